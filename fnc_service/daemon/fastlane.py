"""The fast lane of step batches (SPEC 3.4): a batch of plain messages read in one pass.

A high-rate agent sends batches of plain step messages (``seq``, ``sensors``,
``actions``, optional ``rewards`` and ``writer``/``n``): judged one by one on the general
path (decode, parse, check, journal record, model step) that costs ~20 us a message. Here
a compiled scanner (:func:`fnc_service.model.kernels.wire_kernels.scan_step_batch`) reads
the payload's bytes once into the checked arrays and the journal frames the general path
would build, and :meth:`fnc_service.daemon.instance.Instance.apply_plain_batch` applies
the whole batch with one journal write and one compiled model call per history block.

It changes no rule: a batch it does not take whole (any message not plain, a seq or a
stream number not following on, the instance not in its plain state, no compiled
kernels) goes to the general path untouched, which judges every message as if it came
alone. ``tests/test_fast_lane.py`` holds the two paths to the same state, journal and
replies.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fnc_service.model import kernels

__all__ = ["BATCH_PREFIX", "PlainBatch", "scan"]

#: A step batch's first bytes: fixmap 1, fixstr "steps" (``protocol.codec.batch_payload``).
BATCH_PREFIX = b"\x81\xa5steps"
#: Bytes a journal frame adds to a message: 8 of frame head, 7 of the record tag.
_FRAME_EXTRA = 15
_CRC_TABLE: np.ndarray | None = None


@dataclass(slots=True)
class PlainBatch:
    """A batch of plain messages as the scanner read it (arrays of ``count`` rows)."""

    count: int
    seqs: np.ndarray  # int64 (B,)
    ns: np.ndarray | None  # int64 (B,): the writer stream's numbers, if the messages have one
    writer: str | None
    sensors: np.ndarray  # float64 (B, M)
    values: np.ndarray  # float64 (B, K)
    present: np.ndarray  # bool (B, K)
    actions: np.ndarray  # float64 (B, N)
    frames: bytes  # the B journal frames, in order
    frame_end: np.ndarray  # int64 (B,): where each frame ends in ``frames``

    def payloads(self) -> list[bytes]:
        """The B journal records (each frame without its 8-byte head)."""
        out = []
        begin = 0
        for end in self.frame_end.tolist():
            out.append(self.frames[begin + 8 : end])
            begin = end
        return out


def crc_table() -> np.ndarray:
    """The tables of zlib's CRC-32 (reflected polynomial 0xEDB88320) for eight bytes at a
    time, (8, 256), as the scanner takes them: row 0 is the usual byte table, row t the
    CRC of a byte followed by t zero bytes. (Here, not beside the scanner: importing
    that module imports numba, which a process running the AOT kernels never needs.)"""
    table = np.zeros((8, 256), np.uint32)
    for i in range(256):
        c = i
        for _ in range(8):
            c = (c >> 1) ^ 0xEDB88320 if c & 1 else c >> 1
        table[0, i] = c
    for t in range(1, 8):
        for i in range(256):
            prev = int(table[t - 1, i])
            table[t, i] = (prev >> 8) ^ int(table[0, prev & 0xFF])
    return table


def _count_of(raw: bytes) -> int:
    """The message count in the list header after :data:`BATCH_PREFIX` (0: none read)."""
    if len(raw) < 8:
        return 0
    head = raw[7]
    if 0x90 <= head <= 0x9F:
        return head & 0x0F
    if head == 0xDC and len(raw) >= 10:
        return int.from_bytes(raw[8:10], "big")
    if head == 0xDD and len(raw) >= 12:
        return int.from_bytes(raw[8:12], "big")
    return 0


def scan(raw: bytes, m: int, n: int, k: int, max_steps: int) -> PlainBatch | None:
    """The batch ``raw`` read whole when every message in it is plain for an instance of
    M features, N actions and K reward channels, and it holds at most ``max_steps``;
    None otherwise (or without compiled kernels): the general path judges it."""
    global _CRC_TABLE
    table = kernels.wire_table()
    if table is None or not raw.startswith(BATCH_PREFIX):
        return None
    count = _count_of(raw)
    if not 1 <= count <= max_steps:
        return None
    if _CRC_TABLE is None:
        _CRC_TABLE = crc_table()
    seqs = np.empty(count, np.int64)
    ns = np.empty(count, np.int64)
    sensors = np.empty((count, m))
    values = np.empty((count, k))
    present = np.empty((count, k), np.bool_)
    actions = np.empty((count, n))
    frames = np.empty(len(raw) + _FRAME_EXTRA * count, np.uint8)
    frame_end = np.empty(count, np.int64)
    info = np.zeros(3, np.int64)
    got = table.scan_step_batch(
        np.frombuffer(raw, np.uint8),
        count,
        seqs,
        ns,
        sensors,
        values,
        present,
        actions,
        frames,
        frame_end,
        info,
        _CRC_TABLE,
    )
    if got != count:
        return None
    writer = None
    if info[0]:
        at, size = int(info[1]), int(info[2])
        writer = raw[at : at + size].decode("ascii")
    return PlainBatch(
        count,
        seqs,
        ns if writer is not None else None,
        writer,
        sensors,
        values,
        present,
        actions,
        frames[: int(frame_end[-1])].tobytes(),
        frame_end,
    )
