"""The snapshot file format and the names of the files in an instance directory.

Snapshot file ``snapshot-<generation:010d>.fncs``: the file header and records of
:mod:`fnc_service.storage.framing`, as a journal segment (all integers little-endian)::

    header (24 bytes)  magic b"FNCS" | format version u16 (=2, FILE_VERSION) | flags u16 (=0)
                       | generation u64 | previous generation i64 (=-1)
    record             the meta: msgpack map with string keys, the caller's keys plus
                       seq (int >= 0 or nil), time (unix seconds), generation, and
                       blob_bytes (the length of the model bytes)
    record ...         the model bytes (``Cartographer.to_bytes()``, opaque here), in
                       pieces of at most MAX_RECORD_BYTES; nothing after the last one

Version 1 files (written before the framing was shared) are still read::

    header (28 bytes)  magic b"FNCS" | version u16 (=1) | flags u16 (=0)
                       | generation u64 | meta length u32 | blob length u64
    meta | blob | crc32 u32 over every byte before it

:func:`read_snapshot` checks every one of these fields (no pickle anywhere) and raises
:class:`SnapshotDamaged` with the reason; :func:`write_snapshot_file` writes and fsyncs
one (the caller renames it into place and fsyncs the directory).
"""

from __future__ import annotations

import math
import os
import re
import struct
import zlib
from pathlib import Path
from typing import Any

import msgpack

from fnc_service.storage.framing import (
    FILE_VERSION,
    HEADER_SIZE,
    MAX_RECORD_BYTES,
    encode_frame,
    file_header,
    frame_head,
    parse_file_header,
    scan_records,
    write_all,
)

__all__ = [
    "FILE_VERSION",
    "SNAPSHOT_RE",
    "SEGMENT_RE",
    "GENERATION_RE",
    "MAX_GENERATION",
    "classify",
    "generation_of",
    "SnapshotDamaged",
    "snapshot_name",
    "segment_name",
    "read_snapshot",
    "write_snapshot_file",
]

_MAGIC = b"FNCS"
# Version 1 (read only): its own header and one crc32 over the whole file.
_V1_HEADER = struct.Struct("<4sHHQIQ")
_V1_CRC = struct.Struct("<I")
# Generations are written with at least 10 digits ({:010d}) and may grow wider: a name
# is ours only in exactly that form, so a stray "snapshot-9999999999.fncs.orig" neither
# counts as a generation nor hides the wider names that come after it.
SNAPSHOT_RE = re.compile(r"^snapshot-(\d{10,})\.fncs$")
SEGMENT_RE = re.compile(r"^journal-(\d{10,})\.fncj$")
#: Any file of a generation: live, ``.tmp`` or ``.corrupt`` (used to allocate and prune).
GENERATION_RE = re.compile(
    r"^(?:snapshot-(\d{10,})\.fncs|journal-(\d{10,})\.fncj)(?:\.tmp|(?:\.\d+)?\.corrupt)?$"
)
#: Far beyond any generation a daemon reaches (one per snapshot), and within the u64 /
#: i64 header fields: a bigger number in a name was not written by us.
MAX_GENERATION = 2**62


def classify(name: str) -> tuple[str, int] | None:
    """``(kind, generation)`` for a file name fnc-service writes, else None.

    kind is ``"snapshot"``, ``"segment"``, ``"tmp"`` (a snapshot being written) or
    ``"corrupt"`` (a damaged file set aside by recovery).
    """
    m = GENERATION_RE.match(name)
    if m is None:
        return None
    digits = m.group(1) or m.group(2)
    gen = int(digits)
    if gen > MAX_GENERATION or digits != f"{gen:010d}":
        return None  # not a name we would produce (leading zeros beyond 10, too large)
    if name.endswith(".corrupt"):
        return "corrupt", gen
    if name.endswith(".tmp"):
        return ("tmp", gen) if m.group(1) else None  # only snapshots are written via .tmp
    return ("snapshot" if m.group(1) else "segment"), gen


def generation_of(name: str) -> int | None:
    """The generation of one of our files (any kind), else None."""
    got = classify(name)
    return None if got is None else got[1]


class SnapshotDamaged(Exception):
    """A snapshot file that fails validation; recovery turns it into a warning."""


def snapshot_name(gen: int) -> str:
    return f"snapshot-{gen:010d}.fncs"


def segment_name(gen: int) -> str:
    return f"journal-{gen:010d}.fncj"


def write_snapshot_file(path: Path, gen: int, meta: dict, blob: bytes) -> int:
    """Write and fsync one snapshot file (``meta`` gets ``blob_bytes``); returns its size.
    Raises OSError, or TypeError if ``meta`` cannot be encoded."""
    try:
        meta_bytes = msgpack.packb({**meta, "blob_bytes": len(blob)}, use_bin_type=True)
    except Exception as exc:
        raise TypeError(f"meta is not msgpack-encodable: {exc}") from exc
    view = memoryview(blob)
    pieces = [view[i : i + MAX_RECORD_BYTES] for i in range(0, len(view), MAX_RECORD_BYTES)]
    # The header and the meta record in one write; each piece of the model after its
    # frame head, not copied into a bigger buffer.
    first = file_header(_MAGIC, FILE_VERSION, gen) + encode_frame(meta_bytes)
    size = len(first)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    try:
        write_all(fd, first)
        for piece in pieces:
            head = frame_head(piece)
            write_all(fd, head)
            write_all(fd, piece)
            size += len(head) + len(piece)
        os.fsync(fd)
    finally:
        os.close(fd)
    return size


