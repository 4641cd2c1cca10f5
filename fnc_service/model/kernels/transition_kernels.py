"""Numba kernels behind :class:`fnc_service.model.transitions.SparseTransitions` (optional).

Importing this module imports numba; :mod:`fnc_service.model.transitions` falls back to its
pure-numpy path when that fails or when ``FNC_NO_NUMBA=1`` is set.

Layout (a "gapped CSR", see ``transitions.py``): row r holds ``length[r]`` entries at
``acols/avals[start[r] : start[r] + length[r]]`` inside a block of ``cap[r]`` slots of one
arena, sorted by column. A row with ``slot[r] >= 0`` lives instead in row ``slot[r]`` of the
``dense`` pool (n_cols float64, 0.0 = absent; ``length[r]`` still counts its entries,
``cap[r]`` is 0). ``st`` = [used, sum of caps, sum of lengths, dense rows handed out,
slots on free lists]: arena slots handed out, slots owned by rows (the rest of ``used``
is holes left by relocated rows), stored entries. Blocks come in size classes ``csize``
(about 1.5x apart); a block a row leaves goes on its class's free list (``fhead``) and
the next row that grows into that class reuses it, so relocations leave few holes for
compactions to close. Kernels never allocate: Python grows the arena and the pool
(realloc) beforehand. ``st[5]`` counts the rows an outer product skipped (below).

Rows whose update is exactly nothing are skipped: ``lb[r, 0] > 0`` means row r is full
(all n_cols entries stored, so a dense row) and every entry is >= ``lb[r, 0]`` (entries
only grow, so a bound once true stays true). For an increment ``inc = x * s`` with
``s <= smax``, rounding is monotone, so ``inc <= fl(x * smax)``; when
``fl(x * smax) * 2**54 < lb`` (the scaling is exact), ``inc`` is below ``entry * 2**-54``,
less than half an ulp of the entry, and ``entry + inc`` rounds to ``entry``: the row's
update changes no bit and is not done (nor its memory read). ``lb[r, 1]`` counts the
row's updates since the bound was last taken; every ``LB_REFRESH``-th one takes it again
(the entries grew), reading the row once.

Prefetching. The table is far larger than the caches and a step reads it at scattered
places, so the kernels ask for rows ahead of use (``llvm.prefetch``, a hint: it changes
no value). The outcome prediction streams ~120 rows of 8 KB a step on the compat
trace; asked for into L1 (``_prefetch``, x86 ``prefetcht0``) a whole row evicts itself
from the 32 KiB L1 before it is read, so those rows are asked for into L2
(``_prefetch_l2``, ``prefetcht1``) one row at a time, ``MAX_AHEAD`` rows ahead, and the
bookkeeping of their rows (slot, start, length, occ) ``FEAT_AHEAD`` features ahead.
Measured on that trace at 10,000 steps, one prediction with fresh inputs: 136-164 us
asking for a whole feature's rows into L1, 92-98 us asking into L2 a row at a time,
~68 us with the pool on huge pages as well (``transitions._reserve``); in the same
process, alternating call by call, the bookkeeping prefetch took 111 us to 107 us.
A dense row that directly follows, in the pool, the row read before it (the store keeps
its dense rows in row order, ``SparseTransitions._relayout``) is not asked for: the
hardware's stream prefetcher already follows it, and asking was measured no faster.
``add_outer`` asks for a row's cells ``ADD_AHEAD`` rows ahead and for the row's
bookkeeping ``META_AHEAD`` rows ahead (it must be read before the row can be asked for).
"""

from __future__ import annotations

import numpy as np
from llvmlite import ir
from numba import njit, types
from numba.core import cgutils
from numba.extending import intrinsic

#: 2**54: an increment below entry / 2**54 is less than half an ulp of the entry
TWO54 = 18014398509481984.0
#: A full row's lower bound is taken again after this many updates of the row
LB_REFRESH = 32
#: Rows ahead of the one worked on that the outcome prediction asks for (into L2)
MAX_AHEAD = 2
#: Features ahead whose rows' bookkeeping the outcome prediction asks for
FEAT_AHEAD = 3
#: Rows ahead of the one worked on that add_outer asks for
ADD_AHEAD = 2
#: Rows ahead whose bookkeeping add_outer asks for (it must be there to ask for the row)
META_AHEAD = 8

