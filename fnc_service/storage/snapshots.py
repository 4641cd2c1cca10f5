"""The snapshot file format and the names of the files in an instance directory.

Snapshot file ``snapshot-<generation:010d>.fncs`` (all integers little-endian)::

    header (28 bytes)  magic b"FNCS" | format version u16 (=1) | flags u16 (=0)
                       | generation u64 | meta length u32 | blob length u64
    meta               msgpack map with string keys: the caller's keys plus
                       seq (int >= 0 or nil), time (unix seconds), generation
    blob               the model bytes (``Cartographer.to_bytes()``), opaque here
    crc32 u32          over every byte before it

:func:`read_snapshot` checks every one of these fields (no pickle anywhere) and raises
:class:`SnapshotDamaged` with the reason; :func:`write_snapshot_file` writes and fsyncs
one (the caller renames it into place and fsyncs the directory).
"""

from __future__ import annotations

import errno
import math
import os
import re
import struct
import zlib
from pathlib import Path

import msgpack

from fnc_service.storage.journal import write_all

__all__ = [
    "SNAPSHOT_VERSION",
    "SNAPSHOT_RE",
    "SEGMENT_RE",
    "GENERATION_RE",
    "MAX_GENERATION",
    "classify",
    "generation_of",
    "SnapshotDamaged",
    "snapshot_name",
    "segment_name",
    "os_reason",
    "read_snapshot",
    "write_snapshot_file",
]

SNAPSHOT_VERSION = 1
_MAGIC = b"FNCS"
_HEADER = struct.Struct("<4sHHQIQ")
_CRC = struct.Struct("<I")
# Generations are written with at least 10 digits ({:010d}) and may grow wider: a name
# is ours only in exactly that form, so a stray "snapshot-9999999999.fncs.orig" neither
# counts as a generation nor hides the wider names that come after it.
SNAPSHOT_RE = re.compile(r"^snapshot-(\d{10,})\.fncs$")
SEGMENT_RE = re.compile(r"^journal-(\d{10,})\.fncj$")
#: Any file of a generation: live, ``.tmp`` or ``.corrupt`` (used to allocate and prune).
GENERATION_RE = re.compile(
    r"^(?:snapshot-(\d{10,})\.fncs|journal-(\d{10,})\.fncj)(?:\.tmp|(?:\.\d+)?\.corrupt)?$")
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


def os_reason(exc: OSError) -> str:
    """``"No space left on device (ENOSPC)"``: the text an operator can act on."""
    if not exc.errno:
        return str(exc)
    return f"{os.strerror(exc.errno)} ({errno.errorcode.get(exc.errno, exc.errno)})"


def write_snapshot_file(path: Path, gen: int, meta_bytes: bytes, blob: bytes) -> int:
    """Write and fsync one snapshot file; returns its size. Raises OSError."""
    header = _HEADER.pack(_MAGIC, SNAPSHOT_VERSION, 0, gen, len(meta_bytes), len(blob))
    crc = zlib.crc32(blob, zlib.crc32(meta_bytes, zlib.crc32(header)))
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    try:
        write_all(fd, header)
        write_all(fd, meta_bytes)
        write_all(fd, blob)
        write_all(fd, _CRC.pack(crc))
        os.fsync(fd)
    finally:
        os.close(fd)
    return len(header) + len(meta_bytes) + len(blob) + _CRC.size


def read_snapshot(path: Path, generation: int) -> tuple[bytes, dict]:
    """Load and validate one snapshot file: ``(blob, meta)`` or :class:`SnapshotDamaged`."""
    data = path.read_bytes()
    head = _HEADER.size
    if len(data) < head + _CRC.size:
        raise SnapshotDamaged(f"truncated: {len(data)} bytes, shorter than the header")
    magic, version, flags, gen, meta_len, blob_len = _HEADER.unpack_from(data, 0)
    if magic != _MAGIC:
        raise SnapshotDamaged(f"bad magic {magic!r}, not an fnc snapshot")
    if version != SNAPSHOT_VERSION:
        raise SnapshotDamaged(
            f"format version {version}, this build reads only {SNAPSHOT_VERSION}"
        )
    if flags != 0:
        raise SnapshotDamaged(f"unknown flags {flags:#x}")
    if gen != generation:
        raise SnapshotDamaged(f"header says generation {gen}, file name says {generation}")
    expected = head + meta_len + blob_len + _CRC.size
    if len(data) != expected:
        what = "truncated" if len(data) < expected else "trailing bytes"
        raise SnapshotDamaged(f"{what}: header promises {expected} bytes, file has {len(data)}")
    (crc,) = _CRC.unpack_from(data, expected - _CRC.size)
    if zlib.crc32(memoryview(data)[: expected - _CRC.size]) != crc:
        raise SnapshotDamaged("checksum mismatch")
    try:
        meta = msgpack.unpackb(data[head : head + meta_len], raw=False, strict_map_key=True)
    except Exception as exc:  # noqa: BLE001 - any decode failure is damage
        raise SnapshotDamaged(f"meta is not valid msgpack ({exc})") from exc
    if not isinstance(meta, dict) or not all(isinstance(k, str) for k in meta):
        raise SnapshotDamaged("meta is not a map with string keys")
    seq = meta.get("seq")
    if seq is not None and (type(seq) is not int or seq < 0):
        raise SnapshotDamaged(f"meta seq {seq!r} is not an int >= 0 or nil")
    stamp = meta.get("time")
    if not isinstance(stamp, (int, float)) or isinstance(stamp, bool) or not math.isfinite(stamp):
        raise SnapshotDamaged(f"meta time {stamp!r} is not a finite number")
    if meta.get("generation") != generation:
        raise SnapshotDamaged(
            f"meta generation {meta.get('generation')!r} is not {generation}"
        )
    return data[head + meta_len : head + meta_len + blob_len], meta
