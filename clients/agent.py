"""AgentClient: stream an agent's steps to one instance of the service.

::

    with AgentClient("robot1") as agent:          # the instance must exist (`fnc create`)
        seq = agent.observe(sensors, rewards)     # step seq observed ...
        p = agent.predict(min_seq=seq)            # ... ask what each action brings ...
        agent.act(actions)                        # ... and complete it
        agent.step(sensors, rewards, actions)     # or all in one message

Steps go out on their own Zenoh session through a publisher declared with
``CongestionControl.BLOCK`` and ``Reliability.RELIABLE`` (no loss under load, order
kept); queries (``predict``, ``info``) and the ``events`` subscription use a second
session so a step flood does not delay them (docs/zenoh.md, Head-of-line blocking).

Seq numbers: a new client continues after the instance's last observed seq (read from
``info``), so a restarted agent is not taken for a duplicate.

Streams (SPEC section 3): every message carries this client's ``writer`` id and its
number ``n`` (0, 1, 2, ... in send order). The service applies a writer's messages only
in that order, refusing any that skips one (a ``gap`` event: the client resends from the
number named), so a lost message can never be overtaken by a newer one. The first
message takes the instance over from any earlier writer; a client whose instance was
taken over by another (two agents on one instance) gets ``conflict`` refusals, and its
``observe``/``act``/``step``/``flush``/``close`` raise :class:`ConflictError`.

Exactly-once (issue 4): with ``outbox=N`` (default) and a service that reports
``durable_seq``, every sent message stays in a bounded :class:`~clients.outbox.Outbox`
until the service says it is durable; after a reconnect (the step publisher's matching
status goes back to true) the client asks ``info`` for ``durable_seq`` and resends the
rest, in order, before any new step (new steps wait in the outbox meanwhile, so the
service never sees a newer seq before the older ones it missed). A ``storage`` event
(the service could not journal a step) triggers the same replay once ``info`` shows the
disk healthy again. Steps the service refused as invalid leave the outbox. When the
outbox is full, ``observe``/``act``/``step`` wait (up to ``outbox_timeout``) for
acknowledgements, then raise ``TimeoutError``. Acknowledgements come from the ``durable``
events and from ``info``; see :mod:`clients.outbox` for the exact rule.
"""

from __future__ import annotations

import collections
import logging
import secrets
import threading
import time
from collections.abc import Callable
from typing import Any, Unpack

import numpy as np
import zenoh

from protocol import codec, keys, messages, replies, validate
from protocol.errors import (
    ConflictError,
    DeliveryError,
    FieldTypeError,
    FncError,
    InvalidError,
    StorageError,
)
from protocol.messages import Event
from protocol.version import parse_revision

from .base import ClientBase, length_of, reward_list
from .config import ConnectionKwargs, ConnectionOptions, check_timeout
from .events import EventStream
from .outbox import Outbox
from .planner_client import PlannerClient, Prediction
from .transport import declare_callback

__all__ = ["AgentClient", "BATCH_STEPS"]

#: Most messages and bytes per step batch sent by :meth:`AgentClient.step_batch`; less
#: when the service's ``info.limits`` say so (its ``max_batch_steps``, half its
#: ``max_payload_bytes``; SPEC 11). A message alone over the bytes goes alone.
BATCH_STEPS = 256
BATCH_BYTES = 1 << 20


def _count(value: Any, default: int) -> int:
    """``value`` if it is an integer >= 1 (a limit a service reported), else ``default``."""
    return value if type(value) is int and value >= 1 else default


log = logging.getLogger(__name__)