__all__ = [
    "room_kernel",
    "add_outer_kernel",
    "add_outer_where_kernel",
    "max_into_kernel",
    "max_into_where_kernel",
    "compact_kernel",
    "get_kernel",
    "permute_rows_kernel",
]


def _prefetch_codegen(locality: int):
    """llvm.prefetch of ``arr[idx]``'s cache line: a read, temporal ``locality`` 0-3, data
    cache (x86: 3 is prefetcht0, into L1; 2 is prefetcht1, into L2). Never faults."""

    def codegen(context, builder, signature, args):
        ary = context.make_array(signature.args[0])(context, builder, args[0])
        i8p, i32 = ir.IntType(8).as_pointer(), ir.IntType(32)
        fn = cgutils.get_or_insert_function(
            builder.module, ir.FunctionType(ir.VoidType(), [i8p, i32, i32, i32]), "llvm.prefetch"
        )
        ptr = builder.bitcast(builder.gep(ary.data, [args[1]]), i8p)
        const = [ir.Constant(i32, 0), ir.Constant(i32, locality), ir.Constant(i32, 1)]
        builder.call(fn, [ptr, *const])
        return context.get_dummy_value()

    return codegen


# Two intrinsics, one for each hint, sharing their code generation.
@intrinsic
def _prefetch(typingctx, arr, idx):
    """Hint the CPU to load ``arr[idx]``'s cache line into L1, for the few lines a step is
    about to use."""
    return types.void(arr, idx), _prefetch_codegen(3)


@intrinsic
def _prefetch_l2(typingctx, arr, idx):
    """Hint the CPU to load ``arr[idx]``'s cache line into L2 (not L1), for streams: a
    whole row asked for into the 32 KiB L1 evicts itself before it is read (module doc,
    "Prefetching")."""
    return types.void(arr, idx), _prefetch_codegen(2)


@njit(cache=True, error_model="numpy", inline="always")
def _prefetch_row(acols, avals, s, ln):
    # Rows lie scattered over a large arena, so each step's reads are mostly cache misses
    # at row starts; asking for the next row while working on this one overlaps them
    # (measured 1.6x on scattered 3 KB reads here).
    for z in range(0, ln, 16):
        _prefetch(acols, s + z)
    for z in range(0, ln, 8):
        _prefetch(avals, s + z)


@njit(cache=True, error_model="numpy", inline="always")
def _prefetch_row_l2(acols, avals, s, ln):
    for z in range(0, ln, 32):  # 2-byte columns: 32 a line (4-byte: 16, every other line)
        _prefetch_l2(acols, s + z)
    for z in range(0, ln, 8):
        _prefetch_l2(avals, s + z)


@njit(cache=True, error_model="numpy")
def size_class(csize, want):
    """Index of the smallest block size >= want (csize ascends to n_cols, want <= n_cols)."""
    ci = 0
    while csize[ci] < want:
        ci += 1
    return ci


@njit(cache=True, error_model="numpy")
def grow_class(csize, need, n_cols):
    """The size class a row relocates to when it needs ``need`` slots: >= 25% slack."""
    want = need + (need >> 2) + 1
    return size_class(csize, want if want < n_cols else n_cols)


@njit(cache=True, error_model="numpy")
def free_block(avals, st, csize, fhead, s, cap):
    """Put the block [s, s + cap) on the free list of the largest class that fits in it.

    A free block's first value slot holds the next free block's start (exact as a
    float64: arena positions are far below 2**53); the rest of the block is a hole
    until it is reused.
    """
    ci = size_class(csize, np.int64(cap))
    if csize[ci] > cap:
        ci -= 1
    avals[s] = float(fhead[ci])
    fhead[ci] = s
    st[4] += csize[ci]


