"""Numba kernels behind :class:`fnc_service.transitions.SparseTransitions` (optional).

Importing this module imports numba; :mod:`fnc_service.transitions` falls back to its
pure-numpy path when that fails or when ``FNC_NO_NUMBA=1`` is set.

Layout shared with the Python side (see ``transitions.py`` for the full picture):

- main store, CSR: ``indptr`` int64 (n_rows + 1), ``mcols`` int32, ``mvals`` float64,
  columns sorted inside each row;
- delta store for entries created since the last merge: ``d_key`` int64
  (``row * n_cols + col``), ``d_val`` float64, ``d_next`` int32 (per-row chain, newest
  first, headed by ``row_head[row]``), found by key through the open-addressing table
  ``slots`` (int32 indices into the delta arrays, -1 = empty, linear probing).

Every kernel only reads and writes these arrays; allocation and growth stay in Python
so that big arrays are grown with ``ndarray.resize`` (realloc) and never copied twice.
"""

from __future__ import annotations

import numpy as np
from numba import njit

__all__ = [
    "add_outer_kernel",
    "max_into_kernel",
    "merge_kernel",
    "rehash_kernel",
    "get_kernel",
]

# Fibonacci hashing: multiply by 2**64 / phi (as a wrapping int64) and keep the top bits.
_GOLDEN = np.int64(-7046029254386353131)


@njit(cache=True, inline="always")
def _slot(key, shift, mask):
    return ((key * _GOLDEN) >> shift) & mask


@njit(cache=True)
def _lower_bound(a, lo, hi, x):
    while lo < hi:
        mid = (lo + hi) >> 1
        if a[mid] < x:
            lo = mid + 1
        else:
            hi = mid
    return lo


@njit(cache=True)
def add_outer_kernel(indptr, mcols, mvals, rows, xs, cols, svals, n_cols,
                     d_key, d_val, d_next, row_head, slots, shift, d_n):
    """sum[rows[a], cols[b]] += xs[a] * svals[b]; returns the new delta count.

    The caller guarantees room for len(rows) * len(cols) new delta entries.
    """
    mask = slots.shape[0] - 1
    n_c = cols.shape[0]
    for a in range(rows.shape[0]):
        r = rows[a]
        xa = xs[a]
        lo = indptr[r]
        e = indptr[r + 1]
        base = r * n_cols
        for b in range(n_c):
            c = cols[b]
            inc = xa * svals[b]
            # cols are sorted, so each search can start where the previous one stopped
            p = _lower_bound(mcols, lo, e, c)
            lo = p
            if p < e and mcols[p] == c:
                mvals[p] += inc
                lo = p + 1
                continue
            key = base + c
            h = _slot(key, shift, mask)
            if row_head[r] != -1:
                while True:
                    s = slots[h]
                    if s == -1 or d_key[s] == key:
                        break
                    h = (h + 1) & mask
                if slots[h] != -1:
                    d_val[slots[h]] += inc
                    continue
            else:
                while slots[h] != -1:
                    h = (h + 1) & mask
            if inc == 0.0:
                # an underflowed product: a dense store would still read 0.0 here
                continue
            d_key[d_n] = key
            d_val[d_n] = 0.0 + inc
            d_next[d_n] = row_head[r]
            row_head[r] = d_n
            slots[h] = d_n
            d_n += 1
    return d_n


@njit(cache=True)
def rehash_kernel(d_key, d_n, slots, shift):
    """Rebuild the (all -1) table ``slots`` from the first d_n delta keys."""
    mask = slots.shape[0] - 1
    for q in range(d_n):
        h = _slot(d_key[q], shift, mask)
        while slots[h] != -1:
            h = (h + 1) & mask
        slots[h] = q


@njit(cache=True)
def get_kernel(indptr, mcols, mvals, r, k, n_cols, d_key, d_val, row_head, slots, shift):
    s = indptr[r]
    e = indptr[r + 1]
    p = _lower_bound(mcols, s, e, k)
    if p < e and mcols[p] == k:
        return mvals[p]
    if row_head[r] == -1:
        return 0.0
    mask = slots.shape[0] - 1
    key = r * n_cols + k
    h = _slot(key, shift, mask)
    while slots[h] != -1:
        if d_key[slots[h]] == key:
            return d_val[slots[h]]
        h = (h + 1) & mask
    return 0.0


