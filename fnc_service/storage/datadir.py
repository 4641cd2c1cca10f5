"""The daemon's data directory: checked usable, then held with an exclusive lock for life.

::

    lock = DataDirLock.acquire(Path("/var/lib/fnc"), holder={"service": "lab"})
    ...                                   # snapshots and journals under it
    lock.release()                        # or just exit: the kernel drops the lock

Two daemons on one directory would each restore every instance and overwrite each
other's snapshots and journals, so the second one is refused at once: the lock is an
``flock(LOCK_EX | LOCK_NB)`` on the directory itself (so removing the label file below
does not free it) and on ``<data_dir>/.fnc-service.lock``, whose content (one JSON line:
pid, service id, host, endpoints, start time) names the holder in the refusal. The
kernel releases it however the holder ends (SIGKILL included), so a stale file never
blocks a start. A directory that cannot be used at all (a file, not creatable, read-only)
raises :class:`DataDirError`; the CLI turns both into distinct exit codes.
"""

from __future__ import annotations

import fcntl
import json
import logging
import os
import socket
import time
from pathlib import Path

from fnc_service.storage.framing import os_reason
from protocol.errors import StorageError

__all__ = ["LOCK_NAME", "DataDirError", "DataDirLocked", "DataDirLock"]

log = logging.getLogger("fnc_service.storage.datadir")

LOCK_NAME = ".fnc-service.lock"


class DataDirError(StorageError):
    """The data directory cannot be used at all (permanent until an operator acts)."""


class DataDirLocked(DataDirError):
    """Another running daemon holds the data directory."""


class DataDirLock:
    """An acquired lock on a data directory (see the module docstring)."""

    def __init__(self, path: Path, fd: int, dir_fd: int | None = None) -> None:
        self.path = path
        self._fd: int | None = fd
        self._dir_fd: int | None = dir_fd

    @classmethod
    def acquire(cls, path: Path | str, *, holder: dict | None = None) -> DataDirLock:
        """Create ``path`` if needed, check it is a writable directory and lock it."""
        path = Path(path)
        if path.exists() and not path.is_dir():
            raise DataDirError(f"data directory {path}: exists and is not a directory")
        try:
            path.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise DataDirError(
                f"data directory {path}: cannot create it: {os_reason(exc)}"
            ) from exc
        # The directory itself is what is locked: a lock on the file alone would be lost
        # by a careless `rm` of the file while the daemon runs (then a second daemon
        # could lock a new file). The file only names the holder.
        try:
            dir_fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY | os.O_CLOEXEC)
        except OSError as exc:
            raise DataDirError(f"data directory {path}: cannot open: {os_reason(exc)}") from exc
        try:
            fcntl.flock(dir_fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            os.close(dir_fd)
            if isinstance(exc, BlockingIOError):
                who = _holder_text(_read_holder_at(path / LOCK_NAME))
                raise DataDirLocked(
                    f"data directory {path}: in use by another fnc-service ({who}); stop it "
                    "or give this one another --data-dir"
                ) from None
            raise DataDirError(f"data directory {path}: cannot lock: {os_reason(exc)}") from exc
        try:
            return cls._acquire_file(path, dir_fd, holder)
        except BaseException:
            os.close(dir_fd)
            raise

    @classmethod
    def _acquire_file(cls, path: Path, dir_fd: int, holder: dict | None) -> DataDirLock:
        lock_path = path / LOCK_NAME
        try:
            fd = os.open(lock_path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
        except OSError as exc:
            raise DataDirError(
                f"data directory {path}: not writable ({lock_path.name}: {os_reason(exc)})"
            ) from exc
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            who = _holder_text(_read_holder(fd))
            os.close(fd)
            raise DataDirLocked(
                f"data directory {path}: in use by another fnc-service ({who}); stop it "
                "or give this one another --data-dir"
            ) from None
        except OSError as exc:
            os.close(fd)
            raise DataDirError(
                f"data directory {path}: cannot lock {lock_path.name}: {os_reason(exc)}"
            ) from exc
        if not os.access(path, os.W_OK | os.X_OK):
            os.close(fd)
            raise DataDirError(f"data directory {path}: not writable by this user")
        info = {
            "pid": os.getpid(),
            "host": socket.gethostname(),
            "since": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            **(holder or {}),
        }
        try:
            os.ftruncate(fd, 0)
            os.pwrite(fd, (json.dumps(info, default=str) + "\n").encode(), 0)
        except OSError as exc:  # a full disk: the lock holds, only its label is missing
            log.warning(
                "data directory %s: holder not recorded in %s: %s", path, LOCK_NAME, os_reason(exc)
            )
        return cls(path, fd, dir_fd)

    def release(self) -> None:
        for fd in (self._fd, self._dir_fd):
            if fd is not None:
                os.close(fd)  # closing the only descriptor drops its flock
        self._fd = self._dir_fd = None


def _read_holder_at(lock_path: Path) -> dict:
    try:
        fd = os.open(lock_path, os.O_RDONLY | os.O_CLOEXEC)
    except OSError:
        return {"note": "its lock file was removed"}
    try:
        return _read_holder(fd)
    finally:
        os.close(fd)


def _read_holder(fd: int) -> dict:
    try:
        data = os.pread(fd, 4096, 0)
        obj = json.loads(data.decode() or "{}")
        return obj if isinstance(obj, dict) else {}
    except (OSError, ValueError):
        return {}


def _holder_text(holder: dict) -> str:
    if not holder or set(holder) == {"note"}:
        return "holder unknown" + (f": {holder['note']}" if holder else "")
    parts = [f"pid {holder.get('pid')}"]
    if holder.get("service") is not None:
        parts.append(f"service {holder['service']!r}")
    if holder.get("host"):
        parts.append(f"host {holder['host']}")
    if holder.get("endpoints"):
        parts.append(f"endpoints {','.join(map(str, holder['endpoints']))}")
    if holder.get("since"):
        parts.append(f"since {holder['since']}")
    return ", ".join(parts)
