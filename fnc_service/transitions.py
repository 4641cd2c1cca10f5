"""Transition sums of the FNC model: ``sum[i, j, k]`` stored as a 2-D table.

Row ``r = i * (N + 2) + j`` (feature i, action column j), column k (outcome feature).
Two stores with one interface, bit-identical for the same sequence of operations:

- :class:`DenseTransitions`: a numpy ``(n_rows, n_cols)`` array, for small models;
- :class:`SparseTransitions`: memory grows with the entries actually touched
  (~12 bytes each once merged), for M in the thousands.

::

    t = make_transitions(n_rows, n_cols)            # dense if <= 32 MiB, else sparse
    t.add_outer(rows, xs, cols, svals)              # sum[rows, cols] += outer(xs, svals)
    t.max_into(out, feats, weights, occ)            # outcome prediction, eq (8)
    rows, cols, vals = t.to_coo()                   # canonical, for snapshots
    t2 = type(t).from_coo(n_rows, n_cols, rows, cols, vals)

The sparse store keeps a CSR *main* part (int64 row pointers, int32 columns, float64
values) plus a small *delta* of entries created since the last merge. The delta is
folded into main in place, walking from the back after growing the main arrays with
``ndarray.resize`` (a realloc: large blocks are remapped, not copied), so a merge never
holds two copies of the big arrays. Hot paths are numba kernels (:mod:`._kernels`); a
pure-numpy path gives the same bits when numba is missing or ``FNC_NO_NUMBA=1``.

Entries are only ever created by adding a positive product, so a stored value is never
0.0; an increment that underflows to 0.0 creates nothing (the dense store would still
read 0.0 there), which keeps ``to_coo`` of both stores identical.
"""

from __future__ import annotations

import math
import os

import numpy as np

from protocol.errors import SnapshotError

try:
    if os.environ.get("FNC_NO_NUMBA", "") not in ("", "0"):
        raise ImportError("disabled by FNC_NO_NUMBA")
    from fnc_service import _kernels as _K
except ImportError:  # numba missing or disabled: the numpy path takes over
    _K = None

__all__ = [
    "HAVE_NUMBA",
    "DENSE_LIMIT_BYTES",
    "DenseTransitions",
    "SparseTransitions",
    "make_transitions",
    "warm_up",
]

HAVE_NUMBA = _K is not None
DENSE_LIMIT_BYTES = 32 * 2**20
_I64 = np.int64
_F64 = np.float64


def _check_shape(n_rows: int, n_cols: int) -> tuple[int, int]:
    for name, v in (("n_rows", n_rows), ("n_cols", n_cols)):
        if isinstance(v, bool) or not isinstance(v, int | np.integer) or v < 1:
            raise ValueError(f"{name} must be a positive integer, got {v!r}")
    n_rows, n_cols = int(n_rows), int(n_cols)
    if n_cols >= 2**31 or n_rows * n_cols >= 2**62:
        raise ValueError(f"transition table {n_rows} x {n_cols} is too large to index")
    return n_rows, n_cols


def _as(a, dtype) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=dtype)


def _check_bounds(name: str, idx: np.ndarray, limit: int) -> None:
    # indices are sorted, so the ends bound them all; kernels must never index out of range
    if idx.ndim != 1:
        raise ValueError(f"{name} must be one-dimensional")
    if idx.shape[0] and (idx[0] < 0 or idx[-1] >= limit):
        raise ValueError(f"{name} must lie in [0, {limit}), got {idx[0]}..{idx[-1]}")


