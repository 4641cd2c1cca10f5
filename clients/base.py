"""What every client shares: configuration, an owned Zenoh session, context management."""

from __future__ import annotations

import logging
import os
import threading
from collections.abc import Sequence
from typing import Any

import zenoh

from protocol import keys
from protocol.errors import DeliveryError, FieldTypeError

from .config import client_config
from .transport import open_session

__all__ = ["ClientBase", "length_of"]

log = logging.getLogger(__name__)


def length_of(values: Any, field: str) -> int:
    """The length of a list-like argument, or a FieldTypeError naming ``field``."""
    if values is None or isinstance(values, (str, bytes, dict)):
        raise FieldTypeError(field, "a list of numbers", values)
    try:
        return len(values)
    except TypeError:
        raise FieldTypeError(field, "a list of numbers", values) from None


class ClientBase:
    """Opens one Zenoh session from the shared config; ``close()`` is idempotent.

    Subclasses call :meth:`_open` for each extra session they need (the agent keeps
    its step stream and its queries apart, see ZENOH-NOTES on head-of-line blocking).
    """

    def __init__(
        self,
        *,
        connect: str | Sequence[str] | None = None,
        zenoh_config: str | os.PathLike[str] | None = None,
        prefix: str = keys.DEFAULT_PREFIX,
        config: zenoh.Config | None = None,
    ) -> None:
        self.prefix = keys.validate_prefix(prefix)
        self._connect = connect
        self._zenoh_config = zenoh_config
        self._config = config
        self._sessions: list[zenoh.Session] = []
        self._close_lock = threading.Lock()
        self._closed = False

    def _new_config(self) -> zenoh.Config:
        if self._config is None:
            # Built once: zenoh.open() does not consume the config, so sessions share it.
            self._config = client_config(connect=self._connect, zenoh_config=self._zenoh_config)
        return self._config

    def _open(self) -> zenoh.Session:
        session = open_session(self._new_config())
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
        try:
            self._before_close()
        finally:
            for session in reversed(self._sessions):
                try:
                    session.close()
                except zenoh.ZError:
                    pass  # already gone with its link; nothing left to release
            self._sessions.clear()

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
