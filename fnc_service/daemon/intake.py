"""The step intake: how step messages get from Zenoh to the service.

Two forms. :class:`StepDrain`, for the subscriber on every name (a service alone, the
default): a FIFO handler that one thread of its own drains, taking whatever waits in it
at once (up to ``max_group()``): a message that comes alone is judged as soon as it
arrives, a stream in groups, and only one Python thread ever touches step messages, so
none waits for another's GIL (about 5x less daemon CPU a single-step message in a
flood than the callback form below: README, Performance, "Single step messages that
stream").

:class:`StepIntake`, for the subscribers of a routed service (one per hosted instance,
section 2 of the SPEC): their callbacks feed one queue and one intake thread. A drain
thread per subscriber would not do there: a thread blocked in a handler's ``recv()``
wakes every 100 ms (zenoh-python checks for signals), which with hundreds of
instances is idle CPU. The rest of this docstring is about that form.

A message that comes alone (more than :data:`BURST_S` after the previous one arrived
or was judged, nothing waiting, nobody judging) is judged at once on the callback's own
thread: a lock-step agent's step pays no thread hop. A message that was already waiting
behind the previous one (a client streaming faster than messages are judged one by one:
Zenoh hands the next one over within microseconds of the callback's return) is queued
instead, and so is every one after it while the burst lasts; a thread of the intake's
own takes every queued message at once (up to ``max_group()``): the service
then offers consecutive single messages for one instance to the fast lane as one batch
(:mod:`fnc_service.daemon.fastlane`), which judges them together with the same result
as each alone (SPEC 3.4).

When the intake thread took a single message and nothing followed it within
:data:`BURST_S` (two messages close together, as a lock-step agent's act right after its
observation was judged, but no stream behind them), the next
:data:`DIRECT_AFTER_ALONE` messages are judged on their callbacks' threads whatever their
spacing: queueing gains nothing there and costs a thread hop.

Order is kept: one thread at a time judges messages (``busy``), in arrival order; a
message that arrives while another is judged waits in the queue behind it. The queue is
bounded (:data:`QUEUE_LIMIT`): a callback waits for room, so Zenoh holds a BLOCK
sender's next messages back instead of the service dropping anything, as when the
callbacks themselves were slow. ::

    intake = StepIntake(service._on_steps, max_group=lambda: 256)
    subscriber callback: intake.put(sample)
    intake.close()           # at stop: what is queued is handed over first
"""

from __future__ import annotations

import collections
import logging
import threading
import time
from collections.abc import Callable
from typing import Any

__all__ = [
    "StepDrain",
    "StepIntake",
    "BURST_S",
    "DIRECT_AFTER_ALONE",
    "DRAIN_BYTES",
    "DRAIN_SLOTS",
    "drain_slots",
    "QUEUE_LIMIT",
    "QUEUE_BYTES",
]

log = logging.getLogger("fnc_service.daemon.intake")

#: A message that arrives within this long of the previous one's arrival or judgment
#: is part of a burst: it is queued for the intake thread rather than judged on its
#: callback's thread. (Zenoh hands a waiting message over within microseconds, more on
#: a loaded machine; a lock-step agent's messages that come this close are caught by
#: DIRECT_AFTER_ALONE: one hop in 65.)
BURST_S = 200e-6
#: After the intake thread took a lone message, this many are judged directly.
DIRECT_AFTER_ALONE = 64
#: Messages queued at most, and their payload bytes at most (one larger message still
#: goes in alone); a callback waits for room beyond that (backpressure).
QUEUE_LIMIT = 1024
QUEUE_BYTES = 4 << 20
#: The drain's FIFO handler holds at most this many messages; when it is full, Zenoh
#: holds the sender's next ones back (BLOCK publishers wait; nothing is dropped), as it
#: does for a callback's queue (which has 256 slots too).
DRAIN_SLOTS = 256
#: ... and at most this many of the largest messages the service takes (its
#: ``max_payload_bytes``): 256 waiting messages at the 4 MiB cap would be 1 GiB; 64 slots
#: kept the throughput of small messages (16 cost 2-3x more CPU a step).
DRAIN_BYTES = 256 << 20


