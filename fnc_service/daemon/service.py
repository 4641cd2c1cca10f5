"""The Zenoh adapter: serves protocol v1 for the instances of a :class:`Registry`.

One Zenoh session (router mode, the one clients connect to) holds every subscriber,
queryable and token. Two sessions (queries or intake on a second one, behind a private
unix socket) were measured and removed: one session was as fast or faster, and intake on
a second made query p99 far worse during a flood (docs/zenoh.md, Head-of-line blocking).

Every callback turns a failure into an event or a ``reply_err`` and never
raises into Zenoh; nothing here changes a model except through
:class:`~fnc_service.daemon.instance.Instance`. Usage::

    svc = Service(load_config(path)); svc.start()   # logs "fnc-service ready ..."
    ...; svc.stop()                                  # stop intake, snapshot all, close
"""

from __future__ import annotations

import collections
import concurrent.futures
import contextlib
import logging
import sys
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from typing import Any

import zenoh
from pydantic import ValidationError

from fnc_service.daemon import export, fastlane
from fnc_service.daemon.config import (
    Config,
    ConfigError,
    InstanceSpec,
    SessionOpenError,
    describe_errors,
)
from fnc_service.daemon.instance import META_VERSION, WAITING, _plain, build_model
from fnc_service.daemon.intake import StepDrain, StepIntake, drain_slots
from fnc_service.daemon.metrics import Metrics
from fnc_service.daemon.querypool import QueryPool
from fnc_service.daemon.registry import Registry
from fnc_service.daemon.replicas import Replication, flag
from fnc_service.daemon.waiters import Parked, Waiters
from fnc_service.daemon.zenoh_config import front_config, listen_endpoints
from protocol import codec, keys, messages, validate
from protocol.errors import (
    ExistsError,
    FieldTypeError,
    FncError,
    InvalidError,
    NotFoundError,
    NotReadyError,
    SnapshotError,
    StorageError,
    TooLargeError,
    UnavailableError,
    error_from_wire,
    error_to_wire,
)
from protocol.version import PROTOCOL_REVISION

__all__ = ["Service", "ENCODING"]

log = logging.getLogger("fnc_service.daemon.service")
ENCODING = "application/msgpack"
#: The largest predict request answered on the queryable's thread (what-if sensors of
#: the largest cheap instance fit: see Service._dispatch).
CHEAP_REQUEST_BYTES = 16_384


