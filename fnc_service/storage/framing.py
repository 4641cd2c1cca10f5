"""The one on-disk record format of fnc-service: journal segments and snapshot files.

Every file fnc-service writes for an instance is a file header followed by records (all
integers little-endian)::

    header (24 bytes)  magic 4 bytes | format version u16 | flags u16 (=0)
                       | generation u64 | previous generation i64 (-1: none)
    record ...         length u32 | crc32 u32 | payload (`length` bytes)

The crc32 of a record covers its 4 length bytes and its payload, so a torn or flipped
length is caught as well as a damaged payload. A record longer than
:data:`MAX_RECORD_BYTES` is treated as damage (a flipped length byte must not make
recovery allocate gigabytes). What a payload holds is up to the file kind:

- journal segment (:mod:`fnc_service.storage.journal`): magic ``b"FNCJ"``, version 1;
  ``previous generation`` is the segment this one follows; each payload is one msgpack
  map (a journal record).
- snapshot file (:mod:`fnc_service.storage.snapshots`): magic ``b"FNCS"``, version
  :data:`FILE_VERSION` (2); ``previous generation`` is -1; the first payload is the meta
  (a msgpack map), the following ones the model bytes in order, in pieces of at most
  :data:`MAX_RECORD_BYTES`; nothing may follow the last piece (the meta says how many
  bytes they hold).

The helpers the storage modules share for writing are here too (:func:`write_all`,
:func:`fsync_dir`, :func:`os_reason`).
"""

from __future__ import annotations

import errno
import os
import struct
import zlib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

__all__ = [
    "FILE_VERSION",
    "HEADER_SIZE",
    "MAX_RECORD_BYTES",
    "RecordScan",
    "encode_frame",
    "frame_head",
    "file_header",
    "parse_file_header",
    "scan_records",
    "fsync_dir",
    "write_all",
    "os_reason",
]

#: Format version of snapshot files (version 1: one header with the meta and blob lengths
#: and a crc32 over the whole file, still read by :mod:`fnc_service.storage.snapshots`).
#: Journal segments were already header-plus-records and are still version 1.
FILE_VERSION = 2

_HEADER = struct.Struct("<4sHHQq")
_FRAME = struct.Struct("<II")
HEADER_SIZE = _HEADER.size
FRAME_SIZE = _FRAME.size
MAX_RECORD_BYTES = 64 * 1024 * 1024


def file_header(magic: bytes, version: int, generation: int, previous: int = -1) -> bytes:
    return _HEADER.pack(magic, version, 0, generation, previous)


def parse_file_header(
    data: bytes | memoryview, magic: bytes, versions: tuple[int, ...], generation: int, what: str
) -> tuple[int, int] | str:
    """``(version, previous generation)`` of a good header, else the reason it is not."""
    if len(data) < HEADER_SIZE:
        return f"header truncated ({len(data)} of {HEADER_SIZE} bytes)"
    got_magic, version, flags, gen, previous = _HEADER.unpack_from(data, 0)
    if got_magic != magic:
        return f"bad magic {bytes(got_magic)!r}, not {what}"
    if version not in versions:
        readable = " or ".join(str(v) for v in versions)
        return f"format version {version}, this build reads only {readable}"
    if flags != 0:
        return f"unknown flags {flags:#x}"
    if gen != generation:
        return f"header says generation {gen}, file name says {generation}"
    if previous < -1:
        return f"bad previous generation {previous}"
    return version, previous


def frame_head(payload: bytes | memoryview) -> bytes:
    """The 8 bytes (length, crc32) that precede ``payload`` in a record."""
    length = len(payload).to_bytes(4, "little")
    return length + zlib.crc32(payload, zlib.crc32(length)).to_bytes(4, "little")


def encode_frame(payload: bytes) -> bytes:
    """One whole record around ``payload`` (for small payloads written in one call)."""
    length = len(payload).to_bytes(4, "little")  # frame_head, inlined: once per append
    return length + zlib.crc32(payload, zlib.crc32(length)).to_bytes(4, "little") + payload


@dataclass
class RecordScan:
    """What :func:`scan_records` found: the decoded records up to the first bad one."""

    records: list[Any] = field(default_factory=list)
    good_end: int = 0  # offset just past the last good record
    problem: str = ""  # why scanning stopped before the end of the data ("" = clean)
    problem_offset: int = 0


def scan_records(
    view: memoryview, pos: int, decode: Callable[[memoryview], tuple[Any, str]]
) -> RecordScan:
    """Read the records of ``view`` from ``pos`` to its end, stopping at the first damaged
    one. ``decode(payload)`` returns ``(record, "")`` or ``(None, why it is no good)``."""
    scan = RecordScan(good_end=pos)
    end = len(view)
    unpack = _FRAME.unpack_from
    crc32 = zlib.crc32
    while pos < end:
        if end - pos < FRAME_SIZE:
            problem = f"torn record header ({end - pos} of {FRAME_SIZE} bytes)"
        else:
            length, crc = unpack(view, pos)
            body = pos + FRAME_SIZE
            if length > MAX_RECORD_BYTES:
                problem = f"record length {length} over the {MAX_RECORD_BYTES}-byte limit"
            elif end - body < length:
                problem = f"torn record (length {length}, {end - body} bytes present)"
            else:
                payload = view[body : body + length]
                if crc32(payload, crc32(view[pos : pos + 4])) != crc:
                    problem = "record checksum mismatch"
                else:
                    obj, problem = decode(payload)
                    if not problem:
                        scan.records.append(obj)
                        pos = body + length
                        scan.good_end = pos
                        continue
        scan.problem, scan.problem_offset = problem, pos
        break
    return scan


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


def os_reason(exc: OSError) -> str:
    """``"No space left on device (ENOSPC)"``: the text an operator can act on."""
    if not exc.errno:
        return str(exc)
    return f"{os.strerror(exc.errno)} ({errno.errorcode.get(exc.errno, exc.errno)})"