# Indices below are cast to unsigned where numba cannot see they are >= 0: a signed
# index gets a negative-index fix-up on every access, which keeps LLVM from turning
# copy loops into memmove and costs ~1.4x on the scatter loops (measured 10x on moves).
@njit(cache=True, error_model="numpy", inline="always")
def _copy_up(acols, avals, src, dst, n):
    """a[dst:dst+n] = a[src:src+n] for dst <= src or disjoint ranges."""
    us, ud = np.uint64(src), np.uint64(dst)
    for u in range(n):
        acols[ud + np.uint64(u)] = acols[us + np.uint64(u)]
    for u in range(n):
        avals[ud + np.uint64(u)] = avals[us + np.uint64(u)]


@njit(cache=True, error_model="numpy", inline="always")
def _move_up(acols, avals, lo, hi, shift):
    """a[lo+shift:hi+shift] = a[lo:hi] for shift >= 0 (overlapping: copied from the top)."""
    ush = np.uint64(shift)
    for u in range(hi - lo):
        q = np.uint64(hi - 1 - u)
        acols[q + ush] = acols[q]
    for u in range(hi - lo):
        q = np.uint64(hi - 1 - u)
        avals[q + ush] = avals[q]


@njit(cache=True, error_model="numpy", inline="always")
def _lower_bound(a, lo, hi, x):
    while lo < hi:
        mid = (lo + hi) >> 1
        if a[np.uint64(mid)] < x:
            lo = mid + 1
        else:
            hi = mid
    return lo


@njit(cache=True, error_model="numpy", inline="always")
def _find(a, lo, hi, x, remaining):
    """Lower bound of x in a[lo:hi] when ``remaining`` sorted keys are still to be found.

    Rows are read from memory anyway, so for short gaps between keys a linear scan
    (predictable branches, sequential loads) beats binary search (measured: ~25% faster
    on the drifting-bins trace, equal on the compat one).
    """
    if hi - lo <= 16 * remaining:
        while lo < hi and a[np.uint64(lo)] < x:
            lo += 1
        return lo
    return _lower_bound(a, lo, hi, x)


@njit(cache=True, error_model="numpy")
def room_kernel(length, slot, rows, n_c, n_cols, promote, csize):
    """(arena slots, dense rows) add_outer may need in the worst case: every sparse row
    relocated to fresh space, every row that reached ``promote`` entries turned dense."""
    total = 0
    dense = 0
    for a in range(rows.shape[0]):
        r = rows[a]
        if slot[r] >= 0:
            continue
        if length[r] >= promote:
            dense += 1
        else:
            total += csize[grow_class(csize, np.int64(length[r] + n_c), n_cols)]
    return total, dense


@njit(cache=True, error_model="numpy")
def _to_dense(start, length, cap, acols, avals, st, slot, dense, r, csize, fhead):
    """Move row r's entries into the next free dense row; its arena block is freed."""
    sl = st[3]
    st[3] += 1
    slot[r] = sl
    s = start[r]
    for p in range(s, s + length[r]):
        dense[sl, acols[p]] = avals[p]  # dense rows start as zeros: never handed out before
    if cap[r] > 0:
        free_block(avals, st, csize, fhead, s, cap[r])
    st[1] -= cap[r]
    cap[r] = 0
    start[r] = 0
    return sl


@njit(cache=True, error_model="numpy", inline="always")
def _prefetch_add_row(rows, xs, a, smax, lb, slot, start, length, acols, avals, flat, cols, n_cols):
    """Ask for what add_outer will touch in row ``rows[a]``: nothing if it will be
    skipped, a sparse row whole, a dense row's cells of ``cols`` only."""
    r = rows[a]
    b = lb[r, 0]
    if b > 0.0 and (xs[a] * smax) * TWO54 < b:
        return  # that row will be skipped: nothing to fetch
    sl = slot[r]
    if sl < 0:
        _prefetch_row(acols, avals, start[r], length[r])
    else:
        base = sl * n_cols
        for c in range(cols.shape[0]):
            _prefetch(flat, base + cols[c])


