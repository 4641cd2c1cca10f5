"""A versioned, self-describing, checksummed container of named numpy arrays (no pickle).

Layout (all integers little-endian)::

    magic            8 bytes, names the content (e.g. b"FNCMODEL")
    version          u16
    header length    u32
    header           msgpack map: the caller's fields plus
                     "arrays": [[name, dtype, shape, nbytes], ...] in file order
    arrays           raw little-endian bytes of each array, in header order
    crc              u32 CRC-32 of everything before it

:func:`unpack` checks the magic, the version, the checksum, every array description
and that the arrays fill the file exactly, and raises :class:`SnapshotError` otherwise.
Used by :meth:`fnc_service.model.cartographer.Cartographer.to_bytes`.
"""

from __future__ import annotations

import math
import struct
import zlib
from typing import Any

import msgpack
import numpy as np

from protocol import validate
from protocol.errors import SnapshotError

__all__ = ["pack", "unpack"]

_HEADER = struct.Struct("<8sHI")  # magic, version, header length
_CRC = struct.Struct("<I")


def pack(magic: bytes, version: int, header: dict, arrays: dict[str, np.ndarray]) -> bytes:
    """The container bytes for ``header`` (msgpack-able fields) and ``arrays``."""
    le = {
        name: np.ascontiguousarray(a, dtype=a.dtype.newbyteorder("<")) for name, a in arrays.items()
    }
    full = dict(header)
    full["arrays"] = [[name, a.dtype.str, list(a.shape), int(a.nbytes)] for name, a in le.items()]
    hbytes = msgpack.packb(full, use_bin_type=True)
    parts: list[Any] = [_HEADER.pack(magic, version, len(hbytes)), hbytes]
    # Views, not tobytes() copies, and the CRC computed part by part: the one copy left
    # (join) and crc32 release the GIL on large buffers, where each extra copy of a large
    # model held it for a few hundred ms (other instances' queries waited).
    parts += [
        memoryview(a).cast("B") if a.size else b""  # type: ignore[arg-type]  # numpy arrays are buffers; its stubs do not say so
        for a in le.values()
    ]
    crc = 0
    for part in parts:
        crc = zlib.crc32(part, crc)
    parts.append(_CRC.pack(crc))
    return b"".join(parts)


def unpack(blob: Any, magic: bytes, max_version: int) -> tuple[int, dict, dict[str, np.ndarray]]:
    """``(version, header, arrays)`` of a container; the arrays are read-only views."""
    if not isinstance(blob, (bytes, bytearray, memoryview)):
        raise SnapshotError(f"expected bytes, got {type(blob).__name__}")
    blob = bytes(blob)
    if len(blob) < _HEADER.size + _CRC.size:
        raise SnapshotError(f"truncated: {len(blob)} bytes")
    got_magic, version, hlen = _HEADER.unpack_from(blob, 0)
    if got_magic != magic:
        raise SnapshotError(f"not a {magic.decode(errors='replace')} snapshot (bad magic)")
    if version > max_version:
        raise SnapshotError(
            f"format version {version} is newer than this software supports "
            f"({max_version}); upgrade fnc-service"
        )
    if version < 1:
        raise SnapshotError(f"unknown format version {version}")
    end = len(blob) - _CRC.size
    (crc,) = _CRC.unpack_from(blob, end)
    if zlib.crc32(blob[:end]) != crc:
        raise SnapshotError("checksum mismatch: the snapshot is corrupt or truncated")
    offset = _HEADER.size + hlen
    try:
        header = msgpack.unpackb(blob[_HEADER.size : offset], raw=False)
        specs = list(header["arrays"])
    except (ValueError, TypeError, KeyError, msgpack.exceptions.UnpackException) as exc:
        raise SnapshotError(f"unreadable header ({exc})") from exc
    if not isinstance(header, dict):
        raise SnapshotError("header is not a map")
    arrays: dict[str, np.ndarray] = {}
    for spec in specs:
        try:
            name, dtype, shape, nbytes = spec
            dt = np.dtype(dtype)
            count = math.prod(validate.whole_number(d, "shape") for d in shape)
        except (TypeError, ValueError) as exc:
            raise SnapshotError(f"invalid array description {spec!r}") from exc
        if dt.kind not in "iuf" or count * dt.itemsize != nbytes or offset + nbytes > end:
            raise SnapshotError(f"array {name!r}: inconsistent size or type")
        arrays[name] = np.frombuffer(blob, dtype=dt, count=count, offset=offset).reshape(shape)
        offset += nbytes
    if offset != end:
        raise SnapshotError(f"{end - offset} unexplained bytes after the arrays")
    return version, header, arrays
