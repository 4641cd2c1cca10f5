"""The per-instance journal: segment files of checksummed msgpack records.

This is the low-level half of :mod:`fnc_service.storage.store` (which owns the directory, the
snapshots and recovery); the daemon should use :class:`fnc_service.storage.store.InstanceStore`.

Segment file ``journal-<gen:010d>.fncj``: the file header and records of
:mod:`fnc_service.storage.framing` (all integers little-endian)::

    header (24 bytes)  magic b"FNCJ" | version u16 (=1) | flags u16 (=0)
                       | generation u64 | previous generation i64 (-1: none)
    record ...         length u32 | crc32 u32 | payload (msgpack map, `length` bytes)

``previous generation`` links each segment to the one it follows, so a segment deleted
from the middle of a chain is detected instead of silently skipped. A payload must decode
(no pickle: plain msgpack, string keys) to a map whose optional ``"seq"`` is an int >= 0.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgpack

from fnc_service.storage.framing import (
    HEADER_SIZE,
    MAX_RECORD_BYTES,
    encode_frame,
    file_header,
    fsync_dir,
    os_reason,
    parse_file_header,
    scan_records,
    write_all,
)
from protocol.errors import StorageError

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
    "create_segment",
    "fsync_segment",
    "set_fsync_observer",
]

JOURNAL_VERSION = 1
_MAGIC = b"FNCJ"
SEGMENT_HEADER_SIZE = HEADER_SIZE


def segment_header(generation: int, previous: int) -> bytes:
    return file_header(_MAGIC, JOURNAL_VERSION, generation, previous)


def parse_segment_header(data: bytes | memoryview, generation: int) -> tuple[int | None, str]:
    """``(previous_generation, "")`` for a good header, else ``(None, reason)``."""
    got = parse_file_header(data, _MAGIC, (JOURNAL_VERSION,), generation, "a journal segment")
    if isinstance(got, str):
        return None, got
    return got[1], ""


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


def _decode(payload: memoryview) -> tuple[Any, str]:
    try:
        obj = msgpack.unpackb(payload, raw=False, strict_map_key=True)
    except Exception as exc:  # noqa: BLE001 - any decode failure is damage
        return None, f"record is not valid msgpack ({exc})"
    return obj, check_record(obj)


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
    found = scan_records(memoryview(data), SEGMENT_HEADER_SIZE, _decode)
    return SegmentScan(
        previous, found.records, found.good_end, len(data), found.problem, found.problem_offset
    )


def create_segment(path: Path, gen: int, *, previous: int) -> int:
    """Create segment ``gen`` (header written, file and directory fsynced); returns its
    descriptor, open for appending. Raises :class:`StorageError`, leaving no file."""
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_APPEND, 0o644)
    except OSError as exc:
        raise StorageError(f"{path}: cannot create journal segment: {os_reason(exc)}") from exc
    try:
        write_all(fd, segment_header(gen, previous))
        os.fsync(fd)
        fsync_dir(path.parent)
    except OSError as exc:
        os.close(fd)
        try:
            path.unlink()
        except OSError:
            pass
        raise StorageError(f"{path}: cannot create journal segment: {os_reason(exc)}") from exc
    return fd


#: Called with the seconds each segment fsync took (the daemon's metrics endpoint sets
#: it: ``fnc_journal_fsync_seconds``); None: fsyncs are not timed. One per process.
_fsync_observer: Callable[[float], None] | None = None


def set_fsync_observer(
    observer: Callable[[float], None] | None, *, only: Callable[[float], None] | None = None
) -> None:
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
