"""msgpack encode/decode for protocol v1 payloads, as plain functions."""

from __future__ import annotations

from typing import Any

import msgpack

from .errors import FieldTypeError, InvalidError, TooLargeError

__all__ = [
    "DEFAULT_MAX_PAYLOAD",
    "encode",
    "decode",
    "decode_map",
    "map_items_raw",
    "entries_raw",
    "map_is_unique",
    "batch_payload",
]

#: Default cap on an incoming payload (bytes); the service makes it configurable.
DEFAULT_MAX_PAYLOAD = 16 * 1024 * 1024


def encode(obj: Any) -> bytes:
    """Pack a payload: maps with string keys, lists, numbers, nil, strings, bools."""
    packed: bytes = msgpack.packb(obj, use_bin_type=True)  # msgpack is untyped (pyproject)
    return packed


def decode(data: bytes, *, max_bytes: int = DEFAULT_MAX_PAYLOAD) -> Any:
    """Unpack one msgpack object, turning every failure into :class:`InvalidError`."""
    return _unpack(data, max_bytes, None)


def _unpack(data: bytes, max_bytes: int, pairs_hook: Any) -> Any:
    if len(data) > max_bytes:
        raise TooLargeError("payload bytes", max_bytes, len(data))
    try:
        if pairs_hook is None:
            return msgpack.unpackb(data, raw=False, strict_map_key=True, use_list=True)
        return msgpack.unpackb(
            data, raw=False, strict_map_key=True, use_list=True, object_pairs_hook=pairs_hook
        )
    except InvalidError:  # the hook's own refusal
        raise
    except msgpack.exceptions.StackError as exc:
        raise InvalidError("payload: msgpack nested too deeply") from exc
    except (ValueError, TypeError, msgpack.exceptions.UnpackException) as exc:
        # (msgpack says nothing for some bytes, e.g. 0xc1, "never used": name the kind)
        raise InvalidError(
            f"payload: not valid msgpack ({str(exc) or type(exc).__name__})"
        ) from exc


def _map_length(data: bytes) -> int | None:
    """The entry count in the header of the msgpack map ``data`` starts with."""
    head = data[0]
    if 0x80 <= head <= 0x8F:
        return head & 0x0F
    if head == 0xDE:
        return int.from_bytes(data[1:3], "big")
    if head == 0xDF:
        return int.from_bytes(data[1:5], "big")
    return None


def _no_repeats(pairs: list[tuple[Any, Any]]) -> dict[Any, Any]:
    out = dict(pairs)
    if len(out) != len(pairs):
        seen: set[Any] = set()
        for key, _ in pairs:
            if key in seen:
                raise InvalidError(f"payload: key {key!r} appears more than once in a map")
            seen.add(key)
    return out


def decode_map(
    data: bytes,
    *,
    max_bytes: int = DEFAULT_MAX_PAYLOAD,
    empty_ok: bool = False,
    nested: bool = False,
) -> dict[str, Any]:
    """Decode a payload that must be a map with string keys (``b""`` gives ``{}`` if allowed).

    A key repeated in the map is refused (SPEC 1), naming it; ``nested``: in the maps
    inside it too (an admin request's ``params``), at the price of a slower decode."""
    if empty_ok and len(data) == 0:
        return {}
    obj = _unpack(data, max_bytes, _no_repeats if nested else None)
    if obj is None and empty_ok:
        return {}
    if not isinstance(obj, dict):
        raise FieldTypeError("payload", "a msgpack map with string keys", obj)
    for key in obj:
        if not isinstance(key, str):
            raise FieldTypeError("payload key", "a string", key)
    if not nested and _map_length(data) != len(obj):  # a repeated key: name it
        decode_map(data, max_bytes=max_bytes, nested=True)
    return obj


def map_items_raw(data: bytes, field: str) -> list[bytes]:
    """The msgpack bytes of each element of the list under ``field`` in the map that
    ``data`` holds (a payload :func:`decode_map` accepted, so it is well formed): a step
    batch's messages as received, to check and journal each one like a single step."""
    unpacker = msgpack.Unpacker(raw=False, strict_map_key=True, max_buffer_size=len(data) + 1)
    unpacker.feed(data)
    out: list[bytes] = []
    for _ in range(unpacker.read_map_header()):
        if unpacker.unpack() != field:
            unpacker.skip()
            continue
        for _ in range(unpacker.read_array_header()):
            begin = unpacker.tell()
            unpacker.skip()
            out.append(data[begin : unpacker.tell()])
    return out


def entries_raw(data: bytes, field: str, max_entries: int) -> list[bytes] | None:
    """The msgpack bytes of each entry of the list under ``field`` when ``data`` is a
    map of that one field, read without decoding any string or checking any key (an
    entry may hold a key that is not a string, or a string that is not UTF-8: a step
    batch whose whole payload :func:`decode_map` refuses for one entry, whose entries
    are then each judged alone); None unless ``data`` is exactly such a map of 1 to
    ``max_entries`` well-formed entries."""
    try:
        unpacker = msgpack.Unpacker(raw=True, strict_map_key=False, max_buffer_size=len(data) + 1)
        unpacker.feed(data)
        if unpacker.read_map_header() != 1 or unpacker.unpack() != field.encode():
            return None
        count = unpacker.read_array_header()
        if not 1 <= count <= max_entries:
            return None
        out: list[bytes] = []
        for _ in range(count):
            begin = unpacker.tell()
            unpacker.skip()
            out.append(data[begin : unpacker.tell()])
        return out if unpacker.tell() == len(data) else None
    except Exception:  # noqa: BLE001 - any malformed bytes: not such a map
        return None


def map_is_unique(data: bytes, obj: dict[str, Any]) -> bool:
    """Whether the msgpack map ``data`` (decoded as ``obj``) has no repeated key: its
    header counts as many entries as ``obj`` holds."""
    return _map_length(data) == len(obj)


_BATCH_HEAD = msgpack.packb({"steps": []})[:-1]  # fixmap 1, "steps", then the list header


def batch_payload(messages: list[bytes]) -> bytes:
    """A step batch ``{"steps": [m0, m1, ...]}`` from messages already encoded (SPEC 3.4),
    without decoding them again."""
    count = len(messages)
    if count < 16:
        head = bytes((0x90 | count,))
    elif count < 1 << 16:
        head = b"\xdc" + count.to_bytes(2, "big")
    else:
        head = b"\xdd" + count.to_bytes(4, "big")
    return b"".join((_BATCH_HEAD, head, *messages))
