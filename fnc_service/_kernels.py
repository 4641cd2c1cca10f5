"""Numba kernels behind :class:`fnc_service.transitions.SparseTransitions` (optional).

Importing this module imports numba; :mod:`fnc_service.transitions` falls back to its
pure-numpy path when that fails or when ``FNC_NO_NUMBA=1`` is set.

Layout (a "gapped CSR", see ``transitions.py``): row r holds ``length[r]`` entries at
``acols/avals[start[r] : start[r] + length[r]]`` inside a block of ``cap[r]`` slots of one
arena; the first ``nsorted[r]`` are sorted by column, the rest (a short tail of recent
insertions) are not. ``st`` = [used, sum of caps, sum of lengths]: arena slots handed out,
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
           "get_kernel", "flush_kernel", "new_cap", "dense_add_outer_kernel",
           "dense_max_into_kernel"]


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


@njit(cache=True, inline="always")
def tail_limit(ns):
    # New entries are appended unsorted after a row's sorted head and merged in once
    # the tail passes this size: most steps then only append (shifting half of every
    # touched row each step cost more than scanning a short tail for misses; 15% less
    # add_outer time on the drifting-bins trace).
    return 16 + (ns >> 4)


@njit(cache=True)
def merge_tail(acols, avals, s, ns, ln, buf_c, buf_v):
    """Sort the unsorted tail a[s+ns : s+ln] and merge it into the sorted head in place."""
    t = ln - ns
    for u in range(t):
        buf_c[u] = acols[s + ns + u]
        buf_v[u] = avals[s + ns + u]
    for u in range(1, t):
        kc = buf_c[u]
        vv = buf_v[u]
        q = u
        while q > 0 and buf_c[q - 1] > kc:
            buf_c[q] = buf_c[q - 1]
            buf_v[q] = buf_v[q - 1]
            q -= 1
        buf_c[q] = kc
        buf_v[q] = vv
    w = s + ln - 1
    p = s + ns - 1
    u = t - 1
    while u >= 0:
        if p >= s and acols[p] > buf_c[u]:
            acols[w] = acols[p]
            avals[w] = avals[p]
            p -= 1
        else:
            acols[w] = buf_c[u]
            avals[w] = buf_v[u]
            u -= 1
        w -= 1


@njit(cache=True)
def add_outer_kernel(start, length, nsorted, cap, acols, avals, st, rows, xs, cols, svals,
                     n_cols, touch, clock):
    """sum[rows[a], cols[b]] += xs[a] * svals[b]; the arena has room_kernel() free slots.

    Row r is ``[sorted head of nsorted[r] entries | unsorted tail]``; a full row moves
    to the end of the arena (st[0]) with slack, leaving a hole.
    """
    n_c = cols.shape[0]
    new = np.empty(n_c, dtype=np.bool_)
    incs = np.empty(n_c, dtype=np.float64)
    buf_c = np.empty(64, dtype=acols.dtype)
    buf_v = np.empty(64, dtype=np.float64)
    n_r = rows.shape[0]
    for a in range(n_r):
        r = rows[a]
        xa = xs[a]
        s = start[r]
        ln = length[r]
        e = s + ln
        ns = nsorted[r]
        ms = s + ns
        if a + 2 < n_r:
            _prefetch_row(acols, avals, start[rows[a + 2]], length[rows[a + 2]])
        lo = s
        n_new = 0
        for b in range(n_c):
            c = cols[b]
            inc = xa * svals[b]
            # cols are sorted, so each search of the head starts where the last one ended
            p = _find(acols, lo, ms, c, n_c - b)
            if p < ms and acols[p] == c:
                avals[p] += inc
                lo = p + 1
                new[b] = False
                continue
            lo = p
            q = ms
            while q < e and acols[q] != c:
                q += 1
            if q < e:
                avals[q] += inc
                new[b] = False
            else:
                # an underflowed product creates nothing: a dense store still reads 0.0
                new[b] = inc != 0.0
                n_new += new[b]
                incs[b] = inc
        if n_new == 0:
            continue
        need = ln + n_new
        if need > cap[r]:
            nc = new_cap(need, n_cols)
            w = st[0]
            for q in range(ln):
                acols[w + q] = acols[s + q]
                avals[w + q] = avals[s + q]
            start[r] = w
            s = w
            e = s + ln
            st[0] += nc
            st[1] += nc - cap[r]
            cap[r] = nc
        w = e
        for b in range(n_c):
            if new[b]:
                acols[w] = cols[b]
                avals[w] = 0.0 + incs[b]
                w += 1
        length[r] = need
        if need - ns > tail_limit(ns):
            t = need - ns
            if t > buf_c.shape[0]:
                buf_c = np.empty(2 * t, dtype=acols.dtype)
                buf_v = np.empty(2 * t, dtype=np.float64)
            merge_tail(acols, avals, s, ns, need, buf_c, buf_v)
            nsorted[r] = need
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
def get_kernel(start, length, nsorted, acols, avals, r, k):
    s = start[r]
    ms = s + nsorted[r]
    p = _lower_bound(acols, s, ms, k)
    if p < ms and acols[p] == k:
        return avals[p]
    for q in range(ms, s + length[r]):
        if acols[q] == k:
            return avals[q]
    return 0.0


@njit(cache=True)
def flush_kernel(start, length, nsorted, acols, avals):
    """Merge every row's tail into its head (rows sorted again, contents unchanged)."""
    buf_c = np.empty(64, dtype=acols.dtype)
    buf_v = np.empty(64, dtype=np.float64)
    for r in range(start.shape[0]):
        t = length[r] - nsorted[r]
        if t == 0:
            continue
        if t > buf_c.shape[0]:
            buf_c = np.empty(2 * t, dtype=acols.dtype)
            buf_v = np.empty(2 * t, dtype=np.float64)
        merge_tail(acols, avals, start[r], nsorted[r], length[r], buf_c, buf_v)
        nsorted[r] = length[r]


@njit(cache=True)
def max_into_kernel(start, length, acols, avals, out, feats, weights, occ):
    """out[j, k] = max(out[j, k], w * (v * (1.0 / (occ[i, j] + 1.0)))) over stored entries."""
    n_a2 = out.shape[0]
    n_f = feats.shape[0]
    for n in range(n_f):
        i = feats[n]
        w = weights[n]
        for j in range(n_a2):
            r = i * n_a2 + j
            d = 1.0 / (occ[i, j] + 1.0)  # one division a row, not one an entry
            s = start[r]
            if j + 1 < n_a2:
                _prefetch_row(acols, avals, start[r + 1], length[r + 1])
            elif n + 1 < n_f:
                nr = feats[n + 1] * n_a2
                _prefetch_row(acols, avals, start[nr], length[nr])
            for p in range(s, s + length[r]):
                k = acols[p]
                t = w * (avals[p] * d)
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
            d = 1.0 / (occ[i, j] + 1.0)
            for k in range(n_cols):
                t = w * (a[r, k] * d)
                o = out[j, k]
                out[j, k] = t if t > o else o
