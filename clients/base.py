"""What every client shares: configuration, an owned Zenoh session, context management."""

from __future__ import annotations

import itertools
import logging
import sys
import threading
import weakref
from typing import Any, Unpack

import numpy as np
import zenoh

from protocol.errors import DeliveryError, FieldTypeError, InvalidError

from .config import ConnectionKwargs, ConnectionOptions
from .transport import open_session

__all__ = ["ClientBase", "length_of", "plain", "reward_list"]

log = logging.getLogger(__name__)

#: Clients not closed yet. Zenoh's callback threads are not daemon threads and Python
#: joins those before ``atexit`` handlers run, so a script that never calls ``close()``
#: would hang at exit: ``threading._register_atexit`` runs earlier, closing them first.
#: In creation order (a dict underneath), so an agent closes before the planner client
#: it made for itself: its flush still needs that one.
_OPEN: weakref.WeakValueDictionary[int, ClientBase] = weakref.WeakValueDictionary()
_counter = itertools.count()
_AT_EXIT_LOCK = threading.Lock()
_at_exit_registered = False


def _close_all_at_exit() -> None:
    """Close (flush) every client left open; report, never raise, what was not delivered."""
    for client in list(_OPEN.values()):
        if client.closed:
            continue
        try:
            client.close()
        except DeliveryError as err:
            print(f"{type(client).__name__}: {err}", file=sys.stderr, flush=True)
        except Exception as err:  # noqa: BLE001 - at exit: report, never raise
            print(
                f"{type(client).__name__}: close at exit failed: {type(err).__name__}: {err}",
                file=sys.stderr,
                flush=True,
            )


def _register_at_exit() -> None:
    global _at_exit_registered
    with _AT_EXIT_LOCK:
        if _at_exit_registered:
            return
        try:
            # private CPython hook (not in the stubs): runs before non-daemon threads are
            # joined at exit, which atexit does not
            threading._register_atexit(_close_all_at_exit)  # type: ignore[attr-defined]
        except RuntimeError:  # the interpreter is already shutting down
            return
        _at_exit_registered = True


def length_of(values: Any, field: str) -> int:
    """The length of a list-like argument, or a FieldTypeError naming ``field``."""
    if values is None or isinstance(values, (str, bytes, dict)):
        raise FieldTypeError(field, "a list of numbers", values)
    try:
        return len(values)
    except TypeError:
        raise FieldTypeError(field, "a list of numbers", values) from None


def plain(value: Any) -> Any:
    """``value`` with numpy scalars made Python numbers, in dicts and lists too (msgpack
    cannot pack ``numpy.int64``, e.g. a Gymnasium space's ``n``)."""
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, dict):
        return {k: plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [plain(v) for v in value]
    return value


def reward_list(rewards: Any, k: int | None) -> Any:
    """A single number as the rewards of an instance with one channel: ``[r]``."""
    if (
        rewards is None
        or isinstance(rewards, (bool, np.bool_))
        or not isinstance(rewards, (int, float, np.integer, np.floating))
    ):
        return rewards  # a list, or something the validators will name
    if k not in (None, 1):
        raise InvalidError(
            f"rewards: a single number is only for an instance with one reward "
            f"channel; this one has {k}: give a list of {k} (nil for none)"
        )
    return [rewards]


class ClientBase:
    """Opens one Zenoh session from the shared config; ``close()`` is idempotent.

    Subclasses call :meth:`_open` for each extra session they need (the agent keeps
    its step stream and its queries apart: docs/zenoh.md, Head-of-line blocking).
    """

    def __init__(
        self, *, connection: ConnectionOptions | None = None, **options: Unpack[ConnectionKwargs]
    ) -> None:
        #: How this client reaches the service (also passed to the clients it opens).
        self.connection = ConnectionOptions.of(connection, options)
        self.prefix = self.connection.prefix
        self.timeout = self.connection.timeout
        self._sessions: list[zenoh.Session] = []
        # Threads of the client's own, joined once the sessions are closed: one still in
        # a Zenoh call when the interpreter finalizes would abort the process (see
        # clients.transport.declare_callback).
        self._threads: list[threading.Thread] = []
        self._close_lock = threading.Lock()
        self._closed = False
        _register_at_exit()
        self._open_key = next(_counter)
        _OPEN[self._open_key] = self

    def _wait(self, timeout: float | None) -> float:
        """A call's timeout (checked), or this client's default."""
        return self.connection.wait(timeout)

    def _open(self) -> zenoh.Session:
        # zenoh.open() does not consume the config, so every session shares one.
        session = open_session(self.connection.zenoh)
        self._sessions.append(session)
        return session

    @property
    def closed(self) -> bool:
        return self._closed

    def _check_open(self) -> None:
        if self._closed:
            raise RuntimeError(f"{type(self).__name__} is closed")

    def _before_close(self) -> None:
        """Hook: flush or undeclare before the sessions go."""

    def _release(self, *attrs: str) -> None:
        """Close (event streams, clients) or undeclare (Zenoh entities) these attributes."""
        for attr in attrs:
            entity = getattr(self, attr, None)
            if entity is None:
                continue
            if hasattr(entity, "undeclare"):
                try:
                    entity.undeclare()
                except zenoh.ZError:
                    pass  # its session or link is already gone
            else:
                entity.close()

    def close(self) -> None:
        with self._close_lock:
            if self._closed:
                return
            self._closed = True
        _OPEN.pop(self._open_key, None)
        try:
            self._before_close()
        finally:
            for session in reversed(self._sessions):
                try:
                    session.close()
                except zenoh.ZError:
                    pass  # already gone with its link; nothing left to release
            self._sessions.clear()
            for thread in self._threads:
                if thread is not threading.current_thread() and thread.ident is not None:
                    thread.join(timeout=2.0)  # each sees ``closed`` within a wait

    def __enter__(self) -> Any:
        return self

    def __exit__(self, exc_type: object, *exc: object) -> None:
        if exc_type is None:
            self.close()
            return
        try:
            self.close()
        except DeliveryError as err:  # do not hide the exception already on its way
            log.error("%s", err)

    def __del__(self) -> None:
        # Callback threads are not daemon threads: an unclosed session hangs the exit. No
        # flushing here (no queries from a finalizer): just release the sessions.
        if getattr(self, "_closed", True):
            return
        self._closed = True
        for session in getattr(self, "_sessions", []):
            try:
                session.close()
            except Exception:  # noqa: BLE001 - never raise from a finalizer
                pass
