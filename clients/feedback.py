"""FeedbackClient: send reward to an instance by hand (the paper's intermittent reward, 1.8).

::

    with FeedbackClient("robot1") as fb:
        fb.send(+1)                       # channel 0
        fb.send(-1, channel="comfort", source="alice")
        fb.confirm()                      # wait until the service applied both

Each message is applied on arrival as one reward update of that channel with the
instance's current trace (eq 11). Messages go through a BLOCK/RELIABLE publisher, and
:meth:`confirm` (also tried, best effort, by :meth:`close`) waits until the service's ``feedback``
counter shows them, or raises the error of a rejection the service announced as an
event (an unknown channel name, say). Events do not say who sent the message they
refuse: with several feedback clients on one instance, a client may see another's.
"""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Sequence
from typing import Any

import zenoh

from protocol import codec, keys, messages
from protocol.errors import FncError, error_from_wire
from protocol.messages import Event

from . import wire
from .base import ClientBase
from .events import EventStream
from .transport import DEFAULT_TIMEOUT, query_one

__all__ = ["FeedbackClient"]


class FeedbackClient(ClientBase):
    """Publishes ``{channel, value, source?}`` on ``<prefix>/<name>/reward``."""

    def __init__(
        self,
        name: str,
        *,
        connect: str | Sequence[str] | None = None,
        zenoh_config: str | os.PathLike[str] | None = None,
        prefix: str = keys.DEFAULT_PREFIX,
        config: zenoh.Config | None = None,
        timeout: float = DEFAULT_TIMEOUT,
        source: str | None = None,
    ) -> None:
        super().__init__(connect=connect, zenoh_config=zenoh_config, prefix=prefix, config=config)
        self.name = keys.validate_name(name)
        self.timeout = float(timeout)
        self.source = source
        self.sent = 0
        self.refused = 0  # rejections the service announced, reported or not
        self._rejections: list[FncError] = []
        self._lock = threading.Lock()
        try:
            self._session = self._open()
            # Also tells us at once whether the instance exists (NotFoundError).
            self._baseline = wire.feedback_count_from_info(self.info())
            self.events = EventStream(self._session, self.name, prefix=self.prefix)
            self.events.add_callback(self._on_event)
            self._publisher = self._session.declare_publisher(
                keys.reward(self.name, self.prefix),
                congestion_control=zenoh.CongestionControl.BLOCK,
                reliability=zenoh.Reliability.RELIABLE,
            )
            deadline = time.monotonic() + self.timeout
            # A put before the service's subscription reaches this session is dropped.
            while not self._publisher.matching_status.matching:
                if time.monotonic() > deadline:
                    raise TimeoutError(f"no subscriber for {keys.reward(self.name, self.prefix)}")
                time.sleep(0.005)
        except BaseException:
            self.close()
            raise

    def _on_event(self, event: Event) -> None:
        if (event.extra or {}).get("topic") == "reward" and event.kind != "durable":
            code = (event.extra or {}).get("code", "invalid")
            with self._lock:
                self.refused += 1
                self._rejections.append(error_from_wire({"error": code, "message": event.reason}))

    def info(self) -> dict:
        return query_one(self._session, keys.info(self.name, self.prefix), timeout=self.timeout)

    def send(self, value: float, channel: int | str = 0, source: str | None = None) -> dict:
        """Publish one feedback value; returns the message sent. Bad input raises here."""
        self._check_open()
        src = self.source if source is None else source
        msg: dict[str, Any] = {"channel": channel, "value": value}
        if src is not None:
            msg["source"] = src
        checked = messages.parse_reward(msg)  # the same checks the service makes
        wire_msg = messages.reward_to_wire(checked.channel, checked.value, checked.source)
        self._publisher.put(codec.encode(wire_msg))
        with self._lock:
            self.sent += 1
        return wire_msg

    def rejections(self) -> list[FncError]:
        """Errors the service announced for this client's feedback so far (and clears them)."""
        with self._lock:
            out, self._rejections = self._rejections, []
        return out

    def confirm(self, *, timeout: float | None = None) -> int:
        """Wait until the service counted every message sent; returns how many it applied.

        Raises the first rejection the service announced, or ``TimeoutError``.
        """
        wait = self.timeout if timeout is None else float(timeout)
        deadline = time.monotonic() + wait
        while True:
            applied = wire.feedback_count_from_info(self.info()) - self._baseline
            with self._lock:  # refusals and their errors are updated together
                refused = self.refused
                errors, self._rejections = self._rejections, []
            if errors:
                raise errors[0]
            if applied + refused >= self.sent:
                return applied
            if time.monotonic() > deadline:
                raise TimeoutError(
                    f"the service applied {applied} of {self.sent} feedback messages "
                    f"within {wait:g} s"
                )
            time.sleep(0.01)

    def _before_close(self) -> None:
        if getattr(self, "_publisher", None) is not None and self.sent:
            # Closing a session drops what is still queued: wait for the service first.
            try:
                self.confirm()
            except (FncError, TimeoutError, ConnectionError):
                pass  # best effort; call confirm() yourself to see the outcome
        self._release("events", "_publisher")
