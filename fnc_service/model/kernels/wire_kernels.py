"""Numba loop for the daemon's fast lane of step batches (SPEC 3.4), optional.

:func:`scan_step_batch` reads a step batch payload ``{"steps": [m0, m1, ...]}`` straight
from its msgpack bytes when every message in it is *plain*: a map of at most six of the
fields ``seq``, ``sensors``, ``rewards``, ``actions``, ``writer``, ``n`` (``seq``,
``sensors`` and ``actions`` always; no ``end``), with numbers the message parser and
checker of :mod:`protocol.messages` accept. It fills the checked arrays and writes every
message's journal frame, exactly as the daemon's general path would build them (the
record ``{"t": "step", **message}`` as :func:`fnc_service.daemon.instance._step_record`
builds it from the message's own bytes, framed as
:func:`fnc_service.storage.framing.encode_frame` frames it). Anything else (another
encoding of a key, a bool where a number goes, an ``end``, a value out of range, a
truncated payload, bytes after the list...) makes it return -1 and write nothing the
caller keeps: the general path then judges the batch and names whatever is wrong. It
only ever accepts a subset of what that path accepts, with the same values.

The caller (:meth:`fnc_service.daemon.instance.Instance.apply_plain_batch`) then checks
what needs the instance's state (seq order, the writer stream) and applies the batch.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

__all__ = ["scan_step_batch"]

#: The record tag put in front of a step message's fields: msgpack "t", "step".
_TAG = (0xA1, 0x74, 0xA4, 0x73, 0x74, 0x65, 0x70)
_REWARD_MAX = 1e100
_SEQ_MAX = np.uint64(2**63 - 1)


@njit(cache=True, inline="always")
def _u(buf, pos, size):
    """The big-endian unsigned integer of ``size`` bytes at ``pos`` (caller checked)."""
    v = np.uint64(0)
    for i in range(size):
        v = (v << np.uint64(8)) | np.uint64(buf[pos + i])
    return v


@njit(cache=True, inline="always")
def _count(buf, pos, end):
    """An array header at ``pos``: (element count, position after it), or (-1, 0)."""
    if pos >= end:
        return -1, 0
    h = buf[pos]
    if 0x90 <= h <= 0x9F:
        return np.int64(h & 0x0F), pos + 1
    if h == 0xDC and pos + 3 <= end:
        return np.int64(_u(buf, pos + 1, 2)), pos + 3
    if h == 0xDD and pos + 5 <= end:
        return np.int64(_u(buf, pos + 1, 4)), pos + 5
    return -1, 0


@njit(cache=True, inline="always")
def _whole(buf, pos, end):
    """A non-negative integer within int64 at ``pos``: (value, next position), or
    (-1, 0) for anything else (the general path decides those)."""
    if pos >= end:
        return -1, 0
    h = buf[pos]
    if h <= 0x7F:
        return np.int64(h), pos + 1
    if 0xCC <= h <= 0xCF:
        size = 1 << (h - 0xCC)
        if pos + 1 + size > end:
            return -1, 0
        v = _u(buf, pos + 1, size)
        if v > _SEQ_MAX:
            return -1, 0
        return np.int64(v), pos + 1 + size
    if 0xD0 <= h <= 0xD3:
        size = 1 << (h - 0xD0)
        if pos + 1 + size > end:
            return -1, 0
        if buf[pos + 1] >= 0x80:  # negative
            return -1, 0
        return np.int64(_u(buf, pos + 1, size)), pos + 1 + size
    return -1, 0


@njit(cache=True, inline="always")
def _number(buf, pos, end, f64, u64, f32, u32):
    """A number at ``pos`` as the parser takes it (a float, or an int exactly
    representable: at most 32 bits): (1, next position) with its value in ``f64[0]``,
    (2, next position) for nil, or (0, 0) for anything else."""
    if pos >= end:
        return 0, 0
    h = buf[pos]
    if h == 0xCB:
        if pos + 9 > end:
            return 0, 0
        u64[0] = _u(buf, pos + 1, 8)
        return 1, pos + 9
    if h == 0xCA:
        if pos + 5 > end:
            return 0, 0
        u32[0] = np.uint32(_u(buf, pos + 1, 4))
        f64[0] = np.float64(f32[0])
        return 1, pos + 5
    if h <= 0x7F:
        f64[0] = np.float64(h)
        return 1, pos + 1
    if h >= 0xE0:
        f64[0] = np.float64(np.int64(h) - 256)
        return 1, pos + 1
    if h == 0xC0:
        return 2, pos + 1
    if 0xCC <= h <= 0xCE:
        size = 1 << (h - 0xCC)
        if pos + 1 + size > end:
            return 0, 0
        f64[0] = np.float64(_u(buf, pos + 1, size))
        return 1, pos + 1 + size
    if 0xD0 <= h <= 0xD2:
        size = 1 << (h - 0xD0)
        if pos + 1 + size > end:
            return 0, 0
        v = np.int64(_u(buf, pos + 1, size))
        if buf[pos + 1] >= 0x80:  # two's complement of `size` bytes
            v -= np.int64(1) << np.int64(8 * size)
        f64[0] = np.float64(v)
        return 1, pos + 1 + size
    return 0, 0


@njit(cache=True, inline="always")
def _key(buf, pos, end):
    """A step field name at ``pos``: (field number, next position) with 0 seq, 1 sensors,
    2 rewards, 3 actions, 4 writer, 5 n; (-1, 0) for anything else."""
    if pos >= end:
        return -1, 0
    h = buf[pos]
    if h < 0xA1 or h > 0xA7:
        return -1, 0
    size = h - 0xA0
    if pos + 1 + size > end:
        return -1, 0
    c = buf[pos + 1]
    nxt = pos + 1 + size
    if size == 1 and c == 0x6E:  # n
        return 5, nxt
    if size == 3 and c == 0x73 and buf[pos + 2] == 0x65 and buf[pos + 3] == 0x71:  # seq
        return 0, nxt
    if size == 6:  # writer
        w = (0x77, 0x72, 0x69, 0x74, 0x65, 0x72)
        for i in range(6):
            if buf[pos + 1 + i] != w[i]:
                return -1, 0
        return 4, nxt
    if size == 7:  # sensors, rewards, actions
        if c == 0x73:
            word = (0x73, 0x65, 0x6E, 0x73, 0x6F, 0x72, 0x73)
            field = 1
        elif c == 0x72:
            word = (0x72, 0x65, 0x77, 0x61, 0x72, 0x64, 0x73)
            field = 2
        elif c == 0x61:
            word = (0x61, 0x63, 0x74, 0x69, 0x6F, 0x6E, 0x73)
            field = 3
        else:
            return -1, 0
        for i in range(7):
            if buf[pos + 1 + i] != word[i]:
                return -1, 0
        return field, nxt
    return -1, 0


@njit(cache=True, inline="always")
def _writer_ok(c):
    """A character of a writer id, [A-Za-z0-9_.-] (protocol.messages.WRITER_PATTERN)."""
    return (
        (0x30 <= c <= 0x39)
        or (0x41 <= c <= 0x5A)
        or (0x61 <= c <= 0x7A)
        or c == 0x5F
        or c == 0x2E
        or c == 0x2D
    )


@njit(cache=True, inline="always")
def _crc(table, crc, buf, lo, hi):
    """zlib.crc32 of ``buf[lo:hi]`` continuing from ``crc``, eight bytes a step."""
    c = crc ^ np.uint32(0xFFFFFFFF)
    i = lo
    t0, t1, t2, t3 = table[0], table[1], table[2], table[3]
    t4, t5, t6, t7 = table[4], table[5], table[6], table[7]
    ff = np.uint32(0xFF)
    while i + 8 <= hi:
        lo4 = c ^ (
            np.uint32(buf[i])
            | (np.uint32(buf[i + 1]) << np.uint32(8))
            | (np.uint32(buf[i + 2]) << np.uint32(16))
            | (np.uint32(buf[i + 3]) << np.uint32(24))
        )
        c = (
            t7[lo4 & ff]
            ^ t6[(lo4 >> np.uint32(8)) & ff]
            ^ t5[(lo4 >> np.uint32(16)) & ff]
            ^ t4[lo4 >> np.uint32(24)]
            ^ t3[buf[i + 4]]
            ^ t2[buf[i + 5]]
            ^ t1[buf[i + 6]]
            ^ t0[buf[i + 7]]
        )
        i += 8
    while i < hi:
        c = t0[(c ^ np.uint32(buf[i])) & ff] ^ (c >> np.uint32(8))
        i += 1
    return c ^ np.uint32(0xFFFFFFFF)


@njit(cache=True)
def scan_step_batch(
    buf, max_steps, seqs, ns, sensors, values, present, actions, frames, frame_end, info, table
):
    """Scan the step batch ``buf`` (see the module docstring). Returns the number of
    messages B (1 <= B <= ``max_steps``), or -1 when it is not a batch of plain messages.

    Outputs (room for ``max_steps`` messages; rows ``[:B]`` are written): ``seqs``,
    ``ns`` int64 (B,) (``ns`` only with writers); ``sensors`` (B, M), ``values`` and
    ``present`` (B, K), ``actions`` (B, N) as :func:`protocol.messages.check_step` gives
    them; ``frames``: the B journal frames one after the other, the i-th ending at
    ``frame_end[i]`` (room: ``len(buf) + 15 * max_steps`` bytes); ``info`` int64 (3,):
    whether the messages carry writer and n (1, all of them, with one writer id) or not
    (0, none of them), and the writer id's offset and length in ``buf``.
    """
    end = buf.shape[0]
    m = sensors.shape[1]
    k_n = values.shape[1]
    n_a = actions.shape[1]
    u64 = np.zeros(1, np.uint64)
    f64 = u64.view(np.float64)
    u32 = np.zeros(1, np.uint32)
    f32 = u32.view(np.float32)
    # {"steps": [...]}: fixmap 1, fixstr "steps", an array header
    if end < 8 or buf[0] != 0x81 or buf[1] != 0xA5:
        return -1
    word = (0x73, 0x74, 0x65, 0x70, 0x73)
    for i in range(5):
        if buf[2 + i] != word[i]:
            return -1
    count, pos = _count(buf, 7, end)
    if count < 1 or count > max_steps:
        return -1
    info[0] = -1
    out = 0  # write position in frames
    for b in range(count):
        start = pos
        if pos >= end:
            return -1
        h = buf[pos]
        if h < 0x83 or h > 0x86:  # 3 to 6 fields (fixmap)
            return -1
        pos += 1
        seen = 0
        w_at = -1
        w_len = 0
        for _ in range(h & 0x0F):
            field, pos = _key(buf, pos, end)
            if field < 0 or seen & (1 << field):
                return -1
            seen |= 1 << field
            if field == 0 or field == 5:
                iv, pos = _whole(buf, pos, end)
                if iv < 0:
                    return -1
                if field == 0:
                    seqs[b] = iv
                else:
                    ns[b] = iv
            elif field == 4:
                if pos >= end:
                    return -1
                c = buf[pos]
                if 0xA1 <= c <= 0xBF:
                    w_len = c - 0xA0
                    w_at = pos + 1
                elif c == 0xD9 and pos + 2 <= end:
                    w_len = buf[pos + 1]
                    w_at = pos + 2
                else:
                    return -1
                if w_len < 1 or w_len > 64 or w_at + w_len > end:
                    return -1
                for i in range(w_len):
                    if not _writer_ok(buf[w_at + i]):
                        return -1
                pos = w_at + w_len
            else:
                size, pos = _count(buf, pos, end)
                want = m if field == 1 else (k_n if field == 2 else n_a)
                if size != want:
                    return -1
                for i in range(size):
                    kind, pos = _number(buf, pos, end, f64, u64, f32, u32)
                    if kind == 0:
                        return -1
                    if field == 2:
                        if kind == 2:
                            values[b, i] = 0.0
                            present[b, i] = False
                            continue
                        v = f64[0]
                        if not (-_REWARD_MAX <= v <= _REWARD_MAX):  # also NaN
                            return -1
                        values[b, i] = v
                        present[b, i] = True
                        continue
                    if kind == 2:
                        return -1
                    v = f64[0]
                    if field == 1:
                        if not (0.0 <= v <= 1.0):  # also NaN
                            return -1
                        if v == 0.0 and math.copysign(1.0, v) < 0.0:
                            return -1  # -0.0: left to the general path (numpy's maximum)
                        sensors[b, i] = v
                    else:
                        if v != 0.0 and v != 1.0:
                            return -1
                        actions[b, i] = v
        # seq, sensors and actions always; writer and n together or neither
        if seen & 0b1011 != 0b1011:
            return -1
        if not seen & 0b100:
            for i in range(k_n):
                values[b, i] = 0.0
                present[b, i] = False
        has_w = 1 if seen & 0b110000 else 0
        if has_w and seen & 0b110000 != 0b110000:
            return -1
        if info[0] < 0:
            info[0] = has_w
            info[1] = w_at
            info[2] = w_len
        elif info[0] != has_w:
            return -1
        elif has_w:
            if w_len != info[2]:
                return -1
            for i in range(w_len):
                if buf[w_at + i] != buf[info[1] + i]:
                    return -1
        # the journal frame: length, crc32, then {"t": "step", **the message}
        length = pos - start + 7
        head = out
        for i in range(4):
            frames[head + i] = (length >> (8 * i)) & 0xFF
        body = head + 8
        frames[body] = buf[start] + 1
        for i in range(7):
            frames[body + 1 + i] = _TAG[i]
        frames[body + 8 : body + length] = buf[start + 1 : pos]
        crc = _crc(table, np.uint32(0), frames, head, head + 4)
        crc = _crc(table, crc, frames, body, body + length)
        for i in range(4):
            frames[head + 4 + i] = (crc >> np.uint32(8 * i)) & np.uint32(0xFF)
        out = body + length
        frame_end[b] = out
    if pos != end:
        return -1  # bytes after the list
    return count
