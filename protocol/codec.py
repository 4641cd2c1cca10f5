"""msgpack encode/decode for protocol v1 payloads, as plain functions."""

from __future__ import annotations

from typing import Any

import msgpack

from .errors import FieldTypeError, InvalidError, TooLargeError

__all__ = ["DEFAULT_MAX_PAYLOAD", "encode", "decode", "decode_map"]

#: Default cap on an incoming payload (bytes); the service makes it configurable.
DEFAULT_MAX_PAYLOAD = 16 * 1024 * 1024


def encode(obj: Any) -> bytes:
    """Pack a payload: maps with string keys, lists, numbers, nil, strings, bools."""
    packed: bytes = msgpack.packb(obj, use_bin_type=True)  # msgpack is untyped (pyproject)
    return packed


def decode(data: bytes, *, max_bytes: int = DEFAULT_MAX_PAYLOAD) -> Any:
    """Unpack one msgpack object, turning every failure into :class:`InvalidError`."""
    if len(data) > max_bytes:
        raise TooLargeError("payload bytes", max_bytes, len(data))
    try:
        return msgpack.unpackb(data, raw=False, strict_map_key=True, use_list=True)
    except msgpack.exceptions.StackError as exc:
        raise InvalidError("payload: msgpack nested too deeply") from exc
    except (ValueError, TypeError, msgpack.exceptions.UnpackException) as exc:
        raise InvalidError(f"payload: not valid msgpack ({exc})") from exc


def decode_map(
    data: bytes, *, max_bytes: int = DEFAULT_MAX_PAYLOAD, empty_ok: bool = False
) -> dict[str, Any]:
    """Decode a payload that must be a map with string keys (``b""`` gives ``{}`` if allowed)."""
    if empty_ok and len(data) == 0:
        return {}
    obj = decode(data, max_bytes=max_bytes)
    if obj is None and empty_ok:
        return {}
    if not isinstance(obj, dict):
        raise FieldTypeError("payload", "a msgpack map with string keys", obj)
    for key in obj:
        if not isinstance(key, str):
            raise FieldTypeError("payload key", "a string", key)
    return obj