class Service:
    """One running fnc-service: sessions, declarations, callbacks, shutdown."""

    def __init__(self, config: Config, *, joining: bool | None = None) -> None:
        self.config = config
        # Whether the service meets a fabric at start (start-up fencing waits for it):
        # None, from its own connect endpoints (a worker of `serve --workers` is told).
        self._joining = joining
        self.id = config.service.id
        self.prefix = config.service.prefix
        self.limits = config.limits
        self.registry = Registry(config, on_advance=self._on_advance, on_change=self._on_change)
        self.registry.claim = self._claim
        self.waiters = Waiters(
            answer=self._answer_parked,
            expire=self._expire_parked,
            seq_of=self._seq_of,
            max_parked=config.limits.max_parked,
            max_per_instance=config.limits.max_parked_per_instance,
        )
        # Predict and info are answered here, not on the Zenoh callback thread: a reply
        # can wait on a querier that stopped reading (SPEC §11, ``max_queued_queries``).
        self.queries = QueryPool(
            threads=config.service.query_threads, max_queued=config.limits.max_queued_queries
        )
        self.counters = {"bad_key": 0, "unknown_instance": 0, "events": 0}
        # Refusals for storage (codes storage, unavailable) over the service's life, and
        # the per-instance counts by code (Instance.rejections): metrics only.
        self.storage_errors = 0
        self._rejections_lock = threading.Lock()
        self.metrics = Metrics(self)
        self._front: zenoh.Session | None = None
        self._decl: list[Any] = []  # queryables + service token
        self._subs: list[Any] = []  # intake subscribers on every name (wildcards)
        # Routed intake (SPEC 2): when this service does not answer for names it does not
        # host (other services are up, serve_unknown "auto"), it subscribes to the step
        # and reward keys of its own instances only, so Zenoh brings it their messages
        # alone, not the whole fabric's: name -> its subscribers. Guarded by _token_lock.
        self._routed: dict[str, list[Any]] | None = None
        self._tokens: dict[str, Any] = {}
        self._token_lock = threading.Lock()
        self._intake_open = False
        self._serving = False  # instance tokens wait until the queryables exist
        # Held by an intake callback while it works (one thread per subscriber, so never
        # contended in steady state); stop() takes them to wait for callbacks in flight.
        self._intake_locks = {"step": threading.Lock(), "reward": threading.Lock()}
        self._step_intake = StepIntake(self._on_steps, max_group=self._max_group, hold=_Held)
        self._stop = threading.Event()
        self._durable_thread: threading.Thread | None = None
        self.endpoints: list[str] = []
        # key -> instance name of valid concrete keys already seen, per topic.
        self._names: dict[str, dict[str, str]] = {"step": {}, "reward": {}}
        # Ids of the other services alive on this prefix (their liveliness tokens): with
        # serve_unknown "auto", names this service does not host get no answer meanwhile.
        self._others: set[str] = set()
        # Moves (SPEC 8.3): names moved away recently -> the service they went to; the
        # transfers being received: id -> {name, source, parts, chunks, bytes, deadline}.
        self._moved: dict[str, str] = {}
        self._incoming: dict[str, dict] = {}
        self._arrival_from: dict[str, str] = {}  # instances received, not yet served: source
        self._moves_lock = threading.Lock()
        self._move_timeout = config.service.move_timeout_ms / 1000
        self._admin_pool = concurrent.futures.ThreadPoolExecutor(
            max_workers=ADMIN_THREADS, thread_name_prefix="fnc-admin"
        )
        self.replication = Replication(self)  # followers, both sides (SPEC 8.4)
        # (monotonic time, total steps applied) about once a second (_sample_steps).
        self._step_samples: collections.deque[tuple[float, int]] = collections.deque()
        # The data directory as it may appear in messages (resolved once: info is polled).
        data_dir = config.service.data_dir
        self._path_roots = tuple(
            sorted({str(data_dir.resolve()), str(data_dir.absolute())}, key=len, reverse=True)
        )

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> None:
        cfg = self.config
        # A thread holding the GIL in a long call (a heavy step's kernels, a large reply's
        # encoding) keeps it up to the switch interval after another thread asks for it;
        # every query needs it a few times. Measured in bench/bench_isolation.py (README).
        sys.setswitchinterval(cfg.service.gil_switch_interval_ms / 1000.0)
        front_conf = front_config(cfg.zenoh, prefix=self.prefix)
        self.endpoints = listen_endpoints(front_conf)
        self.metrics.start()  # first: a port it cannot bind stops us before Zenoh opens
        try:
            self._front = zenoh.open(front_conf)
        except zenoh.ZError as exc:
            self._close_sessions()
            raise SessionOpenError(f"cannot open Zenoh session on {self.endpoints}: {exc}") from exc
        log.info(
            "zenoh session open mode=%s endpoints=%s",
            front_conf.get_json("mode"),
            ",".join(self.endpoints),
        )
        # Import the model (and compile its kernels) now, not on the first create.
        from fnc_service.model import cartographer as model  # noqa: F401

        self.registry.restore_all()
        joining = self._joining
        if joining is None:
            joining = bool(front_conf.get_json("connect/endpoints").strip("[] \n"))
        self._fence(joining)
        self.registry.ensure_declared()
        self.waiters.start()
        self.queries.start()
        self._declare()
        self.replication.start_all()
        self.registry.start_snapshotter()
        self._durable_thread = threading.Thread(
            target=self._durable_loop, name="fnc-durable", daemon=True
        )
        self._durable_thread.start()
        log.info(
            "fnc-service ready id=%s endpoints=%s instances=%d",
            self.id,
            ",".join(self.endpoints),
            len(self.registry),
        )

    def _declare(self) -> None:
        front = intake = queries = self._front
        p = self.prefix
        assert front is not None and intake is not None and queries is not None
        self._intake_open = True
        self._declare_wildcards()
        self._decl.append(
            queries.declare_queryable(keys.instance_wildcard("predict", p), self._on_predict)
        )
        self._decl.append(
            queries.declare_queryable(keys.instance_wildcard("info", p), self._on_info)
        )
        self._declare_contract(front, queries)
        # Liveliness last: whoever sees a token can use what it announces.
        self._serving = True
        for name in self.registry.names():
            self._on_change(name, True)
        self._decl.append(front.liveliness().declare_token(keys.live_service(self.id, p)))

    def _declare_wildcards(self) -> None:
        front, p = self._front, self.prefix
        assert front is not None
        self._subs.append(
            StepDrain(
                front,
                keys.instance_wildcard("step", p),
                self._on_steps_any,
                max_group=self._max_group,
                slots=drain_slots(self.limits.max_payload_bytes),
            )
        )
        self._subs += _declared_callbacks(
            lambda: [
                front.declare_subscriber(keys.instance_wildcard("reward", p), self._on_reward_any)
            ]
        )

    def _declare_routed(self, name: str) -> list[Any]:
        front = self._front
        assert front is not None
        return _declared_callbacks(
            lambda: [
                front.declare_subscriber(keys.step(name, self.prefix), self._on_step),
                front.declare_subscriber(keys.reward(name, self.prefix), self._on_reward),
            ]
        )

    def _route_intake(self) -> None:
        """Housekeeping: subscribe to every name while this service answers for names it
        does not host (alone on the prefix, or ``serve_unknown`` true), else to its own
        instances' keys only. A message that arrives during the switch may be dropped
        (as on a link fault): its sender's next one is a gap, and it resends."""
        if self._front is None or not self._intake_open:
            return
        routed = not self._answers_unknown()
        if routed == (self._routed is not None):
            return
        with self._token_lock:
            if routed:
                # Own names first (the wildcard's callback ignores them from now on),
                # then the wildcard goes.
                self._routed = {}
                for name in self.registry.names():
                    self._routed[name] = self._declare_routed(name)
                old, self._subs = self._subs, []
                for sub in old:
                    _undeclare(sub)
            else:
                self._declare_wildcards()
                old_routed, self._routed = self._routed or {}, None
                for subs in old_routed.values():
                    for sub in subs:
                        _undeclare(sub)
        log.info(
            "intake %s",
            "routed: this service's instances only" if routed else "on every name",
        )

    def stop(self) -> None:
        """Stop intake, answer parked queries, snapshot every instance, close."""
        log.info("fnc-service stopping id=%s", self.id)
        self._intake_open = False
        with self._token_lock:
            subs, self._subs = self._subs, []
            for sub in subs:
                _undeclare(sub)
            for routed in (self._routed or {}).values():
                for sub in routed:
                    _undeclare(sub)
            self._routed = None
        for sub in subs:
            if isinstance(sub, StepDrain):
                sub.join()  # it hands over what waited (dropped: intake is closed)
        self._step_intake.close()  # what it queued is handed over (and dropped)
        # Steps already inside a callback finish before the final snapshot.
        for lock in self._intake_locks.values():
            if lock.acquire(timeout=10):
                lock.release()
        self._stop.set()
        self.waiters.close()
        self.queries.close()
        # Admin ops under way (a create, a move) finish before the final snapshots;
        # those not started yet are dropped (their queriers get no reply).
        self._admin_pool.shutdown(wait=True, cancel_futures=True)
        self.replication.drain()  # followers get the last records before we go
        self.registry.stop_snapshotter()
        done = self.registry.snapshot_all()
        log.info("final snapshots written count=%d", len(done))
        for d in self._decl:
            _undeclare(d)
        self._decl.clear()
        with self._token_lock:
            for pair in self._tokens.values():
                for tok in pair:
                    _undeclare(tok)
            self._tokens.clear()
        if self._durable_thread is not None:
            self._durable_thread.join(timeout=5)
        self.registry.close()
        self.metrics.stop()  # before the session closes: a scrape reads its transports
        self._close_sessions()
        log.info("fnc-service stopped id=%s", self.id)

    def zenoh_sessions(self) -> dict[str, int]:
        """Sessions connected to the daemon's Zenoh session now, by mode (client, peer,
        router): its transports (``SessionInfo.transports``)."""
        front = self._front
        out = {"client": 0, "peer": 0, "router": 0}
        if front is None:
            return out
        try:
            for transport in front.info.transports():
                mode = str(transport.whatami).lower()
                out[mode] = out.get(mode, 0) + 1
        except zenoh.ZError as exc:  # closing
            log.debug("zenoh transports not read: %s", exc)
        return out

    def _close_sessions(self) -> None:
        if self._front is not None:
            try:
                self._front.close()
            except zenoh.ZError as exc:
                log.warning("closing a zenoh session failed: %s", exc)
        self._front = None

    # ------------------------------------------------------------------ registry hooks
    def _on_advance(self, name: str) -> None:
        self.waiters.notify(name, self._seq_of(name))

    def _seq_of(self, name: str) -> int | None:
        try:
            return self.registry.get(name).last_seq
        except NotFoundError:
            return None

    def _on_change(self, name: str, present: bool) -> None:
        """Make the instance's token match what the registry serves *now* (``present``
        is the caller's view, which a later change of the same name may have overtaken).
        Predicts parked on the name are looked at again (those of a deleted instance are
        answered ``not_found`` now)."""
        self.waiters.release(name)
        front = self._front
        if front is None or not self._serving:
            return
        with self._token_lock:
            present = self.registry.serves(name)
            routed = self._routed
            if routed is not None and self._intake_open and present != (name in routed):
                if present:  # its messages come to it before its token says it is here
                    routed[name] = self._declare_routed(name)
                else:
                    for sub in routed.pop(name):
                        _undeclare(sub)
            if present == (name in self._tokens):
                return
            if present:
                live = front.liveliness()
                self._tokens[name] = (
                    live.declare_token(keys.live_instance(name, self.prefix)),
                    live.declare_token(keys.live_host(name, self.id, self.prefix)),
                )
            else:
                for token in self._tokens.pop(name):
                    _undeclare(token)

    # ------------------------------------------------------------------ events
    def _event(
        self, name: str | None, kind: str, reason: str, seq: int | None = None, **extra: Any
    ) -> None:
        session = self._front
        if session is None:
            return
        if name is not None:  # whoever may watch an instance sees no server paths
            reason = _redacted(reason, self._path_roots)
        payload = codec.encode(messages.event_to_wire(kind, reason, seq, **extra))
        key = (
            keys.events(name, self.prefix)
            if name is not None
            else keys.service_events(self.id, self.prefix)
        )
        try:
            session.put(key, payload, encoding=ENCODING)
            self.counters["events"] += 1
        except zenoh.ZError as exc:
            log.warning("event not published on %s: %s", key, exc)

    def _reject(
        self, name: str | None, topic: str, exc: FncError, seq: int | None = None, **extra: Any
    ) -> None:
        kind = _EVENT_KIND.get(exc.code, "rejected")
        log.debug("rejected %s for %s: %s", topic, name, exc.message)
        self._count_rejection(name, exc.code)
        extra.update(getattr(exc, "details", None) or {})
        self._event(name, kind, exc.message, seq, topic=topic, code=exc.code, **extra)
        if name is not None and kind == "unknown_instance":
            # Also on the service's own events key: whoever watches the service sees it.
            self._event(None, kind, exc.message, seq, topic=topic, code=exc.code, **extra)

    def _count_rejection(self, name: str | None, code: str) -> None:
        """Count a refusal for the metrics (off the step's accepted path: refusals only)."""
        inst = None
        if name is not None and self.registry.serves(name):
            try:
                inst = self.registry.get(name)
            except FncError:
                inst = None
        with self._rejections_lock:
            if code in ("storage", "unavailable"):
                self.storage_errors += 1
            if inst is not None:
                inst.rejections[code] += 1

    # ------------------------------------------------------------------ intake
    def _intake_instance(self, sample: zenoh.Sample, topic: str):
        """(name, instance, decoded map, its bytes) or None when rejected (event sent)."""
        got = self._intake_target(sample, topic)
        if got is None:
            return None
        name, inst, raw = got
        obj = self._decoded(name, inst, topic, raw)
        return None if obj is None else (name, inst, obj, raw)

    def _decoded(self, name: str, inst: Any, topic: str, raw: bytes) -> dict | None:
        """The map ``raw`` holds, or None when it is refused (event sent)."""
        try:
            return codec.decode_map(raw, max_bytes=self.limits.max_payload_bytes)
        except InvalidError as exc:
            inst.count("rejected")
            self._reject(name, topic, exc)
            return None

    def _intake_target(self, sample: zenoh.Sample, topic: str, raw: bytes | None = None):
        """(name, instance, payload bytes) or None when rejected (event sent); ``raw``:
        the payload's bytes when the caller has them already."""
        key = str(sample.key_expr)
        cache = self._names[topic]
        name = cache.get(key)
        try:
            if name is None:
                name = keys.parse_instance_key(key, topic, self.prefix)
                if len(cache) < 4096:  # bounded: hostile keys cannot grow it forever
                    cache[key] = name
        except InvalidError as exc:
            self.counters["bad_key"] += 1
            self._event(None, "bad_key", exc.message, topic=topic, key=key[:200])
            return None
        try:
            inst = self.registry.get(name)
        except UnavailableError as exc:  # hosted, but its recovery failed at start
            self._reject(name, topic, exc)
            return None
        except NotFoundError as exc:
            if self._answers_unknown():
                self.counters["unknown_instance"] += 1
                self._reject(name, topic, exc)
            return None
        return name, inst, sample.payload.to_bytes() if raw is None else raw

    def _max_group(self) -> int:
        """The most step messages the intake hands over at once (StepDrain, StepIntake)."""
        return min(INTAKE_GROUP, self.limits.max_batch_steps)

    def _on_step(self, sample: zenoh.Sample) -> None:
        self._step_intake.put(sample)

    def _on_steps_any(self, samples: list[zenoh.Sample]) -> None:
        """The subscriber on every name (:class:`StepDrain`)."""
        routed = self._routed
        if routed is not None:
            # switching to routed intake: what its own subscribers have is theirs
            samples = [s for s in samples if not self._routed_key(s, "step", routed)]
        if samples:
            self._on_steps(samples)

    def _on_steps(self, samples: list[zenoh.Sample]) -> None:
        """Step messages in arrival order, one or several taken together
        (:class:`StepIntake`). Consecutive single messages for one instance are offered
        to the fast lane as one batch (the same result as each alone: SPEC 3.4); what it
        does not take is judged message by message, as it always was."""
        with self._intake_locks["step"]:
            if not self._intake_open:
                return
            count = len(samples)
            raws = [s.payload.to_bytes() for s in samples]  # one copy each
            limit = self.limits.max_payload_bytes

            def single(raw: bytes) -> bool:  # a map of 3 to 6 fields: maybe plain
                return bool(raw) and 0x83 <= raw[0] <= 0x86 and len(raw) <= limit

            i = 0
            while i < count:
                key = str(samples[i].key_expr)
                j = i + 1
                if single(raws[i]):
                    while j < count and single(raws[j]) and str(samples[j].key_expr) == key:
                        j += 1
                if j - i == 1 or not self._steps_on_lane(key, raws[i:j]):
                    for k in range(i, j):
                        self._step(samples[k], raws[k])
                i = j

    def _steps_on_lane(self, key: str, raws: list[bytes]) -> bool:
        """Whether single step messages for one key (their payloads: maps of 3 to 6
        fields), offered to the fast lane as one batch, were all applied there (False:
        nothing changed)."""
        try:
            name = self._names["step"].get(key)
            if name is None or not self.registry.serves(name):
                return False  # the first message's own path names what is wrong
            inst = self.registry.get(name)
            return bool(
                inst.apply_plain_batch(codec.batch_payload(raws), self.limits.max_batch_steps)
            )
        except FncError:
            return False
        except Exception as exc:  # a bug: reported as _step reports one; never judged twice
            log.exception("step intake failed")
            self._event(None, "internal", f"{type(exc).__name__}: {exc}", topic="step")
            return True

    def _routed_key(self, sample: zenoh.Sample, topic: str, routed: dict) -> bool:
        """Whether a message the wildcard brought is for a name with its own subscriber
        (only while the wildcard is being withdrawn)."""
        key = str(sample.key_expr)
        name = self._names[topic].get(key)
        if name is None:
            try:
                name = keys.parse_instance_key(key, topic, self.prefix)
            except InvalidError:
                return False
        return name in routed

    def _step(self, sample: zenoh.Sample, raw: bytes | None = None) -> None:
        try:
            got = self._intake_target(sample, "step", raw)
            if got is None:
                return
            name, inst, raw = got
            limits = self.limits
            if (
                raw.startswith(fastlane.BATCH_PREFIX)
                and len(raw) <= limits.max_payload_bytes
                and inst.apply_plain_batch(raw, limits.max_batch_steps)
            ):
                return  # every message applied on the fast lane
            try:
                obj = codec.decode_map(raw, max_bytes=limits.max_payload_bytes)
            except InvalidError as exc:
                # A batch with an entry that does not decode (a key that is not a
                # string, a string that is not UTF-8): each entry is judged alone.
                entries = None
                if len(raw) <= limits.max_payload_bytes:
                    entries = codec.entries_raw(raw, messages.BATCH_FIELD, limits.max_batch_steps)
                if entries is None:
                    inst.count("rejected")
                    self._reject(name, "step", exc)
                else:
                    self._judge_batch(name, inst, [self._entry(e) for e in entries])
                return
            if messages.BATCH_FIELD in obj:
                self._step_batch(name, inst, obj, raw)
            else:
                self._step_one(name, inst, obj, raw)
        except Exception as exc:  # a bug must not kill the subscriber thread
            log.exception("step callback failed")
            self._event(None, "internal", f"{type(exc).__name__}: {exc}", topic="step")

    def _step_one(self, name: str, inst: Any, obj: dict, raw: bytes | None) -> None:
        """Apply one single step message (a decoded map; a batch's entries go through
        :meth:`_judge_batch`)."""
        self._announce(name, inst, obj, inst.apply_one(obj, raw, None), None)
        if inst.waiting_rewards:
            self._drain_rewards(name, inst)  # rewards waiting for this very step

    def _announce(self, name: str, inst: Any, obj: Any, outcome: Any, index: int | None) -> None:
        """The events of one message's outcome (``Instance.apply_one``/``apply_batch``)."""
        verdict, takeover = outcome
        where = {} if index is None else {"index": index}
        if isinstance(verdict, FncError):
            seq = obj.get("seq") if type(obj) is dict else None
            ok = type(seq) is int and 0 <= seq <= validate.SEQ_MAX  # echo int64 only (SPEC 1)
            stream = _stream_of(obj) if type(obj) is dict else {}
            self._reject(name, "step", verdict, seq if ok else None, **stream, **where)
            if takeover is not None:  # a writer's invalid message 0 took it over
                self._takeover(name, takeover, seq if ok else None, **where)
        elif takeover is not None:
            self._takeover(name, takeover, obj.get("seq"), **where)

    def _step_batch(self, name: str, inst: Any, obj: dict, raw: bytes) -> None:
        """A step batch (SPEC 3.4): each message judged and applied as if it had come
        alone, in order (in groups of up to BATCH_GROUP with one journal write each,
        where the instance allows: ``Instance.apply_batch``); the batch itself is
        refused whole only when malformed."""
        try:
            steps = messages.parse_batch(obj, self.limits.max_batch_steps)
            raws = codec.map_items_raw(raw, messages.BATCH_FIELD)
        except InvalidError as exc:
            inst.count("rejected")
            self._reject(name, "step", exc)
            return
        items = [
            (message, message_raw, _screen(message, message_raw))
            for message, message_raw in zip(steps, raws, strict=True)
        ]
        self._judge_batch(name, inst, items)

    def _entry(self, raw: bytes) -> tuple[Any, bytes, FncError | None]:
        """A batch's entry decoded alone, as a single message would be: ``(map, raw,
        None)``, or ``(None, raw, the error it would get alone)``."""
        try:
            return codec.decode_map(raw, max_bytes=self.limits.max_payload_bytes), raw, None
        except InvalidError as exc:
            return None, raw, exc

    def _judge_batch(
        self, name: str, inst: Any, items: list[tuple[Any, bytes, FncError | None]]
    ) -> None:
        """Judge a batch's entries in order (``(message, its bytes, the error it gets
        before it is parsed, or None)``), each as if it had come alone."""
        index = 0
        while index < len(items):
            if inst.deleted:
                return  # the rest would only be refused one by one
            if inst.groups_batches():
                group = items[index : index + BATCH_GROUP]
                for k, outcome in enumerate(inst.apply_batch(group)):
                    self._announce(name, inst, _judged(group[k]), outcome, index + k)
                index += len(group)
                if inst.waiting_rewards:
                    self._drain_rewards(name, inst)
                continue
            message, message_raw, error = items[index]
            outcome = inst.apply_one(message, message_raw, error)
            self._announce(name, inst, _judged(items[index]), outcome, index)
            if inst.waiting_rewards:
                self._drain_rewards(name, inst)
            index += 1

    def _takeover(
        self, name: str, takeover: tuple[str | None, str], seq: int | None, **where: int
    ) -> None:
        previous, writer = takeover
        reason = f"writer {writer!r} now writes instance {name!r}"
        if previous is not None:
            reason += f", taken over from writer {previous!r}"
        log.info("instance %s: %s at seq %s", name, reason, seq)
        self._event(
            name, "writer", reason, seq, topic="step", writer=writer, previous=previous, **where
        )

    def _on_reward(self, sample: zenoh.Sample) -> None:
        with self._intake_locks["reward"]:
            if self._intake_open:
                self._reward(sample)

    def _on_reward_any(self, sample: zenoh.Sample) -> None:
        routed = self._routed
        if routed is not None and self._routed_key(sample, "reward", routed):
            return
        self._on_reward(sample)

    def _reward(self, sample: zenoh.Sample) -> None:
        try:
            got = self._intake_instance(sample, "reward")
            if got is None:
                return
            name, inst, obj, _ = got
            try:
                reward = messages.parse_reward(obj)
            except InvalidError as exc:
                inst.count("rejected")
                self._reject(name, "reward", exc)
                return
            try:
                k = inst.feedback(reward, wait_s=self.limits.max_wait_ms / 1000.0)
            except FncError as exc:  # InvalidError (bad channel), StorageError, GapError
                self._reject_reward(name, reward, exc)
                return
            if k is None or k == WAITING:
                return  # a resend already applied, or waiting for the step it rates
            log.debug(
                "feedback name=%s channel=%d value=%s source=%s",
                name,
                k,
                reward.value,
                reward.source,
            )
        except Exception as exc:
            log.exception("reward callback failed")
            self._event(None, "internal", f"{type(exc).__name__}: {exc}", topic="reward")

    def _reject_reward(self, name: str, reward: messages.Reward, exc: FncError) -> None:
        extra: dict[str, Any] = (
            {} if reward.writer is None else {"writer": reward.writer, "n": reward.n}
        )
        if reward.at_seq is not None:
            extra["at_seq"] = reward.at_seq
        self._reject(name, "reward", exc, **extra)

    def _drain_rewards(self, name: str, inst: Any) -> None:
        """Apply rewards whose step has come, refuse those that waited too long."""
        for reward, result in inst.drain_rewards():
            if isinstance(result, FncError):
                self._reject_reward(name, reward, result)

    def _durable_loop(self) -> None:
        """Publish a ``durable`` event when an instance's durability (as its store answers
        it) advances. State is kept per instance object, so a re-created name starts
        afresh."""
        seen: dict[Any, tuple[int | None, bool]] = {}
        troubled: dict[Any, str] = {}  # instance -> the storage problem last seen
        last_probe = 0.0
        while not self._stop.wait(0.1):
            now = time.monotonic()
            probe, last_probe = (True, now) if now - last_probe >= 0.5 else (False, last_probe)
            current = self.registry.instances()
            self._sample_steps(now, current)
            self._expire_moves(now)
            self.replication.tick(now)
            self._route_intake()
            for table in (seen, troubled):
                for gone in set(table).difference(current):
                    del table[gone]
            for inst in current:
                self._watch_storage(inst, troubled, probe)
                if inst.waiting_rewards:
                    self._drain_rewards(inst.name, inst)  # expire those waiting too long
                try:
                    state = inst.durability()
                except FncError as exc:  # a store in trouble reports through info
                    log.debug("durability of %s unknown: %s", inst.name, exc)
                    continue
                d, completed = state
                if d is not None and seen.get(inst) != state:
                    seen[inst] = state
                    self._event(
                        inst.name,
                        "durable",
                        f"steps up to {d} are on disk",
                        durable_seq=d,
                        durable_completed=completed,
                    )

    def _sample_steps(self, now: float, current: list[Any]) -> None:
        """Keep (time, steps applied by every instance) about once a second for the last
        ``STEPS_RATE_WINDOW_S``: the ``steps_per_s`` of ``list`` (SPEC 8)."""
        samples = self._step_samples
        if samples and now - samples[-1][0] < 1.0:
            return
        samples.append((now, sum(inst.counters["steps"] for inst in current)))
        while len(samples) > 2 and now - samples[1][0] >= STEPS_RATE_WINDOW_S:
            samples.popleft()

    def steps_per_s(self) -> float:
        """Observations applied per second over the last ~10 s, by every instance (an
        instance deleted meanwhile makes it low for that long)."""
        samples = list(self._step_samples)
        if len(samples) < 2:
            return 0.0
        (t0, s0), (t1, s1) = samples[0], samples[-1]
        return max(0.0, (s1 - s0) / (t1 - t0)) if t1 > t0 else 0.0

    def _watch_storage(self, inst: Any, troubled: dict[Any, str], probe: bool) -> None:
        """Notice by itself that an instance's journal works again: a failed append is
        retried with a record that changes nothing (every 0.5 s); a failed fsync clears
        with the snapshot the snapshotter retries. Recovery is announced as a ``storage``
        event with ``recovered: true`` (no topic), so writers know when to resend."""
        problem = inst.storage_problem()
        if problem is not None:
            troubled[inst] = problem
            if probe and inst.probe_storage():
                problem = inst.storage_problem()
        if problem is None and troubled.pop(inst, None) is not None:
            log.info("instance %s: journal writable again", inst.name)
            self._event(
                inst.name,
                "storage",
                "the journal is writable again; resend what was refused",
                recovered=True,
            )

    # ------------------------------------------------------------------ queries
    def _reply(self, query: zenoh.Query, key: str, body: Any) -> None:
        query.reply(key, codec.encode(body), encoding=ENCODING)

    def _reply_err(self, query: zenoh.Query, exc: BaseException, op: str | None = None) -> None:
        # The service id and op go with every error (SPEC 9): replies to a wildcard query
        # come from several services and must be told apart. The op defaults to the key's
        # last chunk (predict, info, the admin op asked for).
        if op is None:
            op = str(query.key_expr).rsplit("/", 1)[-1]
        body = error_to_wire(exc, service=self.id, op=op)
        if op not in keys.ADMIN_OPS:  # a storage or recovery message names server paths
            body = self._public(body)
        query.reply_err(codec.encode(body), encoding=ENCODING)

    def _public(self, body: dict) -> dict:
        """A reply as any planner may see it: no server paths (SPEC section 6). Only admin
        replies carry ``last_snapshot.path`` and paths in messages."""
        snap = body.get("last_snapshot")
        if isinstance(snap, dict) and "path" in snap:
            body["last_snapshot"] = {k: v for k, v in snap.items() if k != "path"}
        return _redacted(body, self._path_roots)

    def _query_instance(self, query: zenoh.Query, topic: str):
        name = keys.parse_instance_key(str(query.key_expr), topic, self.prefix)
        inst = self.registry.get(name)
        obj = codec.decode_map(
            query.payload.to_bytes() if query.payload is not None else b"",
            max_bytes=self.limits.max_payload_bytes,
            empty_ok=True,
        )
        return name, inst, obj

    def _dispatch(
        self,
        query: zenoh.Query,
        topic: str,
        handler: Callable[[zenoh.Query], bool],
        *,
        inline_cheap: bool = False,
    ) -> None:
        """Queryable callback: queue ``handler(query)`` on the query pool under the
        instance's name (True from it: the query was kept, e.g. parked; else dropped).

        ``inline_cheap``: run it here instead when the instance's queries are cheap
        (:attr:`Instance.cheap_queries`) and none of its queries is queued or running:
        a thread hop costs more than such a predict, and answering one takes this
        thread no longer than decoding a step takes the step intake's."""
        try:
            name = keys.parse_instance_key(str(query.key_expr), topic, self.prefix)
        except InvalidError as exc:
            self._reply_err(query, exc)
            return

        def job() -> None:
            kept = False
            try:
                kept = handler(query)
            finally:
                if not kept:
                    query.drop()

        if self.queries.closing:  # shutting down: answer here, as before the pool
            job()
        elif inline_cheap and self._cheap(name, query) and self.queries.idle(name):
            job()
        elif not self.queries.submit(name, job):
            self._reply_err(
                query,
                TooLargeError(
                    f"queued queries on instance {name!r} (limits.max_queued_queries)",
                    self.queries.max_queued,
                    self.queries.max_queued + 1,
                ),
            )

    def _cheap(self, name: str, query: zenoh.Query) -> bool:
        """A cheap instance and a small request (a large payload is decoded by the pool:
        decoding a megabyte here would hold up every other predict)."""
        inst = self.registry.peek(name)
        if inst is None or not inst.cheap_queries:
            return False
        payload = query.payload
        return payload is None or len(payload) <= CHEAP_REQUEST_BYTES

    def _on_predict(self, query: zenoh.Query) -> None:
        if self.metrics.enabled:
            start = time.perf_counter()
            self._dispatch(query, "predict", lambda q: self._predict(q, start), inline_cheap=True)
        else:
            self._dispatch(query, "predict", self._predict, inline_cheap=True)

    def _predict(self, query: zenoh.Query, start: float | None = None) -> bool:
        try:
            try:
                name, inst, obj = self._query_instance(query, "predict")
            except NotFoundError:
                if not self._answers_unknown():
                    return False
                raise
            req = messages.parse_predict(obj)
            req = messages.check_predict(req, inst.model.n_features)
            if req.min_seq is not None and not inst.seq_reached(req.min_seq):
                wait_ms = self.limits.max_wait_ms
                if req.timeout_ms is not None:
                    wait_ms = min(wait_ms, req.timeout_ms)
                parked = Parked(
                    name,
                    req.min_seq,
                    time.monotonic() + wait_ms / 1000.0,
                    query,
                    req,
                    extra={"instance": inst},
                )
                if wait_ms > 0 and self.waiters.park(parked):
                    return True  # answered by the waiter thread
                raise _not_ready(inst, req.min_seq)
            self._reply(query, keys.predict(name, self.prefix), inst.predict(req))
            if start is not None:
                self.metrics.observe_predict(inst, time.perf_counter() - start)
        except FncError as exc:
            self._reply_err(query, exc)
        except Exception as exc:
            log.exception("predict failed")
            self._reply_err(query, exc)
        return False

    def _answer_parked(self, p: Parked) -> bool:
        """Waiter thread, a step's or a delete's: True once the query's answer is handed
        to the query pool (or given)."""
        inst = self.registry.peek(p.name)
        if inst is None or inst is not p.extra.get("instance", inst):
            # Deleted (and perhaps created anew) while the predict waited: the step it
            # waits for would be another instance's. (An error made here, not raised: a
            # traceback kept by the answer job would keep its frames' objects alive
            # through f_back, e.g. the admin query of a delete, whose final reply Zenoh
            # sends only when it is dropped.)
            to = self._moved.get(p.name)
            self._finish_parked(
                p,
                NotReadyError(
                    f"instance {p.name!r} moved to service {to!r} while the predict waited "
                    f"for step {p.min_seq}; ask again (SPEC 8.3)"
                )
                if to is not None
                else NotFoundError(
                    f"instance {p.name!r} was deleted while the predict waited for step {p.min_seq}"
                ),
            )
            return True
        if not inst.seq_reached(p.min_seq):
            return False

        def job() -> None:
            try:
                self._reply(p.query, keys.predict(p.name, self.prefix), inst.predict(p.request))
            except FncError as exc:
                self._reply_err(p.query, exc)
            finally:
                p.query.drop()

        if inst.cheap_queries and self.queries.idle(p.name):
            job()  # cheaper than a thread hop (see _dispatch)
        elif not self.queries.submit(p.name, job):
            job()  # the pool is full or closing: answer here rather than not at all
        return True

    def _expire_parked(self, p: Parked) -> None:
        try:
            inst = self.registry.get(p.name)
            exc: FncError = _not_ready(inst, p.min_seq)
        except NotFoundError as nf:
            exc = nf.with_traceback(None)  # (see _answer_parked)
        self._finish_parked(p, exc)

    def _finish_parked(self, p: Parked, exc: FncError) -> None:
        def job() -> None:
            try:
                self._reply_err(p.query, exc)
            finally:
                p.query.drop()

        if not self.queries.submit(p.name, job):
            job()

    def _on_info(self, query: zenoh.Query) -> None:
        self._dispatch(query, "info", self._info)

    def _info(self, query: zenoh.Query) -> bool:
        try:
            try:
                name, inst, obj = self._query_instance(query, "info")
            except NotFoundError:
                if not self._answers_unknown():
                    return False
                raise
            writer = messages.parse_info(obj)
            self._reply(
                query,
                keys.info(name, self.prefix),
                self._public(self._info_map(inst, writer)),
            )
        except FncError as exc:
            self._reply_err(query, exc)
        except Exception as exc:
            log.exception("info failed")
            self._reply_err(query, exc)
        return False

    def _info_map(self, inst: Any, writer: str | None = None) -> dict:
        """An instance's ``info`` as the service answers it (SPEC 6): who serves it, the
        protocol, and the limits a sender sizes its messages by (revision 1.5)."""
        return {
            "service": self.id,
            "protocol": PROTOCOL_REVISION,
            **inst.info(writer),
            "limits": {
                "max_payload_bytes": self.limits.max_payload_bytes,
                "max_batch_steps": self.limits.max_batch_steps,
            },
        }

    # ------------------------------------------------------------------ contract
    def _declare_contract(self, front: zenoh.Session, queries: zenoh.Session) -> None:
        """The admin space, answers for keys that take no queries, and the watch on other
        services (SPEC sections 2, 8, 9)."""
        p = self.prefix
        # One queryable for the whole admin space of this service: an op runs only for its
        # concrete key; a wildcard or an unknown op is answered `invalid` and runs nothing.
        self._decl.append(
            queries.declare_queryable(f"{p}/@admin/{self.id}/**", self._on_admin, complete=True)
        )
        for topic in PUT_ONLY_TOPICS:
            self._decl.append(
                queries.declare_queryable(keys.instance_wildcard(topic, p), self._on_put_only)
            )
        self._decl.append(
            queries.declare_queryable(keys.service_events(self.id, p), self._on_put_only)
        )
        self._decl.append(
            front.liveliness().declare_subscriber(
                keys.live_services(p), self._on_service_token, history=True
            )
        )
        self._decl.append(
            front.liveliness().declare_subscriber(
                keys.live_hosts(p), self._on_host_token, history=True
            )
        )

    @contextlib.contextmanager
    def _claim(self, name: str) -> Iterator[None]:
        """Names are unique across a fabric (SPEC 8.2): held around the creation of
        ``name``, once this service's own checks passed. Declare the claim token
        ``<prefix>/@claim/<name>/<id>``; with other services alive, wait
        ``create_settle_ms`` for it to reach them (and theirs to reach us), then refuse
        (ExistsError) if a service serves the name, or has already won it (its token
        ``.../<id>/won``), or claims it too with a lower id. The winner (a lone service at
        once) declares ``.../<id>/won``: a later claimant, whatever its id, then loses.
        Both are withdrawn after the instance's own token is declared, so a later
        claimant sees one or the other."""
        front = self._front
        if front is None:
            yield
            return
        claim_key = keys.claim(name, self.id, self.prefix)
        tokens = [front.liveliness().declare_token(claim_key)]
        try:
            if self._others:
                time.sleep(self.config.service.create_settle_ms / 1000)
                self._check_claims(front, name)
            tokens.append(front.liveliness().declare_token(f"{claim_key}/won"))
            yield
        finally:
            for token in tokens:
                try:
                    token.undeclare()
                except zenoh.ZError as exc:  # closing
                    log.debug("claim on %s not withdrawn: %s", name, exc)

    def _fence(self, joining: bool) -> None:
        """Before serving anything (SPEC 8.2): refuse to start under a service id already
        alive on the prefix, and do not serve a restored instance whose name another
        service serves now (created there while this one was down): it is listed failed,
        its files kept. ``joining``: connect endpoints are configured, so wait up to
        FENCE_WAIT_S for the fabric's tokens to arrive."""
        front = self._front
        assert front is not None
        deadline = time.monotonic() + (FENCE_WAIT_S if joining else 0.0)
        while True:
            services = {
                k.rsplit("/", 1)[-1] for k in _live_keys(front, keys.live_services(self.prefix))
            }
            if services or time.monotonic() >= deadline:
                break
            time.sleep(0.02)
        if self.id in services:
            # Perhaps this service's previous process, just gone: its token lasts until
            # Zenoh's lease ends (10 s for a frozen process). Refuse only if it stays.
            log.warning("service id %s seen alive on the fabric; waiting for it to go", self.id)
            deadline = time.monotonic() + DUPLICATE_WAIT_S
            while self.id in services and time.monotonic() < deadline:
                time.sleep(0.25)
                services = {
                    k.rsplit("/", 1)[-1] for k in _live_keys(front, keys.live_services(self.prefix))
                }
        if self.id in services:
            raise ConfigError(
                f"service id {self.id!r} is already used by a running service on prefix "
                f"{self.prefix!r} (still alive after {DUPLICATE_WAIT_S:g} s): give each "
                "service of a fabric its own id"
            )
        if not services:
            if joining:
                log.warning(
                    "no other service seen within %g s on the connect endpoints: restored "
                    "instances are served unchecked (a peer that is down or frozen cannot "
                    "say whether it serves one of these names; SPEC 8.2)",
                    FENCE_WAIT_S,
                )
            return
        live = {k.rsplit("/", 1)[-1] for k in _live_keys(front, f"{self.prefix}/@live/instance/*")}
        for name in sorted(live & set(self.registry.names())):
            inst = self.registry.get(name)
            mine, follower = inst.epoch, inst.follower
            host, theirs = self._served_elsewhere(name)
            if theirs is not None and mine > theirs:
                # This copy took over from the one served there (a failover, SPEC 8.4):
                # that one is stale and steps down when it next reaches its follower.
                log.warning(
                    "instance %s: served elsewhere at epoch %d, here %d: served here",
                    name,
                    theirs,
                    mine,
                )
                continue
            if host is not None and host == follower and theirs is not None and theirs > mine:
                # Its follower took it over while this service was down (SPEC 8.4): this
                # copy is stale; it is dropped and this service becomes the follower.
                self.registry.fence(
                    name,
                    f"its follower, service {host!r}, took it over (epoch {theirs}) "
                    "while this service was down: this copy is stale and is replaced by a "
                    f"copy followed for {host!r}",
                )
                self.replication.rejoin(name, host)
                continue
            self.registry.fence(
                name,
                "another service of the fabric serves this name (it was created there while "
                "this service was down); not served here, files kept: delete it here, or "
                "delete or move the other one and restart",
            )

    def _check_claims(self, front: zenoh.Session, name: str) -> None:
        """ExistsError if ``name`` is served, won or claimed first elsewhere (SPEC 8.2)."""
        if _live_keys(front, keys.live_instance(name, self.prefix)):
            raise ExistsError(
                f"instance {name!r} exists on another service of this fabric"
                f"{self._host_of(front, name)}; names are unique across services"
            )
        base = keys.claims(name, self.prefix)[: -len("*")]
        won, rivals = set(), set()
        for key in _live_keys(front, base + "**"):
            rest = key[len(base) :].split("/")
            if rest[0] == self.id:
                continue
            (won if rest[1:] == ["won"] else rivals).add(rest[0])
        if won:
            raise ExistsError(
                f"instance {name!r} is being created on service {min(won)!r} (names are "
                "unique across services)"
            )
        if rivals and min(rivals) < self.id:
            raise ExistsError(
                f"instance {name!r} is being created on service {min(rivals)!r} at the same "
                f"time (of two creates of one name, the lower service id wins)"
            )

    def _live_instance(self, name: str) -> bool:
        """Whether some service of the fabric declares instance ``name`` now."""
        front = self._front
        return front is not None and bool(_live_keys(front, keys.live_instance(name, self.prefix)))

    def infos_elsewhere(self, name: str, timeout: float = 1.0) -> dict[str, dict]:
        """The ``info`` of ``name`` from every other service that answers it, by
        service id (every reply: two services may serve one name, SPEC 8.4)."""
        front = self._front
        out: dict[str, dict] = {}
        if front is None:
            return out
        try:
            for reply in front.get(
                keys.info(name, self.prefix),
                timeout=timeout,
                consolidation=zenoh.ConsolidationMode.NONE,
            ):
                if reply.ok is not None:
                    got = codec.decode(reply.ok.payload.to_bytes())
                    sid = got.get("service") if isinstance(got, dict) else None
                    if type(sid) is str and sid != self.id:
                        out[sid] = got
        except (zenoh.ZError, FncError):
            pass
        return out

    def _served_elsewhere(self, name: str) -> tuple[str | None, int | None]:
        """``(service, epoch)`` from another service's ``info`` of ``name`` (None
        for what it does not say: no answer, or an older service)."""
        for sid, got in self.infos_elsewhere(name).items():
            g = got.get("epoch")
            return sid, (g if type(g) is int else None)
        return None, None

    def _host_of(self, front: zenoh.Session, name: str) -> str:
        """`` (service X)`` from the name's own info, or "" if it does not say."""
        try:
            for reply in front.get(keys.info(name, self.prefix), timeout=1.0):
                if reply.ok is not None:
                    service = codec.decode(reply.ok.payload.to_bytes()).get("service")
                    if isinstance(service, str):
                        return f" (service {service!r})"
        except (zenoh.ZError, FncError, AttributeError):
            pass
        return ""

    def _answers_unknown(self) -> bool:
        """Whether to answer for a name this service does not host (``serve_unknown``)."""
        mode = self.config.service.serve_unknown
        return (not self._others) if mode == "auto" else bool(mode)

    def _on_service_token(self, sample: zenoh.Sample) -> None:
        sid = str(sample.key_expr).rsplit("/", 1)[-1]
        if sid == self.id:
            return
        if sample.kind == zenoh.SampleKind.PUT:
            if sid not in self._others:
                self._others.add(sid)
                log.info(
                    "other service on prefix %s: %s (serve_unknown=%s)",
                    self.prefix,
                    sid,
                    self.config.service.serve_unknown,
                )
        elif sid in self._others:
            self._others.discard(sid)
            log.info("service %s on prefix %s is gone", sid, self.prefix)

    def _on_host_token(self, sample: zenoh.Sample) -> None:
        """Another service declares that it serves a name this one serves (a stale copy
        back from a partition, a restart while its successor was away): SPEC 8.4,
        resolved on an admin thread (the older epoch, or the higher id, steps down)."""
        if sample.kind != zenoh.SampleKind.PUT:
            return
        parts = str(sample.key_expr).rsplit("/", 2)
        if len(parts) != 3 or parts[2] == self.id or not self.registry.serves(parts[1]):
            return
        try:
            self._admin_pool.submit(self.replication.resolve_duplicate, parts[1], parts[2])
        except RuntimeError:  # stopping
            pass

    def _on_put_only(self, query: zenoh.Query) -> None:
        key = str(query.key_expr)
        topic = key.rsplit("/", 1)[-1]
        try:
            if topic in PUT_ONLY_TOPICS and not _is_wildcard(key):
                name = keys.parse_instance_key(key, topic, self.prefix)
                if (
                    not self.registry.serves(name)
                    and not self.registry.failed().get(name)
                    and not self._answers_unknown()
                ):
                    return  # not ours: the service hosting it answers
                what = f"{self.prefix}/{name}"
            else:
                what = f"{self.prefix}/<name>"
            kind = (
                "published by the service" if topic == "events" or "@events" in key else "put only"
            )
            raise InvalidError(
                f"{key} takes no queries ({kind}); query {what}/predict or {what}/info, "
                f"or the admin ops {self.prefix}/@admin/{self.id}/<op> "
                f"({', '.join(keys.ADMIN_OPS)})"
            )
        except FncError as exc:
            self._reply_err(query, exc)
        except Exception as exc:
            log.exception("query on %s failed", key)
            self._reply_err(query, exc)

    # ------------------------------------------------------------------ admin
    def _on_admin(self, query: zenoh.Query) -> None:
        """Admin queries run on their own threads: a long one (a move, a create waiting
        for its claim, a big export) holds up neither the others nor Zenoh's callback."""
        try:
            self._admin_pool.submit(self._admin_job, query)
        except RuntimeError:  # stopping: the pool is shut down
            self._reply_err(query, UnavailableError("the service is stopping"))

    def _admin_job(self, query: zenoh.Query) -> None:
        try:
            self._admin(query)
        except zenoh.ZError as exc:  # the session closed while it ran
            log.debug("admin reply not sent: %s", exc)
        finally:
            query.drop()

    def _admin(self, query: zenoh.Query) -> None:
        key = str(query.key_expr)
        op = key.rsplit("/", 1)[-1]
        try:
            handler = {
                "create": self._admin_create,
                "delete": self._admin_delete,
                "list": self._admin_list,
                "snapshot": self._admin_snapshot,
                "export": self._admin_export,
                "import": self._admin_import,
                "fork": self._admin_fork,
                "checksum": self._admin_checksum,
                "move": self._admin_move,
                "receive": self._admin_receive,
                "tail": self._admin_tail,
                "activate": self._admin_activate,
                "follow": self.replication.follow,
                "replicate": self.replication.replicate,
                "unfollow": self.replication.unfollow,
                "promote": self.replication.promote,
            }.get(op)
            if handler is None or key != keys.admin(self.id, op, self.prefix):
                raise InvalidError(_admin_refusal(key, op, self.id, self.prefix))
            payload = query.payload.to_bytes() if query.payload is not None else b""
            limit = self.limits.max_payload_bytes
            if op == "import" and len(payload) > limit:
                raise TooLargeError(
                    "import: request bytes (limits.max_payload_bytes; raise it in the "
                    "service config to import a bigger export, SPEC section 8.1)",
                    limit,
                    len(payload),
                )
            obj = codec.decode_map(payload, max_bytes=limit, empty_ok=True, nested=True)
            body = codec.encode(handler(obj))
            if len(body) > limit:  # e.g. the export of a big model (SPEC 8.1, 11)
                raise TooLargeError(
                    f"{op}: reply bytes (limits.max_payload_bytes; export a bigger model "
                    "offline with `fnc replay <data-dir>/<name> -o FILE`, or raise the "
                    "limit, SPEC section 8.1)",
                    limit,
                    len(body),
                )
            query.reply(key, body, encoding=ENCODING)
        except FncError as exc:
            self._reply_err(query, exc, op)
        except Exception as exc:
            log.exception("admin %s failed", op)
            self._reply_err(query, exc, op)

    def _admin_create(self, obj: dict) -> dict:
        try:
            spec = InstanceSpec.model_validate(obj)
        except ValidationError as exc:
            raise InvalidError(f"create: {describe_errors(exc, 'payload')}") from exc
        inst = self.registry.create(spec)
        return self._info_map(inst)

    def _admin_delete(self, obj: dict) -> dict:
        _only(obj, {"name", "force"}, "delete")
        name = messages.instance_name(obj)
        with self.replication.busy(name, "delete"):
            return self._delete_instance(name, obj)

    def _delete_instance(self, name: str, obj: dict) -> dict:
        force = flag(obj, "force")
        try:
            inst = self.registry.get(name)
        except FncError:  # not hosted, or failed at start: the registry says which
            inst = None
        if inst is not None:  # its follower's copy goes first, confirmed (SPEC 8.4)
            self.replication.release(inst, force=force, what="delete")
        self.registry.delete(name)
        if inst is not None:  # rewards that waited for a step of it will never be applied
            gone = NotFoundError(f"instance {name!r} was deleted while the reward waited")
            for reward in inst.take_waiting_rewards():
                self._reject_reward(name, reward, gone)
        return {"service": self.id, "name": name, "deleted": True}

    def _admin_export(self, obj: dict) -> dict:
        _only(obj, {"name"}, "export")
        name = messages.instance_name(obj)
        blob, meta = self.registry.get(name).export_state()
        data = export.encode(blob, meta, name=name)
        return {
            "service": self.id,
            "name": name,
            "seq": meta["last_seq"],
            "format": export.EXPORT_VERSION,
            "model_sha256": export.model_sha256(blob),
            "bytes": len(data),
            "data": data,
        }

    def _admin_checksum(self, obj: dict) -> dict:
        _only(obj, {"name"}, "checksum")
        name = messages.instance_name(obj)
        blob, seq = self.registry.get(name).model_state_bytes()
        return {
            "service": self.id,
            "name": name,
            "seq": seq,
            "model_sha256": export.model_sha256(blob),
            "model_bytes": len(blob),
        }

    def _admin_import(self, obj: dict) -> dict:
        _only(obj, {"name", "data"}, "import")
        name = messages.instance_name(obj)
        if "data" not in obj:
            raise InvalidError("import: data: missing (the bytes of an export, msgpack bin)")
        inst = self._create_from_export(name, obj["data"], "import")
        return self._info_map(inst)

    def _create_from_export(
        self, name: str, data: Any, how: str, follow_of: str | None = None
    ) -> Any:
        """``registry.create`` of instance ``name`` from the bytes of an export file
        (``how``: ``import``; ``move``: the streams are taken over and the instance
        waits for its activation; ``follow``: a copy followed for ``follow_of``)."""
        from fnc_service.model.cartographer import Cartographer

        blob, meta = export.decode(data)
        inst_meta = meta["instance"]
        if inst_meta.get("version") != META_VERSION:
            raise InvalidError(
                f"{how}: data: instance meta version "
                f"{inst_meta.get('version')!r}, this service reads only "
                f"{META_VERSION}"
            )
        spec_map = inst_meta.get("spec")
        if not isinstance(spec_map, dict):
            raise InvalidError(f"{how}: data: meta.instance.spec: expected a map")
        try:
            spec = InstanceSpec.model_validate({**spec_map, "name": name})
        except ValidationError as exc:
            raise InvalidError(f"{how}: data: meta.instance.spec: {describe_errors(exc)}") from exc
        try:
            model = Cartographer.from_bytes(blob)
            if (model.n_features, model.n_actions, model.n_rewards) != (
                spec.n_features,
                spec.n_actions,
                spec.n_rewards,
            ):
                raise SnapshotError("model dimensions differ from meta.instance.spec")
            if _plain(model.params) != _plain(build_model(spec).params):
                raise SnapshotError("model options differ from meta.instance.spec")
            return self.registry.create(
                spec, model=model, meta=inst_meta, how=how, follow_of=follow_of
            )
        except SnapshotError as exc:
            raise InvalidError(f"{how}: data: {exc.reason}") from exc

    # ------------------------------------------------------------------ moves (SPEC 8.3)
    def _admin_move(self, obj: dict) -> dict:
        """Move instance ``name`` to service ``to``: freeze it here (steps and rewards are
        refused for storage, so their senders resend them later), send its export to
        ``to`` in parts, stop serving it here, have ``to`` serve it, remove it here. A
        failure before ``to`` serves it serves it here again."""
        _only(obj, {"name", "to"}, "move")
        name = messages.instance_name(obj)
        to = keys.validate_name(obj.get("to"), "to")
        with self.replication.busy(name, "move", f"a move to service {to!r}"):
            return self._move(name, to)

    def _move(self, name: str, to: str) -> dict:
        if to == self.id:
            raise InvalidError(f"move: to: {to!r} is this service; name another one")
        if to not in self._others:
            raise NotFoundError(f"move: to: no service {to!r} is alive on prefix {self.prefix!r}")
        inst = self.registry.get(name)
        started = time.monotonic()
        detached = False
        # The export is sent while the instance still takes messages; what they journal
        # meanwhile is kept and sent after (the tail). NotReadyError if a move is under
        # way (before the try: that move's state is not this one's to undo).
        blob, meta = inst.export_tapped(to, MOVE_TAIL_BYTES)
        # The follower keeps its copy through the move; the target syncs it afresh
        # (SPEC 8.4). Until then that copy is the second one of what was acknowledged.
        self.replication.forget(name, tell=False)
        try:
            data = export.encode(blob, meta, name=name)
            transfer = uuid.uuid4().hex
            parts = [data[i : i + MOVE_PART_BYTES] for i in range(0, len(data), MOVE_PART_BYTES)]
            for i, part in enumerate(parts):
                self._ask(
                    to,
                    "receive",
                    {
                        "transfer": transfer,
                        "name": name,
                        "from": self.id,
                        "part": i,
                        "parts": len(parts),
                        "data": part,
                    },
                )
            # What came during the transfer follows, still serving, for a few rounds while
            # it is long; the last (short) round is sent frozen.
            unsent: list[bytes] = []
            tail_count = 0
            previous = None
            for _ in range(MOVE_LIVE_ROUNDS):
                if inst.moving is not None:  # it froze itself (too much came meanwhile)
                    break
                batch = inst.untap(keep=True)
                if len(batch) < MOVE_LIVE_TAIL or (previous is not None and len(batch) >= previous):
                    unsent = batch  # short, or not shrinking (the target does not keep up)
                    break
                previous = len(batch)
                t_round = time.monotonic()
                self._send_tail(to, transfer, name, batch)
                tail_count += len(batch)
                log.info(
                    "move of %s: %d records sent while serving in %.0f ms",
                    name,
                    len(batch),
                    (time.monotonic() - t_round) * 1e3,
                )
            frozen = time.monotonic()
            inst.freeze(to)  # from here on every message is refused (and resent to `to`)
            unsent += inst.untap()
            frozen_seq = inst.last_seq
            t_tail = time.monotonic()
            self._send_tail(to, transfer, name, unsent)
            tail_count += len(unsent)
            log.info(
                "move of %s: frozen after %.0f ms; last %d records sent in %.0f ms",
                name,
                (t_tail - frozen) * 1e3,
                len(unsent),
                (time.monotonic() - t_tail) * 1e3,
            )
            with self._moves_lock:
                self._moved[name] = to
            self.registry.detach(name, to)  # not served here from now on
            detached = True
            try:
                reply = self._ask(to, "activate", {"transfer": transfer, "name": name})
            except UnavailableError:
                # No answer: `to` may have activated it (a stalled target). Serving it
                # here again could make two hosts serve it: wait for its token instead.
                reply = self._await_activation(name, to)
        except _MoveUnknown as exc:
            raise UnavailableError(f"move: {exc}") from None
        except BaseException:
            with self._moves_lock:
                self._moved.pop(name, None)
            if detached:
                self.registry.reattach(name)
            inst.thaw()
            if inst.follower is not None and self.registry.serves(name):
                self.replication.start(inst)
            self._event(
                name,
                "storage",
                f"instance {name!r} stays on service {self.id!r}: its move to {to!r} failed",
                recovered=True,
            )
            raise
        done = time.monotonic()
        if inst.follower is not None and inst.follower != to:
            self.replication.repoint(name, inst.follower, to)
        try:
            self.registry.finish_leave(name)
        except StorageError as exc:
            log.error(
                "instance %s moved to %s; its files here not removed: %s", name, to, exc.message
            )
        log.info(
            "instance %s moved to %s: %d bytes in %d parts and %d tail records, %.0f ms "
            "(paused %.0f ms)",
            name,
            to,
            len(data),
            len(parts),
            tail_count,
            (done - started) * 1e3,
            (done - frozen) * 1e3,
        )
        return {
            "service": self.id,
            "name": name,
            "to": to,
            "seq": meta.get("last_seq"),
            "frozen_seq": frozen_seq,
            "bytes": len(data),
            "parts": len(parts),
            "tail": tail_count,
            "transfer_ms": round((frozen - started) * 1e3, 1),
            "pause_ms": round((done - frozen) * 1e3, 1),
            "info": reply,
        }

    def _await_activation(self, name: str, to: str) -> dict:
        """After an unanswered ``activate``: `to`'s instance token within the move timeout
        means it serves the instance (the move is done); otherwise the outcome is unknown
        and the instance stays unserved here, listed failed with its files kept (an
        operator checks `to` and restarts this service to serve it again: SPEC 8.3)."""
        front = self._front
        deadline = time.monotonic() + self._move_timeout
        while front is not None and time.monotonic() < deadline:
            if _live_keys(front, keys.live_instance(name, self.prefix)):
                log.warning("move of %s: %s did not answer activate but serves it", name, to)
                return {"service": to, "name": name}
            time.sleep(0.25)
        reason = (
            f"moved to service {to!r}, which did not answer its activation: the outcome is "
            f"unknown, so it is not served here (files kept). If {to!r} does not serve it, "
            f"remove the file MOVING in its directory and restart this service"
        )
        self.registry.fence(name, reason)
        raise _MoveUnknown(reason)

    def _send_tail(self, to: str, transfer: str, name: str, records: list[bytes]) -> None:
        for chunk in _chunks(records, MOVE_PART_BYTES, MOVE_TAIL_RECORDS):
            self._ask(to, "tail", {"transfer": transfer, "name": name, "records": chunk})

    def _ask(self, sid: str, op: str, body: dict, timeout: float | None = None) -> dict:
        """An admin op on another service of the fabric (its error raised as here),
        waiting up to ``timeout`` (default ``move_timeout_ms``) for the answer."""
        front = self._front
        if front is None:
            raise UnavailableError("the service is stopping")
        key = keys.admin(sid, op, self.prefix)
        wait = self._move_timeout if timeout is None else timeout
        started = time.monotonic()
        replies = list(front.get(key, payload=codec.encode(body), timeout=wait))
        if not replies:
            took = time.monotonic() - started
            raise UnavailableError(
                f"{op}: service {sid!r} did not answer "
                + (f"within {wait:g} s" if took >= wait * 0.9 else "(not reachable)")
            )
        r = replies[0]
        if r.ok is not None:
            got = codec.decode(r.ok.payload.to_bytes())
            return got if isinstance(got, dict) else {}
        raw = r.err.payload.to_bytes()
        try:
            err = codec.decode(raw)
        except FncError:  # not the service's: Zenoh's own (a timeout, an unreachable key)
            text = raw[:200].decode("utf-8", "replace")
            raise UnavailableError(f"{op}: service {sid!r} did not answer ({text})") from None
        raise error_from_wire(err) if isinstance(err, dict) else UnavailableError(str(err))

    def _admin_receive(self, obj: dict) -> dict:
        """One part of a moved instance's export (from the service moving it here); the
        last part creates the instance, not served until ``activate``."""
        _only(obj, {"transfer", "name", "from", "part", "parts", "data", "follow"}, "receive")
        name = messages.instance_name(obj)
        source = keys.validate_name(obj.get("from"), "from")
        follow = obj.get("follow")
        epoch, first_record = 0, 1
        if follow is not None:  # a follower's sync (SPEC 8.4)
            if not isinstance(follow, dict):
                raise FieldTypeError("follow", "a map {epoch, first}", follow)
            _only(follow, {"epoch", "first"}, "receive: follow")
            epoch = validate.whole_number(follow.get("epoch"), "follow.epoch", 0, INT64_MAX)
            first_record = validate.whole_number(follow.get("first"), "follow.first", 1, INT64_MAX)
            self.replication.check_sync(name, source, epoch)
        transfer = obj.get("transfer")
        if type(transfer) is not str or not 1 <= len(transfer) <= 64:
            raise FieldTypeError("transfer", "a transfer id (1 to 64 characters)", transfer)
        part = validate.whole_number(obj.get("part"), "part", 0)
        parts = validate.whole_number(obj.get("parts"), "parts", 1)
        data = obj.get("data")
        if not isinstance(data, bytes) or not data:
            raise FieldTypeError("data", "msgpack bin (a part of an export)", data)
        cap = self.limits.max_model_bytes
        if follow is None and part == 0:
            # Moved here by the primary of the copy kept here: that copy is superseded.
            self.registry.drop_following(name, source)
        if follow is None and part == 0 and self._arrival_from.get(name) == source:
            # A retry of a move from the same service (its first attempt failed after
            # the last part): that arrival is dropped, this one starts afresh.
            self.registry.drop_arrival(name)
            self._arrival_from.pop(name, None)
        with self._moves_lock:
            got = self._incoming.get(transfer)
            if got is None:
                if part != 0:
                    raise InvalidError(f"receive: transfer {transfer!r}: part {part} before part 0")
                if len(self._incoming) >= MAX_INCOMING_MOVES:
                    raise TooLargeError(
                        "receive: moves received at once",
                        MAX_INCOMING_MOVES,
                        len(self._incoming) + 1,
                    )
                got = self._incoming[transfer] = {
                    "name": name,
                    "from": source,
                    "parts": parts,
                    "chunks": [],
                    "bytes": 0,
                }
            if (got["name"], got["from"], got["parts"]) != (name, source, parts):
                raise InvalidError(f"receive: transfer {transfer!r}: name, from or parts changed")
            if part != len(got["chunks"]):
                raise InvalidError(
                    f"receive: transfer {transfer!r}: expected part "
                    f"{len(got['chunks'])}, got {part}"
                )
            if got["bytes"] + len(data) > cap:
                self._incoming.pop(transfer, None)
                raise TooLargeError(
                    "receive: export bytes (limits.max_model_bytes)", cap, got["bytes"] + len(data)
                )
            got["chunks"].append(data)
            got["bytes"] += len(data)
            got["deadline"] = time.monotonic() + self._move_timeout
            last = part == parts - 1
            if last:
                self._incoming.pop(transfer, None)
        if not last:
            return {"service": self.id, "transfer": transfer, "part": part}
        if follow is not None:
            self.replication.check_sync(name, source, epoch)
            data = b"".join(got["chunks"])
            try:
                meta_epoch = export.decode(data)[1]["instance"].get("epoch", 0)
            except (FncError, KeyError, TypeError, AttributeError):
                meta_epoch = None  # _create_from_export names what is wrong with it
            if meta_epoch is not None and meta_epoch != epoch:
                raise InvalidError(
                    f"receive: follow.epoch {epoch} differs from the export's epoch "
                    f"{meta_epoch}: nothing kept (the copy here, if any, is unchanged)"
                )
            inst = self._create_from_export(name, data, "follow", follow_of=source)
            self.replication.received(name, source, transfer, first_record, inst)
        else:
            inst = self._create_from_export(name, b"".join(got["chunks"]), "move")
            self._arrival_from[name] = source
        return {
            "service": self.id,
            "transfer": transfer,
            "part": part,
            "name": name,
            "seq": inst.last_seq,
        }

    def _admin_tail(self, obj: dict) -> dict:
        """Records the mover journalled after the export it sent (SPEC 8.3), journalled
        and applied here in order; a record that does not apply drops the arrival."""
        _only(obj, {"transfer", "name", "records"}, "tail")
        name = messages.instance_name(obj)
        records = obj.get("records")
        if type(records) is not list or not all(isinstance(r, bytes) for r in records):
            raise FieldTypeError("records", "a list of msgpack bin (journal records)", records)
        inst = self.registry.arriving(name, touch=True)
        try:
            inst.catch_up(records)
        except FncError:
            self.registry.drop_arrival(name)
            raise
        return {"service": self.id, "name": name, "seq": inst.last_seq, "records": len(records)}

    def _admin_activate(self, obj: dict) -> dict:
        """Serve an instance a move sent here; tell its senders to resend what the old
        host refused meanwhile (a ``storage`` event with ``recovered: true``)."""
        _only(obj, {"transfer", "name"}, "activate")
        name = messages.instance_name(obj)
        inst = self.registry.activate(name)
        self._arrival_from.pop(name, None)
        if inst.follower is not None:
            if inst.store is not None:
                inst.store.gate(0, None)  # acknowledged once the follower has it
            self.replication.start(inst)
        with self._moves_lock:
            self._moved.pop(name, None)
        self._event(
            name,
            "storage",
            f"instance {name!r} is served by service {self.id!r} "
            "(moved here): resend what was refused",
            recovered=True,
        )
        return self._info_map(inst)

    def _expire_moves(self, now: float) -> None:
        """Drop transfers and arrivals whose mover went silent (housekeeping)."""
        with self._moves_lock:
            for transfer in [t for t, g in self._incoming.items() if g.get("deadline", now) < now]:
                log.warning(
                    "move transfer %s of %s: no part for %g s: dropped",
                    transfer,
                    self._incoming[transfer]["name"],
                    self._move_timeout,
                )
                del self._incoming[transfer]
        self.registry.expire_arrivals(now)

    def _admin_fork(self, obj: dict) -> dict:
        _only(obj, {"name", "as"}, "fork")
        name = messages.instance_name(obj)
        new = keys.validate_name(obj.get("as"), "as")
        if new == name:
            raise InvalidError(f"fork: as: {new!r} is the instance forked; give a new name")
        inst = self.registry.fork(name, lambda spec: spec.model_copy(update={"name": new}))
        return self._info_map(inst)

    def _admin_list(self, obj: dict) -> dict:
        _only(obj, set(), "list")
        out = []
        model_bytes = 0
        for inst in self.registry.instances():
            m = inst.model
            size = inst.nbytes
            model_bytes += size
            out.append(
                {
                    "name": inst.name,
                    "n_features": m.n_features,
                    "n_actions": m.n_actions,
                    "n_rewards": m.n_rewards,
                    "seq": inst.last_seq,
                    "state": "ready",
                    "error": None,
                    "model_bytes": size,
                }
            )
        for name, reason in self.registry.failed().items():
            out.append(
                {
                    "name": name,
                    "n_features": None,
                    "n_actions": None,
                    "n_rewards": None,
                    "seq": None,
                    "state": "failed",
                    "error": reason,
                    "model_bytes": None,
                }
            )
        out.sort(key=lambda entry: entry["name"])
        following = self.replication.listing()
        return {
            "service": self.id,
            "prefix": self.prefix,
            "protocol": PROTOCOL_REVISION,
            "instances": out,
            "counters": dict(self.counters),
            "following": following,
            "load": {
                "instances": len(out),
                "following": len(following),
                "model_bytes": model_bytes + sum(c["model_bytes"] for c in following),
                "steps_per_s": round(self.steps_per_s(), 1),
            },
        }

    def _admin_snapshot(self, obj: dict) -> dict:
        _only(obj, {"name"}, "snapshot")
        name = messages.instance_name(obj) if obj.get("name") is not None else None
        if name is not None:
            return {"service": self.id, "snapshots": self.registry.snapshot(name)}
        errors: list[dict] = []
        done = self.registry.snapshot(None, errors)
        return {"service": self.id, "snapshots": done, "errors": errors}


