"""The per-instance journal: segment files of length-prefixed, checksummed msgpack records.

This is the low-level half of :mod:`fnc_service.storage.store` (which owns the directory, the
snapshots and recovery); the daemon should use :class:`fnc_service.storage.store.InstanceStore`.

Segment file ``journal-<gen:010d>.fncj`` (all integers little-endian)::

    header (24 bytes)  magic b"FNCJ" | version u16 (=1) | reserved u16 (=0)
                       | generation u64 | previous generation i64 (-1: none)
    record ...         length u32 | crc32 u32 | payload (msgpack map, `length` bytes)

The crc32 of a record covers its 4 length bytes and its payload, so a torn or flipped
length is caught as well as a damaged payload. ``previous generation`` links each
segment to the one it follows, so a segment deleted from the middle of a chain is
detected instead of silently skipped. A payload must decode (no pickle: plain msgpack,
string keys) to a map whose optional ``"seq"`` is an int >= 0.
"""

from __future__ import annotations

import errno
import heapq
import itertools
import os
import struct
import threading
import time
import weakref
import zlib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgpack

__all__ = [
    "JOURNAL_VERSION",
    "MAX_RECORD_BYTES",
    "SEGMENT_HEADER_SIZE",
    "SegmentScan",
    "encode_frame",
    "segment_header",
    "parse_segment_header",
    "scan_segment",
    "check_record",
    "fsync_dir",
    "fsync_segment",
    "set_fsync_observer",
    "write_all",
    "Flusher",
    "FLUSHER",
]

JOURNAL_VERSION = 1
_MAGIC = b"FNCJ"
_HEADER = struct.Struct("<4sHHQq")
_FRAME = struct.Struct("<II")
SEGMENT_HEADER_SIZE = _HEADER.size
#: A frame claiming more than this is treated as corruption (a flipped length byte
#: must not make recovery allocate gigabytes). Protocol payloads are capped far below.
MAX_RECORD_BYTES = 64 * 1024 * 1024


def segment_header(generation: int, previous: int) -> bytes:
    return _HEADER.pack(_MAGIC, JOURNAL_VERSION, 0, generation, previous)


def parse_segment_header(data: bytes | memoryview, generation: int) -> tuple[int | None, str]:
    """``(previous_generation, "")`` for a good header, else ``(None, reason)``."""
    if len(data) < SEGMENT_HEADER_SIZE:
        return None, f"header truncated ({len(data)} of {SEGMENT_HEADER_SIZE} bytes)"
    magic, version, _reserved, gen, previous = _HEADER.unpack_from(data, 0)
    if magic != _MAGIC:
        return None, f"bad magic {bytes(magic)!r}, not a journal segment"
    if version != JOURNAL_VERSION:
        return None, f"format version {version}, this build reads only {JOURNAL_VERSION}"
    if gen != generation:
        return None, f"header says generation {gen}, file name says {generation}"
    if previous < -1:
        return None, f"bad previous generation {previous}"
    return previous, ""


def encode_frame(payload: bytes) -> bytes:
    """One record frame around an already msgpack-encoded payload."""
    length = len(payload).to_bytes(4, "little")
    crc = zlib.crc32(payload, zlib.crc32(length))
    return length + crc.to_bytes(4, "little") + payload


def check_record(obj: Any) -> str:
    """Empty string if ``obj`` is a valid journal record, else why not."""
    if not isinstance(obj, dict):
        return f"record is a {type(obj).__name__}, not a map"
    for key in obj:
        if not isinstance(key, str):
            return f"record key {key!r} is not a string"
    seq = obj.get("seq")
    if seq is not None and (type(seq) is not int or seq < 0):
        return f"record seq {seq!r} is not an int >= 0"
    return ""


@dataclass
class SegmentScan:
    """What :func:`scan_segment` found in one segment file."""

    previous: int | None  # previous generation from the header, None if the header is bad
    records: list[dict] = field(default_factory=list)
    good_end: int = 0  # offset just past the last good record (0: header unusable)
    size: int = 0  # file size as read
    problem: str = ""  # why scanning stopped before the end of the file ("" = clean)
    problem_offset: int = 0