def read_snapshot(path: Path, generation: int) -> tuple[bytes, dict]:
    """Load and validate one snapshot file: ``(blob, meta)`` or :class:`SnapshotDamaged`."""
    data = path.read_bytes()
    if len(data) < HEADER_SIZE:
        raise SnapshotDamaged(f"truncated: {len(data)} bytes, shorter than the header")
    if data[:4] == _MAGIC and data[4:6] == b"\x01\x00":
        blob, meta = _read_v1(data, generation)
    else:
        got = parse_file_header(data, _MAGIC, (FILE_VERSION, 1), generation, "an fnc snapshot")
        if isinstance(got, str):
            raise SnapshotDamaged(got)
        blob, meta = _read_records(data, got[1])
    _check_meta(meta, generation)
    return blob, meta


def _decode_meta(payload: memoryview) -> tuple[Any, str]:
    try:
        return msgpack.unpackb(payload, raw=False, strict_map_key=True), ""
    except Exception as exc:  # noqa: BLE001 - any decode failure is damage
        return None, f"meta is not valid msgpack ({exc})"


def _read_records(data: bytes, previous: int) -> tuple[bytes, dict]:
    """The meta record and the model pieces after it (format version 2)."""
    if previous != -1:
        raise SnapshotDamaged(f"header names previous generation {previous}, expected -1")
    first = [True]

    def decode(payload: memoryview) -> tuple[Any, str]:
        if first[0]:  # the meta; every later record is a piece of the model bytes
            first[0] = False
            return _decode_meta(payload)
        return payload, ""

    scan = scan_records(memoryview(data), HEADER_SIZE, decode)
    if not scan.records:
        problem = scan.problem or "no meta record"
        raise SnapshotDamaged(f"offset {scan.problem_offset}: {problem}")
    meta, pieces = scan.records[0], scan.records[1:]
    if not isinstance(meta, dict):
        raise SnapshotDamaged("meta is not a map with string keys")
    want = meta.pop("blob_bytes", None)
    if type(want) is not int or want < 0:
        raise SnapshotDamaged(f"meta blob_bytes {want!r} is not an int >= 0")
    got = sum(len(p) for p in pieces)
    if got > want or (got == want and scan.problem):
        raise SnapshotDamaged(
            f"trailing bytes: meta promises {want} bytes of model, the"
            f" file holds more from offset {scan.good_end}"
        )
    if scan.problem:
        torn = "truncated: " if scan.problem.startswith("torn") else ""
        raise SnapshotDamaged(f"{torn}offset {scan.problem_offset}: {scan.problem}")
    if got < want:
        raise SnapshotDamaged(f"truncated: meta promises {want} bytes of model, file has {got}")
    return (bytes(pieces[0]) if len(pieces) == 1 else b"".join(pieces)), meta


def _read_v1(data: bytes, generation: int) -> tuple[bytes, dict]:
    head = _V1_HEADER.size
    if len(data) < head + _V1_CRC.size:
        raise SnapshotDamaged(f"truncated: {len(data)} bytes, shorter than the header")
    _magic, _version, flags, gen, meta_len, blob_len = _V1_HEADER.unpack_from(data, 0)
    if flags != 0:
        raise SnapshotDamaged(f"unknown flags {flags:#x}")
    if gen != generation:
        raise SnapshotDamaged(f"header says generation {gen}, file name says {generation}")
    expected = head + meta_len + blob_len + _V1_CRC.size
    if len(data) != expected:
        what = "truncated" if len(data) < expected else "trailing bytes"
        raise SnapshotDamaged(f"{what}: header promises {expected} bytes, file has {len(data)}")
    (crc,) = _V1_CRC.unpack_from(data, expected - _V1_CRC.size)
    if zlib.crc32(memoryview(data)[: expected - _V1_CRC.size]) != crc:
        raise SnapshotDamaged("checksum mismatch")
    meta, problem = _decode_meta(memoryview(data)[head : head + meta_len])
    if problem:
        raise SnapshotDamaged(problem)
    return data[head + meta_len : head + meta_len + blob_len], meta


def _check_meta(meta: Any, generation: int) -> None:
    if not isinstance(meta, dict) or not all(isinstance(k, str) for k in meta):
        raise SnapshotDamaged("meta is not a map with string keys")
    seq = meta.get("seq")
    if seq is not None and (type(seq) is not int or seq < 0):
        raise SnapshotDamaged(f"meta seq {seq!r} is not an int >= 0 or nil")
    stamp = meta.get("time")
    if not isinstance(stamp, (int, float)) or isinstance(stamp, bool) or not math.isfinite(stamp):
        raise SnapshotDamaged(f"meta time {stamp!r} is not a finite number")
    if meta.get("generation") != generation:
        raise SnapshotDamaged(f"meta generation {meta.get('generation')!r} is not {generation}")