#: Event kind for each refusal code (SPEC section 7); anything else is ``rejected``.
_EVENT_KIND = {
    "storage": "storage",
    "unavailable": "storage",
    "not_found": "unknown_instance",
    "gap": "gap",
    "conflict": "conflict",
}


#: A moved instance's export travels in parts of this size (SPEC 8.3): below the
#: default ``limits.max_payload_bytes`` (4 MiB) with room for the request's other fields.
MOVE_PART_BYTES = 1 << 20
#: Records journalled during a move's transfer kept for its tail; past this many bytes
#: the instance freezes early. And the records sent per ``tail`` request.
MOVE_TAIL_BYTES = 256 << 20
MOVE_TAIL_RECORDS = 2048
#: Rounds of the tail sent while still serving, while a round brings this many records
#: or more (each round is shorter than the one before on a model that keeps up).
MOVE_LIVE_ROUNDS = 3
MOVE_LIVE_TAIL = 100
#: Transfers a service receives at once.
MAX_INCOMING_MOVES = 4

#: The largest integer a message field takes (SPEC 1, 17).
INT64_MAX = 2**63 - 1

#: Threads running admin queries (each op on one; more wait their turn).
ADMIN_THREADS = 8

#: At start with connect endpoints: how long to wait for the fabric's tokens (SPEC 8.2).
FENCE_WAIT_S = 2.0
#: How long a service id seen alive at start may take to go before the start is refused
#: (longer than Zenoh's 10 s lease, after which a dead holder's token goes).
DUPLICATE_WAIT_S = 12.0

