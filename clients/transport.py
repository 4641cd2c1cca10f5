"""The clients' boundary with Zenoh: opening sessions and running queries.

Every ``zenoh.ZError`` raised while opening a session becomes a ``ConnectionError``
here, and every query reply becomes either a decoded map or the matching
:class:`~protocol.errors.FncError` (rebuilt with :func:`protocol.errors.error_from_wire`),
so the client classes never handle raw Zenoh failures themselves.
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Callable
from typing import Any, TypeVar

import zenoh

from protocol import codec
from protocol.errors import (
    FncError,
    NotFoundError,
    RemoteError,
    UnreachableError,
    error_from_wire,
)

__all__ = [
    "DEFAULT_TIMEOUT",
    "open_session",
    "declare_callback",
    "query_one",
    "query_all",
    "decode_reply",
    "no_reply",
]

T = TypeVar("T")

#: Seconds a query waits for its reply unless told otherwise.
DEFAULT_TIMEOUT = 5.0


def declare_callback(declare: Callable[[], T]) -> T:
    """``declare()``, a Zenoh declaration given a Python callback (a subscriber, a
    matching listener), made so that the thread Zenoh runs the callback on is not a
    daemon thread.

    zenoh-python starts a ``threading.Thread`` per callback, which inherits the
    declaring thread's daemon flag. A daemon one is not joined at exit, and when it wakes
    as the interpreter finalizes (its channel closing with the session) the process
    aborts: "FATAL: exception not rethrown", exit -6 (docs/zenoh.md, "Callback threads").
    A client opened from a daemon thread (an HTTP server's request thread, a pool's
    worker) declares on a short-lived ordinary thread instead."""
    if not threading.current_thread().daemon:
        return declare()
    done: list[T] = []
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


def open_session(conf: zenoh.Config) -> zenoh.Session:
    """Open a Zenoh session, turning a refused or unreachable endpoint into ``ConnectionError``."""
    try:
        return zenoh.open(conf)
    except zenoh.ZError as exc:
        try:
            where = ", ".join(json.loads(conf.get_json("connect/endpoints"))) or "(no endpoints)"
        except (zenoh.ZError, ValueError):
            where = "(unknown endpoints)"
        raise ConnectionError(
            f"cannot open a Zenoh session to {where}: {exc}; is the fnc service running "
            "there (`fnc-service serve`) and are the endpoint and credentials right?"
        ) from exc


def _payload(obj: Any) -> bytes | None:
    return None if obj is None else codec.encode(obj)


def decode_reply(
    reply: zenoh.Reply, *, max_bytes: int = codec.DEFAULT_MAX_PAYLOAD
) -> dict | FncError | TimeoutError:
    """A reply's decoded map, or the error it carries (never raised here)."""
    if reply.ok is not None:
        try:
            return codec.decode_map(reply.ok.payload.to_bytes(), max_bytes=max_bytes, empty_ok=True)
        except FncError as exc:
            return RemoteError(f"malformed reply from the service: {exc.message}")
    if reply.err is None:  # neither a sample nor an error: not a reply Zenoh documents
        return RemoteError("malformed reply from the service: no result and no error")
    raw = reply.err.payload.to_bytes()
    if raw == b"Timeout":
        # Zenoh's own timeout marker, not the service's: treat it like no reply at all.
        return TimeoutError("Zenoh reported a timeout")
    try:
        return error_from_wire(codec.decode(raw))
    except FncError:
        return RemoteError(f"malformed error reply: {raw[:80]!r}")


def query_one(
    session: zenoh.Session,
    key: str,
    request: Any = None,
    *,
    timeout: float = DEFAULT_TIMEOUT,
    max_bytes: int = codec.DEFAULT_MAX_PAYLOAD,
) -> dict:
    """Send one query, return the first successful reply's map (``max_bytes``: the
    largest reply accepted, ``protocol.codec.DEFAULT_MAX_PAYLOAD`` by default).

    Several services may answer one instance key (each serves ``<prefix>/*/...``; those
    that do not host the instance say ``not_found``), so replies are not consolidated:
    the first success wins; with none, the most telling error is raised (``not_found``
    only if every service said so); with no reply at all, ``UnreachableError`` (a
    ``ConnectionError``) when nothing took the query, else ``TimeoutError``.
    """
    started = time.monotonic()
    replies = session.get(
        key,
        payload=_payload(request),
        timeout=timeout,
        consolidation=zenoh.ConsolidationMode.NONE,
    )
    errors: list[FncError] = []
    timed_out = False
    for reply in replies:
        result = decode_reply(reply, max_bytes=max_bytes)
        if isinstance(result, dict):
            return result
        if isinstance(result, FncError):
            errors.append(result)
        else:
            timed_out = True
    if errors:
        errors.sort(key=lambda e: isinstance(e, NotFoundError))
        raise errors[0]
    raise no_reply(key, timeout, time.monotonic() - started, timed_out)


def no_reply(key: str, timeout: float, elapsed: float, timed_out: bool = False) -> Exception:
    """The error for a query that got no answer: unreachable (nothing took the query, so
    Zenoh ended it at once) or slow (it was taken but not answered in time), with the
    time it really took (a session whose link dies ends its queries early)."""
    if not timed_out and elapsed < min(0.5 * timeout, timeout - 0.05):
        return UnreachableError(
            f"no fnc service answered on {key} (the query ended after {elapsed * 1000:.0f} ms "
            f"with no reply: nothing reachable serves this key): is the service up, is this "
            "client connected to it, and does it host this instance? (`fnc list`)"
        )
    return TimeoutError(
        f"no reply on {key} after {elapsed:.1f} s (timeout {timeout:g} s): the service is "
        "slow or the link stalled"
    )


def query_all(
    session: zenoh.Session, key: str, request: Any = None, *, timeout: float = DEFAULT_TIMEOUT
) -> list[tuple[str, dict | FncError]]:
    """Every reply to a query on a wildcard key (consolidation off), as ``(replier, result)``."""
    replies = session.get(
        key,
        payload=_payload(request),
        timeout=timeout,
        consolidation=zenoh.ConsolidationMode.NONE,
        target=zenoh.QueryTarget.ALL,
    )
    out: list[tuple[str, dict | FncError]] = []
    for reply in replies:
        result = decode_reply(reply)
        if isinstance(result, TimeoutError):
            continue
        out.append((str(reply.replier_id) if reply.replier_id is not None else "?", result))
    return out