def _check_coo(n_rows: int, n_cols: int, rows, cols, vals):
    """Validate canonical COO data; returns (rows int64, cols int64, vals float64)."""
    try:
        n_rows, n_cols = _check_shape(n_rows, n_cols)
    except ValueError as exc:
        raise SnapshotError(f"transitions: {exc}") from None
    arrs = []
    for name, a, kinds in (("rows", rows, "iu"), ("cols", cols, "iu"), ("vals", vals, "f")):
        a = np.asarray(a)
        if a.ndim != 1:
            raise SnapshotError(f"transitions: {name} must be 1-D, got shape {a.shape}")
        if a.dtype.kind not in kinds:
            raise SnapshotError(f"transitions: {name} has dtype {a.dtype}, expected "
                                f"{'integers' if kinds == 'iu' else 'floats'}")
        arrs.append(a)
    rows, cols, vals = arrs
    if not rows.shape[0] == cols.shape[0] == vals.shape[0]:
        raise SnapshotError(f"transitions: rows, cols, vals have lengths {rows.shape[0]}, "
                            f"{cols.shape[0]}, {vals.shape[0]}")
    for name, a, limit in (("rows", rows, n_rows), ("cols", cols, n_cols)):
        bad = np.flatnonzero((a < 0) | (a >= limit))
        if bad.size:
            raise SnapshotError(f"transitions: {name}[{bad[0]}] = {a[bad[0]]} is outside "
                                f"[0, {limit})")
    bad = np.flatnonzero(~(np.isfinite(vals) & (vals > 0)))
    if bad.size:
        raise SnapshotError(f"transitions: vals[{bad[0]}] = {vals[bad[0]]!r}, expected a "
                            "finite value > 0")
    rows, cols, vals = rows.astype(_I64), cols.astype(_I64), vals.astype(_F64)
    if rows.shape[0] > 1:
        ok = (rows[1:] > rows[:-1]) | ((rows[1:] == rows[:-1]) & (cols[1:] > cols[:-1]))
        bad = np.flatnonzero(~ok)
        if bad.size:
            b = bad[0] + 1
            raise SnapshotError(f"transitions: entry {b} ({rows[b]}, {cols[b]}) is not after "
                                f"entry {b - 1} ({rows[b - 1]}, {cols[b - 1]}); entries must be "
                                "sorted by (row, col) without duplicates")
    return n_rows, n_cols, rows, cols, vals


