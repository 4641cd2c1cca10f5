"""Numba kernels behind :class:`fnc_service.transitions.SparseTransitions` (optional).

Importing this module imports numba; :mod:`fnc_service.transitions` falls back to its
pure-numpy path when that fails or when ``FNC_NO_NUMBA=1`` is set.

Layout (a "gapped CSR", see ``transitions.py``): row r holds ``length[r]`` entries sorted
by column at ``acols/avals[start[r] : start[r] + length[r]]`` inside a block of ``cap[r]``
slots of one arena. ``st`` = [used, sum of caps, sum of lengths]: arena slots handed out,
slots owned by rows (the rest of ``used`` is holes left by relocated rows), stored entries.
Kernels never allocate arena space: Python grows the arena (realloc) beforehand.
"""

from __future__ import annotations

import numpy as np
from llvmlite import ir
from numba import njit, types
from numba.core import cgutils
from numba.extending import intrinsic

__all__ = ["room_kernel", "add_outer_kernel", "max_into_kernel", "compact_kernel",
           "get_kernel", "new_cap", "dense_add_outer_kernel", "dense_max_into_kernel"]


@intrinsic
def _prefetch(typingctx, arr, idx):
    """Hint the CPU to load ``arr[idx]``'s cache line (llvm.prefetch; never faults)."""
    sig = types.void(arr, idx)

    def codegen(context, builder, signature, args):
        ary = context.make_array(signature.args[0])(context, builder, args[0])
        i8p, i32 = ir.IntType(8).as_pointer(), ir.IntType(32)
        fn = cgutils.get_or_insert_function(
            builder.module, ir.FunctionType(ir.VoidType(), [i8p, i32, i32, i32]),
            "llvm.prefetch")
        ptr = builder.bitcast(builder.gep(ary.data, [args[1]]), i8p)
        # read, high temporal locality, data cache
        builder.call(fn, [ptr, ir.Constant(i32, 0), ir.Constant(i32, 3), ir.Constant(i32, 1)])
        return context.get_dummy_value()

    return sig, codegen


@njit(cache=True, inline="always")
def _prefetch_row(acols, avals, s, ln):
    # Rows lie scattered over a large arena, so each step's reads are mostly cache misses
    # at row starts; asking for the next row while working on this one overlaps them
    # (measured 1.6x on scattered 3 KB reads here).
    for z in range(0, ln, 16):
        _prefetch(acols, s + z)
    for z in range(0, ln, 8):
        _prefetch(avals, s + z)


@njit(cache=True, inline="always")
def new_cap(need, n_cols):
    # 1.5x growth: fewer relocations (each leaves a hole) for a little slack in hot rows
    c = need + (need >> 1) + 4
    return c if c < n_cols else n_cols


@njit(cache=True, inline="always")
def _lower_bound(a, lo, hi, x):
    while lo < hi:
        mid = (lo + hi) >> 1
        if a[mid] < x:
            lo = mid + 1
        else:
            hi = mid
    return lo


@njit(cache=True, inline="always")
def _find(a, lo, hi, x, remaining):
    """Lower bound of x in a[lo:hi] when ``remaining`` sorted keys are still to be found.

    Rows are read from memory anyway, so for short gaps between keys a linear scan
    (predictable branches, sequential loads) beats binary search (measured: ~25% faster
    on the drifting-bins trace, equal on the compat one).
    """
    if hi - lo <= 16 * remaining:
        while lo < hi and a[lo] < x:
            lo += 1
        return lo
    return _lower_bound(a, lo, hi, x)


@njit(cache=True)
def room_kernel(length, rows, n_c, n_cols):
    """Arena slots add_outer may need in the worst case (every row relocated)."""
    total = 0
    for a in range(rows.shape[0]):
        total += new_cap(length[rows[a]] + n_c, n_cols)
    return total