@njit(cache=True, error_model="numpy", inline="always")
def _prefetch_meta(r, lb, slot, start, length, touch):
    """Ask for row r's bookkeeping (bound, slot, start, length, touch): five arrays of
    n_rows entries each, which the step's outcome prediction has pushed out of L2."""
    _prefetch(lb, 2 * r)
    _prefetch(slot, r)
    _prefetch(start, r)
    _prefetch(length, r)
    _prefetch(touch, r)


@njit(cache=True, error_model="numpy")
def _add_rows(
    start,
    length,
    cap,
    acols,
    avals,
    st,
    rows,
    xs,
    cols,
    svals,
    n_cols,
    touch,
    clock,
    slot,
    dense,
    promote,
    a0,
    csize,
    fhead,
    lb,
):
    """Rows a0.. of an outer product; returns the first row without room, or -1 (done).

    The per-entry work calls no helper that takes arrays unless numba inlines it
    (``inline="always"``): every real call costs two atomic reference counts per array
    argument (measured: 12% of a compat step). Only rare events (a row relocating or
    turning dense, an arena nearly full) make such calls.
    """
    n_c = cols.shape[0]
    new = np.empty(n_c, dtype=np.bool_)
    incs = np.empty(n_c, dtype=np.float64)
    pos = np.empty(n_c, dtype=np.int64)  # where each new column goes (old row position)
    n_r = rows.shape[0]
    flat = dense.reshape(-1)
    free = acols.shape[0]
    n_dense = dense.shape[0]
    smax = 0.0
    for b in range(n_c):
        if svals[b] > smax:
            smax = svals[b]
    for a in range(a0, min(a0 + ADD_AHEAD, n_r)):
        _prefetch_add_row(
            rows, xs, a, smax, lb, slot, start, length, acols, avals, flat, cols, n_cols
        )
    for a in range(a0, min(a0 + META_AHEAD, n_r)):
        _prefetch_meta(rows[a], lb.reshape(-1), slot, start, length, touch)
    for a in range(a0, n_r):
        if a + META_AHEAD < n_r:
            _prefetch_meta(rows[a + META_AHEAD], lb.reshape(-1), slot, start, length, touch)
        if a + ADD_AHEAD < n_r:
            _prefetch_add_row(
                rows,
                xs,
                a + ADD_AHEAD,
                smax,
                lb,
                slot,
                start,
                length,
                acols,
                avals,
                flat,
                cols,
                n_cols,
            )
        r = rows[a]
        xa = xs[a]
        bound = lb[r, 0]
        if bound > 0.0 and (xa * smax) * TWO54 < bound:
            st[5] += 1  # every entry + its increment rounds to the entry (module doc)
            continue
        # room for this row's worst case (room_kernel's rule), else stop here
        if slot[r] < 0:
            if length[r] >= promote:
                if st[3] >= n_dense:
                    return a
            elif free - st[0] < n_cols and (  # no block is larger than n_cols
                free - st[0] < csize[grow_class(csize, np.int64(length[r] + n_c), n_cols)]
            ):
                return a
        sl = slot[r]
        if sl < 0 and length[r] >= promote:
            sl = _to_dense(start, length, cap, acols, avals, st, slot, dense, r, csize, fhead)
        if sl >= 0:
            n_new = 0
            base = np.uint64(sl * n_cols)
            for b in range(n_c):
                q = base + np.uint64(cols[b])
                inc = xa * svals[b]
                o = flat[q]
                # the sparse path's "0.0 + inc" for a new entry is this same sum
                if o == 0.0 and inc != 0.0:
                    n_new += 1
                flat[q] = o + inc
            length[r] += n_new
            touch[r] = clock
            st[2] += n_new
            if length[r] == n_cols:  # full: every cell > 0
                if bound == 0.0 or lb[r, 1] >= LB_REFRESH:
                    least = flat[base]
                    for k in range(1, n_cols):
                        v = flat[base + np.uint64(k)]
                        least = v if v < least else least
                    lb[r, 0] = least
                    lb[r, 1] = 0.0
                else:
                    lb[r, 1] += 1.0
            continue
        s = start[r]
        ln = length[r]
        e = s + ln
        lo = s
        n_new = 0
        for b in range(n_c):
            c = cols[b]
            inc = xa * svals[b]
            # cols are sorted, so each search starts where the last one ended
            p = _find(acols, lo, e, c, n_c - b)
            if p < e and acols[np.uint64(p)] == c:
                avals[np.uint64(p)] += inc
                lo = p + 1
                new[b] = False
            else:
                lo = p
                # an underflowed product creates nothing: a dense store still reads 0.0
                new[b] = inc != 0.0
                n_new += new[b]
                incs[b] = inc
                pos[b] = p
        touch[r] = clock
        if n_new == 0:
            continue
        need = ln + n_new
        if need > cap[r]:
            # move to a block of the next size class (a freed one if there is one, else
            # fresh), merging the new entries in on the way
            ci = grow_class(csize, need, n_cols)
            nc = csize[ci]
            w0 = fhead[ci]
            if w0 >= 0:
                fhead[ci] = int(avals[w0])
                st[4] -= nc
            else:
                w0 = st[0]
                st[0] += nc
            # copied segment by segment (plain copy loops: memcpy), new entries between
            w = w0
            p = s
            for b in range(n_c):
                if not new[b]:
                    continue
                _copy_up(acols, avals, p, w, pos[b] - p)
                w += pos[b] - p
                p = pos[b]
                acols[w] = cols[b]
                avals[w] = 0.0 + incs[b]
                w += 1
            _copy_up(acols, avals, p, w, e - p)
            if cap[r] > 0:
                free_block(avals, st, csize, fhead, s, cap[r])
            start[r] = w0
            st[1] += nc - cap[r]
            cap[r] = nc
        else:
            # in place, from the end, segment by segment (overlapping moves up: copied
            # backwards); entries before the first new one stay where they are
            shift = n_new
            hi = e
            for b in range(n_c - 1, -1, -1):
                if not new[b]:
                    continue
                lo = pos[b]
                _move_up(acols, avals, lo, hi, shift)
                shift -= 1
                acols[lo + shift] = cols[b]
                avals[lo + shift] = 0.0 + incs[b]
                hi = lo
        length[r] = need
        st[2] += n_new
    return -1