class AgentClient(ClientBase):
    """Publishes numbered steps for instance ``name``; see the module docstring."""

    def __init__(
        self,
        name: str,
        *,
        start_seq: int | None = None,
        validate_steps: bool = True,
        outbox: int = 10_000,
        outbox_timeout: float = 30.0,
        on_event: Callable[[Event], None] | None = None,
        writer: str | None = None,
        connection: ConnectionOptions | None = None,
        **options: Unpack[ConnectionKwargs],
    ) -> None:
        super().__init__(connection=connection, **options)
        self.name = keys.validate_name(name)
        #: This client's stream id (SPEC 3): random unless given.
        self.writer: str = writer or secrets.token_hex(8)
        messages.parse_info({"writer": self.writer})  # FieldTypeError if not a writer id
        self.outbox_timeout = check_timeout(outbox_timeout)
        self._lock = threading.RLock()  # one publisher, one order: steps and resends
        self._acked = threading.Condition(self._lock)
        self._matching = threading.Event()
        self._reconnected = threading.Event()
        # Set when the link to the service drops: from then on new messages only go to the
        # outbox until resend() has replayed it, so the service never sees a newer seq
        # before the older ones it missed (it would take those for duplicates).
        self._need_resend = False
        # Bumped by every reason to replay (link drop, gap, storage refusal): a replay
        # clears _need_resend only if no new reason arrived while it ran.
        self._epoch = 0
        self._flag_lock = threading.Lock()
        self._conflict: ConflictError | None = None
        self._n = 0  # the number of the next message in this writer's stream
        self._last_replay_from: int | None = None
        self._streams = False  # does the service know streams (info has next_n)?
        self._sent = 0
        self.resends = 0
        # Seqs whose observation the service refused as invalid: they will never arrive.
        self._refused: collections.deque[int] = collections.deque(maxlen=1024)
        try:
            # Queries first: they tell us whether the instance exists at all.
            self._planner = PlannerClient(self.name, connection=self.connection)
            info = self._planner.info()
            self._streams = "next_n" in info
            revision = info.get("protocol")
            self._batches = isinstance(revision, str) and parse_revision(revision) >= (1, 5)
            # Batches sized by the service's limits (info, revision 1.5): at most
            # BATCH_STEPS messages and BATCH_BYTES bytes, within both of its limits.
            raw_limits = info.get("limits")
            limits: dict[str, Any] = raw_limits if isinstance(raw_limits, dict) else {}
            steps_cap = _count(limits.get("max_batch_steps"), 1024)
            bytes_cap = _count(limits.get("max_payload_bytes"), 2 << 20)
            self._batch_steps: int = min(BATCH_STEPS, steps_cap)
            self._batch_bytes: int = min(BATCH_BYTES, bytes_cap // 2)
            self.dims = replies.dims_from_info(info) if validate_steps else None
            durable = replies.durability_from_info(info)
            self._outbox = Outbox(outbox) if outbox and durable is not None else None
            if durable is not None:
                self._ack(durable)
            if self._streams and info.get("writer") == self.writer:
                # The same writer id as the stream holding the instance (a restarted agent
                # given a fixed id): go on with its numbering, or every message up to the
                # service's next_n would be taken for a resend.
                self._n = validate.whole_number(info.get("next_n"), "info.next_n", 0)
            last = replies.last_seq_from_info(info)
            if start_seq is None:
                self._next_seq = 0 if last is None else last + 1
            else:
                self._next_seq = validate.seq_number(start_seq, "start_seq")
            self._pending: int | None = None
            self.events = EventStream(
                self._planner.session, self.name, prefix=self.prefix, callback=on_event
            )
            self.events.add_callback(self._on_event)
            self._step_session = self._open()
            self._publisher = self._step_session.declare_publisher(
                keys.step(self.name, self.prefix),
                congestion_control=zenoh.CongestionControl.BLOCK,
                reliability=zenoh.Reliability.RELIABLE,
            )
            self._matching_listener = declare_callback(
                lambda: self._publisher.declare_matching_listener(self._on_matching)
            )
            # zenoh 1.10's stub types matching_status as bool; it is a MatchingStatus
            # (docs/zenoh.md, "Type stubs")
            if self._publisher.matching_status.matching:  # type: ignore[attr-defined]
                self._matching.set()
            # Puts made before the service's subscription reaches us would be dropped.
            if not self._matching.wait(self.timeout):
                raise TimeoutError(
                    f"no subscriber for {keys.step(self.name, self.prefix)} within "
                    f"{self.timeout:g} s: is the service up?"
                )
            self._reconnected.clear()
            self._resender: threading.Thread | None = None
            if self._outbox is not None:
                self._resender = threading.Thread(
                    target=self._resend_loop, name=f"fnc-agent-{self.name}-resend", daemon=True
                )
                self._resender.start()
                self._threads.append(self._resender)
        except BaseException:
            self.close()
            raise

    # ----------------------------------------------------------------- properties
    @property
    def next_seq(self) -> int:
        """The seq the next ``observe``/``step`` will carry."""
        return self._next_seq

    @property
    def last_seq(self) -> int | None:
        """The seq of the last observed step (None before the first)."""
        return self._next_seq - 1 if self._next_seq > 0 else None

    @property
    def pending_seq(self) -> int | None:
        """The observed step waiting for ``act``, if any."""
        return self._pending

    @property
    def unacknowledged(self) -> int:
        """Messages sent but not yet durable at the service (0 without an outbox)."""
        return 0 if self._outbox is None else len(self._outbox)

    @property
    def connected(self) -> bool:
        """True when steps reach the service and no replay after an outage is pending."""
        return self._matching.is_set() and not self._need_resend

    @property
    def exactly_once(self) -> bool:
        """True if this client keeps an outbox (the service reports ``durable_seq``)."""
        return self._outbox is not None

    @property
    def conflict(self) -> ConflictError | None:
        """The refusal received when another writer took the instance over, if any."""
        return self._conflict

    def _check_writable(self) -> None:
        self._check_open()
        if self._conflict is not None:
            raise self._conflict

    # ----------------------------------------------------------------- steps
    def observe(self, sensors: Any, rewards: Any = None, *, end: bool = False) -> int:
        """Observe a new step; returns its seq. Complete it with :meth:`act`.

        ``end=True``: this observation is the last of its episode (Gymnasium's
        ``terminated or truncated``; SPEC 3.3): the service learns the transition into it
        and its rewards, then restarts the traces, and no action follows it (there is
        then nothing to :meth:`act` on)."""
        with self._lock:
            self._check_writable()
            seq = self._next_seq
            wire_msg = self._build(seq, sensors, rewards, None, end)
            self._send(seq, True, wire_msg)
            self._next_seq = seq + 1
            self._pending = None if end else seq
            return seq

    def act(self, actions: Any) -> int:
        """Complete the step observed last with the N binary ``actions``; returns its seq."""
        with self._lock:
            self._check_writable()
            if self._pending is None:
                raise InvalidError("act() without a pending observe(): call observe() first")
            seq = self._pending
            wire_msg = self._build(seq, None, None, actions)
            self._send(seq, False, wire_msg)
            self._pending = None
            return seq

    def step(
        self, sensors: Any, rewards: Any = None, actions: Any = None, *, end: bool = False
    ) -> int:
        """Observe and complete a step in one message; returns its seq. ``end=True``:
        the last observation of its episode (see :meth:`observe`)."""
        with self._lock:
            self._check_writable()
            seq = self._next_seq
            wire_msg = self._build(seq, sensors, rewards, actions, end)
            self._send(seq, True, wire_msg)
            self._next_seq = seq + 1
            self._pending = seq if actions is None and not end else None
            return seq

    def step_batch(
        self, sensors: Any, rewards: Any = None, actions: Any = None, *, ends: Any = None
    ) -> list[int]:
        """Send T steps at once (recorded experience, a high-rate agent); returns their seqs.

        ``sensors``: T rows of M values; ``rewards``: None or T rows of K entries (None
        = absent), ``actions``: None (each step left to be completed by the next one, the
        last pending) or T rows of N binary values; ``ends``: None or T bools (SPEC 3.3).
        Every row is checked first: a bad one raises naming its row and field, and
        nothing is sent. Each step is its own message (its own seq and stream number, kept
        in the outbox and resent alone); they travel in batches of up to
        :data:`BATCH_STEPS` messages and :data:`BATCH_BYTES` bytes, within the limits the
        service's ``info`` reports (SPEC 3.4) to a service of revision 1.5 or later, one
        by one to an older one."""
        rows = self._batch_rows(sensors, rewards, actions, ends)
        with self._lock:
            self._check_writable()
            first = self._next_seq
            seqs = list(range(first, first + len(rows)))
            pending = self._pending
            chunk: list[bytes] = []
            size = 0
            for seq, (s, r, a, end) in zip(seqs, rows, strict=True):
                wire_msg = messages.step_to_wire(seq, s, r, a, end=end)
                payload, n = self._stamp(wire_msg)
                if self._outbox is not None:
                    if self._outbox.full and chunk:  # what waits for room must be out
                        self._publisher.put(codec.batch_payload(chunk))
                        chunk, size = [], 0
                    self._wait_for_room()
                    self._outbox.add(seq, True, payload, n)
                if n is not None:
                    self._n = n + 1
                self._sent += 1
                self._next_seq = seq + 1
                pending = seq if a is None and not end else None
                if self._outbox is not None and self._need_resend:
                    continue  # resend() sends it, in order
                if not self._batches or len(payload) > self._batch_bytes:
                    if chunk:  # in order: what is waiting goes first
                        self._publisher.put(codec.batch_payload(chunk))
                        chunk, size = [], 0
                    self._publisher.put(payload)
                    continue
                if chunk and size + len(payload) > self._batch_bytes:
                    self._publisher.put(codec.batch_payload(chunk))
                    chunk, size = [], 0
                chunk.append(payload)
                size += len(payload)
                if len(chunk) >= self._batch_steps:
                    self._publisher.put(codec.batch_payload(chunk))
                    chunk, size = [], 0
            if chunk:
                self._publisher.put(codec.batch_payload(chunk))
            self._pending = pending
            return seqs

    def _batch_rows(self, sensors: Any, rewards: Any, actions: Any, ends: Any) -> list[tuple]:
        """``(sensors, rewards, actions, end)`` per row, checked with the service's rules."""
        try:
            s = np.asarray(sensors, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise FieldTypeError("sensors", "T rows of M numbers", sensors) from exc
        if s.ndim != 2 or s.shape[0] == 0:
            raise InvalidError(f"sensors: expected T >= 1 rows of M numbers, got shape {s.shape}")
        t = s.shape[0]
        for field, value in (("rewards", rewards), ("actions", actions), ("ends", ends)):
            if value is not None and length_of(value, field) != t:
                raise InvalidError(
                    f"{field}: expected {t} rows (one per row of sensors), got {len(value)}"
                )
        dims = self.dims
        k = None if dims is None else dims[2]
        m = s.shape[1] if dims is None else dims[0]
        if not (np.isfinite(s).all() and s.min() >= 0.0 and s.max() <= 1.0) or s.shape[1] != m:
            for i in range(t):  # name the first bad row
                try:
                    validate.unit_vector(s[i], m, "sensors")
                except InvalidError as exc:
                    raise InvalidError(f"row {i}: {exc.message}") from exc
        if dims is not None:
            fast = self._batch_rows_whole(s, rewards, actions, ends, dims)
            if fast is not None:
                return fast
        out = []
        for i in range(t):
            r = None if rewards is None else reward_list(rewards[i], k)
            a = None if actions is None else actions[i]
            end = False if ends is None else ends[i]
            if not isinstance(end, (bool, np.bool_)):
                raise FieldTypeError(f"ends[{i}]", "a bool (True or False)", end)
            try:
                if dims is not None:
                    step = messages.Step(0, s[i], r, a, end=bool(end))
                    checked = messages.check_step(step, *dims)
                    a = checked.actions
                    r = None if r is None else checked.rewards
                elif a is not None:
                    a = validate.binary_vector(a, length_of(a, "actions"), "actions")
            except InvalidError as exc:
                raise InvalidError(f"row {i}: {exc.message}") from exc
            out.append((s[i], r, a, bool(end)))
        return out

    @staticmethod
    def _batch_rows_whole(
        s: np.ndarray, rewards: Any, actions: Any, ends: Any, dims: tuple[int, int, int]
    ) -> list[tuple] | None:
        """:meth:`_batch_rows` of the usual arguments, checked as whole arrays (the
        sensors are checked already): actions a (T, N) array of 0/1, rewards None or
        rows of K floats-or-None (or a (T, K) array of finite numbers), ends None or
        bools. The same rows, or None for anything else: the row by row check then
        names what is wrong."""
        t = s.shape[0]
        _, n, k = dims
        a_rows: list[Any] = [None] * t
        if actions is not None:
            try:
                a = np.asarray(actions)
            except (TypeError, ValueError):  # ragged rows, None among them
                return None
            if a.shape != (t, n) or a.dtype.kind not in "biuf":
                return None
            a = a.astype(np.float64)
            if not ((a == 0.0) | (a == 1.0)).all():
                return None
            a_rows = list(a)
        r_rows: list[Any] = [None] * t
        if rewards is not None:
            if isinstance(rewards, np.ndarray):
                if rewards.shape != (t, k) or rewards.dtype.kind not in "iuf":
                    return None
                r = rewards.astype(np.float64)
                if not (np.abs(r) <= validate.REWARD_MAX).all():  # also NaN
                    return None
                r_rows = r.tolist()
            else:
                limit = validate.REWARD_MAX
                for i, row in enumerate(rewards):
                    if type(row) is not list or len(row) != k:
                        return None
                    for v in row:
                        if v is not None and (type(v) is not float or not -limit <= v <= limit):
                            return None
                    r_rows[i] = row
        e_rows = [False] * t
        if ends is not None:
            for i, end in enumerate(ends):
                if not isinstance(end, (bool, np.bool_)):
                    return None
                e_rows[i] = bool(end)
        return list(zip(s, r_rows, a_rows, e_rows, strict=True))

    def _stamp(self, wire_msg: dict) -> tuple[bytes, int | None]:
        """The message encoded with its number in this writer's stream (if the service
        knows streams), and that number; the caller uses it up once the message is kept."""
        n = None
        if self._streams:
            n = self._n
            wire_msg["writer"], wire_msg["n"] = self.writer, n
        return codec.encode(wire_msg), n

    def _build(self, seq: int, sensors: Any, rewards: Any, actions: Any, end: bool = False) -> dict:
        """The wire map of a step, checked here with the service's own rules (the
        instance's dimensions when known), so a bad step fails in the caller."""
        if end is None or isinstance(end, (bool, np.bool_)):
            end = bool(end)  # numpy's bool too (a Gymnasium env's terminated)
        else:
            raise FieldTypeError("end", "a bool (True or False)", end)
        rewards = reward_list(rewards, None if self.dims is None else self.dims[2])
        if sensors is None and rewards is not None:
            raise InvalidError("rewards given without sensors: rewards belong to an observation")
        if self.dims is not None:
            checked = messages.check_step(
                messages.Step(seq, sensors, rewards, actions, end=end), *self.dims
            )
            return messages.step_to_wire(
                seq,
                checked.sensors,
                None if rewards is None else checked.rewards,
                checked.actions,
                end=end,
            )
        if sensors is not None:
            sensors = validate.unit_vector(sensors, length_of(sensors, "sensors"), "sensors")
        if actions is not None:
            actions = validate.binary_vector(actions, length_of(actions, "actions"), "actions")
        return messages.step_to_wire(seq, sensors, rewards, actions, end=end)

    def _send(self, seq: int, observes: bool, wire_msg: dict) -> None:
        payload, n = self._stamp(wire_msg)
        if self._outbox is not None:
            self._wait_for_room()
            self._outbox.add(seq, observes, payload, n)
        if n is not None:
            self._n = n + 1
        self._sent += 1
        if self._outbox is not None and self._need_resend:
            return  # resend() will send it, in order
        self._publisher.put(payload)

    def _wait_for_room(self) -> None:
        assert self._outbox is not None
        if not self._outbox.full:
            return
        deadline = time.monotonic() + self.outbox_timeout
        self._refresh_durable()
        while self._outbox.full:
            left = deadline - time.monotonic()
            if left <= 0:
                raise TimeoutError(
                    f"outbox full: {len(self._outbox)} messages sent to {self.name!r} are not "
                    f"durable at the service after {self.outbox_timeout:g} s"
                )
            self._acked.wait(min(left, 0.2))
            if self._outbox.full:
                self._refresh_durable()

    def _refresh_durable(self) -> None:
        try:
            info = self._planner.info(timeout=min(self.timeout, 1.0))
        except (TimeoutError, ConnectionError) as exc:
            log.debug("info for durable_seq failed: %s", exc)
            return
        durable = replies.durability_from_info(info)
        if durable is not None:
            self._ack(durable)

    def _ack(self, durable: replies.Durability) -> None:
        with self._acked:
            if self._outbox is not None and self._outbox.ack(durable.seq, durable.completed):
                self._acked.notify_all()

    # ----------------------------------------------------------------- reconnects
    def _replay_needed(self) -> None:
        """Something was lost or refused: hold new messages, replay the outbox."""
        if self._outbox is None:
            return
        with self._flag_lock:
            self._epoch += 1
            self._need_resend = True
        self._reconnected.set()

    def _on_event(self, event: Event) -> None:
        durable = replies.durability_from_event(event)
        mine = replies.stream_writer(event) in (None, self.writer)
        if durable is not None:
            self._ack(durable)
        elif (conflict := replies.conflict_for(event, self.writer)) is not None:
            self._conflict = conflict
            with self._acked:
                self._acked.notify_all()
            log.error("%s: %s", self.name, conflict.message)
        elif replies.step_gap(event) and mine and self._replay_covers(event):
            pass  # refused while a replay from that very point was under way
        elif (replies.storage_refusal(event) or replies.step_gap(event)) and mine:
            # A step was not journalled, or one of ours was missed: hold new steps in
            # the outbox and replay from what the service has, once it can take them.
            self._replay_needed()
        elif replies.storage_recovered(event):
            if self._need_resend:
                self._reconnected.set()
            elif self.unacknowledged:
                # A new host (a move, a follower's failover: SPEC 8.3, 8.4) asks for what
                # it has not acknowledged; the messages sent to the old one since may be
                # lost without a refusal (it died), so no gap would ever ask for them.
                self._replay_needed()
        elif (seq := replies.refused_step_seq(event)) is not None and mine:
            with self._acked:
                self._refused.append(seq)
                if self._outbox is not None:
                    self._outbox.discard(seq)
                self._acked.notify_all()

    def _replay_covers(self, event: Event) -> bool:
        """A gap that names the message the last replay started from: that replay (or
        its own failure, which bumps the epoch) already answers it. Without this, every
        message in flight during a replay would start another full replay."""
        expected = (event.extra or {}).get("expected_n")
        return isinstance(expected, int) and expected == self._last_replay_from

    def _on_matching(self, status: zenoh.MatchingStatus) -> None:
        if status.matching:
            if not self._matching.is_set():
                self._reconnected.set()
            self._matching.set()
        else:
            self._matching.clear()
            # A put racing this flag is lost by Zenoh but kept in the outbox; the epoch
            # makes a replay running right now leave the flag set, so another follows.
            self._replay_needed()

    def _resend_loop(self) -> None:
        while not self._closed:
            self._reconnected.wait(0.25)
            self._reconnected.clear()
            if self._closed or not self._need_resend or not self._matching.is_set():
                continue
            try:
                self.resend()
            except (FncError, TimeoutError, ConnectionError, zenoh.ZError) as exc:
                log.debug("resend to %s not possible yet: %s", self.name, exc)  # retried
            except Exception:  # noqa: BLE001 - keep the thread alive; retried
                log.exception("resend to %s failed", self.name)

    def resend(self) -> int:
        """Ask the service for ``durable_seq`` and resend every later message, in order.

        Called by the client itself after a reconnect; returns how many were resent.
        Raises ``TimeoutError`` if the service does not answer ``info``.
        """
        if self._outbox is None:
            return 0
        with self._flag_lock:
            epoch = self._epoch
        # Not under the lock: new messages meanwhile only queue up in the outbox.
        info = self._planner.info(timeout=min(self.timeout, 1.0))
        if info.get("storage_error"):
            raise StorageError(f"{self.name}: {info['storage_error']} (resend postponed)")
        with self._lock:
            durable = replies.durability_from_info(info)
            if durable is not None:
                self._ack(durable)
            # Messages the service already took (stream position) need no resend.
            from_n = info.get("next_n") if info.get("writer") == self.writer else None
            from_n = from_n if isinstance(from_n, int) else None
            entries = self._outbox.pending(from_n)
            self._last_replay_from = from_n
            for entry in entries:
                self._publisher.put(entry.payload)
            with self._flag_lock:
                if self._epoch == epoch:  # no drop, gap or refusal while replaying
                    self._need_resend = False
            self.resends += len(entries)
        if entries:
            log.info("resent %d step messages to %s after reconnect", len(entries), self.name)
        return len(entries)

    # ----------------------------------------------------------------- queries
    def predict(
        self,
        sensors: Any = None,
        *,
        min_seq: int | None = None,
        outcomes: bool = True,
        timeout: float | None = None,
    ) -> Prediction:
        """Predictions of this instance (see :meth:`PlannerClient.predict`)."""
        return self._planner.predict(sensors, min_seq=min_seq, outcomes=outcomes, timeout=timeout)

    def info(self, *, timeout: float | None = None) -> dict:
        return self._planner.info(timeout=timeout)

    def flush(self, *, timeout: float | None = None) -> dict:
        """Wait until the service has applied every message sent (and, with an outbox,
        made it durable); returns the last ``info``. Raises ``TimeoutError`` otherwise
        (the service unreachable or behind all along), or :class:`ConflictError` if
        another writer took the instance over.

        A completion (``act``) of the last step counts as durable once the service
        reports ``durable_completed``; a service that does not is trusted once it shows
        the step completed (``pending`` false) and ``durable_seq`` at that step.
        """
        wait = self._wait(timeout)
        deadline = time.monotonic() + wait
        with self._lock:
            target, acted, sent_n = self.last_seq, self._pending is None, self._n
        info: dict | None = None
        last = durable = problem = None
        while True:
            if self._conflict is not None:
                raise self._conflict
            try:
                info = self._planner.info(timeout=max(0.1, min(1.0, deadline - time.monotonic())))
                problem = None
            except (TimeoutError, ConnectionError) as exc:
                info, problem = None, exc  # an outage: keep trying until the deadline
            if info is not None:
                last = replies.last_seq_from_info(info)
                durable = replies.durability_from_info(info)
                if self._is_done(info, target, acted, sent_n, last, durable):
                    return info
            if time.monotonic() >= deadline:
                holder = (
                    ""
                    if info is None
                    or not self._streams
                    or info.get("writer") in (None, self.writer)
                    else f"; the instance is written by {info['writer']!r}"
                )
                raise TimeoutError(
                    f"flush: the service is at seq {last} (durable {durable}), the client sent "
                    f"up to {target}; {self.unacknowledged} message(s) not acknowledged"
                    + holder
                    + ("" if problem is None else f"; last query: {problem}")
                )
            time.sleep(0.01)

    def _is_done(
        self,
        info: dict,
        target: int | None,
        acted: bool,
        sent_n: int,
        last: int | None,
        durable: replies.Durability | None,
    ) -> bool:
        if self._streams and sent_n:
            # Every message of ours was judged by the service, in our stream.
            done = info.get("writer") == self.writer and info.get("next_n", 0) >= sent_n
        else:
            done = (
                target is None
                or target in self._refused
                or (
                    last is not None
                    and last >= target
                    and not (last == target and acted and info.get("pending") is True)
                )
            )
        if done and self._outbox is not None and durable is not None:
            self._ack(durable)
            with self._lock:
                done = len(self._outbox) == 0 or (
                    durable.completed is None
                    and target is not None
                    and durable.seq == target
                    and info.get("pending") is False
                    and self._outbox.only_completion_of(target)
                )
        return done

    # ----------------------------------------------------------------- lifecycle
    def _before_close(self) -> None:
        """Flush (up to ``timeout``) before the sessions go; raise what was not delivered."""
        failure: BaseException | None = None
        try:
            if getattr(self, "_sent", 0):
                try:
                    self.flush()
                except (FncError, TimeoutError, ConnectionError) as exc:
                    failure = exc
        finally:
            self._reconnected.set()  # the resender sees ``closed`` now
            self._release("events", "_matching_listener", "_publisher", "_planner")
        if failure is not None:
            box = getattr(self, "_outbox", None)
            entries = [] if box is None else box.pending()
            count = len(entries) if box is not None else "an unknown number of"
            raise DeliveryError(
                f"{self.name}: closed with {count} step message(s) not acknowledged as "
                f"durable by the service ({failure}); they were not delivered for sure: "
                "resend them (error.entries) after the service is back",
                undelivered=len(entries),
                entries=entries,
            ) from failure