#: The window of ``steps_per_s`` in the ``list`` reply (seconds).
STEPS_RATE_WINDOW_S = 10.0

#: The most queued single step messages handed to the fast lane as one batch.
INTAKE_GROUP = 256

#: Messages of a step batch judged together, with one journal write (SPEC 3.4): the
#: instance is locked for a group at a time (about 0.5 ms for M=16).
BATCH_GROUP = 64


class _Payload:
    """A payload copied out of Zenoh's buffers, read like a sample's (``to_bytes``, no
    further copy)."""

    __slots__ = ("data",)

    def __init__(self, data: bytes) -> None:
        self.data = data

    def to_bytes(self) -> bytes:
        return self.data

    def __len__(self) -> int:
        return len(self.data)


class _Held:
    """A step message queued in the intake: its key and payload copied, so that the
    sample, and the receive buffer it is a view of (up to a whole batch of the link),
    are released at once rather than held while it waits."""

    __slots__ = ("key_expr", "payload")

    def __init__(self, sample: zenoh.Sample) -> None:
        self.key_expr = str(sample.key_expr)
        self.payload = _Payload(sample.payload.to_bytes())


class _MoveUnknown(Exception):
    """A move's activation went unanswered and its token never came (outcome unknown)."""


def _chunks(records: list[bytes], max_bytes: int, max_count: int) -> Iterator[list[bytes]]:
    """``records`` in order, in lists of at most ``max_count`` records and ``max_bytes``
    bytes (a record larger than that goes alone: a record is one message the source
    took, within its ``max_payload_bytes``)."""
    chunk: list[bytes] = []
    size = 0
    for r in records:
        if chunk and (size + len(r) > max_bytes or len(chunk) >= max_count):
            yield chunk
            chunk, size = [], 0
        chunk.append(r)
        size += len(r)
    if chunk:
        yield chunk


