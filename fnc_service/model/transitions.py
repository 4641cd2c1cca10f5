"""Transition sums of the FNC model: ``sum[i, j, k]`` stored as a sparse 2-D table.

Row ``r = i * (N + 2) + j`` (feature i, action column j), column k (outcome feature).
:class:`SparseTransitions` keeps only the sums actually touched (10 bytes an entry for
M <= 65536, 12 above, plus ~20% slack and holes), for models with M in the thousands;
small models keep theirs in one dense array (:class:`fnc_service.model.store.DenseStore`).

::

    t = SparseTransitions(n_rows, n_cols)
    t.add_outer(rows, xs, cols, svals)              # sum[rows, cols] += outer(xs, svals)
    t.max_into(out, feats, weights, occ)            # outcome prediction, eq (8)
    indptr, cols, vals = t.to_csr()                 # compact, for snapshots
    t2 = SparseTransitions.from_csr(n_rows, n_cols, indptr, cols, vals)   # or to/from_coo

The store is a "gapped CSR": each row's entries, sorted by column, sit in a block
of one arena (``cols`` uint16/int32, ``vals`` float64) with room to grow. A step's new
entries are merged into a row in one pass from its end; a full row moves to a block of
the next size class (sizes about 1.5x apart, at least 25% slack), and the block it
leaves goes on a free list from which the next row growing into that size takes it, so
relocations leave few holes. When holes still pass 1/8 of the arena, rows slide down in
place to close them (rows untouched lately also drop their slack). A row that reaches
``dense_fill`` (default 1/4) of ``n_cols`` entries moves to a dense row of a pool
(``n_cols`` float64, 0.0 = absent): additions become direct, and a dense row costs at
most 8 / (10 * 0.25) = 3.2x the bytes of its sparse form (less with the sparse slack).
Rows turn dense in the order they fill; when that pays (``_relayout_if_due``) the pool is
put back in row order, so one feature's rows are one contiguous block for the outcome
prediction to stream.
The arena and the pool grow with ``ndarray.resize`` (a realloc: the allocator remaps
large blocks rather than copying), so no operation ever holds two copies of the table.
Keeping a row contiguous is what makes the hot paths fast: a step reads each touched
row once, sequentially. The hot paths are compiled kernels
(:mod:`fnc_service.model.kernels`); a pure-numpy path (rows always sparse, no free
lists) gives the same bits when numba is missing or ``FNC_NO_NUMBA=1``.

Entries are only ever created by adding a positive product, so a stored value is never
0.0; an increment that underflows to 0.0 creates nothing (a dense table would still
read 0.0 there), which keeps ``to_coo`` equal to that of a dense table fed the same sums
(``tests/dense_transitions.py`` is such a table, the oracle of the store's tests).
"""

from __future__ import annotations

import mmap
import sys

import numpy as np

from fnc_service.model import kernels
from protocol.errors import SnapshotError

__all__ = ["SparseTransitions", "warm_up"]

_I64 = np.int64
_F64 = np.float64
# rows grown in the last this many add_outer calls keep their slack through a compaction
_HOT_CALLS = 256
# entries gathered at once by to_csr / to_coo (bounds their transient index arrays)
_GATHER_BLOCK = 1 << 20
# compact when holes exceed 1/2**_HOLE_SHIFT of the used arena
_HOLE_SHIFT = 3
#: A sparse row holding this fraction of n_cols entries moves to a dense row (kernel path)
DENSE_ROW_FILL = 0.25
#: Entry updates (rows x columns) of one add_outer done per kernel call: the compiled
#: kernels hold the GIL (numba.pycc exports have no ``nogil``), so a large outer product
#: runs in slices of about this much work, and other threads get the GIL in between.
CHUNK_WORK = 1 << 17
#: The dense rows are put back in row order (``_relayout``) once the rows out of order,
#: summed over the add calls since the last time, reach this many times the dense rows:
#: a relayout copies each dense row once (~1 us a row here), and a dense row out of
#: order costs a prediction that reads it ~0.3 us more (~0.003 us a step on the compat
#: trace, whose features are active 1% of the time); see ``_relayout_if_due``.
RELAYOUT_PAYBACK = 384
#: Bytes of rows moved per kernel call of a relayout (the GIL is offered in between).
RELAYOUT_STEP_BYTES = 8 << 20


def _check_shape(n_rows: int, n_cols: int) -> tuple[int, int]:
    for name, v in (("n_rows", n_rows), ("n_cols", n_cols)):
        if isinstance(v, bool) or not isinstance(v, int | np.integer) or v < 1:
            raise ValueError(f"{name} must be a positive integer, got {v!r}")
    n_rows, n_cols = int(n_rows), int(n_cols)
    if n_cols >= 2**31 or n_rows * n_cols >= 2**62:
        raise ValueError(f"transition table {n_rows} x {n_cols} is too large to index")
    return n_rows, n_cols


def _col_dtype(n_cols: int) -> type:
    return np.uint16 if n_cols <= 1 << 16 else np.int32


def _as(a, dtype) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=dtype)


def _check_bounds(name: str, idx: np.ndarray, limit: int) -> None:
    # indices are sorted, so the ends bound them all; kernels must never index out of range
    if idx.ndim != 1:
        raise ValueError(f"{name} must be one-dimensional")
    if idx.shape[0] and (idx[0] < 0 or idx[-1] >= limit):
        raise ValueError(f"{name} must lie in [0, {limit}), got {idx[0]}..{idx[-1]}")