@njit(cache=True, error_model="numpy")
def _select_above(v, thr, idx, vals):
    """idx[:n], vals[:n] = the positions and values of v > thr, in order; returns n."""
    n = 0
    for i in range(v.shape[0]):
        if v[i] > thr:
            idx[n] = i
            vals[n] = v[i]
            n += 1
    return n


@njit(cache=True, error_model="numpy")
def add_outer_kernel(
    start,
    length,
    cap,
    acols,
    avals,
    st,
    rows,
    xs,
    cols,
    svals,
    n_cols,
    touch,
    clock,
    slot,
    dense,
    promote,
    a0,
    csize,
    fhead,
    lb,
):
    """sum[rows[a], cols[b]] += xs[a] * svals[b] for a >= a0.

    Returns -1 when done, or the first row index a it had no room for (Python makes
    room_kernel()'s room for rows a.. and calls again from a: rows are done whole).
    A sparse row stays sorted by column: a step's new entries are merged in by one pass
    from the row's end (entries before the first new one do not move), or while the row
    is copied to a bigger block when it is full (the block it leaves is freed). A row
    that holds ``promote`` entries when touched moves to dense row ``slot[r]`` (0.0 =
    absent) for good. Rows whose update rounds to nothing are skipped (``lb``, module doc).
    """
    return _add_rows(
        start,
        length,
        cap,
        acols,
        avals,
        st,
        rows,
        xs,
        cols,
        svals,
        n_cols,
        touch,
        clock,
        slot,
        dense,
        promote,
        a0,
        csize,
        fhead,
        lb,
    )