def _live_keys(session: zenoh.Session, key_expr: str) -> list[str]:
    """The keys of the liveliness tokens matching ``key_expr`` declared now."""
    found = []
    for reply in session.liveliness().get(key_expr, timeout=2.0):
        if reply.ok is not None:
            found.append(str(reply.ok.key_expr))
    return found


def _screen(message: Any, raw: bytes) -> FncError | None:
    """Why a batch's message is refused before it is parsed, or None: not a map, a key
    that is not a string or is repeated (SPEC 1): the error the message's own bytes
    get from the decoder, as they would alone."""
    if (
        type(message) is dict
        and all(type(key) is str for key in message)
        and codec.map_is_unique(raw, message)
    ):
        return None
    try:
        codec.decode_map(raw)
    except InvalidError as exc:
        return exc
    return FieldTypeError("payload", "a msgpack map with string keys", message)


def _judged(item: tuple[Any, bytes, FncError | None]) -> Any:
    """The message a batch entry's events name: none when it was refused before it was
    parsed (its fields are not read, as they are not for a message alone)."""
    return None if item[2] is not None else item[0]


def _stream_of(obj: dict) -> dict:
    """``writer``/``n`` of a refused message, when it carried well-formed ones, so that a
    writer can tell its own refusals from other writers' (SPEC section 7)."""
    try:
        writer, n = messages.parse_stream(obj, "step")
    except InvalidError:
        return {}
    return {} if writer is None else {"writer": writer, "n": n}