def _outer_args(store, rows, xs, cols, svals) -> tuple:
    """add_outer's arguments as contiguous int64/float64 arrays, checked against ``store``."""
    rows, cols = _as(rows, _I64), _as(cols, _I64)
    xs, svals = _as(xs, _F64), _as(svals, _F64)
    _check_bounds("rows", rows, store.n_rows)
    _check_bounds("cols", cols, store.n_cols)
    if rows.shape[0] != xs.shape[0] or cols.shape[0] != svals.shape[0]:
        raise ValueError("add_outer: rows/xs or cols/svals differ in length")
    return rows, xs, cols, svals


def _check_max_into(store, out, feats, weights) -> int:
    n_a2 = out.shape[0] if getattr(out, "ndim", 0) == 2 else 0
    if (
        n_a2 == 0
        or out.shape[1] != store.n_cols
        or out.dtype != _F64
        or not out.flags.c_contiguous
        or store.n_rows % n_a2
    ):
        raise ValueError("max_into: out must be C-contiguous float64 (n_actions2, n_cols)")
    _check_bounds("feats", feats, store.n_rows // n_a2)
    if feats.shape[0] != weights.shape[0]:
        raise ValueError("max_into: feats and weights differ in length")
    return n_a2


def _max_into_args(store, out, feats, weights, occ):
    """max_into's arguments, checked against ``store``: (n_a2, feats, weights, occ), or None
    when there is no feature to fold in."""
    feats, weights = _as(feats, _I64), _as(weights, _F64)
    n_a2 = _check_max_into(store, out, feats, weights)
    if feats.shape[0] == 0:
        return None
    return n_a2, feats, weights, _check_occ(occ, n_a2, feats)


def _check_occ(occ, n_a2: int, feats: np.ndarray) -> np.ndarray:
    occ = _as(occ, _F64)
    if occ.ndim != 2 or occ.shape[1] != n_a2 or occ.shape[0] <= feats[-1]:
        raise ValueError(f"max_into: occ must be (M, {n_a2}), got {occ.shape}")
    return occ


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
            raise SnapshotError(
                f"transitions: {name} has dtype {a.dtype}, expected "
                f"{'integers' if kinds == 'iu' else 'floats'}"
            )
        arrs.append(a)
    rows, cols, vals = arrs
    if not rows.shape[0] == cols.shape[0] == vals.shape[0]:
        raise SnapshotError(
            f"transitions: rows, cols, vals have lengths {rows.shape[0]}, "
            f"{cols.shape[0]}, {vals.shape[0]}"
        )
    for name, a, limit in (("rows", rows, n_rows), ("cols", cols, n_cols)):
        bad = np.flatnonzero((a < 0) | (a >= limit))
        if bad.size:
            raise SnapshotError(
                f"transitions: {name}[{bad[0]}] = {a[bad[0]]} is outside [0, {limit})"
            )
    bad = np.flatnonzero(~(np.isfinite(vals) & (vals > 0)))
    if bad.size:
        raise SnapshotError(
            f"transitions: vals[{bad[0]}] = {vals[bad[0]]!r}, expected a finite value > 0"
        )
    rows, cols, vals = rows.astype(_I64), cols.astype(_I64), vals.astype(_F64)
    if rows.shape[0] > 1:
        ok = (rows[1:] > rows[:-1]) | ((rows[1:] == rows[:-1]) & (cols[1:] > cols[:-1]))
        bad = np.flatnonzero(~ok)
        if bad.size:
            b = bad[0] + 1
            raise SnapshotError(
                f"transitions: entry {b} ({rows[b]}, {cols[b]}) is not after "
                f"entry {b - 1} ({rows[b - 1]}, {cols[b - 1]}); entries must be "
                "sorted by (row, col) without duplicates"
            )
    return n_rows, n_cols, rows, cols, vals


class SparseTransitions:
    """Only touched sums are stored, each row sorted by column in a block of one arena.

    A row that outgrows its block moves to a block of the next size class (a freed one
    when there is one, else at the end of the arena) with at least 25% slack; when holes
    still exceed 1/8 of the arena (and at least ``merge_min`` slots; tests set it tiny),
    rows slide down in place to close them. On the kernel path a row touched while it
    holds ``dense_fill * n_cols`` entries becomes a dense row of the pool. Measured on the
    drifting-bins trace: 11.7M entries in 145 MB (1.24x of 10 bytes an entry).
    ``use_numba=None`` uses the numba kernels when available; ``False`` forces the numpy
    path (rows always sparse).

    Preconditions (the model guarantees them; only the cheap ones are checked): rows and
    cols sorted and unique, xs and svals > 0 and finite, out >= 0.
    """

    #: Memory grows with the entries stored (the model's budget checks ask growth_bytes).
    grows = True

    def __init__(
        self,
        n_rows: int,
        n_cols: int,
        *,
        use_numba: bool | None = None,
        merge_min: int = 1 << 16,
        dense_fill: float = DENSE_ROW_FILL,
    ) -> None:
        self.n_rows, self.n_cols = _check_shape(n_rows, n_cols)
        if not 0.0 < dense_fill <= 1.0:
            raise ValueError(f"dense_fill must be in (0, 1], got {dense_fill!r}")
        # the kernels for this store's column dtype (None: numpy path), chosen once here
        self._kn = kernels.transition_table(_col_dtype(self.n_cols), use_numba)
        self._numba = self._kn is not None
        self._merge_min = max(1, int(merge_min))
        self._start = np.zeros(self.n_rows, dtype=_I64)
        self._length = np.zeros(self.n_rows, dtype=np.int32)
        self._cap = np.zeros(self.n_rows, dtype=np.int32)
        # 2-byte columns when they fit (M <= 65536): 10 instead of 12 bytes an entry, and
        # the row scans of add_outer read half the memory
        self._cols: np.ndarray = np.empty(0, dtype=_col_dtype(self.n_cols))
        self._vals = np.empty(0, dtype=_F64)
        # used slots, sum of caps, entries, dense rows, slots on free lists, rows skipped
        self._st = np.zeros(6, dtype=_I64)
        # arena block sizes 1, 2, 3, 4, 6, 9, ... (about 1.5x apart) up to n_cols, and the
        # head of each size's free list (-1: empty); the kernel path reuses freed blocks
        sizes = [1, 2, 3, 4]
        while sizes[-1] < self.n_cols:
            sizes.append(sizes[-1] + (sizes[-1] >> 1))
        self._csize = np.array([v for v in sizes if v < self.n_cols] + [self.n_cols], _I64)
        self._fhead = np.full(self._csize.shape[0], -1, dtype=_I64)
        # kernel path: a row holding this many entries when touched becomes a dense row
        # of the pool (n_cols float64); slot[r] is its pool row, -1 while sparse
        self._promote = max(1, int(np.ceil(dense_fill * self.n_cols)))
        self._slot = np.full(self.n_rows, -1, dtype=_I64)
        self._pool = np.zeros((0, self.n_cols), dtype=_F64)
        # the pool's address space, reserved on its first growth when it can be (_reserve):
        # the pool then grows in place, with neither copies nor zero-filling, on huge pages
        self._pool_map: mmap.mmap | None = None
        self._pool_tried = False
        # dense rows handed out when the pool was last put in row order (_relayout), and
        # the rows out of order summed over the add calls since (_relayout_if_due)
        self._in_order = 0
        self._out_of_order = 0
        # kernel path: a full row's lower bound on its entries (0: none) and its updates
        # since the bound was taken; a row whose increments all round away is skipped
        # (transition_kernels' module doc). Derived data: never saved, rebuilt as rows fill.
        self._lb = np.zeros((self.n_rows, 2), dtype=_F64)
        # add_outer_where's selection buffers (rows, xs, cols, svals, info), made on first use
        self._scratch: tuple[np.ndarray, ...] | None = None
        self._longest = 0  # bound on row length for the numpy binary search
        self._touch = np.zeros(self.n_rows, dtype=_I64)  # add_outer call that last grew a row
        self._clock = 0

    # ------------------------------------------------------------------ public interface
    def add_outer(self, rows, xs, cols, svals) -> None:
        """``sum[rows[a], cols[b]] += xs[a] * svals[b]``; rows and cols sorted, unique."""
        rows, xs, cols, svals = _outer_args(self, rows, xs, cols, svals)
        n_c = cols.shape[0]
        if rows.shape[0] == 0 or n_c == 0:
            return
        self._clock += 1
        self._add_rows_sliced(rows, xs, cols, svals)
        self._relayout_if_due()

    def _add_rows_sliced(self, rows, xs, cols, svals) -> None:
        """add_outer's work (checked arguments, clock already advanced), in slices of
        about CHUNK_WORK entry updates. Each row is done whole by one call, and rows are
        independent, so the sums are the same bits as one call. With more than one slice
        the worst-case room is made once first, so the arena grows at most once."""
        n_r, n_c = rows.shape[0], cols.shape[0]
        step = max(1, CHUNK_WORK // n_c)
        if n_r > step:
            self._reserve(rows, n_c)
        for lo in range(0, n_r, step):
            r, x = rows[lo : lo + step], xs[lo : lo + step]
            if not self._numba:
                self._np_add_outer(r, x, cols, svals)
                continue
            a = 0
            while a >= 0:  # the kernel stops at the first row it has no room for
                a = self._kn.add_outer_kernel(
                    self._start,
                    self._length,
                    self._cap,
                    self._cols,
                    self._vals,
                    self._st,
                    r,
                    x,
                    cols,
                    svals,
                    self.n_cols,
                    self._touch,
                    self._clock,
                    self._slot,
                    self._pool,
                    self._promote,
                    a,
                    self._csize,
                    self._fhead,
                    self._lb,
                )
                if a >= 0:
                    self._make_room(r[a:], n_c)
        self._longest = min(self.n_cols, self._longest + n_c)

    def _worst_room(self, rows: np.ndarray, n_c: int) -> tuple[int, int]:
        """(arena slots, dense pool rows) adding ``n_c`` new columns to each of ``rows``
        may need at most (what the add itself reserves, on its path)."""
        if self._numba:
            slots, n_dense = self._kn.room_kernel(
                self._length, self._slot, rows, n_c, self.n_cols, self._promote, self._csize
            )
            return int(slots), int(n_dense)
        need = self._length[rows].astype(_I64) + n_c
        return int(np.minimum(need + (need >> 1) + 4, self.n_cols).sum()), 0

    def _reserve(self, rows: np.ndarray, n_c: int) -> None:
        slots, n_dense = self._worst_room(rows, n_c)
        self._ensure_room(slots)
        if n_dense:
            self._ensure_pool(n_dense)

    def growth_bytes(self, rows, n_c: int) -> int:
        """Most bytes :attr:`nbytes` can grow by when ``add_outer`` adds ``n_c`` columns to
        ``rows`` (sorted, unique; a superset is fine). Read-only; O(len(rows))."""
        rows = _as(rows, _I64)
        if rows.shape[0] == 0 or n_c <= 0:
            return 0
        _check_bounds("rows", rows, self.n_rows)
        n_c = min(int(n_c), self.n_cols)
        slots, n_dense = self._worst_room(rows, n_c)
        grow = 0
        size, used = self._cols.shape[0], int(self._st[0])
        if used + slots > size:
            new = max(used + slots, size + (size >> 4), 1024)
            grow += (new - size) * (self._cols.itemsize + self._vals.itemsize)
        have, busy = self._pool.shape[0], int(self._st[3])
        if busy + n_dense > have:
            new = max(busy + n_dense, have + (have >> 2), 16)
            grow += (new - have) * self.n_cols * self._pool.itemsize
        if self._numba and self._scratch is None:
            grow += 16 * (self.n_rows + self.n_cols) + 16
        return grow

    def add_outer_where(self, x, s, thr: float) -> None:
        """``add_outer`` over the rows with ``x[r] > thr`` and the columns with ``s[k] > thr``.

        ``x`` (n_rows) and ``s`` (n_cols) are float64 arrays with values >= 0, ``thr >= 0``.
        One kernel call on the compiled path (the selection happens inside it).
        """
        x, s = _as(x, _F64), _as(s, _F64)
        if x.shape != (self.n_rows,) or s.shape != (self.n_cols,):
            raise ValueError(f"add_outer_where: x must be ({self.n_rows},), s ({self.n_cols},)")
        thr = float(thr)
        if not thr >= 0.0:
            raise ValueError(f"add_outer_where: thr must be >= 0, got {thr!r}")
        self.add_outer_where_valid(x, s, thr)

    def add_outer_where_valid(
        self,
        x: np.ndarray,
        s: np.ndarray,
        thr: float,
        selected: tuple[np.ndarray, np.ndarray, int] | None = None,
    ) -> None:
        """:meth:`add_outer_where` for arguments known to be right (the model's own
        contiguous float64 arrays, values >= 0, ``thr`` a float >= 0): no checks.

        ``selected = (rows, xs, n)``: ``rows[:n]`` (int64, ascending) are exactly the
        rows with ``x > thr`` and ``xs[:n]`` their values (contiguous buffers of n_rows);
        the compiled path then does not scan x (the bits are the same either way)."""
        if not self._numba:
            # select here, add in slices (same bits: the kernel below selects the same
            # rows and columns, then adds the same way)
            rows, cols = np.flatnonzero(x > thr), np.flatnonzero(s > thr)
            if rows.shape[0] and cols.shape[0]:
                self._clock += 1
                self._add_rows_sliced(rows, x[rows], cols, s[cols])
            return
        if self._scratch is None:
            self._scratch = (
                np.empty(self.n_rows, _I64),
                np.empty(self.n_rows, _F64),
                np.empty(self.n_cols, _I64),
                np.empty(self.n_cols, _F64),
                np.zeros(2, _I64),
            )
        rows, xs, cols, svals, info = self._scratch
        n_given = -1
        if selected is not None:
            rows, xs, n_given = selected
        self._clock += 1
        a = 0
        while a >= 0:
            # the kernel selects, and adds when the selection is at most CHUNK_WORK entry
            # updates (one call, the usual case); a larger one it leaves to the slices
            a = self._kn.add_outer_where_kernel(
                self._start,
                self._length,
                self._cap,
                self._cols,
                self._vals,
                self._st,
                x,
                s,
                thr,
                self.n_cols,
                self._touch,
                self._clock,
                self._slot,
                self._pool,
                self._promote,
                a,
                rows,
                xs,
                cols,
                svals,
                info,
                self._csize,
                self._fhead,
                self._lb,
                CHUNK_WORK,
                n_given,
            )
            if a == -2:
                n_r, n_c = int(info[0]), int(info[1])
                self._add_rows_sliced(rows[:n_r], xs[:n_r], cols[:n_c], svals[:n_c])
                break
            if a >= 0:
                self._make_room(rows[a : info[0]], int(info[1]))
        self._relayout_if_due()

    def max_into(self, out, feats, weights, occ) -> None:
        """``out[j, k] = max(out[j, k], w * (v * (1.0 / (occ[i, j] + 1.0))))`` per stored entry."""
        args = _max_into_args(self, out, feats, weights, occ)
        if args is None:
            return
        _, feats, weights, occ = args
        if self._numba:
            self._kn.max_into_kernel(
                self._start,
                self._length,
                self._cols,
                self._vals,
                out,
                feats,
                weights,
                occ,
                self._slot,
                self._pool,
            )
        else:
            self._np_max_into(out, feats, weights, occ)

    def max_into_where(self, out, s, thr: float, occ) -> None:
        """``max_into`` over the features with ``s[i] > thr`` (thr >= 0), weighted by ``s[i]``."""
        s = _as(s, _F64)
        n_a2 = _check_max_into(self, out, np.zeros(0, _I64), s[:0])
        if s.shape != (self.n_rows // n_a2,):
            raise ValueError(f"max_into_where: s must be ({self.n_rows // n_a2},), got {s.shape}")
        occ = _as(occ, _F64)
        if occ.shape != (s.shape[0], n_a2):
            raise ValueError(f"max_into_where: occ must be ({s.shape[0]}, {n_a2}), got {occ.shape}")
        self.max_into_where_valid(out, s, float(thr), occ)

    def max_into_where_valid(
        self, out: np.ndarray, s: np.ndarray, thr: float, occ: np.ndarray
    ) -> None:
        """:meth:`max_into_where` for arguments known to be right: no checks."""
        if not self._numba:
            feats = np.flatnonzero(s > thr)
            self.max_into(out, feats, s[feats], occ)
            return
        self._kn.max_into_where_kernel(
            self._start,
            self._length,
            self._cols,
            self._vals,
            out,
            s,
            thr,
            occ,
            self._slot,
            self._pool,
        )

    def outcomes(self, s: np.ndarray, thr: float, occ: np.ndarray, n2: int) -> np.ndarray:
        """The outcome prediction (eq 7-8) for the features with ``s_i > thr``: a new
        ``(n2, n_cols)`` array (the model's store interface; ``occ`` is ``(M * n2,)``)."""
        out = np.zeros((n2, self.n_cols))
        self.max_into_where_valid(out, s, thr, occ.reshape(-1, n2))
        return out

    def to_coo(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Stored entries sorted by (row, col): rows int64, cols int64, vals float64.

        24 bytes an entry: for snapshots of big stores prefer :meth:`to_csr` (10-12).
        """
        _, cols, vals = self.to_csr()
        rows = np.repeat(np.arange(self.n_rows, dtype=_I64), self._length)
        return rows, cols.astype(_I64), vals

    def to_csr(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Entries in row order: indptr int64 (n_rows + 1), cols uint16 (n_cols <= 65536)
        or int32, vals float64. Gathered a block of rows at a time, so the only transient
        beyond the result is one block's positions."""
        indptr = np.zeros(self.n_rows + 1, dtype=_I64)
        np.cumsum(self._length, out=indptr[1:])
        nnz = int(indptr[-1])
        cols = np.empty(nnz, dtype=self._cols.dtype)
        vals = np.empty(nnz, dtype=_F64)
        # dense rows count as empty in the arena: their entries are gathered below
        arena_len = np.where(self._slot < 0, self._length, 0).astype(_I64)
        r0 = 0
        while r0 < self.n_rows:
            # rows [r0, r1) hold about _GATHER_BLOCK entries
            r1 = int(np.searchsorted(indptr, indptr[r0] + _GATHER_BLOCK, side="right"))
            r1 = min(self.n_rows, max(r1 - 1, r0 + 1))
            ln = arena_len[r0:r1]
            pos = _ranges(self._start[r0:r1], ln)
            dst = _ranges(indptr[r0:r1], ln)
            cols[dst] = self._cols[pos]
            vals[dst] = self._vals[pos]
            r0 = r1
        dense_rows = np.flatnonzero(self._slot >= 0)
        step = max(1, _GATHER_BLOCK // self.n_cols)
        for b in range(0, dense_rows.shape[0], step):
            rr = dense_rows[b : b + step]
            block = self._pool[self._slot[rr]]
            which, cc = np.nonzero(block)  # row-major: by row, then column
            first = np.cumsum(self._length[rr].astype(_I64)) - self._length[rr]
            dst = indptr[rr][which] + (np.arange(which.shape[0]) - first[which])
            cols[dst] = cc
            vals[dst] = block[which, cc]
        return indptr, cols, vals

    @classmethod
    def from_csr(cls, n_rows, n_cols, indptr, cols, vals, **options) -> SparseTransitions:
        """Inverse of :meth:`to_csr`; bad data raises :class:`SnapshotError`."""
        try:
            n_rows, n_cols = _check_shape(n_rows, n_cols)
        except ValueError as exc:
            raise SnapshotError(f"transitions: {exc}") from None
        indptr = np.asarray(indptr)
        if indptr.ndim != 1 or indptr.dtype.kind not in "iu" or indptr.shape[0] != n_rows + 1:
            raise SnapshotError(
                f"transitions: indptr must be {n_rows + 1} integers, got "
                f"{indptr.dtype} {indptr.shape}"
            )
        lengths = np.diff(indptr)
        if indptr[0] != 0 or np.any(lengths < 0):
            raise SnapshotError("transitions: indptr must start at 0 and never decrease")
        if np.any(lengths > n_cols):
            raise SnapshotError(f"transitions: a row holds more than n_cols={n_cols} entries")
        cols, vals = np.asarray(cols), np.asarray(vals)
        nnz = int(indptr[-1])
        for name, a, kinds in (("cols", cols, "iu"), ("vals", vals, "f")):
            if a.ndim != 1 or a.shape[0] != nnz or a.dtype.kind not in kinds:
                raise SnapshotError(
                    f"transitions: {name} must be {nnz} "
                    f"{'integers' if kinds == 'iu' else 'floats'}, got "
                    f"{a.dtype} {a.shape}"
                )
        if nnz and (int(cols.min()) < 0 or int(cols.max()) >= n_cols):
            raise SnapshotError(f"transitions: a column is outside [0, {n_cols})")
        if nnz > 1:
            # strictly increasing inside each row; a row's first entry may drop
            ok = cols[1:] > cols[:-1]
            firsts = indptr[1:-1][(lengths[1:] > 0) & (indptr[1:-1] > 0)]
            ok[firsts - 1] = True
            bad = np.flatnonzero(~ok)
            if bad.size:
                raise SnapshotError(
                    f"transitions: cols[{bad[0] + 1}] = {cols[bad[0] + 1]} "
                    "is not after the previous column of its row"
                )
        bad = np.flatnonzero(~(np.isfinite(vals) & (vals > 0)))
        if bad.size:
            raise SnapshotError(
                f"transitions: vals[{bad[0]}] = {vals[bad[0]]!r}, expected a finite value > 0"
            )
        t = cls(n_rows, n_cols, **options)
        t._start[:] = indptr[:-1]
        t._length[:] = lengths
        t._cap[:] = lengths
        # fresh copies own their data, so later growth can realloc them in place
        t._cols = cols.astype(_col_dtype(n_cols))
        t._vals = vals.astype(_F64)
        t._st[:3] = nnz
        t._longest = int(lengths.max())
        return t

    @classmethod
    def from_coo(cls, n_rows, n_cols, rows, cols, vals, **options) -> SparseTransitions:
        n_rows, n_cols, rows, cols, vals = _check_coo(n_rows, n_cols, rows, cols, vals)
        t = cls(n_rows, n_cols, **options)
        t._length[:] = np.bincount(rows, minlength=n_rows)
        t._cap[:] = t._length
        np.cumsum(t._length[:-1], out=t._start[1:])
        # fresh arrays from _check_coo own their data, so later growth can realloc them
        t._cols = cols.astype(_col_dtype(n_cols))
        t._vals = vals
        t._st[:3] = rows.shape[0]
        t._longest = int(t._length.max())
        return t

    @property
    def nnz(self) -> int:
        return int(self._st[2])

    @property
    def rows_skipped(self) -> int:
        """Row updates skipped so far because every increment rounded to nothing (kernel
        path; the bits are those of doing them: ``transition_kernels``' module doc)."""
        return int(self._st[5])

    @property
    def nbytes(self) -> int:
        arrs: tuple[np.ndarray, ...] = (
            self._start,
            self._length,
            self._cap,
            self._touch,
            self._cols,
            self._vals,
            self._slot,
            self._pool,
            self._csize,
            self._fhead,
            self._lb,
            *(self._scratch or ()),
        )
        return int(sum(a.nbytes for a in arrs))

    def get(self, r: int, k: int) -> float:
        r, k = int(r), int(k)
        if not (0 <= r < self.n_rows and 0 <= k < self.n_cols):
            raise IndexError(f"({r}, {k}) is outside {self.n_rows} x {self.n_cols}")
        if self._numba:
            return float(
                self._kn.get_kernel(
                    self._start, self._length, self._cols, self._vals, r, k, self._slot, self._pool
                )
            )
        s = int(self._start[r])
        e = s + int(self._length[r])
        p = s + int(np.searchsorted(self._cols[s:e], k))
        return float(self._vals[p]) if p < e and self._cols[p] == k else 0.0

    # ------------------------------------------------------------------ arena management
    def _ensure_room(self, slots: int) -> None:
        size = self._cols.shape[0]
        used = int(self._st[0])
        if used + slots <= size:
            return
        holes = used - int(self._st[1])
        if holes > max(self._merge_min, used >> _HOLE_SHIFT):
            self._compact()
            used = int(self._st[0])
        if used + slots > size:
            size = max(used + slots, size + (size >> 4), 1024)
            # realloc: large blocks are remapped by the allocator, not copied
            _grow(self._cols, size)
            _grow(self._vals, size)

    def _make_room(self, rows: np.ndarray, n_c: int) -> None:
        """Arena and pool room for add_outer of ``n_c`` columns on ``rows``, worst case."""
        slots, n_dense = self._kn.room_kernel(
            self._length, self._slot, rows, n_c, self.n_cols, self._promote, self._csize
        )
        self._ensure_room(slots)
        if n_dense:
            self._ensure_pool(n_dense)

    def _ensure_pool(self, n_dense: int) -> None:
        have = self._pool.shape[0]
        used = int(self._st[3])
        if used + n_dense > have:
            size = max(used + n_dense, have + (have >> 2), 16)
            if self._pool_map is None and not self._pool_tried:
                self._pool_tried = True
                self._pool_map = _reserve(self.n_rows * self.n_cols * 8)
                if self._pool_map is not None:
                    old = self._pool
                    self._pool = self._pool_rows(have)
                    self._pool[:] = old
            if self._pool_map is not None:
                # every row is dense at most once: n_rows rows are the most ever needed
                self._pool = self._pool_rows(min(size, self.n_rows))
            else:
                # realloc; the rows added are zeros (ndarray.resize fills with zeros)
                _grow(self._pool, size)

    def _relayout_if_due(self) -> None:
        """:meth:`_relayout` once the reads it would have made faster have cost as much
        as it costs (a ski-rental rule: at most twice the cost of the best schedule):
        the rows out of order, summed over add calls (one a step for the model), reach
        RELAYOUT_PAYBACK times the dense rows. When rows keep turning dense this
        relayouts about every sqrt(2 * PAYBACK * dense rows / rate) calls; when they stop,
        the last ones are put in order within PAYBACK * dense / out-of-order calls."""
        dense = int(self._st[3])
        self._out_of_order += dense - self._in_order
        if self._out_of_order >= RELAYOUT_PAYBACK * dense and dense > self._in_order:
            self._relayout()

    def _relayout(self) -> None:
        """Put the dense rows in the pool in row order: row r's dense row comes before
        row r2's when r < r2, so one feature's rows (i * (N+2) + j) are one contiguous
        block and the outcome prediction reads each block as one stream, in address
        order (rows turn dense in the order they fill, scattered over the pool). Values
        do not change, only where they are: the bits of every result are the same.

        In place (one row and an index of the dense rows as scratch), each row copied
        once, in slices of about RELAYOUT_STEP_BYTES rows a kernel call. On the compat
        trace (bench/bench_long_traces.py) one prediction at 50,000 steps reads its ~110
        dense rows in ~65-80 us in row order against ~85-105 us scattered; the 7
        relayouts of that trace (when due, ``_relayout_if_due``) take ~60 ms in all.
        """
        n = int(self._st[3])
        self._in_order = n
        self._out_of_order = 0
        if not self._numba or n == 0:
            return
        rows = np.flatnonzero(self._slot >= 0)  # ascending
        src = self._slot[rows]  # the pool row each one holds now
        if rows.shape[0] != n:
            raise AssertionError("dense-row bookkeeping is inconsistent")
        tmp = np.empty(self.n_cols, dtype=_F64)
        state = np.array([0, -1], dtype=_I64)
        budget = max(1, RELAYOUT_STEP_BYTES // (8 * self.n_cols))
        pool = self._pool[:n]
        while not self._kn.permute_rows_kernel(pool, src, tmp, state, budget):
            pass
        self._slot[rows] = np.arange(n, dtype=_I64)

    def _pool_rows(self, n: int) -> np.ndarray:
        """The first ``n`` rows of the pool's reserved mapping (never-touched pages read
        as zeros, so rows not handed out yet are zeros, as ``resize`` would make them)."""
        assert self._pool_map is not None
        return np.frombuffer(self._pool_map, dtype=_F64, count=n * self.n_cols).reshape(
            n, self.n_cols
        )

    def _compact(self) -> None:
        # every hole closes, free blocks included
        self._fhead[:] = -1
        self._st[4] = 0
        live = np.flatnonzero(self._cap)
        order = live[np.argsort(self._start[live], kind="stable")]
        recent = self._clock - _HOT_CALLS
        if self._numba:
            self._kn.compact_kernel(
                self._start,
                self._length,
                self._cap,
                self._cols,
                self._vals,
                order,
                self._st,
                self._touch,
                recent,
            )
            return
        cold = order[self._touch[order] < recent]
        self._cap[cold] = self._length[cold]
        w = 0
        for r in order.tolist():
            s, ln = int(self._start[r]), int(self._length[r])
            if s != w:  # overlapping slices: numpy copies through a buffer when needed
                self._cols[w : w + ln] = self._cols[s : s + ln]
                self._vals[w : w + ln] = self._vals[s : s + ln]
                self._start[r] = w
            w += int(self._cap[r])
        self._st[0] = self._st[1] = w

    # ------------------------------------------------------------------ numpy path
    def _np_find(self, rr: np.ndarray, cc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Vectorised lower bound of cc within row rr: (arena position, found)."""
        lo = self._start[rr]
        end = lo + self._length[rr]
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
        n_r, n_c = rows.shape[0], cols.shape[0]
        rr = np.repeat(rows, n_c)
        cc = np.tile(cols, n_r)
        inc = (xs[:, None] * svals[None, :]).ravel()
        pos, found = self._np_find(rr, cc)
        self._vals[pos[found]] += inc[found]
        new = ~found & (inc != 0.0)
        if not new.any():
            return
        ins = pos[new] - self._start[rr[new]]  # in-row offsets survive a compaction
        k_row = new.reshape(n_r, n_c).sum(axis=1)
        touched = k_row > 0
        tr, k = rows[touched], k_row[touched].astype(_I64)
        ln = self._length[tr].astype(_I64)
        need = ln + k
        nc = np.minimum(need + (need >> 1) + 4, self.n_cols)
        self._ensure_room(int(nc.sum()))  # worst case: a compaction trims every cap
        reloc = need > self._cap[tr]
        old_start = self._start[tr]  # read after a possible compaction
        base = old_start.copy()
        if reloc.any():
            used = int(self._st[0])
            rc = nc[reloc]
            base[reloc] = used + np.cumsum(rc) - rc
            self._st[0] = used + int(rc.sum())
            self._st[1] += int((rc - self._cap[tr[reloc]]).sum())
            self._cap[tr[reloc]] = rc
        # old entries of the touched rows move up past the new entries placed before them
        src = _ranges(old_start, ln)
        row_of = np.repeat(np.arange(tr.shape[0]), ln)
        new_keys = rr[new] * self.n_cols + cc[new]  # sorted: rows then cols ascending
        first_new = np.cumsum(k) - k
        old_keys = tr[row_of] * self.n_cols + self._cols[src]
        before = np.searchsorted(new_keys, old_keys) - first_new[row_of]
        dest_old = base[row_of] + (src - old_start[row_of]) + before
        nrow = np.repeat(np.arange(tr.shape[0]), k)
        rank = np.arange(new_keys.shape[0]) - first_new[nrow]
        dest_new = base[nrow] + ins + rank
        moved_c, moved_v = self._cols[src], self._vals[src]  # gathered copies: safe in place
        self._cols[dest_old] = moved_c
        self._vals[dest_old] = moved_v
        self._cols[dest_new] = cc[new]
        self._vals[dest_new] = 0.0 + inc[new]
        self._start[tr] = base
        self._length[tr] = need
        self._touch[tr] = self._clock
        self._st[2] += int(k.sum())

    def _np_max_into(self, out, feats, weights, occ) -> None:
        n_a2 = out.shape[0]
        r = (feats[:, None] * n_a2 + np.arange(n_a2)).ravel()
        ln = self._length[r].astype(_I64)
        tot = int(ln.sum())
        if tot == 0:
            return
        rep = np.repeat(np.arange(r.shape[0]), ln)
        pos = _ranges(self._start[r], ln)
        d = (1.0 / (occ[feats] + 1.0)).ravel()[rep]
        t = np.repeat(weights, n_a2)[rep] * (self._vals[pos] * d)
        flat = out.reshape(-1)
        np.maximum.at(
            flat, np.tile(np.arange(n_a2), feats.shape[0])[rep] * self.n_cols + self._cols[pos], t
        )


#: ndarray.resize zero-fills what it adds while holding the GIL (hundreds of ms for a
#: few hundred MB): grow in steps of about this many bytes, offering the GIL in between.
GROW_STEP_BYTES = 16 << 20


def _grow(a: np.ndarray, n: int) -> None:
    """``a.resize`` to ``n`` rows (in place, zeros added), in steps of GROW_STEP_BYTES."""
    row = max(1, a.itemsize * (a.shape[1] if a.ndim == 2 else 1))
    step = max(1, GROW_STEP_BYTES // row)
    have = a.shape[0]
    while have < n:
        have = min(n, have + step)
        a.resize((have, *a.shape[1:]), refcheck=False)


#: A pool of at least this many bytes (n_rows x n_cols float64, every row dense) is reserved
#: at once as address space (``_reserve``); a smaller one grows with ``resize``.
RESERVE_MIN_BYTES = 4 << 20
#: ... and of at most this many (address space only: pages are mapped as rows are used).
RESERVE_MAX_BYTES = 1 << 40
_MAP_NORESERVE = 0x4000  # <sys/mman.h> on Linux (Python's mmap module does not name it)


def _reserve(n_bytes: int) -> mmap.mmap | None:
    """An anonymous, zero, private mapping of ``n_bytes`` advised to use transparent huge
    pages, or None where that cannot be had (then the pool grows with ``resize``).

    Why: the dense rows of the pool are most of a long trace's table (77 of 92 MB on the
    compat trace at 10,000 steps) and each step reads ~120 of them at scattered places;
    on 4 KiB pages nearly every row read is also a TLB miss. numpy advises huge pages
    for the arrays it allocates but not for those ``resize`` reallocates, and a
    reallocation that moves the data splits huge pages anyway. A reservation made once
    never moves: pages are mapped (zeros, 2 MiB at a time where the kernel can) only as
    rows are written, so memory use is that of the rows handed out, as before.

    Linux only (``MAP_NORESERVE``: the address space is not charged as memory); not
    with an address-space limit (``RLIMIT_AS``), which the reservation would use up.
    """
    if not (RESERVE_MIN_BYTES <= n_bytes <= RESERVE_MAX_BYTES) or not sys.platform.startswith(
        "linux"
    ):
        return None
    try:
        import resource

        if resource.getrlimit(resource.RLIMIT_AS)[0] != resource.RLIM_INFINITY:
            return None
        flags = mmap.MAP_PRIVATE | mmap.MAP_ANONYMOUS | _MAP_NORESERVE
        mm = mmap.mmap(-1, n_bytes, flags=flags, prot=mmap.PROT_READ | mmap.PROT_WRITE)
    except (ImportError, OSError, ValueError, OverflowError):
        return None
    try:
        mm.madvise(mmap.MADV_HUGEPAGE)
    except (AttributeError, OSError):
        pass  # still reserved: the pool grows in place, on 4 KiB pages
    return mm


def _ranges(starts: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """Concatenated ``arange(s, s + n)`` for each (s, n), as int64 positions."""
    tot = int(lengths.sum())
    if tot == 0:
        return np.empty(0, dtype=_I64)
    offs = np.cumsum(lengths) - lengths
    return np.arange(tot, dtype=_I64) + np.repeat(starts - offs, lengths)


def warm_up() -> None:
    """Compile (or load from cache) the numba kernels now rather than on the first step."""
    if not kernels.transition_table():
        return
    t = SparseTransitions(4, 3, merge_min=1)
    one = np.ones(1)
    for r in (0, 1):
        t.add_outer(np.array([r, 3]), np.ones(2), np.array([1]), one)
    t.max_into(np.zeros((2, 3)), np.array([0, 1]), np.ones(2), np.zeros((2, 2)))
    t.get(0, 1)
    t.to_coo()