@njit(cache=True)
def add_outer_kernel(start, length, cap, acols, avals, st, rows, xs, cols, svals, n_cols,
                     touch, clock):
    """sum[rows[a], cols[b]] += xs[a] * svals[b]; the arena has room_kernel() free slots."""
    n_c = cols.shape[0]
    pos = np.empty(n_c, dtype=np.int64)
    new = np.empty(n_c, dtype=np.bool_)
    incs = np.empty(n_c, dtype=np.float64)
    n_r = rows.shape[0]
    for a in range(n_r):
        r = rows[a]
        xa = xs[a]
        s = start[r]
        e = s + length[r]
        if a + 2 < n_r:
            # two rows ahead: a row's work is shorter than a miss to memory under load
            _prefetch_row(acols, avals, start[rows[a + 2]], length[rows[a + 2]])
        lo = s
        n_new = 0
        for b in range(n_c):
            c = cols[b]
            inc = xa * svals[b]
            # cols are sorted, so each search starts where the previous one stopped
            p = _find(acols, lo, e, c, n_c - b)
            if p < e and acols[p] == c:
                avals[p] += inc
                lo = p + 1
                new[b] = False
            else:
                lo = p
                # an underflowed product creates nothing: a dense store still reads 0.0
                new[b] = inc != 0.0
                n_new += new[b]
            pos[b] = p
            incs[b] = inc
        if n_new == 0:
            continue
        need = e - s + n_new
        if need <= cap[r]:
            # room in the row's block: shift the tail up, inserting from the back
            k = n_new
            hi = e
            for b in range(n_c - 1, -1, -1):
                if not new[b]:
                    continue
                ip = pos[b]
                for q in range(hi - 1, ip - 1, -1):
                    acols[q + k] = acols[q]
                    avals[q + k] = avals[q]
                acols[ip + k - 1] = cols[b]
                avals[ip + k - 1] = 0.0 + incs[b]
                k -= 1
                hi = ip
        else:
            nc = new_cap(need, n_cols)
            w = st[0]
            start[r] = w
            st[0] += nc
            st[1] += nc - cap[r]
            cap[r] = nc
            q = s
            for b in range(n_c):
                if not new[b]:
                    continue
                ip = pos[b]
                while q < ip:
                    acols[w] = acols[q]
                    avals[w] = avals[q]
                    w += 1
                    q += 1
                acols[w] = cols[b]
                avals[w] = 0.0 + incs[b]
                w += 1
            while q < e:
                acols[w] = acols[q]
                avals[w] = avals[q]
                w += 1
                q += 1
        length[r] = need
        touch[r] = clock
        st[2] += n_new


@njit(cache=True)
def compact_kernel(start, length, cap, acols, avals, order, st, touch, recent):
    """Close holes: rows in ``order`` (by start) slide down to be contiguous.

    Rows not grown since call ``recent`` also lose their slack (cap = length); hot rows
    keep it, or they would move again, leaving new holes, at their next insertion.
    Every row moves to a lower (or equal) position, so copying front to back is safe.
    """
    w = 0
    for n in range(order.shape[0]):
        r = order[n]
        s = start[r]
        ln = length[r]
        if s != w:
            for q in range(ln):
                acols[w + q] = acols[s + q]
                avals[w + q] = avals[s + q]
            start[r] = w
        if touch[r] < recent:
            cap[r] = ln
        w += cap[r]
    st[0] = w
    st[1] = w


@njit(cache=True)
def get_kernel(start, length, acols, avals, r, k):
    s = start[r]
    e = s + length[r]
    p = _lower_bound(acols, s, e, k)
    if p < e and acols[p] == k:
        return avals[p]
    return 0.0


@njit(cache=True)
def max_into_kernel(start, length, acols, avals, out, feats, weights, occ):
    """out[j, k] = max(out[j, k], w * (v / (occ[i, j] + 1.0))) over stored entries."""
    n_a2 = out.shape[0]
    n_f = feats.shape[0]
    for n in range(n_f):
        i = feats[n]
        w = weights[n]
        for j in range(n_a2):
            r = i * n_a2 + j
            d = occ[i, j] + 1.0
            s = start[r]
            if j + 1 < n_a2:
                _prefetch_row(acols, avals, start[r + 1], length[r + 1])
            elif n + 1 < n_f:
                nr = feats[n + 1] * n_a2
                _prefetch_row(acols, avals, start[nr], length[nr])
            for p in range(s, s + length[r]):
                k = acols[p]
                t = w * (avals[p] / d)
                # a select, not a branch: which of the two wins is a coin toss (2x faster)
                o = out[j, k]
                out[j, k] = t if t > o else o


@njit(cache=True)
def dense_add_outer_kernel(a, rows, xs, cols, svals):
    """DenseTransitions.add_outer: same products, same += as the numpy fancy-index path."""
    for ia in range(rows.shape[0]):
        r = rows[ia]
        x = xs[ia]
        for b in range(cols.shape[0]):
            a[r, cols[b]] += x * svals[b]


@njit(cache=True)
def dense_max_into_kernel(a, out, feats, weights, occ):
    """DenseTransitions.max_into: absent entries read 0.0, as in the numpy path."""
    n_a2 = out.shape[0]
    n_cols = out.shape[1]
    for n in range(feats.shape[0]):
        i = feats[n]
        w = weights[n]
        for j in range(n_a2):
            r = i * n_a2 + j
            d = occ[i, j] + 1.0
            for k in range(n_cols):
                t = w * (a[r, k] / d)
                o = out[j, k]
                out[j, k] = t if t > o else o