@njit(cache=True, error_model="numpy")
def add_outer_where_kernel(
    start,
    length,
    cap,
    acols,
    avals,
    st,
    x,
    s,
    thr,
    n_cols,
    touch,
    clock,
    slot,
    dense,
    promote,
    a0,
    rows,
    xs,
    cols,
    svals,
    info,
    csize,
    fhead,
    lb,
    max_work,
    n_given,
):
    """add_outer over the rows with x[r] > thr and the columns with s[k] > thr (thr >= 0).

    ``rows, xs, cols, svals`` are scratch of n_rows / n_cols; ``info`` gets the number of
    rows and columns selected. Returns as add_outer_kernel; the selection is the same on
    a repeated call (x and s are not changed). A selection of more than ``max_work``
    entry updates is not added: -2 is returned, and the caller adds the selection left
    in the scratch in slices (the kernels hold the GIL). ``n_given >= 0``: the first
    ``n_given`` entries of ``rows, xs`` already are the rows of x > thr and their values
    (the model's act listed them), and x is not read.
    """
    n_c = _select_above(s, thr, cols, svals)
    if n_given >= 0:
        n_r = n_given if n_c else 0
    else:
        n_r = _select_above(x, thr, rows, xs) if n_c else 0
    info[0] = n_r
    info[1] = n_c
    if n_r == 0:
        return -1
    if n_r * n_c > max_work:
        return -2
    return _add_rows(
        start,
        length,
        cap,
        acols,
        avals,
        st,
        rows[:n_r],
        xs[:n_r],
        cols[:n_c],
        svals[:n_c],
        n_cols,
        touch,
        clock,
        slot,
        dense,
        promote,
        a0,
        csize,
        fhead,
        lb,
    )


@njit(cache=True, error_model="numpy")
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


@njit(cache=True, error_model="numpy")
def get_kernel(start, length, acols, avals, r, k, slot, dense):
    if slot[r] >= 0:
        return dense[slot[r], k]
    s = start[r]
    e = s + length[r]
    p = _lower_bound(acols, s, e, k)
    return avals[p] if p < e and acols[p] == k else 0.0


@njit(cache=True, error_model="numpy")
def permute_rows_kernel(pool, src, tmp, state, budget):
    """``pool[k] = old pool[src[k]]`` for k < len(src), in place, moving at most ``budget``
    rows a call; returns 1 when done, 0 to be called again with the same arguments.

    ``src`` is a permutation of 0 .. len(src) - 1; it is used up (entries become -1 as
    their rows land). ``tmp`` holds one row; ``state`` (2 int64, [0, -1] at first) is
    where the previous call stopped: the cycle's first row, and the row to fill next (-1:
    between cycles). Each cycle saves its first row in ``tmp`` and pulls every other row
    of the cycle into place behind it, so each row is copied once (twice: the first).
    """
    n = src.shape[0]
    n_cols = pool.shape[1]
    k = state[0]
    j = state[1]
    moved = 0
    while moved < budget:
        if j < 0:
            while k < n and (src[k] < 0 or src[k] == k):
                src[k] = -1
                k += 1
            if k >= n:
                state[0] = k
                state[1] = -1
                return 1
            for c in range(n_cols):
                tmp[c] = pool[k, c]
            j = k
        s = src[j]
        src[j] = -1
        if s == k:
            for c in range(n_cols):
                pool[j, c] = tmp[c]
            j = -1
            k += 1
        else:
            for c in range(n_cols):
                pool[j, c] = pool[s, c]
            j = s
        moved += 1
    state[0] = k
    state[1] = j
    return 0


@njit(cache=True, error_model="numpy", inline="always")
def _prefetch_feature(b, n_a2, slot, start, length, occf):
    """Ask for the bookkeeping of rows b .. b + n_a2 - 1 (one feature's)."""
    _prefetch(slot, b)
    _prefetch(slot, b + n_a2 - 1)
    _prefetch(start, b)
    _prefetch(start, b + n_a2 - 1)
    _prefetch(length, b)
    _prefetch(length, b + n_a2 - 1)
    _prefetch(occf, b)
    _prefetch(occf, b + n_a2 - 1)


