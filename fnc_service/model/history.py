"""The feature-action traces of recent steps, so that a late reward lands on its step.

A reward message may say which step it rates (``at_seq``, SPEC section 4): it is then one
eq (11) update with the trace X as it stood right after that step was completed. Keeping
X itself for every step would cost its whole size per step (without a floor it fills
every row). Instead this keeps, per completed step, the feature trace ``s_bar`` and the
actions its act used (references at first, so recording costs next to nothing; packed
sparse every ``checkpoint_every`` steps), plus a copy of the whole trace X at each such
point. X after step s is rebuilt exactly from the last checkpoint before s by replaying
eq (5) with the model's own arithmetic::

    X = max(gamma_r * X with values under the floor dropped, s_bar * A)

(multiplying by gamma_r >= 0 and taking a maximum are exact and monotone in IEEE
arithmetic, so the replay gives the model's bits; ``tests/test_trace_history.py`` checks
it against the model after every step, on every trace path.) ::

    h = TraceHistory(n_features=M, n_actions=N, window=10_000, gamma=0.7, floor=0.01)
    h.start(*model.trace())                   # the trace before the first recorded act
    model.act_valid(a)                        # completes step seq, then:
    h.record(seq, model.feature_trace_ref(), a, model.trace)
    rows, values = h.trace_at(seq)            # X right after step seq was completed

The arrays passed in are kept by reference until they are packed: the model's feature
trace is never modified in place, and neither are the action arrays the caller passes.
"""

from __future__ import annotations

import collections
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = [
    "TraceHistory",
    "DEFAULT_WINDOW",
    "DEFAULT_MAX_BYTES",
    "CHECKPOINT_EVERY",
    "HistoryError",
]

#: Completed steps whose trace stays available for a late reward.
DEFAULT_WINDOW = 10_000
#: At most this many bytes of history per instance: older blocks go first (the window
#: then covers fewer steps; a step with many active features costs 12 bytes a feature).
DEFAULT_MAX_BYTES = 16 * 2**20
#: Steps per packed block; a copy of the whole trace X starts each block.
CHECKPOINT_EVERY = 64
#: Episode ends without an act remembered, to name them when a reward asks for one.
_ENDED_KEPT = 1024
#: Up to this many trace rows, a rebuild runs on a dense array (as the model does).
_DENSE_ROWS = 65_536


class HistoryError(LookupError):
    """The step asked for is not (or no longer) in the history; the message says why."""


@dataclass
class _Block:
    """``count`` consecutive completed steps and the trace X before the first of them."""

    first: int  # index of its first step
    seqs: np.ndarray  # int64 (count,)
    indptr: np.ndarray  # int64 (count + 1,): each step's slice of feats/vals
    feats: np.ndarray  # int32: features with s_bar > 0 at the act
    vals: np.ndarray  # float64: their s_bar
    acts: np.ndarray  # bool (count, N): the actions
    base: tuple[np.ndarray, np.ndarray]  # X (rows int64, values float64) before `first`
    resets: np.ndarray  # bool (count,): X restarted from zero before this step's act

    @property
    def count(self) -> int:
        return int(self.seqs.size)

    @property
    def nbytes(self) -> int:
        arrays = (self.seqs, self.indptr, self.feats, self.vals, self.acts, self.resets, *self.base)
        return sum(a.nbytes for a in arrays) + 600


