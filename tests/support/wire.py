"""Raw-Zenoh helpers for daemon tests (no dependency on ``clients/``).

::

    body = query(session, keys.info("a"))                  # decoded reply, or raises FncError
    admin(session, "test", "create", name="a", n_features=4, n_actions=2)
    with Events(session, keys.events("a")) as ev: ...; ev.wait_for(lambda e: ...)
    pub = step_publisher(session, "a"); pub.put(codec.encode(step_to_wire(0, ...)))
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Any

import zenoh

from protocol import codec, keys
from protocol.errors import FncError, error_from_wire

__all__ = [
    "query",
    "query_replies",
    "admin",
    "Events",
    "step_publisher",
    "wait_until",
    "info",
    "wait_for_seq",
]


def query_replies(
    session: zenoh.Session, key: str, payload: bytes | None = None, *, timeout: float = 5.0
) -> list[zenoh.Reply]:
    return list(
        session.get(
            key, payload=payload, timeout=timeout, consolidation=zenoh.ConsolidationMode.NONE
        )
    )


def query(
    session: zenoh.Session,
    key: str,
    body: Any = None,
    *,
    raw: bytes | None = None,
    timeout: float = 5.0,
) -> Any:
    """One query; the decoded ok reply, or the rebuilt FncError raised; TimeoutError if none."""
    payload = raw if raw is not None else (None if body is None else codec.encode(body))
    replies = query_replies(session, key, payload, timeout=timeout)
    if not replies:
        raise TimeoutError(f"no reply on {key}")
    if len(replies) > 1:
        raise AssertionError(f"{len(replies)} replies on {key}, expected one")
    reply = replies[0]
    if reply.ok is not None:
        return codec.decode(reply.ok.payload.to_bytes())
    err_bytes = reply.err.payload.to_bytes()
    try:
        decoded = codec.decode(err_bytes)
    except FncError:
        raise TimeoutError(f"{key}: zenoh error {err_bytes!r}") from None
    raise error_from_wire(decoded)


def admin(
    session: zenoh.Session, service_id: str, op: str, *, timeout: float = 5.0, **body: Any
) -> Any:
    return query(session, keys.admin(service_id, op), body, timeout=timeout)


def info(session: zenoh.Session, name: str) -> dict:
    return query(session, keys.info(name))


def step_publisher(session: zenoh.Session, name: str) -> zenoh.Publisher:
    """Loss-free publisher: BLOCK + RELIABLE (docs/zenoh.md, Loss-free publishing)."""
    return session.declare_publisher(
        keys.step(name),
        congestion_control=zenoh.CongestionControl.BLOCK,
        reliability=zenoh.Reliability.RELIABLE,
    )


def wait_until(
    pred: Callable[[], bool],
    *,
    timeout: float = 10.0,
    what: str = "condition",
    interval: float = 0.02,
) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return
        time.sleep(interval)
    raise TimeoutError(f"{what} not reached after {timeout} s")


def wait_for_seq(session: zenoh.Session, name: str, seq: int, *, timeout: float = 10.0) -> dict:
    """Poll ``info`` until the instance observed ``seq`` (and the message count settles)."""
    box: dict = {}

    def reached() -> bool:
        box["info"] = info(session, name)
        return box["info"]["seq"] is not None and box["info"]["seq"] >= seq

    wait_until(reached, timeout=timeout, what=f"{name} seq {seq}")
    return box["info"]


class Events:
    """Collects decoded events published on a key expression."""

    def __init__(self, session: zenoh.Session, key: str) -> None:
        self._lock = threading.Lock()
        self._cond = threading.Condition(self._lock)
        self.items: list[dict] = []
        self._sub = session.declare_subscriber(key, self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        try:
            obj = codec.decode(sample.payload.to_bytes())
        except FncError:
            obj = {"undecodable": sample.payload.to_bytes()}
        if isinstance(obj, dict):
            obj["_key"] = str(sample.key_expr)
        with self._cond:
            self.items.append(obj)
            self._cond.notify_all()

    def wait_for(self, pred: Callable[[dict], bool], *, timeout: float = 5.0) -> dict:
        deadline = time.monotonic() + timeout
        with self._cond:
            while True:
                for e in self.items:
                    if pred(e):
                        return e
                left = deadline - time.monotonic()
                if left <= 0:
                    raise TimeoutError(f"no matching event; got {self.items}")
                self._cond.wait(left)

    def of_kind(self, *kinds: str) -> list[dict]:
        with self._lock:
            return [e for e in self.items if e.get("kind") in kinds]

    def close(self) -> None:
        self._sub.undeclare()

    def __enter__(self) -> Events:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
