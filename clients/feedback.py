"""FeedbackClient: send reward to an instance by hand (the paper's intermittent reward, 1.8).

::

    with FeedbackClient("robot1") as fb:
        fb.send(+1)                       # channel 0, with the trace current on arrival
        fb.send(-1, channel="comfort", source="alice")
        fb.send(+1, at_seq=seq)           # rates step seq (its trace), even if late
        fb.confirm()                      # wait until the service made all durable

Each message is applied on arrival as one reward update of that channel with the
instance's current trace (eq 11). Delivery is exactly-once, like steps (SPEC section 4):
every message carries this client's ``writer`` id and its number ``n`` and stays in an
outbox until the service reports it durable (``info`` with ``{writer}``). After a link
drop, or a ``gap`` refusal (the service missed one), the client asks the service how far
its stream got and resends the rest in order; resends of applied messages are counted as
duplicates, never applied twice. :meth:`confirm` waits for all of it, or raises the
first rejection the service announced for this client (an unknown channel name, say);
:meth:`close` confirms and raises :class:`~protocol.errors.DeliveryError` naming what
was never acknowledged. When the outbox is full, :meth:`send` waits (up to
``outbox_timeout``) for acknowledgements, then raises ``TimeoutError``.
"""

from __future__ import annotations

import collections
import logging
import secrets
import threading
import time
from typing import Any, Unpack

import zenoh

from protocol import codec, keys, messages, replies
from protocol.errors import DeliveryError, FncError, error_from_wire
from protocol.messages import Event

from .base import ClientBase
from .config import ConnectionKwargs, ConnectionOptions, check_timeout
from .events import EventStream
from .transport import declare_callback, query_one

__all__ = ["FeedbackClient"]

log = logging.getLogger(__name__)

#: confirm() resends what the service lacks once its stream has not moved for this long
#: (a query can overtake the puts sent just before it: those are not lost).
_RESEND_AFTER_S = 0.5
#: How long confirm() waits for refusal events that may land after the info reply that
#: counted their messages (events and queries travel on different sessions).
LATE_EVENT_S = 0.1