@njit(cache=True, error_model="numpy")
def _max_rows(start, length, acols, avals, out, feats, weights, occ, slot, dense):
    n_a2 = out.shape[0]
    n_f = feats.shape[0]
    n_cols = out.shape[1]
    flat = dense.reshape(-1)
    oflat = out.reshape(-1)
    occf = occ.reshape(-1)
    n_rows = n_f * n_a2
    for n in range(min(n_f, FEAT_AHEAD)):
        _prefetch_feature(feats[n] * n_a2, n_a2, slot, start, length, occf)
    # The rows lie scattered over the arena and the pool and are mostly cold (a feature's
    # rows were last read when it was last active): row q + MAX_AHEAD is asked for, into
    # L2, while row q is worked on (module doc, "Prefetching": 1.5x over asking for a whole
    # feature's rows at once into L1).
    for q in range(-MAX_AHEAD, n_rows):
        qa = q + MAX_AHEAD
        if q >= 0 and q % n_a2 == 0 and q // n_a2 + FEAT_AHEAD < n_f:
            # a feature's bookkeeping (slot, start, length, occ of its rows), further ahead:
            # the row prefetch below must read it to know where the row is
            _prefetch_feature(feats[q // n_a2 + FEAT_AHEAD] * n_a2, n_a2, slot, start, length, occf)
        if qa < n_rows:
            fa = qa // n_a2
            j2 = qa - fa * n_a2
            r2 = feats[fa] * n_a2 + j2
            sl2 = slot[r2]
            if sl2 < 0:
                _prefetch_row_l2(acols, avals, start[r2], length[r2])
            elif j2 == 0 or slot[r2 - 1] != sl2 - 1:
                # a dense row right after the one read before it (the pool in row order,
                # SparseTransitions._relayout) is left to the hardware's stream prefetcher
                for z in range(sl2 * n_cols, (sl2 + 1) * n_cols, 8):
                    _prefetch_l2(flat, z)
        if q < 0:
            continue
        n = q // n_a2
        j = q - n * n_a2
        i = feats[n]
        w = weights[n]
        r = i * n_a2 + j
        d = 1.0 / (occ[i, j] + 1.0)  # one division a row, not one an entry
        sl = slot[r]
        ob = np.uint64(j * n_cols)
        if sl >= 0:
            base = np.uint64(sl * n_cols)
            for k in range(n_cols):
                uk = np.uint64(k)
                t = w * (flat[base + uk] * d)
                o = oflat[ob + uk]
                oflat[ob + uk] = t if t > o else o
            continue
        s = np.uint64(start[r])
        for u in range(length[r]):
            p = s + np.uint64(u)
            uk = ob + np.uint64(acols[p])
            t = w * (avals[p] * d)
            # a select, not a branch: which of the two wins is a coin toss (2x faster)
            o = oflat[uk]
            oflat[uk] = t if t > o else o


@njit(cache=True, error_model="numpy")
def max_into_kernel(start, length, acols, avals, out, feats, weights, occ, slot, dense):
    """out[j, k] = max(out[j, k], w * (v * (1.0 / (occ[i, j] + 1.0)))) over stored entries.

    A dense row's absent entries (0.0) give w * 0.0 = 0.0, which never wins: out >= 0.
    """
    _max_rows(start, length, acols, avals, out, feats, weights, occ, slot, dense)


@njit(cache=True, error_model="numpy")
def max_into_where_kernel(start, length, acols, avals, out, s, thr, occ, slot, dense):
    """max_into over the features with s[i] > thr (thr >= 0), weighted by s[i]."""
    feats = np.empty(s.shape[0], dtype=np.int64)
    weights = np.empty(s.shape[0], dtype=np.float64)
    n_f = _select_above(s, thr, feats, weights)
    _max_rows(start, length, acols, avals, out, feats[:n_f], weights[:n_f], occ, slot, dense)