def scan_segment(path: Path, generation: int) -> SegmentScan:
    """Read every good record of a segment, stopping at the first damaged one."""
    data = path.read_bytes()
    previous, reason = parse_segment_header(data, generation)
    if previous is None:
        return SegmentScan(None, size=len(data), problem=reason, problem_offset=0)
    scan = SegmentScan(previous, good_end=SEGMENT_HEADER_SIZE, size=len(data))
    view = memoryview(data)
    pos = SEGMENT_HEADER_SIZE
    end = len(data)
    unpack = _FRAME.unpack_from
    while pos < end:
        problem = ""
        if end - pos < _FRAME.size:
            problem = f"torn record header ({end - pos} of {_FRAME.size} bytes)"
        else:
            length, crc = unpack(view, pos)
            body = pos + _FRAME.size
            if length > MAX_RECORD_BYTES:
                problem = f"record length {length} over the {MAX_RECORD_BYTES}-byte limit"
            elif end - body < length:
                problem = f"torn record (length {length}, {end - body} bytes present)"
            else:
                payload = view[body : body + length]
                if zlib.crc32(payload, zlib.crc32(view[pos : pos + 4])) != crc:
                    problem = "record checksum mismatch"
                else:
                    try:
                        obj = msgpack.unpackb(payload, raw=False, strict_map_key=True)
                    except Exception as exc:  # noqa: BLE001 - any decode failure is damage
                        obj, problem = None, f"record is not valid msgpack ({exc})"
                    if not problem:
                        problem = check_record(obj)
                    if not problem:
                        scan.records.append(obj)
                        pos = body + length
                        scan.good_end = pos
                        continue
        scan.problem, scan.problem_offset = problem, pos
        break
    return scan


#: Called with the seconds each segment fsync took (the daemon's metrics endpoint sets
#: it: ``fnc_journal_fsync_seconds``); None: fsyncs are not timed. One per process.
_fsync_observer: Callable[[float], None] | None = None


def set_fsync_observer(observer: Callable[[float], None] | None, *,
                       only: Callable[[float], None] | None = None) -> None:
    """Time every journal segment fsync with ``observer`` (None: stop). With ``only``,
    the observer is replaced only if ``only`` is the one set (a stopping service clears
    its own observer, never another's)."""
    global _fsync_observer
    if only is None or _fsync_observer == only:
        _fsync_observer = observer


def fsync_segment(fd: int) -> None:
    """``os.fsync`` of a journal segment, timed when an observer is set."""
    observer = _fsync_observer
    if observer is None:
        os.fsync(fd)
        return
    start = time.perf_counter()
    try:
        os.fsync(fd)
    finally:
        observer(time.perf_counter() - start)


def fsync_dir(directory: Path) -> None:
    """Make a rename/create/unlink in ``directory`` durable."""
    fd = os.open(directory, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_all(fd: int, data: bytes | memoryview) -> None:
    """``os.write`` until everything is written (short writes happen near ENOSPC)."""
    view = memoryview(data)
    while view:
        n = os.write(fd, view)
        if n <= 0:  # pragma: no cover - the kernel reports ENOSPC with an error instead
            raise OSError(errno.ENOSPC, "short write")
        view = view[n:]


class Flusher:
    """One background thread that fsyncs journals whose interval has elapsed.

    Shared by every store of the process, so 200 instances cost one thread. A store
    schedules itself once per dirty interval (the first append after a sync), which
    keeps the per-append cost to a flag check.
    """

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._heap: list[tuple[float, int, weakref.ref]] = []
        self._counter = itertools.count()
        self._thread: threading.Thread | None = None

    def schedule(self, owner: object, deadline: float) -> None:
        with self._cond:
            heapq.heappush(self._heap, (deadline, next(self._counter), weakref.ref(owner)))
            if self._thread is None or not self._thread.is_alive():
                self._thread = threading.Thread(
                    target=self._run, name="fnc-journal-flusher", daemon=True
                )
                self._thread.start()
            elif self._heap[0][2]() is owner:
                self._cond.notify()

    def _run(self) -> None:
        while True:
            with self._cond:
                while not self._heap:
                    self._cond.wait()
                deadline, _, ref = self._heap[0]
                delay = deadline - time.monotonic()
                if delay > 0:
                    self._cond.wait(delay)
                    continue
                heapq.heappop(self._heap)
            owner = ref()
            if owner is not None:
                callback: Callable[[], None] = owner._background_flush  # type: ignore[attr-defined]
                try:
                    callback()
                except Exception:  # noqa: BLE001 - the store records its own failures
                    pass
            del owner


FLUSHER = Flusher()