class FeedbackClient(ClientBase):
    """Publishes ``{channel, value, source?, writer, n}`` on ``<prefix>/<name>/reward``."""

    def __init__(
        self,
        name: str,
        *,
        source: str | None = None,
        outbox: int = 10_000,
        outbox_timeout: float = 30.0,
        writer: str | None = None,
        connection: ConnectionOptions | None = None,
        **options: Unpack[ConnectionKwargs],
    ) -> None:
        super().__init__(connection=connection, **options)
        self.name = keys.validate_name(name)
        self.outbox_timeout = check_timeout(outbox_timeout)
        if isinstance(outbox, bool) or not isinstance(outbox, int) or outbox < 1:
            raise ValueError(f"outbox: expected an integer >= 1, got {outbox!r}")
        self.capacity = outbox
        self.source = source
        #: This client's stream id (SPEC 4): random unless given.
        self.writer: str = writer or secrets.token_hex(8)
        messages.parse_info({"writer": self.writer})  # FieldTypeError if not a writer id
        self.sent = 0  # messages sent by this client
        self._n = self._n0 = 0  # the number of the next one in its stream, and the first
        self.refused = 0  # rejections the service announced for this client's messages
        self.resends = 0
        self.restreams = 0  # times the service forgot this writer and it started anew
        self._carried = 0  # messages applied in earlier streams of this client
        self._last_replay_from: int | None = None
        self._rejections: list[FncError] = []
        self._lock = threading.Lock()
        self._acked = threading.Condition(self._lock)
        self._outbox: collections.deque[tuple[int, bytes]] = collections.deque()
        self._epoch = 0
        self._need_resend = False
        self._wake = threading.Event()
        self._resender: threading.Thread | None = None
        try:
            self._session = self._open()
            # Also tells us at once whether the instance exists (NotFoundError).
            first = (
                query_one(
                    self._session,
                    keys.info(self.name, self.prefix),
                    {"writer": self.writer},
                    timeout=self.timeout,
                )
                if writer is not None
                else self.info()
            )
            self._streams = "next_n" in first
            self._baseline = replies.feedback_count_from_info(first)
            if self._streams and writer is not None:
                # A fixed writer id used before (a restarted tool): continue its numbering.
                self._n = self._n0 = replies.feedback_stream_from_info(first, self.writer)[0]
            self.events = EventStream(self._session, self.name, prefix=self.prefix)
            self.events.add_callback(self._on_event)
            self._publisher = self._session.declare_publisher(
                keys.reward(self.name, self.prefix),
                congestion_control=zenoh.CongestionControl.BLOCK,
                reliability=zenoh.Reliability.RELIABLE,
            )
            self._matching = threading.Event()
            self._listener = declare_callback(
                lambda: self._publisher.declare_matching_listener(self._on_matching)
            )
            # zenoh 1.10's stub types matching_status as bool; it is a MatchingStatus
            # (docs/zenoh.md, "Type stubs")
            if self._publisher.matching_status.matching:  # type: ignore[attr-defined]
                self._matching.set()
            # A put before the service's subscription reaches this session is dropped.
            if not self._matching.wait(self.timeout):
                raise TimeoutError(
                    f"no subscriber for {keys.reward(self.name, self.prefix)} "
                    f"within {self.timeout:g} s: is the service up?"
                )
            if self._streams:
                self._resender = threading.Thread(
                    target=self._resend_loop, name=f"fnc-feedback-{self.name}", daemon=True
                )
                self._resender.start()
                self._threads.append(self._resender)
        except BaseException:
            self.close()
            raise

    # ----------------------------------------------------------------- state
    @property
    def connected(self) -> bool:
        """True while the service's reward subscription is reachable."""
        return self._matching.is_set()

    @property
    def unacknowledged(self) -> int:
        """Messages sent that the service has not yet reported durable."""
        return len(self._outbox)

    def info(self, writer: str | None = None) -> dict:
        """The instance's ``info``, with the ``feedback_stream`` of ``writer`` (this
        client's writer id unless given)."""
        streams = getattr(self, "_streams", False)
        request = {"writer": writer or self.writer} if streams else None
        return query_one(
            self._session, keys.info(self.name, self.prefix), request, timeout=self.timeout
        )

    # ----------------------------------------------------------------- sending
    def send(
        self,
        value: float,
        channel: int | str = 0,
        source: str | None = None,
        *,
        at_seq: int | None = None,
    ) -> dict:
        """Publish one feedback value; returns the message sent. Bad input raises here.

        ``at_seq``: the step this rates (e.g. the seq ``AgentClient.step`` returned): the
        service applies it with the trace right after that step, waiting for the step if
        it has not arrived yet. Without it, the trace current when it arrives is used.
        """
        self._check_open()
        src = self.source if source is None else source
        msg: dict[str, Any] = {"channel": _plain_channel(channel), "value": _plain(value)}
        if src is not None:
            msg["source"] = src
        if at_seq is not None:
            msg["at_seq"] = _plain(at_seq)
        checked = messages.parse_reward(msg)  # the same checks the service makes
        with self._lock:
            n = self._n
            wire_msg = messages.reward_to_wire(
                checked.channel,
                checked.value,
                checked.source,
                writer=self.writer if self._streams else None,
                n=n,
                at_seq=checked.at_seq,
            )
            payload = codec.encode(wire_msg)
            if self._streams:
                self._wait_for_room()
                self._outbox.append((n, payload))
            self._n = n + 1
            self.sent += 1
            if not self._need_resend:
                self._publisher.put(payload)
        return wire_msg

    def _wait_for_room(self) -> None:
        deadline = time.monotonic() + self.outbox_timeout
        while len(self._outbox) >= self.capacity:
            left = deadline - time.monotonic()
            if left <= 0:
                raise TimeoutError(
                    f"outbox full: {len(self._outbox)} feedback messages to {self.name!r} "
                    f"not durable at the service after {self.outbox_timeout:g} s"
                )
            self._wake.set()  # the resender asks the service how far it got
            self._acked.wait(min(left, 0.2))

    def _ack(self, durable: int) -> None:
        """Forget every message numbered below ``durable`` (lock held)."""
        box = self._outbox
        while box and box[0][0] < durable:
            box.popleft()
        self._acked.notify_all()

    # ----------------------------------------------------------------- resending
    def _replay_needed(self) -> None:
        with self._lock:
            self._epoch += 1
            self._need_resend = True
        self._wake.set()

    def _on_matching(self, status: zenoh.MatchingStatus) -> None:
        if status.matching:
            self._matching.set()
            self._wake.set()
        else:
            self._matching.clear()
            self._replay_needed()  # puts made now are lost by Zenoh

    def _on_event(self, event: Event) -> None:
        extra = event.extra or {}
        if extra.get("topic") != "reward" or event.kind == "durable":
            return
        if self._streams and extra.get("writer") != self.writer:
            return  # another client's message
        if event.kind == "gap":
            expected = extra.get("expected_n")
            if isinstance(expected, int) and expected == self._last_replay_from:
                return  # refused while a replay from that very point was under way
            self._replay_needed()
        elif event.kind in ("rejected", "conflict"):
            code = extra.get("code", "invalid")
            with self._lock:
                # Too many waiting is not final: the message is kept and resent once the
                # sender's waiting rewards are through (confirm() sees to it).
                if code != "too_large":
                    self.refused += 1
                self._rejections.append(error_from_wire({"error": code, "message": event.reason}))
        elif event.kind == "storage":
            self._replay_needed()  # not journalled: resent once the disk works again

    def _resend_loop(self) -> None:
        last = 0.0
        while not self._closed:
            self._wake.wait(0.5)
            self._wake.clear()
            if self._closed or not self._matching.is_set():
                continue
            if not self._need_resend and not (self._outbox and len(self._outbox) >= self.capacity):
                continue
            time.sleep(max(0.0, last + 0.2 - time.monotonic()))  # at most 5 replays a second
            last = time.monotonic()
            try:
                self.resend()
            except (FncError, TimeoutError, ConnectionError, zenoh.ZError) as exc:
                log.debug("feedback resend to %s not possible yet: %s", self.name, exc)
                time.sleep(0.1)
            except Exception:  # noqa: BLE001 - keep the thread alive; retried
                log.exception("feedback resend to %s failed", self.name)

    def resend(self) -> int:
        """Ask the service how far this client's stream got; resend the rest, in order."""
        with self._lock:
            epoch = self._epoch
        info = self.info()
        if info.get("storage_error"):
            raise FncError(f"{self.name}: {info['storage_error']} (resend postponed)")
        nxt, durable, waiting = replies.feedback_stream_from_info(info, self.writer)
        with self._lock:
            self._ack(durable)
            if self._outbox and nxt + waiting < self._outbox[0][0]:
                self._restream()
                nxt = waiting = 0
            # Rewards still waiting at the service count as received: resend after them.
            entries = [p for n, p in self._outbox if n >= nxt + waiting]
            self._last_replay_from = nxt + waiting
            for payload in entries:
                self._publisher.put(payload)
            if self._epoch == epoch:
                self._need_resend = False
            self.resends += len(entries)
        if entries:
            log.info("resent %d feedback messages to %s", len(entries), self.name)
        return len(entries)

    def _restream(self) -> None:
        """The service no longer knows this writer (it remembers the 4,096 most recently
        active ones, SPEC 4) and expects message 0, but the oldest message kept has a
        higher number: go on as a new writer, renumbering what was not acknowledged from
        0. A message that had been applied but not yet acknowledged as durable is then
        applied once more: the one case in which feedback is at-least-once (lock held)."""
        old = self.writer
        # Acknowledged messages of the old stream still count as applied in confirm().
        self._carried += self._outbox[0][0] - self._n0
        self.writer = secrets.token_hex(8)
        renumbered: collections.deque[tuple[int, bytes]] = collections.deque()
        for i, (_, payload) in enumerate(self._outbox):
            msg = codec.decode_map(payload)
            msg["writer"], msg["n"] = self.writer, i
            renumbered.append((i, codec.encode(msg)))
        self._outbox = renumbered
        self._n, self._n0 = len(renumbered), 0
        self.restreams += 1
        log.warning(
            "%s: the service forgot feedback writer %s; resending %d message(s) as writer %s",
            self.name,
            old,
            len(renumbered),
            self.writer,
        )

    # ----------------------------------------------------------------- confirmation
    def rejections(self) -> list[FncError]:
        """Errors the service announced for this client's feedback so far (and clears them)."""
        with self._lock:
            out, self._rejections = self._rejections, []
        return out

    def _late_rejection(self) -> BaseException | None:
        """A refusal announced just after the ``info`` reply that counted its message: the
        events come on a session of their own, so the reply may overtake the event; they
        get ``LATE_EVENT_S`` to land before ``confirm`` says all went through."""
        deadline = time.monotonic() + LATE_EVENT_S
        while True:
            with self._lock:
                if self._rejections:
                    errors, self._rejections = self._rejections, []
                    return errors[0]
            if time.monotonic() >= deadline:
                return None
            time.sleep(0.005)

    def confirm(self, *, timeout: float | None = None) -> int:
        """Wait until the service made every message sent durable (or refused it); returns
        how many it applied. Raises the first rejection announced, or ``TimeoutError``."""
        wait = self._wait(timeout)
        deadline = time.monotonic() + wait
        problem: BaseException | None = None
        behind: tuple[int, float] | None = None  # (next seen, since when) while short
        while True:
            with self._lock:  # refusals and their errors are updated together
                errors, self._rejections = self._rejections, []
                refused, sent, last = self.refused, self.sent, self._n
                writer = self.writer
            if errors:
                raise errors[0]
            try:
                info = self.info(writer)
                problem = None
            except (TimeoutError, ConnectionError) as exc:
                info, problem = None, exc  # an outage: keep trying until the deadline
            if info is not None and self._streams and self.writer != writer:
                info = None  # the client went on as a new writer meanwhile: ask again
            if info is not None:
                if self._streams:
                    nxt, durable, waiting = replies.feedback_stream_from_info(info, writer)
                    with self._lock:
                        self._ack(durable)
                    if durable >= last:
                        late = self._late_rejection()
                        if late is not None:
                            raise late
                        return self._carried + nxt - self._n0 - refused
                    if nxt + waiting < last:
                        # Missing at the service: in flight still (a query may overtake
                        # the puts sent just before it), or lost. Resend only when it
                        # stays behind without moving for a while, so a busy service
                        # does not get every recent message twice.
                        now = time.monotonic()
                        if behind is None or behind[0] != nxt:
                            behind = (nxt, now)
                        elif now - behind[1] >= _RESEND_AFTER_S:
                            behind = None
                            self._replay_needed()  # the service misses some: resend them
                    else:
                        behind = None
                else:  # a service without streams: count what it applied
                    applied = replies.feedback_count_from_info(info) - self._baseline
                    if applied >= sent - refused:
                        return sent - refused
            if time.monotonic() > deadline:
                raise TimeoutError(
                    f"{self.unacknowledged} of {sent} feedback messages to {self.name!r} not "
                    f"acknowledged as durable within {wait:g} s"
                    + ("" if problem is None else f" (last query: {problem})")
                )
            time.sleep(0.01)

    def _before_close(self) -> None:
        failure: BaseException | None = None
        try:
            if getattr(self, "_publisher", None) is not None and self.sent:
                try:
                    self.confirm()
                except (FncError, TimeoutError, ConnectionError) as exc:
                    failure = exc
        finally:
            self._wake.set()
            self._release("events", "_listener", "_publisher")
        if failure is not None and self._outbox:
            entries = list(self._outbox)
            raise DeliveryError(
                f"{self.name}: closed with {len(entries)} feedback message(s) not acknowledged "
                f"as durable by the service ({failure})",
                undelivered=len(entries),
                entries=entries,
            ) from failure
        if failure is not None and not isinstance(failure, (TimeoutError, ConnectionError)):
            raise failure  # a rejection the caller has not seen yet


def _plain(value: Any) -> Any:
    """numpy scalars (a reward or a seq computed with numpy) as plain Python numbers."""
    item = getattr(value, "item", None)
    return item() if callable(item) and getattr(value, "shape", None) == () else value


def _plain_channel(channel: Any) -> Any:
    return channel if isinstance(channel, str) else _plain(channel)
