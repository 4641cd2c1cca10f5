"""One hosted FNC instance: the model, its step state machine, counters and persistence.

The step protocol (``protocol/SPEC.md``) in one place::

    {seq, sensors[, rewards][, actions]}  seq > last: observe step seq (completing a
                                          pending step with no action first), then act
                                          if actions are given.
    {seq, actions}                        seq == last and pending: complete it.
    seq <= last (or an already completed  duplicate: counted, ignored.
    seq == last)
    {seq, actions} with seq > last        rejected: that step was never observed.

Two rules keep a refused message from being overtaken (SPEC section 3):

- *Streams.* A message with ``writer`` and ``n`` belongs to that writer's stream: only
  ``n == next_n`` of the writer holding the instance is considered (smaller: a resend,
  duplicate; larger: ``gap``, resend from ``next_n``); ``n == 0`` of another writer takes
  the instance over; any other message of another writer is a ``conflict``. Every
  message a stream's number admits is journalled (a ``skip`` record when it is judged
  without being applied), so ``next_n`` survives a restart exactly.
- *Holes.* After a message is refused for storage, nothing newer is applied until that
  message (same seq, same fields) arrives again: ``gap``, resend from its seq.

A message is validated in full (``protocol.messages.check_step``) and journalled
before the model is touched, and the whole update runs under the instance lock,
so nothing is ever half-applied and nobody reads a half-updated model.

Usage::

    inst = Instance.create(spec, store=InstanceStore(dir))
    inst.apply_step(messages.parse_step(wire_map))     # -> "applied" | "duplicate"
    inst.feedback(messages.parse_reward(wire_map))
    inst.predict(messages.parse_predict(wire_map))     # -> wire map
"""

from __future__ import annotations

import collections
import inspect
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import msgpack
import numpy as np

from fnc_service.daemon import fastlane
from fnc_service.daemon.config import InstanceSpec
from fnc_service.daemon.feedback import WAITING, Feedback
from fnc_service.model.history import DEFAULT_MAX_BYTES, DEFAULT_WINDOW, TraceHistory
from protocol import codec, messages
from protocol.errors import (
    ConflictError,
    FncError,
    GapError,
    InvalidError,
    NotFoundError,
    NotReadyError,
    SnapshotError,
    StorageError,
    ValueRangeError,
)

if TYPE_CHECKING:  # the store is optional for in-memory use (tests, benchmarks)
    from fnc_service.storage.store import InstanceStore

__all__ = ["Instance", "build_model", "META_VERSION", "WAITING"]

#: Version of the ``meta`` map saved with every snapshot.
META_VERSION = 1
_COUNTERS = (
    "steps",
    "actions",
    "auto_completed",
    "duplicates",
    "rejected",
    "feedback",
    "feedback_duplicates",
    "episodes",
)


def build_model(spec: InstanceSpec) -> Any:
    """A fresh Cartographer for ``spec``; bad params raise InvalidError naming them."""
    from fnc_service.model.cartographer import (
        Cartographer,  # late: the model module is heavy and owned elsewhere
    )

    _check_params(spec, Cartographer)
    try:
        if spec.preset == "naive-cartographer":
            return Cartographer.like_naive_cartographer(
                spec.n_features, spec.n_actions, spec.n_rewards, **spec.params
            )
        return Cartographer(
            n_features=spec.n_features,
            n_actions=spec.n_actions,
            n_rewards=spec.n_rewards,
            **spec.params,
        )
    except TypeError as exc:
        # An unknown keyword: say which ones are accepted.
        raise InvalidError(f"params: {exc}") from exc


def _check_params(spec: InstanceSpec, cls: Any) -> None:
    """Unknown ``params`` keywords named with the accepted ones (not Python's TypeError)."""
    if spec.preset == "naive-cartographer":
        fixed, func = 3, cls.like_naive_cartographer
    else:
        fixed, func = 0, cls.__init__
    sig = inspect.signature(func)
    if any(p.kind is p.VAR_KEYWORD for p in sig.parameters.values()):
        return
    named = [
        p.name
        for p in sig.parameters.values()
        if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY) and p.name != "self"
    ]
    accepted = [n for n in named[fixed:] if n not in ("n_features", "n_actions", "n_rewards")]
    unknown = sorted(set(spec.params) - set(accepted))
    if unknown:
        what = "the naive-cartographer preset" if fixed else "the model"
        raise InvalidError(
            f"params: unknown option(s) {unknown} for {what}; accepted: {', '.join(accepted)}"
        )


#: Model size (features x (actions + 2) x reward channels) up to which a predict is
#: answered on the thread that received it: ~10-30 us, less than a thread hop.
CHEAP_QUERY_ENTRIES = 4096
#: Records kept for a follower that has not taken them yet (SPEC 8.4); past this the
#: follower is sent the whole instance again.
REPLICA_TAP_BYTES = 64 << 20

_STEP_TAG = msgpack.packb("t") + msgpack.packb("step")

#: What :meth:`Instance.apply_batch` says of one message: its verdict (``"applied"``,
#: ``"takeover"``, ``"duplicate"``) or the error that refused it, and the takeover it
#: made, ``(previous writer, writer)``, if it made one (None otherwise).
Outcome = tuple[Any, tuple[str | None, str] | None]


def _step_record(step: messages.Step, raw: bytes | None) -> dict | tuple[bytes, int]:
    """The journal record of an accepted step: ``{"t": "step", **the message}``.

    From ``raw``, the message's own bytes (a fixmap of at most 14 fields: every step map
    the parser accepts, written by a usual encoder; keys are never repeated, which the
    decoder refuses), the record is those bytes with one field put in front, with no
    encoding (``(bytes, seq)``); otherwise the map to encode.
    Replay reads both alike: nil fields count as absent, as in a message (SPEC 1)."""
    if raw and 0x81 <= raw[0] <= 0x8E:  # fixmap of 1..14 fields
        return bytes((raw[0] + 1,)) + _STEP_TAG + raw[1:], step.seq
    record: dict[str, Any] = {"t": "step", "seq": step.seq}
    for field in ("sensors", "rewards", "actions", "writer", "n"):
        value = getattr(step, field)
        if value is not None:
            record[field] = value
    if step.end:
        record["end"] = True
    return record


def _plain_records(records: list[bytes]) -> bytes | None:
    """The step batch of the messages that journal records ``records`` hold, if every
    one is a step record as :func:`_step_record` writes them (a fixmap of 4 to 7 fields,
    the tag first); None otherwise."""
    if not records:
        return None
    tag = _STEP_TAG
    messages_ = []
    for rec in records:
        if type(rec) is not bytes or not 0x84 <= rec[0] <= 0x87 or rec[1:8] != tag:
            return None
        messages_.append(bytes((rec[0] - 1,)) + rec[8:])
    return codec.batch_payload(messages_)


