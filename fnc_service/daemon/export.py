"""The instance export format: one self-contained file that recreates an instance.

Made by the admin op ``export`` and by ``fnc replay DIR -o FILE``, read by ``import``
(SPEC section 8.1). All integers little-endian::

    magic b"FNCX" | format version u16 (=1) | flags u16 (=0) | meta length u32
    | blob length u64 | meta (msgpack map) | blob | crc32 u32

``crc32`` covers every byte before it. ``blob`` is the model's own snapshot bytes
(``Cartographer.to_bytes()``, :mod:`fnc_service.model.codec`); ``meta`` is::

    {format: "fnc-export", name: <the source instance>, model_sha256: <hex of blob>,
     instance: <Instance.meta(): the map every snapshot file carries>}

so nothing here is a second encoding of the model or of the instance: an export is the
two parts of a snapshot file, without the journal position (generation) and with a
checksum of the model a reader can compare with ``checksum`` / ``fnc replay``.
``import`` takes from ``instance`` the spec (dimensions, reward names, params or preset,
``max_model_bytes``), ``last_seq``/``pending``, the counters and the feedback window's
traces (so rewards with ``at_seq`` of steps before the export still apply); it starts
with no writer stream and no feedback streams (a new instance's positions)::

    data = encode(blob, meta, name="robot1")
    blob, meta = decode(data)            # InvalidError naming what is wrong
"""

from __future__ import annotations

import hashlib
import struct
import zlib
from typing import Any

import msgpack

from protocol.errors import InvalidError

__all__ = ["EXPORT_VERSION", "MAGIC", "encode", "decode", "model_sha256"]

#: Version of the export format; a reader refuses any other.
EXPORT_VERSION = 1
MAGIC = b"FNCX"
_HEADER = struct.Struct("<4sHHIQ")
_CRC = struct.Struct("<I")


def model_sha256(blob: bytes) -> str:
    """The checksum of a model reported by ``checksum``, ``export`` and ``fnc replay``:
    the hex SHA-256 of its ``to_bytes()``."""
    return hashlib.sha256(blob).hexdigest()


def encode(blob: bytes, instance_meta: dict, *, name: str) -> bytes:
    """The export file of a model blob and its instance meta (``Instance.meta()``)."""
    meta = {
        "format": "fnc-export",
        "name": name,
        "model_sha256": model_sha256(blob),
        "instance": instance_meta,
    }
    meta_bytes = msgpack.packb(meta, use_bin_type=True)
    header = _HEADER.pack(MAGIC, EXPORT_VERSION, 0, len(meta_bytes), len(blob))
    crc = zlib.crc32(blob, zlib.crc32(meta_bytes, zlib.crc32(header)))
    return b"".join((header, meta_bytes, blob, _CRC.pack(crc)))


def _bad(what: str) -> InvalidError:
    return InvalidError(f"data: {what}")


def decode(data: Any) -> tuple[bytes, dict]:
    """``(blob, meta)`` of an export file; :class:`InvalidError` (``data: ...``) naming the
    first thing wrong: not an export, another format version, truncated, checksum, meta."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise _bad(f"expected msgpack bin (an export file), got {type(data).__name__}")
    data = bytes(data)
    if len(data) < _HEADER.size + _CRC.size:
        raise _bad(f"{len(data)} bytes, shorter than an export header; not an fnc export")
    magic, version, flags, meta_len, blob_len = _HEADER.unpack_from(data, 0)
    if magic != MAGIC:
        raise _bad(f"bad magic {magic!r} (expected {MAGIC!r}): not an fnc export file")
    if version != EXPORT_VERSION:
        raise _bad(
            f"export format version {version}; this service reads only version "
            f"{EXPORT_VERSION} (export it again with a service of this version)"
        )
    if flags != 0:
        raise _bad(f"unknown flags {flags:#x} in an export of version {version}")
    expected = _HEADER.size + meta_len + blob_len + _CRC.size
    if len(data) != expected:
        what = "truncated" if len(data) < expected else "trailing bytes"
        raise _bad(f"{what}: the header promises {expected} bytes, got {len(data)}")
    (crc,) = _CRC.unpack_from(data, expected - _CRC.size)
    if zlib.crc32(memoryview(data)[: expected - _CRC.size]) != crc:
        raise _bad("checksum mismatch (crc32): the export is damaged")
    start = _HEADER.size
    try:
        meta = msgpack.unpackb(data[start : start + meta_len], raw=False, strict_map_key=True)
    except Exception as exc:  # noqa: BLE001 - any decode failure is damage
        raise _bad(f"meta is not valid msgpack ({exc})") from exc
    if not isinstance(meta, dict) or meta.get("format") != "fnc-export":
        raise _bad("meta is not an fnc-export map")
    blob = data[start + meta_len : start + meta_len + blob_len]
    if meta.get("model_sha256") != model_sha256(blob):
        raise _bad("model_sha256 does not match the model bytes")
    if not isinstance(meta.get("instance"), dict):
        raise _bad("meta.instance: expected a map")
    return blob, meta