#: Instance topics that take puts (or are published by the service) and no queries.
PUT_ONLY_TOPICS = ("step", "reward", "events")


def _is_wildcard(key: str) -> bool:
    return any(chunk in ("*", "**", "$*") or "$*" in chunk for chunk in key.split("/"))


def _admin_refusal(key: str, op: str, sid: str, prefix: str) -> str:
    ops = ", ".join(keys.ADMIN_OPS)
    if _is_wildcard(key):
        return (
            f"admin ops answer only their concrete key {prefix}/@admin/{sid}/<op> "
            f"(<op>: {ops}); {key!r} is a wildcard, so nothing was done. To reach every "
            f"service, find them by their tokens {prefix}/@live/service/* and query each"
        )
    return (
        f"unknown admin op {op!r} on {key!r}; the ops are {ops}, each on its concrete "
        f"key {prefix}/@admin/{sid}/<op>"
    )


def _redacted(value: Any, roots: tuple[str, ...]) -> Any:
    """``value`` with every string's data-dir path replaced by ``<data-dir>``."""
    if isinstance(value, str):
        for root in roots:
            value = value.replace(root, "<data-dir>")
        return value
    if isinstance(value, dict):
        return {k: _redacted(v, roots) for k, v in value.items()}
    if isinstance(value, list):
        return [_redacted(v, roots) for v in value]
    return value