class DenseTransitions:
    """All ``n_rows * n_cols`` sums in one float64 array (absent entries read 0.0)."""

    def __init__(self, n_rows: int, n_cols: int) -> None:
        self.n_rows, self.n_cols = _check_shape(n_rows, n_cols)
        self._a = np.zeros((self.n_rows, self.n_cols), dtype=_F64)

    def add_outer(self, rows, xs, cols, svals) -> None:
        """``sum[rows[a], cols[b]] += xs[a] * svals[b]``; rows and cols sorted, unique."""
        rows, cols = _as(rows, _I64), _as(cols, _I64)
        _check_bounds("rows", rows, self.n_rows)
        _check_bounds("cols", cols, self.n_cols)
        # indices are unique, so fancy-index += adds each product exactly once
        self._a[rows[:, None], cols[None, :]] += _as(xs, _F64)[:, None] * _as(svals, _F64)

    def max_into(self, out, feats, weights, occ) -> None:
        """``out[j, k] = max(out[j, k], w_i * (sum[i, j, k] / (occ[i, j] + 1)))``.

        ``out`` must start >= 0: absent entries count as 0.0 here.
        """
        feats = _as(feats, _I64)
        n_a2 = out.shape[0]
        if feats.shape[0] == 0:
            return
        _check_bounds("feats", feats, self.n_rows // n_a2)
        blk = self._a.reshape(-1, n_a2, self.n_cols)[feats]
        blk /= occ[feats][:, :, None] + 1.0
        blk *= _as(weights, _F64)[:, None, None]
        np.maximum(out, blk.max(axis=0), out=out)

    def to_coo(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        rows, cols = np.nonzero(self._a)
        return rows.astype(_I64), cols.astype(_I64), self._a[rows, cols]

    @classmethod
    def from_coo(cls, n_rows, n_cols, rows, cols, vals) -> DenseTransitions:
        n_rows, n_cols, rows, cols, vals = _check_coo(n_rows, n_cols, rows, cols, vals)
        t = cls(n_rows, n_cols)
        t._a[rows, cols] = vals
        return t

    @property
    def nnz(self) -> int:
        return int(np.count_nonzero(self._a))

    @property
    def nbytes(self) -> int:
        return int(self._a.nbytes)

    def get(self, r: int, k: int) -> float:
        return float(self._a[r, k])


class SparseTransitions:
    """Only touched sums are stored: CSR main part + delta of recent new entries.

    ``merge_min`` is the smallest delta worth merging (tests set it tiny to exercise
    merges); ``use_numba=None`` uses numba when available.
    """

    def __init__(self, n_rows: int, n_cols: int, *, use_numba: bool | None = None,
                 merge_min: int = 1 << 16) -> None:
        self.n_rows, self.n_cols = _check_shape(n_rows, n_cols)
        if use_numba is None:
            use_numba = HAVE_NUMBA
        if use_numba and not HAVE_NUMBA:
            raise RuntimeError("use_numba=True but numba is not importable (or FNC_NO_NUMBA=1)")
        self._numba = bool(use_numba)
        self._merge_min = max(1, int(merge_min))
        self._indptr = np.zeros(self.n_rows + 1, dtype=_I64)
        self._cols = np.empty(0, dtype=np.int32)
        self._vals = np.empty(0, dtype=_F64)
        self._longest = 0  # longest main row: bounds the numpy binary search
        if self._numba:
            self._row_head = np.full(self.n_rows, -1, dtype=np.int32)
            self._d_n = 0
            self._alloc_delta(256)
        else:
            # numpy path: delta kept as sorted keys (row * n_cols + col) and values
            self._d_key = np.empty(0, dtype=_I64)
            self._d_val = np.empty(0, dtype=_F64)

    # ------------------------------------------------------------------ public interface
    def add_outer(self, rows, xs, cols, svals) -> None:
        """``sum[rows[a], cols[b]] += xs[a] * svals[b]``; rows and cols sorted, unique."""
        rows, cols = _as(rows, _I64), _as(cols, _I64)
        xs, svals = _as(xs, _F64), _as(svals, _F64)
        _check_bounds("rows", rows, self.n_rows)
        _check_bounds("cols", cols, self.n_cols)
        if rows.shape[0] != xs.shape[0] or cols.shape[0] != svals.shape[0]:
            raise ValueError("add_outer: rows/xs or cols/svals differ in length")
        need = rows.shape[0] * cols.shape[0]
        if need == 0:
            return
        if not self._numba:
            self._np_add_outer(rows, xs, cols, svals)
            return
        if self._d_n + need > self._merge_limit():
            self._merge()
        if self._d_n + need > self._d_key.shape[0]:
            self._grow_delta(self._d_n + need)
        self._d_n = _K.add_outer_kernel(
            self._indptr, self._cols, self._vals, rows, xs, cols, svals, self.n_cols,
            self._d_key, self._d_val, self._d_next, self._row_head, self._slots,
            self._shift, self._d_n)

    def max_into(self, out, feats, weights, occ) -> None:
        """``out[j, k] = max(out[j, k], w * (v / (occ[i, j] + 1.0)))`` per stored entry."""
        feats, weights = _as(feats, _I64), _as(weights, _F64)
        n_a2 = out.shape[0]
        if (out.ndim != 2 or out.shape[1] != self.n_cols or out.dtype != _F64
                or not out.flags.c_contiguous or self.n_rows % n_a2):
            raise ValueError("max_into: out must be C-contiguous float64 (n_actions2, n_cols)")
        _check_bounds("feats", feats, self.n_rows // n_a2)
        if feats.shape[0] != weights.shape[0]:
            raise ValueError("max_into: feats and weights differ in length")
        if feats.shape[0] == 0:
            return
        occ = _as(occ, _F64)
        if occ.ndim != 2 or occ.shape[1] != n_a2 or occ.shape[0] <= feats[-1]:
            raise ValueError(f"max_into: occ must be (M, {n_a2}), got {occ.shape}")
        if self._numba:
            _K.max_into_kernel(self._indptr, self._cols, self._vals, self.n_cols, self._d_key,
                               self._d_val, self._d_next, self._row_head, out, feats,
                               weights, occ)
        else:
            self._np_max_into(out, feats, weights, occ)

    def to_coo(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Stored entries sorted by (row, col): rows int64, cols int64, vals float64."""
        self._merge()
        rows = np.repeat(np.arange(self.n_rows, dtype=_I64), np.diff(self._indptr))
        return rows, self._cols.astype(_I64), self._vals.copy()

    def to_csr(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Compact export (12 bytes an entry): indptr int64, cols int32, vals float64."""
        self._merge()
        return self._indptr.copy(), self._cols.copy(), self._vals.copy()

    @classmethod
    def from_coo(cls, n_rows, n_cols, rows, cols, vals, **options) -> SparseTransitions:
        n_rows, n_cols, rows, cols, vals = _check_coo(n_rows, n_cols, rows, cols, vals)
        t = cls(n_rows, n_cols, **options)
        np.cumsum(np.bincount(rows, minlength=n_rows), out=t._indptr[1:])
        t._cols = cols.astype(np.int32)
        t._vals = vals  # a fresh array from _check_coo: owned, so resizable
        t._longest = int(np.diff(t._indptr).max())
        return t

    @property
    def nnz(self) -> int:
        d = self._d_n if self._numba else self._d_key.shape[0]
        return int(self._indptr[-1]) + int(d)

    @property
    def nbytes(self) -> int:
        arrs = [self._indptr, self._cols, self._vals, self._d_key, self._d_val]
        if self._numba:
            arrs += [self._d_next, self._row_head, self._slots]
        return int(sum(a.nbytes for a in arrs))

    def get(self, r: int, k: int) -> float:
        r, k = int(r), int(k)
        if not (0 <= r < self.n_rows and 0 <= k < self.n_cols):
            raise IndexError(f"({r}, {k}) is outside {self.n_rows} x {self.n_cols}")
        if self._numba:
            return float(_K.get_kernel(self._indptr, self._cols, self._vals, r, k, self.n_cols,
                                       self._d_key, self._d_val, self._row_head, self._slots,
                                       self._shift))
        s, e = self._indptr[r], self._indptr[r + 1]
        p = s + np.searchsorted(self._cols[s:e], k)
        if p < e and self._cols[p] == k:
            return float(self._vals[p])
        key = r * self.n_cols + k
        q = np.searchsorted(self._d_key, key)
        if q < self._d_key.shape[0] and self._d_key[q] == key:
            return float(self._d_val[q])
        return 0.0

    # ------------------------------------------------------------------ delta and merges
    def _merge_limit(self) -> int:
        nnz = int(self._indptr[-1])
        if self._numba:
            # a merge costs O(nnz): letting the delta grow with main keeps it O(1) amortised
            return max(self._merge_min, nnz >> 4)
        # numpy inserts into a sorted delta (O(delta) a step): balance that against merges
        return max(self._merge_min, math.isqrt(nnz) * 32)

    def _alloc_delta(self, cap: int) -> None:
        self._d_key = np.empty(cap, dtype=_I64)
        self._d_val = np.empty(cap, dtype=_F64)
        self._d_next = np.empty(cap, dtype=np.int32)
        self._new_slots(cap)

    def _new_slots(self, cap: int) -> None:
        bits = max(4, (2 * cap - 1).bit_length())  # table at most half full
        self._slots = np.full(1 << bits, -1, dtype=np.int32)
        self._shift = 64 - bits

    def _grow_delta(self, need: int) -> None:
        cap = max(need, 2 * self._d_key.shape[0])
        for a in (self._d_key, self._d_val, self._d_next):
            a.resize(cap, refcheck=False)
        self._new_slots(cap)
        _K.rehash_kernel(self._d_key, self._d_n, self._slots, self._shift)

    def _merge(self) -> None:
        if not self._numba:
            self._np_merge()
            return
        d_n = self._d_n
        if d_n == 0:
            return
        old = int(self._indptr[-1])
        self._cols.resize(old + d_n, refcheck=False)
        self._vals.resize(old + d_n, refcheck=False)
        longest = _K.merge_kernel(self._indptr, self._cols, self._vals, old, self.n_cols,
                                  self._d_key, self._d_val, self._d_next, self._row_head, d_n)
        self._longest = max(self._longest, int(longest))
        self._row_head[self._d_key[:d_n] // self.n_cols] = -1
        self._slots.fill(-1)
        self._d_n = 0

    # ------------------------------------------------------------------ numpy path
    def _np_find(self, rr: np.ndarray, cc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Vectorised lower bound of cc within main row rr: (position, found)."""
        lo = self._indptr[rr]
        end = self._indptr[rr + 1]
        hi = end.copy()
        mc = self._cols
        if mc.shape[0] == 0:
            return lo, np.zeros(rr.shape[0], dtype=bool)
        for _ in range(self._longest.bit_length()):
            mid = (lo + hi) >> 1
            act = lo < hi
            less = mc.take(mid, mode="clip") < cc
            lo = np.where(act & less, mid + 1, lo)
            hi = np.where(act & ~less, mid, hi)
        found = (lo < end) & (mc.take(lo, mode="clip") == cc)
        return lo, found

    def _np_add_outer(self, rows, xs, cols, svals) -> None:
        n_c = cols.shape[0]
        rr = np.repeat(rows, n_c)
        cc = np.tile(cols, rows.shape[0])
        inc = (xs[:, None] * svals[None, :]).ravel()
        pos, found = self._np_find(rr, cc)
        self._vals[pos[found]] += inc[found]
        miss = ~found
        if not miss.any():
            return
        keys = rr[miss] * self.n_cols + cc[miss]
        im = inc[miss]
        dk = self._d_key
        dp = np.searchsorted(dk, keys)
        hit = dp < dk.shape[0]
        hit[hit] = dk[dp[hit]] == keys[hit]
        self._d_val[dp[hit]] += im[hit]
        new = ~hit & (im != 0.0)
        if new.any():
            self._d_key = np.insert(dk, dp[new], keys[new])
            self._d_val = np.insert(self._d_val, dp[new], 0.0 + im[new])
            if self._d_key.shape[0] > self._merge_limit():
                self._np_merge()

    def _np_merge(self) -> None:
        n_d = self._d_key.shape[0]
        if n_d == 0:
            return
        drows = self._d_key // self.n_cols
        dcols = self._d_key - drows * self.n_cols
        # p[q]: main entries before delta entry q; sorted because the delta keys are
        p, _ = self._np_find(drows, dcols)
        old = int(self._indptr[-1])
        self._cols.resize(old + n_d, refcheck=False)
        self._vals.resize(old + n_d, refcheck=False)
        # move main entries to the back chunk by chunk (from the end, so nothing unread
        # is overwritten): entry at pos moves past the delta entries with p[q] <= pos
        b = old
        chunk = 1 << 18
        while b > 0:
            a = max(0, b - chunk)
            pos = np.arange(a, b, dtype=_I64)
            dest = pos + np.searchsorted(p, pos, side="right")
            self._cols[dest] = self._cols[a:b].copy()
            self._vals[dest] = self._vals[a:b].copy()
            b = a
        dd = p + np.arange(n_d, dtype=_I64)
        self._cols[dd] = dcols
        self._vals[dd] = self._d_val
        self._indptr += np.searchsorted(drows, np.arange(self.n_rows + 1, dtype=_I64))
        self._longest = int(np.diff(self._indptr).max())
        self._d_key = np.empty(0, dtype=_I64)
        self._d_val = np.empty(0, dtype=_F64)

    def _np_max_into(self, out, feats, weights, occ) -> None:
        n_a2 = out.shape[0]
        r = (feats[:, None] * n_a2 + np.arange(n_a2)).ravel()
        jj = np.tile(np.arange(n_a2, dtype=_I64), feats.shape[0])
        d = (occ[feats] + 1.0).ravel()
        wr = np.repeat(weights, n_a2)
        flat = out.reshape(-1)
        s, e = self._indptr[r], self._indptr[r + 1]
        segs = [(s, e, self._cols, self._vals, None)]
        if self._d_key.shape[0]:
            base = r * self.n_cols
            ds = np.searchsorted(self._d_key, base)
            de = np.searchsorted(self._d_key, base + self.n_cols)
            segs.append((ds, de, self._d_key, self._d_val, base))
        for s, e, ks, vs, base in segs:
            ln = e - s
            tot = int(ln.sum())
            if tot == 0:
                continue
            rep = np.repeat(np.arange(r.shape[0]), ln)
            pos = np.arange(tot, dtype=_I64) - (np.cumsum(ln) - ln)[rep] + s[rep]
            k = ks[pos] if base is None else ks[pos] - base[rep]
            t = wr[rep] * (vs[pos] / d[rep])
            np.maximum.at(flat, jj[rep] * self.n_cols + k, t)


def make_transitions(n_rows: int, n_cols: int, storage: str = "auto", **options):
    """A transition store: ``storage`` is "dense", "sparse" or "auto" (dense up to 32 MiB).

    ``options`` go to :class:`SparseTransitions` (``use_numba``, ``merge_min``).
    """
    n_rows, n_cols = _check_shape(n_rows, n_cols)
    if storage == "auto":
        storage = "dense" if n_rows * n_cols * 8 <= DENSE_LIMIT_BYTES else "sparse"
    if storage == "dense":
        return DenseTransitions(n_rows, n_cols)
    if storage == "sparse":
        return SparseTransitions(n_rows, n_cols, **options)
    raise ValueError(f"storage must be 'auto', 'dense' or 'sparse', got {storage!r}")


def warm_up() -> None:
    """Compile (or load from cache) the numba kernels now rather than on the first step."""
    if not HAVE_NUMBA:
        return
    t = SparseTransitions(4, 3, merge_min=1)
    one = np.ones(1)
    for r in (0, 1):
        t.add_outer(np.array([r, 3]), np.ones(2), np.array([1]), one)
    t.max_into(np.zeros((2, 3)), np.array([0, 1]), np.ones(2), np.zeros((2, 2)))
    t.get(0, 1)
    t.to_coo()
