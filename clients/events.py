"""EventStream: what the service says about an instance (rejected steps, durability, ...).

::

    stream = EventStream(session, "robot1", callback=print)   # callback per event, or
    ev = stream.get(timeout=1.0)                              # poll, or
    for ev in stream: ...                                     # iterate until closed

Events are diagnostics, not data: the buffer is bounded (``maxlen``) and drops the
oldest when full, counting what it dropped in :attr:`EventStream.dropped`.
"""

from __future__ import annotations

import collections
import logging
import threading
from collections.abc import Callable, Iterator

import zenoh

from protocol import codec, keys
from protocol.errors import FncError
from protocol.messages import Event, parse_event

from .transport import declare_callback

__all__ = ["EventStream"]

log = logging.getLogger(__name__)


class EventStream:
    """A subscription to ``<prefix>/<name>/events``; close it (or its owner) when done."""

    def __init__(
        self,
        session: zenoh.Session,
        name: str,
        *,
        prefix: str = keys.DEFAULT_PREFIX,
        callback: Callable[[Event], None] | None = None,
        maxlen: int = 1000,
    ) -> None:
        self.key = keys.events(name, prefix)
        self._callbacks: list[Callable[[Event], None]] = [callback] if callback else []
        self._buffer: collections.deque[Event] = collections.deque(maxlen=maxlen)
        self._cond = threading.Condition()
        self._closed = False
        self.dropped = 0
        self.malformed = 0
        self._sub = declare_callback(lambda: session.declare_subscriber(self.key, self._on_sample))

    def add_callback(self, callback: Callable[[Event], None]) -> None:
        """Call ``callback(event)`` for every later event (on Zenoh's callback thread)."""
        with self._cond:
            self._callbacks.append(callback)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        try:
            event = parse_event(codec.decode_map(sample.payload.to_bytes()))
        except FncError as exc:
            self.malformed += 1
            log.debug("ignoring malformed event on %s: %s", self.key, exc)
            return
        with self._cond:
            if len(self._buffer) == self._buffer.maxlen:
                self.dropped += 1
            self._buffer.append(event)
            callbacks = list(self._callbacks)
            self._cond.notify_all()
        for cb in callbacks:
            try:
                cb(event)
            except Exception:  # noqa: BLE001 - a user callback must not kill Zenoh's thread
                log.exception("event callback %r failed", cb)

    def get(self, timeout: float | None = None) -> Event | None:
        """The oldest buffered event, waiting up to ``timeout`` s; None if none came."""
        with self._cond:
            if not self._cond.wait_for(lambda: self._buffer or self._closed, timeout):
                return None
            return self._buffer.popleft() if self._buffer else None

    def drain(self) -> list[Event]:
        """Every buffered event, oldest first, without waiting."""
        with self._cond:
            out = list(self._buffer)
            self._buffer.clear()
            return out

    def __iter__(self) -> Iterator[Event]:
        while True:
            event = self.get()
            if event is None:
                return
            yield event

    def close(self) -> None:
        with self._cond:
            if self._closed:
                return
            self._closed = True
            self._cond.notify_all()
        try:
            self._sub.undeclare()
        except zenoh.ZError:
            pass  # the session is already closed