def drain_slots(max_payload_bytes: int) -> int:
    """The drain's FIFO size for a service taking payloads of up to ``max_payload_bytes``."""
    return max(8, min(DRAIN_SLOTS, DRAIN_BYTES // max(1, max_payload_bytes)))


class StepDrain:
    """A subscriber on ``key`` with a FIFO handler, drained by a thread of its own:
    ``handle(samples)`` gets every message that waits, in arrival order (at least one,
    at most ``max_group()``; no more is added once :data:`QUEUE_BYTES` of payload are
    in: the handler copies them), and is never called by two threads at once. ::

        drain = StepDrain(session, "fnc/*/step", service._on_steps, max_group=lambda: 256)
        drain.undeclare()   # the thread takes what is left, then ends
        drain.join()
    """

    def __init__(
        self,
        session: Any,
        key: str,
        handle: Callable[[list[Any]], None],
        *,
        max_group: Callable[[], int],
        slots: int = DRAIN_SLOTS,
    ) -> None:
        import zenoh  # (late: the queue form above is tested without Zenoh)

        self._error = zenoh.ZError
        self._sub = session.declare_subscriber(key, zenoh.handlers.FifoChannel(slots))
        # The handler, not the subscriber: a thread blocked in the subscriber's recv()
        # would keep undeclare() from borrowing it.
        self._handler = self._sub.handler
        self._handle = handle
        self._max_group = max_group
        # A daemon thread (a service that fails to stop must not hang the process);
        # stop() undeclares and joins it, so it is never in recv() when Python exits.
        self._thread = threading.Thread(target=self._run, name="fnc-step-drain", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        recv, try_recv, error = self._handler.recv, self._handler.try_recv, self._error
        while True:
            try:
                group = [recv()]
            except error:
                return  # undeclared (or the session closed) and nothing left
            limit = max(1, self._max_group())
            size = len(group[0].payload)
            closed = False
            while len(group) < limit and size < QUEUE_BYTES:
                try:
                    sample = try_recv()
                except error:
                    closed = True
                    break
                if sample is None:
                    break
                group.append(sample)
                size += len(sample.payload)
            try:
                self._handle(group)
            except Exception:  # a bug must not end the intake
                log.exception("step intake failed")
            if closed:
                return

    def undeclare(self) -> None:
        """No more messages; what waits is still handed over, then the thread ends."""
        self._sub.undeclare()

    def join(self, timeout: float = 10.0) -> None:
        self._thread.join(timeout)


class StepIntake:
    """See the module docstring. ``handle(samples)`` judges messages in order; it is
    never called by two threads at once."""

    def __init__(
        self,
        handle: Callable[[list[Any]], None],
        *,
        max_group: Callable[[], int],
        size_of: Callable[[Any], int] = lambda sample: len(sample.payload),
        hold: Callable[[Any], Any] = lambda sample: sample,
    ) -> None:
        self._handle = handle
        self._max_group = max_group
        self._size_of = size_of
        self._hold = hold  # what is kept of a message that waits in the queue
        self._bytes = 0  # payload bytes queued
        lock = threading.Lock()
        self._work = threading.Condition(lock)  # the intake thread waits here
        self._room = threading.Condition(lock)  # callbacks wait here for room
        self._queue: collections.deque[tuple[Any, int]] = collections.deque()
        self._busy = False  # a thread judges messages now
        self._last = 0.0  # when the previous message arrived or was judged (monotonic)
        self._closed = False
        self._direct = 0  # messages still to judge directly (DIRECT_AFTER_ALONE)
        self._lone_at: float | None = None  # when a lone queued message was judged
        self._thread = threading.Thread(target=self._run, name="fnc-intake", daemon=True)
        self._thread.start()

    def put(self, sample: Any) -> None:
        """A message from a subscriber callback: judged now, or queued in order."""
        now = time.monotonic()
        size = self._size_of(sample)
        with self._work:
            alone = now - self._last >= BURST_S
            self._last = now
            if self._closed:
                return
            if self._lone_at is not None:
                if now - self._lone_at >= BURST_S:  # that lone message was no stream
                    self._direct = DIRECT_AFTER_ALONE
                self._lone_at = None
            if not self._busy and not self._queue and (alone or self._direct):
                self._busy = True
                if self._direct:
                    self._direct -= 1
            else:
                while (
                    self._queue
                    and (len(self._queue) >= QUEUE_LIMIT or self._bytes + size > QUEUE_BYTES)
                    and not self._closed
                ):
                    self._room.wait()
                self._queue.append((self._hold(sample), size))
                self._bytes += size
                if not self._busy:
                    self._work.notify()
                return
        try:
            self._handle([sample])
        finally:
            self._done()

    def _done(self, lone: bool = False) -> None:
        with self._work:
            self._busy = False
            self._last = time.monotonic()
            if lone and not self._queue:
                self._lone_at = self._last  # the next put tells whether a stream follows
            if self._queue:
                self._work.notify()

    def _run(self) -> None:
        while True:
            with self._work:
                while self._busy or not self._queue:
                    if self._closed and not self._queue:
                        return  # closed, nothing left
                    self._work.wait()
                limit = max(1, self._max_group())
                queue = self._queue
                taken = [queue.popleft() for _ in range(min(limit, len(queue)))]
                self._bytes -= sum(size for _, size in taken)
                group = [sample for sample, _ in taken]
                lone = len(group) == 1 and not queue
                self._busy = True
                self._room.notify_all()
            try:
                self._handle(group)
            except Exception:  # a bug must not end the intake
                log.exception("step intake failed")
            finally:
                self._done(lone)

    def pending(self) -> int:
        """Messages queued now (for tests and metrics)."""
        with self._work:
            return len(self._queue)

    def close(self, timeout: float = 10.0) -> None:
        """Hand over what is queued, then stop the thread (new messages are dropped: the
        service stops taking them first)."""
        with self._work:
            self._closed = True
            self._work.notify_all()
            self._room.notify_all()
        self._thread.join(timeout)