@njit(cache=True)
def max_into_kernel(indptr, mcols, mvals, n_cols, d_key, d_val, d_next, row_head,
                    out, feats, weights, occ):
    """out[j, k] = max(out[j, k], w * (v / (occ[i, j] + 1.0))) over stored entries."""
    n_a2 = out.shape[0]
    for n in range(feats.shape[0]):
        i = feats[n]
        w = weights[n]
        for j in range(n_a2):
            r = i * n_a2 + j
            d = occ[i, j] + 1.0
            for p in range(indptr[r], indptr[r + 1]):
                k = mcols[p]
                t = w * (mvals[p] / d)
                if t > out[j, k]:
                    out[j, k] = t
            q = row_head[r]
            base = r * n_cols
            while q != -1:
                k = d_key[q] - base
                t = w * (d_val[q] / d)
                if t > out[j, k]:
                    out[j, k] = t
                q = d_next[q]


@njit(cache=True)
def merge_kernel(indptr, mcols, mvals, old_nnz, n_cols, d_key, d_val, d_next, row_head, d_n):
    """Fold the delta into the CSR arrays in place, walking from the back.

    ``mcols``/``mvals`` must already hold old_nnz + d_n slots (grown by realloc). Every
    entry moves to a position >= its old one, so writing from the end never overwrites
    data still to be read. Returns the length of the longest row afterwards.
    """
    n_rows = indptr.shape[0] - 1
    shift = d_n
    longest = 0
    buf_c = np.empty(64, dtype=np.int32)
    buf_v = np.empty(64, dtype=np.float64)
    for r in range(n_rows - 1, -1, -1):
        s = indptr[r]
        e = indptr[r + 1]
        if shift == 0:
            # nothing left to move: rows below are already where they belong
            for rr in range(r, -1, -1):
                ln = indptr[rr + 1] - indptr[rr]
                if ln > longest:
                    longest = ln
            break
        q = row_head[r]
        c = 0
        while q != -1:
            c += 1
            q = d_next[q]
        if c == 0:
            if shift > 0:
                for p in range(e - 1, s - 1, -1):
                    mcols[p + shift] = mcols[p]
                    mvals[p + shift] = mvals[p]
        else:
            if c > buf_c.shape[0]:
                size = buf_c.shape[0]
                while size < c:
                    size *= 2
                buf_c = np.empty(size, dtype=np.int32)
                buf_v = np.empty(size, dtype=np.float64)
            base = r * n_cols
            q = row_head[r]
            m = 0
            while q != -1:
                buf_c[m] = np.int32(d_key[q] - base)
                buf_v[m] = d_val[q]
                m += 1
                q = d_next[q]
            if c <= 32:
                # insertion sort: chains are short and arrive newest-first
                for u in range(1, c):
                    kc = buf_c[u]
                    vv = buf_v[u]
                    t = u
                    while t > 0 and buf_c[t - 1] > kc:
                        buf_c[t] = buf_c[t - 1]
                        buf_v[t] = buf_v[t - 1]
                        t -= 1
                    buf_c[t] = kc
                    buf_v[t] = vv
            else:
                order = np.argsort(buf_c[:c])
                sc = buf_c[:c][order]
                sv = buf_v[:c][order]
                buf_c[:c] = sc
                buf_v[:c] = sv
            w = e + shift - 1
            p = e - 1
            t = c - 1
            while t >= 0:
                if p >= s and mcols[p] > buf_c[t]:
                    mcols[w] = mcols[p]
                    mvals[w] = mvals[p]
                    p -= 1
                else:
                    mcols[w] = buf_c[t]
                    mvals[w] = buf_v[t]
                    t -= 1
                w -= 1
            rest = shift - c
            if rest > 0:
                while p >= s:
                    mcols[p + rest] = mcols[p]
                    mvals[p + rest] = mvals[p]
                    p -= 1
        indptr[r + 1] = e + shift
        ln = e + shift - (s + shift - c)
        if ln > longest:
            longest = ln
        shift -= c
    return longest