class Instance(Feedback):
    """A named model plus everything the service keeps about it. Thread-safe."""

    def __init__(
        self,
        spec: InstanceSpec,
        model: Any,
        *,
        store: InstanceStore | None = None,
        on_advance: Callable[[str], None] | None = None,
        feedback_window: int = DEFAULT_WINDOW,
        feedback_window_bytes: int = DEFAULT_MAX_BYTES,
    ) -> None:
        self.spec = spec
        self.name = spec.name
        self.model = model
        #: A predict costs less than handing it to another thread (the service answers
        #: it on the thread that received it: see Service._dispatch).
        self.cheap_queries = (
            model.n_features * (model.n_actions + 2) * max(1, model.n_rewards)
            <= CHEAP_QUERY_ENTRIES
        )
        self.store = store
        self.lock = threading.Lock()
        self.channel_names = spec.channel_names()
        self.last_seq: int | None = None
        self.pending = False  # step last_seq observed but not yet completed
        self.counters = dict.fromkeys(_COUNTERS, 0)
        # Refusals by error code (the service counts them as it reports them in events;
        # metrics only, in memory) and failed snapshot attempts.
        self.rejections: collections.Counter[str] = collections.Counter()
        self.snapshot_failures = 0
        #: Step messages applied on the fast lane (:meth:`apply_plain_batch`; metrics only).
        self.fast_lane_steps = 0
        self.last_snapshot: dict | None = None
        self.storage_error: str | None = None
        self.changes_since_snapshot = 0
        self.last_snapshot_mono = time.monotonic()
        self._last_attempt = 0.0
        self.created = time.time()
        self.deleted = False
        # The step stream holding the instance (SPEC 3): its writer id and the number
        # its next message must carry. None: raw steps (no stream) or none yet.
        self.writer: str | None = None
        self.next_n = 0
        self.last_takeover: tuple[str | None, str] | None = None
        self.takeover_unannounced = False
        # The first message refused for storage and not yet resent: (seq, sensors?,
        # actions?). Nothing newer is applied while it is set (in memory only).
        self.hole: tuple[int, bool, bool, bool] | None = None
        self._probe_bytes = 0  # size of the largest record refused for storage
        # Feedback streams: writer -> [next n, the store's number of its last record,
        # how many of its messages are known durable].
        self.feedback_streams: OrderedDict[str, list[int]] = OrderedDict()
        # Called (outside the lock) when last_seq advances, to wake min_seq waiters.
        self._on_advance = on_advance
        # Traces of recent steps, for rewards that name the step they rate (``at_seq``),
        # and such rewards waiting for their step, in arrival order: (deadline, reward).
        p = model.params
        self.history = TraceHistory(
            n_features=model.n_features,
            n_actions=model.n_actions,
            window=feedback_window,
            gamma=p["trace_memory"],
            floor=p["trace_floor"],
            max_bytes=feedback_window_bytes,
        )
        self.history.start(*model.trace())
        # One queue per feedback writer (None: rewards without one), so that one sender's
        # rewards waiting for a step never hold up another's.
        self._waiting: dict[str | None, collections.deque[tuple[float, messages.Reward]]] = {}
        self.waiting_rewards = 0
        # While a group of batch messages is judged (apply_batch): the journal records
        # and the model work deferred until the group's one journal write succeeded.
        #: The service this instance is being moved to (SPEC 8.3): while set, every
        #: message is refused for storage (its sender resends it to the new host).
        self.moving: str | None = None
        # While a move sends the export (SPEC 8.3): every record journalled since the
        # export's boundary (msgpack bytes, in order), sent after the freeze; its size.
        self._tap: list[bytes] | None = None
        self._tap_bytes = 0
        self._tap_limit = 0
        self._tap_to = ""
        self._group: list[tuple[bytes, int | None, bool]] | None = None
        self._deferred: list[tuple[Callable[..., None], tuple]] = []
        #: Followers (SPEC 8.4): the service holding a copy of this instance (persisted
        #: in its meta), and the epoch of this copy: raised by every failover, so of
        #: two copies the newer is known.
        self.follower: str | None = None
        self.epoch = 0
        #: What the replicator reports for ``info.follower`` (acked_seq, state, error).
        self.replica_state: dict[str, Any] = {}
        # Records journalled and not yet taken by the replicator (None: not following,
        # or dropped past REPLICA_TAP_BYTES: the follower is then synced afresh); set
        # when records come.
        self._rtap: list[bytes] | None = None
        self._rtap_bytes = 0
        self.replica_wake = threading.Event()

    # ------------------------------------------------------------------ creation
    @classmethod
    def create(
        cls,
        spec: InstanceSpec,
        *,
        store: InstanceStore | None = None,
        on_advance: Callable[[str], None] | None = None,
        feedback_window: int = DEFAULT_WINDOW,
        feedback_window_bytes: int = DEFAULT_MAX_BYTES,
    ) -> Instance:
        """A new instance; with a store, its first snapshot is written at once (so it
        survives a crash before any step)."""
        inst = cls(
            spec,
            build_model(spec),
            store=store,
            on_advance=on_advance,
            feedback_window=feedback_window,
            feedback_window_bytes=feedback_window_bytes,
        )
        if store is not None:
            inst.snapshot()
        return inst

    @classmethod
    def restore(
        cls,
        store: InstanceStore,
        *,
        on_advance: Callable[[str], None] | None = None,
        feedback_window: int = DEFAULT_WINDOW,
        feedback_window_bytes: int = DEFAULT_MAX_BYTES,
    ) -> tuple[Instance, list[str]]:
        """Load the newest good snapshot and replay the journal after it.

        Returns the instance and the warnings of the recovery (what was skipped).
        """
        from fnc_service.model.cartographer import Cartographer

        rec = store.recover()
        warnings = list(rec.warnings)
        if rec.blob is None:
            raise SnapshotError(f"{store.directory}: no usable snapshot")
        meta = rec.meta or {}
        if meta.get("version") != META_VERSION:
            raise SnapshotError(f"meta version {meta.get('version')!r}, expected {META_VERSION}")
        try:
            spec = InstanceSpec.model_validate(meta["spec"])
        except Exception as exc:  # pydantic ValidationError, KeyError
            raise SnapshotError(f"meta.spec invalid: {exc}") from exc
        model = Cartographer.from_bytes(rec.blob)
        if (model.n_features, model.n_actions, model.n_rewards) != (
            spec.n_features,
            spec.n_actions,
            spec.n_rewards,
        ):
            raise SnapshotError("model dimensions differ from meta.spec")
        inst = cls(
            spec,
            model,
            store=store,
            on_advance=on_advance,
            feedback_window=feedback_window,
            feedback_window_bytes=feedback_window_bytes,
        )
        inst._load_meta(meta)
        # The snapshot just loaded is the last one (its record is what the store added).
        inst.last_snapshot = {
            "seq": meta.get("seq"),
            "time": meta.get("time"),
            "generation": meta.get("generation", rec.generation),
            "restored": True,
        }
        for i, record in enumerate(rec.records):
            try:
                inst._replay(record)
            except InvalidError as exc:
                # A record that does not apply is skipped, never half-applied (it was
                # validated before it was written, so this means a corrupt journal).
                warnings.append(f"journal record {i} skipped: {exc}")
        # Everything recovered is on disk: the completion of its last step too, unless
        # that step is still pending.
        store.recovered_completion(None if inst.pending else inst.last_seq)
        return inst, warnings

    def _load_meta(self, meta: dict, *, streams: bool = True) -> None:
        """Set the state ``meta()`` saved besides the model (a snapshot's, or an export's
        with ``streams=False``: a new instance holds no writer or feedback stream);
        SnapshotError naming the field that is malformed."""
        inst = self
        last_seq, pending = meta.get("last_seq"), meta.get("pending", False)
        counters = meta.get("counters", {})
        if last_seq is not None and (type(last_seq) is not int or last_seq < 0):
            raise SnapshotError(f"meta.last_seq: expected an int >= 0 or nil, got {last_seq!r}")
        if type(pending) is not bool or (pending and last_seq is None):
            raise SnapshotError(
                f"meta.pending: expected a bool (false before any step), got {pending!r}"
            )
        if not isinstance(counters, dict) or any(
            type(counters.get(k, 0)) is not int or counters.get(k, 0) < 0 for k in _COUNTERS
        ):
            raise SnapshotError(f"meta.counters: expected whole numbers, got {counters!r}")
        epoch = meta.get("epoch", 0)
        if type(epoch) is not int or epoch < 0:
            raise SnapshotError(f"meta.epoch: expected an int >= 0, got {epoch!r}")
        follower = meta.get("follower")
        if follower is not None and (
            type(follower) is not str or not messages.WRITER_PATTERN.fullmatch(follower)
        ):
            raise SnapshotError(f"meta.follower: expected a service id or nil, got {follower!r}")
        inst.last_seq, inst.pending = last_seq, pending
        inst.epoch = epoch if streams else 0
        inst.follower = follower if streams else None
        for k in _COUNTERS:
            inst.counters[k] = counters.get(k, 0)
        if streams:
            inst._restore_streams(meta)
        if "trace_history" in meta:  # else: starts now (snapshots before at_seq existed)
            try:
                inst.history.load_state(meta["trace_history"])
            except (ValueError, TypeError, KeyError, IndexError) as exc:
                raise SnapshotError(f"meta.trace_history: {exc}") from exc
            newest = inst.history.newest()
            if newest is not None and (last_seq is None or newest > last_seq):
                raise SnapshotError(
                    f"meta.trace_history: step {newest} recorded, after meta.last_seq {last_seq!r}"
                )

    def _restore_streams(self, meta: dict) -> None:
        writer, next_n = meta.get("writer"), meta.get("next_n", 0)
        if writer is not None and (
            type(writer) is not str or not messages.WRITER_PATTERN.fullmatch(writer)
        ):
            raise SnapshotError(f"meta.writer: expected a writer id or nil, got {writer!r}")
        if type(next_n) is not int or next_n < 0:
            raise SnapshotError(f"meta.next_n: expected an int >= 0, got {next_n!r}")
        streams = meta.get("feedback_streams", {})
        if not isinstance(streams, dict) or any(
            type(w) is not str or type(n) is not int or n < 0 for w, n in streams.items()
        ):
            raise SnapshotError(
                f"meta.feedback_streams: expected writer -> int, got {str(streams)[:80]}"
            )
        self.writer, self.next_n = writer, next_n
        # Restored state is durable: record number 0 precedes every new record.
        self.feedback_streams = OrderedDict((w, [n, 0, n]) for w, n in streams.items())

    # ------------------------------------------------------------------ state
    def meta(self) -> dict:
        """Everything needed besides the model blob to recreate this instance."""
        return {
            "version": META_VERSION,
            "spec": self.spec.model_dump(mode="json"),
            "params": _plain(self.model.params),
            "last_seq": self.last_seq,
            "pending": self.pending,
            "counters": dict(self.counters),
            "writer": self.writer,
            "next_n": self.next_n,
            "feedback_streams": {w: st[0] for w, st in self.feedback_streams.items()},
            "trace_history": self.history.snapshot_state(self.model.trace()),
            "epoch": self.epoch,
            "follower": self.follower,
        }

    def export_state(self) -> tuple[bytes, dict]:
        """``(model.to_bytes(), meta())`` taken together under the lock: the instance at
        one message boundary (admin ``export``, ``fork``, ``checksum``). NotFoundError
        once the instance is deleted."""
        with self.lock:
            if self.deleted:
                raise NotFoundError(f"instance {self.name!r} was deleted")
            return self.model.to_bytes(), self.meta()

    def model_state_bytes(self) -> tuple[bytes, int | None]:
        """``(model.to_bytes(), last_seq)`` at one message boundary (admin ``checksum``)."""
        with self.lock:
            if self.deleted:
                raise NotFoundError(f"instance {self.name!r} was deleted")
            return self.model.to_bytes(), self.last_seq

    def count(self, counter: str) -> None:
        with self.lock:
            self.counters[counter] += 1

    @property
    def durable_seq(self) -> int | None:
        return None if self.store is None else self.store.durable_seq

    def durability(self) -> tuple[int | None, bool]:
        """``(durable_seq, durable_completed)``, as the store answers it
        (:meth:`fnc_service.storage.store.InstanceStore.durability`)."""
        return (None, False) if self.store is None else self.store.durability()

    # ------------------------------------------------------------------ intake
    def apply_message(self, obj: dict, raw: bytes | None = None) -> str:
        """Parse, check and apply one decoded step map (as :meth:`apply_step`); ``raw``:
        the msgpack bytes ``obj`` was decoded from, if at hand (journalled as received,
        which saves encoding the record again)."""
        try:
            step = messages.parse_step(obj)
        except InvalidError:
            if self._refused_invalid(obj):
                return "duplicate"
            raise
        return self.apply_step(step, raw)

    def apply_step(self, step: messages.Step, raw: bytes | None = None) -> str:
        """Check one parsed step against the model's dimensions and apply it; returns
        ``"applied"``, ``"takeover"`` (applied, and its writer took the instance over:
        see :attr:`last_takeover`) or ``"duplicate"``.

        Raises InvalidError (nothing changed, ``rejected`` counted), GapError /
        ConflictError (refused, see the module docstring) or StorageError (the journal
        cannot be written: nothing applied, nothing newer applied until it is resent).
        """
        m = self.model
        try:
            checked = messages.check_step(step, m.n_features, m.n_actions, m.n_rewards)
        except InvalidError:
            if self._refused_invalid(step):
                return "duplicate"
            raise
        return self._commit(checked, raw)

    def export_tapped(self, to: str, limit: int) -> tuple[bytes, dict]:
        """:meth:`export_state`, and from that boundary on keep every record journalled
        (:meth:`freeze` hands them over): a move sends the export while the instance
        still takes messages, then only what came meanwhile. Past ``limit`` bytes of
        records the instance freezes by itself (the tail stays bounded)."""
        with self.lock:
            if self.deleted:
                raise NotFoundError(f"instance {self.name!r} was deleted")
            if self._tap is not None or self.moving is not None:
                raise NotReadyError(
                    f"instance {self.name!r}: a move to service "
                    f"{self._tap_to or self.moving!r} is under way; retry once it is done"
                )
            self._tap, self._tap_bytes, self._tap_limit, self._tap_to = [], 0, limit, to
            return self.model.to_bytes(), self.meta()

    def _tapped(self, payloads: list[bytes]) -> None:
        """Records just journalled (lock held): kept for a move's tail and for the
        follower."""
        if self._tap is not None:
            self._tap.extend(payloads)
            self._tap_bytes += sum(len(p) for p in payloads)
            if self._tap_bytes > self._tap_limit and self.moving is None:
                self._freeze_locked(self._tap_to)
        if self._rtap is not None:
            self._rtap.extend(payloads)
            self._rtap_bytes += sum(len(p) for p in payloads)
            if self._rtap_bytes > REPLICA_TAP_BYTES:
                self._rtap = None  # the follower is too far behind: it is synced afresh
            self.replica_wake.set()

    # ------------------------------------------------------------------ followers
    def replica_export(self) -> tuple[bytes, dict, int, int | None]:
        """The instance at one message boundary for its follower (SPEC 8.4): ``(model
        bytes, meta, records journalled so far, last_seq)``; from here on every record
        journalled is kept for :meth:`replica_take`."""
        with self.lock:
            if self.deleted:
                raise NotFoundError(f"instance {self.name!r} was deleted")
            self._rtap, self._rtap_bytes = [], 0
            appended = 0 if self.store is None else self.store.records_appended
            return self.model.to_bytes(), self.meta(), appended, self.last_seq

    def replica_take(self) -> tuple[list[bytes], int, int | None] | None:
        """The records journalled since the last call (or :meth:`replica_export`), with
        the number of records journalled and ``last_seq`` once they are applied; None if
        they were dropped (past REPLICA_TAP_BYTES, or never kept): sync afresh."""
        with self.lock:
            self.replica_wake.clear()
            if self._rtap is None:
                return None
            records, self._rtap, self._rtap_bytes = self._rtap, [], 0
            appended = 0 if self.store is None else self.store.records_appended
            return records, appended, self.last_seq

    def replica_untap(self) -> None:
        """Stop keeping records for a follower."""
        with self.lock:
            self._rtap, self._rtap_bytes = None, 0

    def untap(self, *, keep: bool = False) -> list[bytes]:
        """The records kept since :meth:`export_tapped` or the last call, and stop
        keeping them (``keep``: go on keeping the next ones)."""
        with self.lock:
            tail = self._tap or []
            self._tap, self._tap_bytes = ([] if keep and self._tap is not None else None), 0
            return tail

    def catch_up(self, records: list[bytes]) -> None:
        """Journal and apply records another service journalled for this instance after
        the export it was made from (a move's tail, SPEC 8.3), as a restart replays them.
        InvalidError naming the record that does not apply (the instance must then be
        dropped: the caller's move fails).

        Records that are all plain step records (what the fast lane journals) take the
        fast lane whole (the same frames: a record is its message with the tag put in
        front); any other list is journalled and replayed record by record."""
        batch = _plain_records(records)
        if batch is not None and self.apply_plain_batch(batch, len(records)) == len(records):
            return
        items = []
        decoded = []
        for i, payload in enumerate(records):
            try:
                rec = msgpack.unpackb(payload, raw=False, strict_map_key=True)
            except Exception as exc:  # noqa: BLE001 - any malformed bytes
                raise InvalidError(f"tail record {i}: not msgpack ({exc})") from None
            if not isinstance(rec, dict):
                raise InvalidError(f"tail record {i}: expected a map")
            seq = rec.get("seq") if rec.get("t") == "step" else None
            if seq is not None and (type(seq) is not int or seq < 0):
                raise InvalidError(f"tail record {i}: seq {seq!r}")
            completes = seq is not None and (
                rec.get("actions") is not None or rec.get("end") is True
            )
            items.append((payload, seq, completes))
            decoded.append(rec)
        with self.lock:
            if self.store is not None and items:
                self._journal_many(items)
            for i, rec in enumerate(decoded):
                try:
                    self._replay(rec)
                except FncError as exc:
                    raise InvalidError(f"tail record {i}: {exc.message}") from None

    def freeze(self, to: str) -> None:
        """A move to service ``to`` begins (SPEC 8.3): from the next message on, nothing
        changes the instance; every message is refused for storage, naming ``to``."""
        with self.lock:
            self._freeze_locked(to)

    def _freeze_locked(self, to: str) -> None:
        self.moving = to
        self.storage_error = (
            f"instance {self.name!r} is moving to service {to!r}: what is refused now "
            "is applied once it is resent there (a storage event with recovered: true "
            "says when)"
        )

    def thaw(self) -> None:
        """The move failed: take messages again (the hole of a refused one stays: it is
        resent first, SPEC 3.1)."""
        with self.lock:
            self.moving = None
            self.storage_error = None
            self._tap, self._tap_bytes = None, 0

    def groups_batches(self) -> bool:
        """Whether :meth:`apply_batch` may judge messages in groups now: a model of fixed
        size (the budget check needs no up-to-date model), a healthy journal, no hole and
        no reward waiting for a step (those are applied between single messages)."""
        return (
            not getattr(self.model, "grows", True)
            and self.storage_error is None
            and self.hole is None
            and not self.waiting_rewards
        )

    def apply_batch(self, items: list[tuple[Any, bytes | None, FncError | None]]) -> list[Outcome]:
        """Judge and apply step messages in order exactly as :meth:`apply_message` would
        one by one (SPEC 3.4), with one journal write for them all: each message is
        judged against the state its predecessors left, its record kept, and the model
        work deferred; then the records are written at once and the model work done.
        Should that write fail, nothing of the group stays (the state is put back as it
        was) and the messages go through :meth:`apply_message` one by one, which gives
        each the verdict it gets alone (a storage refusal, then gaps).

        ``items``: ``(decoded message, its bytes, None)``, or ``(_, _, error)`` for a
        message the caller found invalid before parsing (counted here, in order).
        Returns one :data:`Outcome` per item."""
        m = self.model
        # Parsing and checking change nothing: done before the lock is taken.
        judged: list[Any] = []
        for obj, _, error in items:
            what: Any = error
            if error is None:
                try:
                    what = messages.parse_step(obj)
                except InvalidError as exc:
                    what = exc
            judged.append(what)
        for i, x in enumerate(judged):
            if type(x) is messages.Step:
                try:
                    judged[i] = messages.check_step(x, m.n_features, m.n_actions, m.n_rewards)
                except InvalidError as exc:
                    judged[i] = exc
        outcomes: list[Outcome] = []
        advanced = False
        with self.lock:
            saved = self._state_of_streams()
            self._group, self._deferred = [], []
            try:
                for (obj, raw, error), what in zip(items, judged, strict=True):
                    outcome, moved = self._judge_locked(obj, raw, error, what)
                    outcomes.append(outcome)
                    advanced |= moved
                records, deferred = self._group, self._deferred
            finally:
                self._group, self._deferred = None, []
            try:
                if records and self.store is not None:
                    self._journal_many(records)
            except StorageError:
                self._restore_streams_state(saved)
                outcomes = []
            else:
                for fn, args in deferred:
                    fn(*args)
        if not outcomes:  # the group's write failed: each message on its own
            return [self.apply_one(obj, raw, error) for obj, raw, error in items]
        if advanced and self._on_advance is not None:
            self._on_advance(self.name)
        return outcomes

    def apply_plain_batch(self, raw: bytes, max_steps: int) -> int:
        """The fast lane (:mod:`fnc_service.daemon.fastlane`): apply the step batch
        ``raw`` whole if every message in it is plain and follows on from the instance's
        state, with one journal write and one compiled model call per history block; the
        result is what :meth:`apply_batch` would leave, message by message, with every
        message ``"applied"``. Returns how many messages were applied: the batch's count,
        or 0 when the fast lane does not take it (nothing changed: the general path
        judges it)."""
        m = self.model
        if not getattr(m, "steps_in_one_call", False):
            return 0
        plain = fastlane.scan(raw, m.n_features, m.n_actions, m.n_rewards, max_steps)
        if plain is None:
            return 0
        seqs = plain.seqs
        count = plain.count
        if count > 1 and not bool((seqs[1:] > seqs[:-1]).all()):
            return 0  # a repeat or a seq out of order: judged one by one
        first, last = int(seqs[0]), int(seqs[-1])
        with self.lock:
            if not self._takes_plain(plain, first):
                return 0
            if self.store is not None:
                try:
                    self.store.append_steps_framed(plain.frames, count, last)
                except (StorageError, OSError) as exc:
                    # nothing stored: the general path gives each message its verdict
                    self._journal_failed(exc, int(np.diff(plain.frame_end, prepend=0).max()))
                    return 0
                self.storage_error = None
                if self._tap is not None or self._rtap is not None:
                    self._tapped(plain.payloads())
            seq_list = seqs.tolist()
            history = self.history
            done = 0
            while done < count:
                upto = min(count, done + history.room())
                f = m.steps_valid(
                    plain.sensors[done:upto],
                    plain.values[done:upto],
                    plain.present[done:upto],
                    plain.actions[done:upto],
                )
                history.record_many(seq_list[done:upto], f, plain.actions[done:upto], m.trace)
                done = upto
            self.last_seq = last
            counters = self.counters
            counters["steps"] += count
            counters["actions"] += count
            self.changes_since_snapshot += count
            self.fast_lane_steps += count
            if plain.writer is None:
                self.writer, self.next_n = None, 0
            else:
                self.next_n = int(plain.ns[-1]) + 1  # type: ignore[index]
        if self._on_advance is not None:
            self._on_advance(self.name)
        return count

    def _takes_plain(self, plain: fastlane.PlainBatch, first: int) -> bool:
        """Whether the fast lane may apply ``plain`` now (lock held): the instance takes
        messages, has nothing waiting (a hole, a reward for a step, an observation to
        complete), and the batch follows on from its last seq and its writer's stream.
        (A reward for one of the batch's steps waits only if it came first, under this
        lock: the batch then goes to the general path, which applies it after its step;
        one that comes later finds its step done.)"""
        if (
            self.deleted
            or self.moving is not None
            or self.storage_error is not None
            or self.hole is not None
            or self.pending
            or self.waiting_rewards
            or self._group is not None
            or (self.last_seq is not None and first <= self.last_seq)
        ):
            return False
        if plain.writer is None:
            return True
        if plain.writer != self.writer:
            return False  # a takeover (message 0 of another writer) or a conflict
        ns = plain.ns
        assert ns is not None
        return int(ns[0]) == self.next_n and bool((np.diff(ns) == 1).all())

    def _judge_locked(
        self, obj: Any, raw: bytes | None, error: FncError | None, what: Any
    ) -> tuple[Outcome, bool]:
        """One message of a group (lock held): its outcome and whether seq advanced.
        ``what``: its CheckedStep, or the error that refused it (``error``: before it was
        parsed; a parse error; a check error)."""
        self.takeover_unannounced = False
        if error is not None:
            self.counters["rejected"] += 1
            return (error, None), False
        if isinstance(what, FncError):  # refused by parse_step or check_step
            if isinstance(what, InvalidError) and type(obj) is dict:
                try:
                    writer, n = messages.parse_stream(obj, "step")
                except InvalidError:
                    writer = n = None
                if self._refused_locked(writer, n):
                    return ("duplicate", None), False
            else:
                self.counters["rejected"] += 1
            return (what, self._takeover_said()), False
        try:
            verdict, moved = self._commit_locked(what, raw)
        except FncError as exc:
            return (exc, self._takeover_said()), False
        return (verdict, self.last_takeover if verdict == "takeover" else None), moved

    def _takeover_said(self) -> tuple[str | None, str] | None:
        """The takeover an invalid message 0 made, if it made one (to announce)."""
        if not self.takeover_unannounced:
            return None
        self.takeover_unannounced = False
        return self.last_takeover

    def apply_one(self, obj: Any, raw: bytes | None, error: FncError | None) -> Outcome:
        """One message applied on its own (:meth:`apply_message`), as an :data:`Outcome`
        (``error``: the caller found it invalid before parsing; it is counted)."""
        if error is not None:
            self.count("rejected")
            return error, None
        try:
            verdict = self.apply_message(obj, raw)
        except FncError as exc:
            return exc, self._takeover_said()
        return verdict, self.last_takeover if verdict == "takeover" else None

    def _state_of_streams(self) -> tuple:
        """What judging messages changes besides the model (put back by the next method)."""
        return (
            self.last_seq,
            self.pending,
            self.writer,
            self.next_n,
            self.hole,
            self.last_takeover,
            dict(self.counters),
            self.changes_since_snapshot,
        )

    def _restore_streams_state(self, saved: tuple) -> None:
        (
            self.last_seq,
            self.pending,
            self.writer,
            self.next_n,
            self.hole,
            self.last_takeover,
            counters,
            self.changes_since_snapshot,
        ) = saved
        self.counters.update(counters)
        self.takeover_unannounced = False

    def _journal_many(self, records: list[tuple[bytes, int | None, bool]]) -> None:
        """Write a group's records at once (lock held); storage errors as :meth:`_journal`."""
        assert self.store is not None
        try:
            self.store.append_many(records)
        except (StorageError, OSError) as exc:
            raise self._journal_failed(exc, max(len(r[0]) for r in records)) from None
        self.storage_error = None
        if self._tap is not None or self._rtap is not None:
            self._tapped([r[0] for r in records])

    def _refused_invalid(self, msg: messages.Step | dict) -> bool:
        """Count an invalid step; the stream number it carries is used up (and journalled)
        if it is the one the stream expects, so that the writer's next message fits.
        True: it is a resend of a message its stream has judged already (``n`` below the
        holding writer's ``next_n``), a duplicate, nothing else checked (SPEC 3.2)."""
        try:
            writer, n = (
                (msg.writer, msg.n)
                if isinstance(msg, messages.Step)
                else messages.parse_stream(msg, "step")
            )
        except InvalidError:
            writer = n = None
        with self.lock:
            return self._refused_locked(writer, n)

    def _refused_locked(self, writer: str | None, n: int | None) -> bool:
        """An invalid message counted (lock held); True if it is a stream resend, counted
        as a duplicate instead (see :meth:`_refused_invalid`)."""
        if writer is not None and writer == self.writer and type(n) is int and n < self.next_n:
            self.counters["duplicates"] += 1
            return True
        self.counters["rejected"] += 1
        if not self.deleted:
            self._skip(writer, n)
        return False

    def _skip(self, writer: str | None, n: int | None) -> None:
        """Journal that stream message ``n`` was judged without being applied, if it is the
        one its stream expects (lock held): the next one of the writer (or a writer's
        message 0, which starts its stream). A storage failure leaves the stream as it
        was: the message is resent."""
        if writer is None or not (n == self.next_n if writer == self.writer else n == 0):
            return
        self._journal({"t": "skip", "writer": writer, "n": n})
        if writer != self.writer:
            self.last_takeover = (self.writer, writer)
            self.takeover_unannounced = True  # the caller raises; the service announces it
            self.writer, self.hole = writer, None
        self.next_n = n + 1  # type: ignore[operator]

    def _commit(self, checked: messages.CheckedStep, raw: bytes | None = None) -> str:
        """Journal and apply a checked step, under the lock."""
        with self.lock:
            verdict, advanced = self._commit_locked(checked, raw)
        if advanced and self._on_advance is not None:
            self._on_advance(self.name)
        return verdict

    def _commit_locked(self, checked: messages.CheckedStep, raw: bytes | None) -> tuple[str, bool]:
        """:meth:`_commit` with the lock held: ``(verdict, whether seq advanced)``."""
        if self.deleted:
            raise InvalidError(f"instance {self.name!r} was deleted")
        try:
            verdict = self._admit(checked)
        except InvalidError:
            self.counters["rejected"] += 1
            self._skip(checked.writer, checked.n)
            raise
        except (GapError, ConflictError):
            self.counters["rejected"] += 1
            raise
        if verdict == "duplicate":
            self.counters["duplicates"] += 1
            if (
                checked.writer is not None
                and checked.n == self.next_n
                and checked.writer == self.writer
            ):
                self._skip(checked.writer, checked.n)
            return verdict, False
        # The message as received (already validated): cheaper than re-encoding the
        # arrays, and replay validates it again into exactly the same arrays.
        record = _step_record(checked.source, raw)
        try:
            self._check_budget(checked)  # counts its refusal
        except InvalidError:  # TooLargeError: judged, so its stream number is used up
            self._skip(checked.writer, checked.n)
            raise
        try:
            # an end step needs no completion: nothing of it is left to make durable
            self._journal(record, completes=checked.actions is not None or checked.end)
        except StorageError:
            if self.hole is None:
                self.hole = _identity(checked)
            raise
        advanced = self._apply(checked)
        verdict = self._advance_stream(checked)
        return verdict, advanced

    def _admit(self, step: messages.CheckedStep) -> str:
        """``"apply"``, ``"takeover"`` or ``"duplicate"`` for a checked step (lock held);
        raises for a message that must not be applied (nothing changed)."""
        writer, n = step.writer, step.n
        if writer is not None and writer == self.writer:
            if n < self.next_n:  # type: ignore[operator]
                return "duplicate"  # a resend of a message already judged
            if n > self.next_n:  # type: ignore[operator]
                storage = self.storage_problem() is not None
                raise GapError(
                    f"step seq {step.seq}: message {n} of writer {writer!r} skips one; "
                    f"resend from message {self.next_n}"
                    + (" once the journal works again (see the storage event)" if storage else ""),
                    writer=writer,
                    n=n,
                    expected_n=self.next_n,
                    **({"storage": True} if storage else {}),
                )
        verdict = self._classify(step)
        if writer is not None and writer != self.writer:
            if n != 0 or verdict == "duplicate":
                holder = "no writer" if self.writer is None else f"writer {self.writer!r}"
                raise ConflictError(
                    f"step seq {step.seq}: instance {self.name!r} is written by {holder}; "
                    f"message {n} of writer {writer!r} is refused (a writer takes an "
                    f"instance over with its message 0 on a new step)",
                    writer=writer,
                    n=n,
                    holder=self.writer,
                )
            return "takeover"
        if self.hole is not None and verdict == "apply" and _identity(step) != self.hole:
            seq, obs, act, _ = self.hole
            what = "observation" if obs else "completion"
            raise GapError(
                f"step seq {step.seq}: the {what} of step {seq} was refused for storage and "
                f"must be resent first (nothing newer is applied before it)",
                resend_from=seq,
            )
        return verdict

    def _advance_stream(self, step: messages.CheckedStep) -> str:
        """After applying ``step`` (lock held): the stream position, holes, takeovers."""
        if self.hole is not None and _identity(step) == self.hole:
            self.hole = None
        writer = step.writer
        if writer is None:
            # A raw step ends any stream's hold: that writer's next message is a conflict.
            self.writer, self.next_n = None, 0
            return "applied"
        self.next_n = step.n + 1  # type: ignore[operator]
        if writer == self.writer:
            return "applied"
        self.last_takeover = (self.writer, writer)
        self.writer, self.hole = writer, None  # the old stream, and what it owed, end here
        return "takeover"

    #: Set by the registry: ``budget(instance, growth_bytes)`` raises TooLargeError when
    #: the model may grow past its own or the service's memory limit (None: no limit).
    budget: Callable[[Instance, int], None] | None = None

    def _check_budget(self, step: messages.CheckedStep) -> None:
        """Refuse a classified step (lock held, before it is journalled, so nothing
        changes) whose model growth could pass the memory budget (SPEC §11)."""
        if self.budget is None or step.sensors is None:
            return
        growth = self.model.growth_bound(step.sensors, act_first=self.pending)
        if growth:
            try:
                self.budget(self, growth)
            except InvalidError:  # TooLargeError
                self.counters["rejected"] += 1
                raise

    def _classify(self, step: messages.CheckedStep) -> str:
        """``"apply"`` or ``"duplicate"``; raises for a completion of an unobserved step."""
        last = self.last_seq
        if step.sensors is not None:
            return "apply" if last is None or step.seq > last else "duplicate"
        if last is None or step.seq > last:
            with_last = "no step observed yet" if last is None else f"last observed is {last}"
            raise ValueRangeError(
                "seq", f"the seq of the last observed step to complete ({with_last})", step.seq
            )
        if step.seq < last or not self.pending:
            return "duplicate"
        return "apply"

    def _apply(self, step: messages.CheckedStep) -> bool:
        """Run a classified, checked step on the model (lock held). True if seq advanced."""
        model = self.model
        advanced = False
        run = self._run
        if step.sensors is not None:
            if self.pending:
                run(self._act, self.last_seq, np.zeros(model.n_actions))
                self.counters["auto_completed"] += 1
            # check_step validated everything: skip the model's own checks (per-step cost).
            run(model.observe_valid, step.sensors, step.reward_values, step.reward_present)
            self.last_seq = step.seq
            self.pending = True
            self.counters["steps"] += 1
            advanced = True
        if step.actions is not None:
            run(self._act, step.seq, step.actions)
            self.pending = False
            self.counters["actions"] += 1
        if step.end:
            # The episode ends with this observation (SPEC 3.3): traces restart from zero,
            # so nothing is learned from it to the next episode's first observation.
            run(self._restart_history, None if step.actions is not None else step.seq)
            run(model.end_episode)
            self.pending = False
            self.counters["episodes"] += 1
        self.changes_since_snapshot += 1
        return advanced

    def _restart_history(self, uncompleted: int | None) -> None:
        self.history.restart(uncompleted=uncompleted)

    def _run(self, fn: Callable[..., None], *args: Any) -> None:
        """Do model work now, or after the journal write of the group being judged."""
        if self._group is None:
            fn(*args)
        else:
            self._deferred.append((fn, args))

    def _act(self, seq: int, actions: np.ndarray) -> None:
        """Complete step ``seq`` on the model, keeping its trace for late rewards."""
        model = self.model
        model.act_valid(actions)
        self.history.record(seq, model.feature_trace_ref(), actions, model.trace)

    def _journal(self, record: dict | tuple[bytes, int], *, completes: bool = False) -> int:
        """Journal ``record``: a map, or (its msgpack bytes, its seq) from _step_record."""
        if self.moving is not None:
            raise StorageError(self.storage_error or f"instance {self.name!r} is moving")
        if self.store is None:
            return 0
        group = self._group
        if group is not None:  # written with the group's other records (apply_batch)
            if type(record) is tuple:
                group.append((record[0], record[1], completes))
            else:
                group.append((msgpack.packb(record), record.get("seq"), completes))  # type: ignore[union-attr]
            return 0
        try:
            if type(record) is tuple:
                number = self.store.append_packed(record[0], seq=record[1], completes=completes)
            else:
                number = self.store.append(record, completes=completes)  # type: ignore[arg-type]
        except (StorageError, OSError) as exc:
            size = len(record[0]) if type(record) is tuple else len(msgpack.packb(record))
            raise self._journal_failed(exc, size) from None
        self.storage_error = None
        if self._tap is not None or self._rtap is not None:
            self._tapped([record[0] if type(record) is tuple else msgpack.packb(record)])
        return number

    def _journal_failed(self, exc: Exception, size: int) -> StorageError:
        """A journal write failed: set ``storage_error`` and make the probe as big as
        ``size``, the largest record that failed (a tiny record may fit in a page the
        journal already has while the disk is still full); the StorageError to raise."""
        if isinstance(exc, StorageError):
            self.storage_error = exc.message
            self._probe_bytes = max(self._probe_bytes, size)
            return exc
        self.storage_error = f"journal write failed: {exc}"
        error = StorageError(self.storage_error)
        error.__cause__ = exc
        return error

    def probe_storage(self) -> bool:
        """If journal writes failed, try one now (a record that changes nothing, fsynced);
        True if the journal is writable again. Called by the service's housekeeping."""
        if (
            self.store is None
            or self.storage_error is None
            or self.store.error is not None
            or self.moving is not None
        ):
            return False  # a sticky fsync failure is cleared by a snapshot, not here
        with self.lock:
            if self.storage_error is None or self.deleted:
                return False
            try:
                self._journal({"t": "nop", "pad": bytes(self._probe_bytes)})
                self.store.flush()
            except StorageError as exc:
                self.storage_error = exc.message
                return False
        return True

    def storage_problem(self) -> str | None:
        """Why this instance cannot journal right now (None: healthy)."""
        return self.storage_error or (self.store.error if self.store is not None else None)

    def _replay(self, record: dict) -> None:
        kind = record.get("t") if isinstance(record, dict) else None
        if kind == "step":
            wire = {
                k: record.get(k)
                for k in ("seq", "sensors", "rewards", "actions", "writer", "n", "end")
                if record.get(k) is not None
            }
            checked = messages.check_step(
                messages.parse_step(wire),
                self.model.n_features,
                self.model.n_actions,
                self.model.n_rewards,
            )
            if self._admit(checked) != "duplicate":
                self._apply(checked)
                self._advance_stream(checked)
        elif kind == "skip":
            writer, n = messages.parse_stream(record, "skip")
            if writer is None or not (n == self.next_n if writer == self.writer else n == 0):
                raise InvalidError(
                    f"skip record of message {n} of writer {writer!r} does not "
                    f"follow the stream ({self.writer!r} at {self.next_n})"
                )
            if writer != self.writer:
                self.writer, self.hole = writer, None
            self.next_n = n + 1  # type: ignore[operator]
        elif kind in ("feedback", "fskip"):
            writer, n = messages.parse_stream(record, kind)
            if kind == "feedback":
                k = self.resolve_channel(record.get("channel"))  # type: ignore[arg-type]
                wire = {"channel": k, "value": record.get("value")}
                if record.get("at_seq") is not None:
                    wire["at_seq"] = record["at_seq"]
                reward = messages.parse_reward(wire)
                trace = None if reward.at_seq is None else self._trace_at(reward.at_seq)
                self._apply_feedback(k, reward.value, trace)
                self.counters["feedback"] += 1
                self.changes_since_snapshot += 1
            if writer is not None:
                self._feedback_done(writer, n, 0)  # type: ignore[arg-type]
        elif kind == "nop":
            pass  # a storage probe (probe_storage)
        else:
            raise InvalidError(f"unknown journal record type {kind!r}")

    # ------------------------------------------------------------------ queries
    def predict(self, req: messages.PredictRequest) -> dict:
        """The predict reply map; read-only. ``req`` as ``messages.check_predict`` returns
        it (what-if sensors a checked float64 array), which the service makes once; a
        request with sensors not checked yet is checked here."""
        s = req.sensors
        if s is not None and not (
            isinstance(s, np.ndarray)
            and s.dtype == np.float64
            and s.shape == (self.model.n_features,)
        ):
            req = messages.check_predict(req, self.model.n_features)
        with self.lock:
            p = self.model.predict_valid(req.sensors, outcomes=req.outcomes)
            seq = self.last_seq
            # Copy under the lock: the arrays may be views of live model state.
            rewards = np.array(p.rewards, dtype=np.float64)
            unc = np.array(p.uncertainties, dtype=np.float64)
            outcomes = None if p.outcomes is None else np.array(p.outcomes, dtype=np.float64)
        return messages.prediction_to_wire(seq, rewards, unc, outcomes)

    def seq_reached(self, min_seq: int) -> bool:
        last = self.last_seq
        return last is not None and last >= min_seq

    def info(self, writer: str | None = None) -> dict:
        """The ``info`` reply map; with ``writer``, that writer's ``feedback_stream`` too."""
        durable_seq, durable_completed = self.durability()
        extra = {} if writer is None else {"feedback_stream": self.feedback_stream(writer)}
        with self.lock:
            m = self.model
            hole = (
                None
                if self.hole is None
                else {
                    "seq": self.hole[0],
                    "sensors": self.hole[1],
                    "actions": self.hole[2],
                    "end": self.hole[3],
                }
            )
            return {
                "name": self.name,
                "n_features": m.n_features,
                "n_actions": m.n_actions,
                "n_rewards": m.n_rewards,
                "reward_names": list(self.channel_names),
                "feature_names": None
                if self.spec.feature_names is None
                else list(self.spec.feature_names),
                "preset": self.spec.preset,
                "params": self._create_params(),
                "seq": self.last_seq,
                "pending": self.pending,
                "durable_seq": durable_seq,
                "durable_completed": durable_completed,
                "counters": dict(self.counters),
                "model_steps": int(m.steps),
                "model_bytes": int(m.nbytes),
                "history_bytes": int(self.history.nbytes),
                "last_snapshot": self.last_snapshot,
                "storage_error": self.storage_error
                or (self.store.error if self.store is not None else None),
                "writer": self.writer,
                "next_n": self.next_n,
                "hole": hole,
                "epoch": self.epoch,
                "follower": None
                if self.follower is None
                else {"service": self.follower, **self.replica_state},
                **extra,
            }

    def _create_params(self) -> dict:
        """``info.params``: what ``create`` accepts back for this instance (SPEC section 8):
        the model's options, or for a preset the preset's keywords with their defaults."""
        if self.spec.preset == "naive-cartographer":
            return _plain(self.model.naive_cartographer_options(**self.spec.params))
        return _plain(self.model.params)

    @property
    def nbytes(self) -> int:
        """Memory the instance holds for its model and its feedback window (budgets)."""
        return int(self.model.nbytes) + int(self.history.nbytes)

    # ------------------------------------------------------------------ persistence
    def snapshot(self) -> dict | None:
        """Write a snapshot now. Blob, meta and the journal cut are taken together under
        the lock; the file is written outside it, so intake only waits for ``to_bytes``."""
        if self.store is None:
            return None
        with self.lock:
            blob = self.model.to_bytes()
            seq, meta = self.last_seq, self.meta()
            try:
                cut = self.store.cut()  # raises StorageError: nothing reset, retried next tick
            except BaseException:
                self.snapshot_failures += 1
                raise
            self.changes_since_snapshot = 0
            self.last_snapshot_mono = time.monotonic()
        try:
            record = self.store.save_snapshot(blob, seq=seq, meta=meta, cut=cut)
        except BaseException:
            with self.lock:  # try again at the next tick
                self.changes_since_snapshot += 1
                self.snapshot_failures += 1
            raise
        record = _plain(dict(record))
        with self.lock:
            self.last_snapshot = record
        return record

    #: Seconds between snapshot attempts while the store reports a sticky failure.
    STORAGE_RETRY_S = 0.8

    def snapshot_due(self, *, every_steps: int, every_seconds: float, now: float) -> bool:
        store = self.store
        if store is not None and store.error is not None:
            # A failed fsync blocks the journal until a full snapshot succeeds (store
            # docs), and no change accumulates meanwhile: keep trying, unhurriedly.
            if now - self._last_attempt >= self.STORAGE_RETRY_S:
                self._last_attempt = now
                return True
            return False
        changes = self.changes_since_snapshot
        if changes == 0:
            return False
        if every_steps and changes >= every_steps:
            return True
        return bool(every_seconds) and now - self.last_snapshot_mono >= every_seconds


def _identity(step: messages.CheckedStep) -> tuple[int, bool, bool, bool]:
    """What a resend must repeat to fill a hole: the seq, which parts it carries, and
    whether it ends its episode."""
    return step.seq, step.sensors is not None, step.actions is not None, step.end


def _plain(obj: Any) -> Any:
    """msgpack/JSON-safe copy (numpy scalars and paths become plain values)."""
    if isinstance(obj, dict):
        return {str(k): _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, (str, int, float, bool)) or obj is None:
        return obj
    return str(obj)