def _not_ready(inst: Any, min_seq: int) -> NotReadyError:
    return NotReadyError(
        f"instance {inst.name!r}: step {min_seq} not observed yet (last observed: {inst.last_seq})"
    )


def _only(obj: dict, allowed: set[str], what: str) -> None:
    messages.reject_unknown(obj, frozenset(allowed), what)


def _declared_callbacks(declare: Callable[[], list[Any]]) -> list[Any]:
    """``declare()``: subscribers given Python callbacks, declared so that the threads
    Zenoh runs their callbacks on are not daemon threads. zenoh-python starts one
    ``threading.Thread`` per callback, which inherits the declaring thread's daemon
    flag; a daemon one is not joined at exit and, waking while the interpreter
    finalizes, aborts the process (exit -6; docs/zenoh.md, "Callback threads"). Routed
    subscribers are declared by the pools' and housekeeping's daemon threads. (The
    clients' ``clients.transport.declare_callback`` does the same: neither package
    imports the other.)"""
    if not threading.current_thread().daemon:
        return declare()
    done: list[list[Any]] = []
    failed: list[BaseException] = []

    def run() -> None:
        try:
            done.append(declare())
        except BaseException as exc:  # noqa: BLE001 - raised in the caller below
            failed.append(exc)

    thread = threading.Thread(target=run, name="fnc-declare", daemon=False)
    thread.start()
    thread.join()
    if failed:
        raise failed[0]
    return done[0]


def _undeclare(entity: Any) -> None:
    try:
        entity.undeclare()
    except zenoh.ZError as exc:
        log.debug("undeclare failed: %s", exc)