class TraceHistory:
    """See the module docstring."""

    def __init__(
        self,
        *,
        n_features: int,
        n_actions: int,
        gamma: float,
        floor: float,
        window: int = DEFAULT_WINDOW,
        checkpoint_every: int = CHECKPOINT_EVERY,
        max_bytes: int = DEFAULT_MAX_BYTES,
    ) -> None:
        if isinstance(window, bool) or not isinstance(window, int) or window < 0:
            raise ValueError(f"window: expected an integer >= 0, got {window!r}")
        self.max_bytes = max_bytes
        self._held = 0  # bytes of the packed blocks
        self.m, self.n, self.n2 = n_features, n_actions, n_actions + 2
        self.window = window
        self.gamma, self.floor = float(gamma), float(floor)
        self.every = max(1, int(checkpoint_every))
        self._blocks: collections.deque[_Block] = collections.deque()
        self._index: dict[int, int] = {}  # seq -> step index (indices never reused)
        self._next = 0  # index of the next step recorded
        # Steps not packed yet: (seq, s_bar, actions, reset) by reference, after _base.
        self._pending: list[tuple[int, np.ndarray, np.ndarray, bool]] = []
        self._reset_next = False  # the next step recorded starts from X = 0 (restart)
        self._base: tuple[np.ndarray, np.ndarray] = (np.zeros(0, np.int64), np.zeros(0))
        # seqs of recent episode ends that no act completed (in memory only)
        self._ended: collections.OrderedDict[int, None] = collections.OrderedDict()

    # ----------------------------------------------------------------- recording
    def start(self, rows: np.ndarray, values: np.ndarray) -> None:
        """Forget everything; ``rows, values``: the trace now (before the next act)."""
        self._blocks.clear()
        self._index.clear()
        self._pending = []
        self._held = 0
        self._reset_next = False
        self._base = (np.asarray(rows, np.int64).copy(), np.asarray(values, np.float64).copy())

    def record(
        self,
        seq: int,
        s_bar: np.ndarray,
        actions: np.ndarray,
        trace: Callable[[], tuple[np.ndarray, np.ndarray]],
    ) -> None:
        """Step ``seq`` was just completed by an act with ``actions`` while the feature
        trace was ``s_bar`` (both kept by reference until packed: never modify them);
        ``trace()`` gives the whole X now (called once per block)."""
        if self.window == 0:
            return
        self._pending.append((seq, s_bar, actions, self._reset_next))
        self._reset_next = False
        self._index[seq] = self._next
        self._next += 1
        if len(self._pending) >= self.every:
            self._pack(trace())

    def room(self) -> int:
        """Steps :meth:`record_many` may take before the next block is packed (its last
        step then packs it, with the trace X after it)."""
        return self.every - len(self._pending) if self.window else self.every

    def record_many(
        self,
        seqs: list[int],
        s_bars: np.ndarray,
        actions: np.ndarray,
        trace: Callable[[], tuple[np.ndarray, np.ndarray]],
    ) -> None:
        """:meth:`record` of steps ``seqs[b]`` with feature traces ``s_bars[b]`` and
        actions ``actions[b]`` (rows kept by reference, as there), all completed before
        the call: at most :meth:`room` of them (``trace()`` is X after the last)."""
        if self.window == 0:
            return
        if len(seqs) > self.room():
            raise ValueError(f"record_many: {len(seqs)} steps, room for {self.room()}")
        pending, index = self._pending, self._index
        at = self._next
        reset = self._reset_next
        count = len(seqs)
        if not pending and count == self.every and self.m <= 4096:
            # a whole block at once, from the arrays themselves (the usual batch case)
            index.update(zip(seqs, range(at, at + count), strict=True))
            self._next = at + count
            self._reset_next = False
            resets = np.zeros(count, bool)
            resets[0] = reset
            self._add_block(self._block(np.array(seqs, np.int64), s_bars, actions, resets), trace())
            return
        for b, seq in enumerate(seqs):
            pending.append((seq, s_bars[b], actions[b], reset))
            reset = False
            index[seq] = at
            at += 1
        self._reset_next = reset
        self._next = at
        if len(pending) >= self.every:
            self._pack(trace())

    def restart(self, *, uncompleted: int | None = None) -> None:
        """The model's trace X restarts from zero (an episode ended): the next step
        recorded is replayed from X = 0. O(1): nothing is packed. ``uncompleted``: the seq
        of the episode's last step if no act completed it (a lookup of it then says so)."""
        if uncompleted is not None:
            self._ended[uncompleted] = None
            while len(self._ended) > _ENDED_KEPT:
                self._ended.popitem(last=False)
        self._reset_next = True

    def _pack(self, after: tuple[np.ndarray, np.ndarray]) -> None:
        """Pack the pending steps into a block; ``after`` is X after the last of them."""
        block = self._block_of_pending()
        self._pending = []
        self._add_block(block, after)

    def _add_block(self, block: _Block, after: tuple[np.ndarray, np.ndarray]) -> None:
        """Keep ``block``, the steps just before the trace ``after``."""
        self._blocks.append(block)
        self._held += block.nbytes
        self._base = (after[0].astype(np.int64), after[1].astype(np.float64))
        # Keep at least `window` steps: drop whole blocks that are older than that, and
        # the oldest ones while the history is over its bytes.
        while self._blocks and (
            self._next - self._blocks[0].first - self._blocks[0].count >= self.window
            or self._held > self.max_bytes
        ):
            old = self._blocks.popleft()
            self._held -= old.nbytes
            for seq in old.seqs.tolist():
                self._index.pop(seq, None)

    def _block_of_pending(self) -> _Block:
        """The pending steps as one block (the history itself is left as it is)."""
        pending = self._pending
        count = len(pending)
        seqs = np.fromiter((p[0] for p in pending), np.int64, count)
        resets = np.fromiter((p[3] for p in pending), bool, count)
        if self.m <= 4096:
            # (concatenate, not stack: stack costs ~1 us an array to reshape each)
            f = np.concatenate([p[1] for p in pending]).reshape(count, self.m)
            acts = np.concatenate([p[2] for p in pending]).reshape(count, self.n)
            return self._block(seqs, f, acts, resets)
        nz = [np.flatnonzero(p[1]) for p in pending]
        feats = np.concatenate(nz) if nz else np.zeros(0, np.int64)
        vals = np.concatenate([p[1][z] for p, z in zip(pending, nz, strict=True)])
        counts = np.fromiter((z.size for z in nz), np.int64, count)
        acts = np.concatenate([p[2] for p in pending]).reshape(count, self.n)
        return self._packed(seqs, feats, vals, counts, acts, resets)

    def _block(
        self, seqs: np.ndarray, f: np.ndarray, acts: np.ndarray, resets: np.ndarray
    ) -> _Block:
        """A block of ``count`` steps from their s_bar rows ``f`` (count, M) and actions
        (count, N), ending at the next step index."""
        step_of, feats = np.nonzero(f)
        vals = f[step_of, feats]
        counts = np.bincount(step_of, minlength=seqs.size)
        return self._packed(seqs, feats, vals, counts, acts, resets)

    def _packed(
        self,
        seqs: np.ndarray,
        feats: np.ndarray,
        vals: np.ndarray,
        counts: np.ndarray,
        acts: np.ndarray,
        resets: np.ndarray,
    ) -> _Block:
        count = seqs.size
        indptr = np.zeros(count + 1, np.int64)
        np.cumsum(counts, out=indptr[1:])
        return _Block(
            self._next - count,
            seqs,
            indptr,
            feats.astype(np.int32),
            vals.astype(np.float64),
            acts != 0,
            self._base,
            resets,
        )

    # ----------------------------------------------------------------- lookup
    def newest(self) -> int | None:
        """The newest seq recorded (None: nothing recorded)."""
        if self._pending:
            return self._pending[-1][0]
        for b in reversed(self._blocks):
            if b.seqs.size:
                return int(b.seqs[-1])
        return None

    def oldest(self) -> int | None:
        """The oldest seq that :meth:`trace_at` can answer (None: nothing recorded)."""
        if self._blocks:
            return int(self._blocks[0].seqs[0])
        return self._pending[0][0] if self._pending else None

    def __contains__(self, seq: int) -> bool:
        return seq in self._index

    def __len__(self) -> int:
        return len(self._index)

    def trace_at(self, seq: int) -> tuple[np.ndarray, np.ndarray]:
        """X right after step ``seq`` was completed, as ``(rows, values)``."""
        index = self._index.get(seq)
        if index is None:
            if seq in self._ended:
                raise HistoryError(
                    f"step {seq} ended its episode with no action taken: "
                    "there is no trace right after it to rate"
                )
            oldest = self.oldest()
            if oldest is not None and seq < oldest:
                raise HistoryError(
                    f"step {seq} is older than the feedback window "
                    f"({self.window} steps; the oldest kept is {oldest})"
                )
            raise HistoryError(
                f"no completed step {seq} in the history (a step that ended "
                "its episode with no action taken has no trace to rate)"
            )
        # (feats, vals, acts, reset) of each step from the base on
        steps: list[tuple[np.ndarray, np.ndarray, np.ndarray, bool]] = []
        block = next((b for b in self._blocks if b.first <= index < b.first + b.count), None)
        if block is not None:
            base = block.base
            for i in range(index - block.first + 1):
                lo, hi = block.indptr[i], block.indptr[i + 1]
                steps.append(
                    (block.feats[lo:hi], block.vals[lo:hi], block.acts[i], bool(block.resets[i]))
                )
        else:  # among the pending steps
            base = self._base
            first = self._next - len(self._pending)
            for _, f, a, reset in self._pending[: index - first + 1]:
                feats = np.flatnonzero(f)
                steps.append((feats, f[feats], np.asarray(a) != 0, reset))
        return self._replay(base, steps)

    def _replay(
        self,
        base: tuple[np.ndarray, np.ndarray],
        steps: list[tuple[np.ndarray, np.ndarray, np.ndarray, bool]],
    ) -> tuple[np.ndarray, np.ndarray]:
        n, n2, gamma, floor = self.n, self.n2, self.gamma, self.floor
        average = np.array([n + 1])
        nothing = np.array([n, n + 1])
        dense = self.m * n2 <= _DENSE_ROWS
        rows, vals = base
        x = np.zeros(self.m * n2 if dense else 0)
        if dense:
            x[rows] = vals
        for feats, fv, acts, reset in steps:
            if reset:  # an episode ended before this step: X restarted from zero
                if dense:
                    x[:] = 0.0
                rows, vals = rows[:0], vals[:0]
            cols = np.flatnonzero(acts)
            cols = nothing if cols.size == 0 else np.concatenate((cols, average))
            fresh = (feats.astype(np.int64)[:, None] * n2 + cols[None, :]).ravel()
            fvals = np.repeat(fv, cols.size)
            if dense:
                x *= gamma
                if floor > 0.0:
                    x[x < floor] = 0.0
                x[fresh] = np.maximum(x[fresh], fvals)
                continue
            decayed = vals * gamma
            keep = decayed >= floor if floor > 0.0 else decayed > 0.0
            rows, vals = rows[keep], decayed[keep]
            if fresh.size:
                merged = np.union1d(rows, fresh)
                out = np.zeros(merged.size)
                out[np.searchsorted(merged, rows)] = vals
                at = np.searchsorted(merged, fresh)
                out[at] = np.maximum(out[at], fvals)
                rows, vals = merged, out
        if dense:
            rows = np.flatnonzero(x)
            return rows.astype(np.int64), x[rows]
        return rows, vals

    # ----------------------------------------------------------------- persistence
    @property
    def nbytes(self) -> int:
        """Approximate bytes held (pending steps, held by reference, at a row each)."""
        pending = len(self._pending) * (40 + 8 * self.m // 8 + self.n)
        return self._held + self._base[0].nbytes * 2 + pending + 90 * len(self._index)

    def snapshot_state(self, trace: tuple[np.ndarray, np.ndarray]) -> dict:
        """Everything, msgpack-able (snapshot meta). ``trace``: the model's X now.

        A read: the pending steps are written as one more block, but the history in
        memory is not packed by it (so a checksum or an export leaves ``nbytes`` and
        the blocks exactly as they were)."""
        blocks = list(self._blocks)
        base = self._base
        if self._pending:
            blocks.append(self._block_of_pending())
            base = (np.asarray(trace[0], np.int64), np.asarray(trace[1], np.float64))
        return {
            "next": self._next,
            "reset_next": self._reset_next,
            "base": [_b(base[0], np.int64), _b(base[1], np.float64)],
            "blocks": [
                [
                    b.first,
                    _b(b.seqs, np.int64),
                    _b(b.indptr, np.int64),
                    _b(b.feats, np.int32),
                    _b(b.vals, np.float64),
                    np.packbits(b.acts, axis=None).tobytes(),
                    _b(b.base[0], np.int64),
                    _b(b.base[1], np.float64),
                    np.packbits(b.resets).tobytes(),
                ]
                for b in blocks
            ],
        }

    def load_state(self, state: Any) -> None:
        """Restore :meth:`snapshot_state`; raises ValueError naming what is malformed."""
        try:
            nxt = state["next"]
            base = (_a(state["base"][0], np.int64), _a(state["base"][1], np.float64))
            blocks: collections.deque[_Block] = collections.deque()
            for item in state["blocks"]:
                # 8 fields: written before episodes existed (no step restarted X)
                first, seqs, indptr, feats, vals, acts, b0, b1 = item[:8]
                seqs, indptr = _a(seqs, np.int64), _a(indptr, np.int64)
                count = seqs.size
                bits = np.unpackbits(np.frombuffer(acts, np.uint8))[: count * self.n]
                if len(item) > 8:
                    resets = np.unpackbits(np.frombuffer(item[8], np.uint8))[:count]
                    if resets.size != count:
                        raise ValueError("a block's resets are short")
                else:
                    resets = np.zeros(count, np.uint8)
                block = _Block(
                    int(first),
                    seqs,
                    indptr,
                    _a(feats, np.int32),
                    _a(vals, np.float64),
                    bits.astype(bool).reshape(count, self.n),
                    (_a(b0, np.int64), _a(b1, np.float64)),
                    resets.astype(bool),
                )
                if (
                    indptr.size != count + 1
                    or indptr[-1] != block.feats.size
                    or block.vals.size != block.feats.size
                    or block.base[0].size != block.base[1].size
                ):
                    raise ValueError("a block's arrays disagree")
                blocks.append(block)
        except (KeyError, IndexError, TypeError, ValueError) as exc:
            raise ValueError(f"trace history malformed: {exc}") from None
        if type(nxt) is not int or nxt < 0 or base[0].size != base[1].size:
            raise ValueError("trace history malformed: next/base")
        # The blocks are consecutive steps, their seqs non-negative and increasing (the
        # index maps each seq to one step), all before `next`.
        last_seq, end = -1, None
        for b in blocks:
            seqs = b.seqs
            if b.first < 0 or (end is not None and b.first != end):
                raise ValueError("trace history malformed: blocks not consecutive")
            if seqs.size and (seqs[0] <= last_seq or np.any(np.diff(seqs) <= 0)):
                raise ValueError("trace history malformed: seqs not increasing from 0")
            if np.any(np.diff(b.indptr) < 0) or (b.indptr.size and b.indptr[0] != 0):
                raise ValueError("trace history malformed: a block's offsets")
            if b.feats.size and (b.feats.min() < 0 or b.feats.max() >= self.m):
                raise ValueError("trace history malformed: a feature index out of range")
            last_seq = int(seqs[-1]) if seqs.size else last_seq
            end = b.first + b.count
        if end is not None and end > nxt:
            raise ValueError("trace history malformed: next before the last block's end")
        reset_next = state.get("reset_next", False) if isinstance(state, dict) else False
        if type(reset_next) is not bool:
            raise ValueError("trace history malformed: reset_next")
        self._blocks, self._base, self._next, self._pending = blocks, base, nxt, []
        self._reset_next = reset_next
        self._held = sum(b.nbytes for b in blocks)
        self._index = {int(s): b.first + i for b in blocks for i, s in enumerate(b.seqs)}


def _b(a: np.ndarray, dtype: Any) -> bytes:
    return np.ascontiguousarray(a, dtype=dtype).tobytes()


def _a(raw: Any, dtype: Any) -> np.ndarray:
    if not isinstance(raw, bytes) or len(raw) % np.dtype(dtype).itemsize:
        raise ValueError("expected packed array bytes")
    return np.frombuffer(raw, dtype).copy()
