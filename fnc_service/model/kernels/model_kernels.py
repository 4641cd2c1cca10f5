"""Numba loops for the model's whole-array trace updates and its predictions, optional.

:mod:`fnc_service.model.cartographer` uses them when numba is available (and not disabled with
``FNC_NO_NUMBA=1``); otherwise its numpy expressions run. Each loop evaluates the
same expression, in the same order, as the numpy code it replaces (the numpy side sums
sequentially on purpose: axis-0 reductions and cumsum, never BLAS or pairwise sums), so
model state and predictions are bit-identical on both paths. No fastmath; compiled with
``error_model="numpy"`` (no divisor is ever 0: every one is 1 + occurrences), which lets
the division loops vectorise.

Arrays are those of :class:`~fnc_service.model.cartographer.Cartographer`: ``x``, ``occ`` are
(M * n2,) with row ``r = i * n2 + j``; ``q`` is (K, M * n2); ``td`` is (M * n2, M).
"""

from __future__ import annotations

import numpy as np
from numba import njit

__all__ = [
    "transitions_dense",
    "rewards_whole",
    "act_whole",
    "steps_whole",
    "outcomes_dense",
    "unc_rewards",
    "in_unit_interval",
]


@njit(cache=True, error_model="numpy")
def transitions_dense(td, x, s, tthr):
    """Transition sums, eq (7): td[r, k] += x[r] * s[k] where both pass the threshold."""
    n_rows, m = td.shape
    for row in range(n_rows):
        xr = x[row]
        if xr > tthr and xr != 0.0:
            for k in range(m):
                sk = s[k]
                if sk > tthr and sk != 0.0:
                    td[row, k] += xr * sk


@njit(cache=True, error_model="numpy")
def rewards_whole(x, q, r, present, occ, alpha, boost):
    """Reward estimates, eq (11), for the channels present.

    Branch-free over rows: where x = 0 the update adds an exact zero, as on the numpy path.
    One or two channels present (the usual case): one pass, rates computed in it; more:
    the rates first into a buffer, then one pass per channel.
    """
    k_n, n_rows = q.shape
    k0 = -1
    k1 = -1
    n_p = 0
    for k in range(k_n):
        if present[k]:
            if n_p == 0:
                k0 = k
            elif n_p == 1:
                k1 = k
            n_p += 1
    if n_p == 0:
        return
    # separate loops, no branch inside: each vectorises (a scalar loop is 6x slower on
    # the denormal traces that long runs without a floor accumulate)
    q0 = q[k0]
    r0 = r[k0]
    if n_p == 1:
        for row in range(n_rows):
            rate = alpha + 1.0 / (1.0 + occ[row]) if boost else alpha
            v = q0[row]
            q0[row] = v + (r0 - v) * x[row] * rate
        return
    if n_p == 2:
        q1 = q[k1]
        r1 = r[k1]
        for row in range(n_rows):
            rate = alpha + 1.0 / (1.0 + occ[row]) if boost else alpha
            xr = x[row]
            v = q0[row]
            q0[row] = v + (r0 - v) * xr * rate
            v = q1[row]
            q1[row] = v + (r1 - v) * xr * rate
        return
    rates = np.empty(n_rows)
    for row in range(n_rows):
        rates[row] = alpha + 1.0 / (1.0 + occ[row]) if boost else alpha
    for k in range(k_n):
        if not present[k]:
            continue
        rk = r[k]
        qk = q[k]
        for row in range(n_rows):
            qv = qk[row]
            qk[row] = qv + (rk - qv) * x[row] * rates[row]


@njit(cache=True, error_model="numpy", inline="always")
def _trace_act(x, f, a, n2, gr, floor, occ, big_a):
    """Eq (5-6) and the occurrences: X = max(gr * X floored, s_bar * A) with the internal
    actions A = [a, do-nothing, average] (written into ``big_a``), occ += X."""
    m = f.shape[0]
    n = a.shape[0]
    nothing = 1.0
    for j in range(n):
        big_a[j] = a[j]
        if a[j] != 0.0:
            nothing = 0.0
    big_a[n] = nothing
    big_a[n + 1] = 1.0
    for i in range(m):
        fi = f[i]
        base = np.uint64(i * n2)  # unsigned: no negative-index fix-ups in the loop
        for j in range(n2):
            q = base + np.uint64(j)
            v = x[q] * gr
            if v < floor:  # floor 0.0: never (v >= 0)
                v = 0.0
            fresh = fi * big_a[j]
            if fresh > v:
                v = fresh
            x[q] = v
            occ[q] += v


@njit(cache=True, error_model="numpy")
def act_whole(x, f, a, n2, gr, floor, occ, thr, old, n_old, sel, selx):
    """Feature-action trace (eq 5-6) with the internal actions, and occurrences.

    Also lists the rows whose new X is > ``thr`` in ascending order (``sel``, their X in
    ``selx``, both n_rows long) and returns how many: the next observation's transition
    update (eq 7) takes them instead of scanning X (a pass over X after the outcome
    prediction has pushed it out of the caches). ``old[:n_old]`` is the list the
    previous act made (X unchanged since), or ``n_old < 0`` (unknown: X is scanned).
    A row's new X is max(its old X * gr, floored, fresh): above thr >= 0 only if its old
    X was (then it is in ``old``: gr <= 1) or it is fresh (f_i > 0 and A_j = 1), so
    those candidates are all that is read.
    """
    m = f.shape[0]
    big_a = np.empty(n2)  # A = [a, do-nothing, average]
    _trace_act(x, f, a, n2, gr, floor, occ, big_a)
    # the list in loops of their own: a branch in the one above keeps it from
    # vectorising (measured 2.5x slower)
    n_sel = 0
    if n_old < 0:
        for q in range(x.shape[0]):
            v = x[q]
            if v > thr:
                sel[n_sel] = q
                selx[n_sel] = v
                n_sel += 1
        return n_sel
    p = 0  # next entry of old
    for i in range(m):
        if f[i] == 0.0:
            continue
        base = i * n2
        for j in range(n2):
            if big_a[j] == 0.0:
                continue
            r = base + j  # a fresh row: the old rows before it come first
            while p < n_old and old[p] <= r:
                q = old[p]
                p += 1
                if q == r:
                    break  # the same row: read once, below
                v = x[q]
                if v > thr:
                    sel[n_sel] = q
                    selx[n_sel] = v
                    n_sel += 1
            v = x[r]
            if v > thr:
                sel[n_sel] = r
                selx[n_sel] = v
                n_sel += 1
    while p < n_old:
        q = old[p]
        p += 1
        v = x[q]
        if v > thr:
            sel[n_sel] = q
            selx[n_sel] = v
            n_sel += 1
    return n_sel


@njit(cache=True, error_model="numpy")
def steps_whole(td, x, f, q, occ, s, r, present, a, f_out, acts, gf, floor, tthr, gr, alpha, boost):
    """Several observe + act steps on a dense model, in order: for each row b, what
    ``Cartographer.observe_valid(s[b], r[b], present[b])`` then ``act_valid(a[b])``
    do with the kernels above (the same loops, so the same bits), without the selected
    rows' list (a dense table takes whole rows; the model then marks it unknown).

    ``f`` is the feature trace s_bar before the first step; ``f_out[b]`` receives it
    after step b's observation (eq 4). ``acts``: the model's acts so far (before the
    first act, X is all zeros and an observation learns nothing: eq 7 and 11)."""
    n_b, m = s.shape
    n2 = x.shape[0] // m
    k_n = q.shape[0]
    prev = f
    big_a = np.empty(n2)
    for b in range(n_b):
        sb = s[b]
        if acts + b > 0:
            transitions_dense(td, x, sb, tthr)
            if k_n:
                rewards_whole(x, q, r[b], present[b], occ, alpha, boost)
        fb = f_out[b]
        if gf > 0.0:
            for i in range(m):
                d = prev[i] * gf
                if floor > 0.0 and d < floor:
                    d = 0.0
                v = sb[i]
                fb[i] = v if v >= d else d  # np.maximum(s, decayed)
        else:
            for i in range(m):
                fb[i] = sb[i]
        prev = fb
        _trace_act(x, fb, a[b], n2, gr, floor, occ, big_a)


@njit(cache=True, error_model="numpy")
def outcomes_dense(td, occ, s, othr, n2):
    """Outcomes, eq (7)-(8), from a dense (M * n2, M) table of transition sums."""
    m = s.shape[0]
    outcomes = np.zeros((n2, m))
    for i in range(m):
        so = s[i]
        if not so > othr or so == 0.0:
            continue
        for j in range(n2):
            row = i * n2 + j
            inv = 1.0 / (occ[row] + 1.0)  # one division a row, not one an entry
            tr = td[row]
            oj = outcomes[j]
            for k in range(m):
                v = so * (tr[k] * inv)
                if v > oj[k]:
                    oj[k] = v
    return outcomes


@njit(cache=True, error_model="numpy")
def unc_rewards(unc, rewards, occ, s, q, max_rewards, zero_u, n2):
    """Uncertainties (eq 9-10) and rewards (eq 12, or the max form) over features s_i > 0,
    written into ``unc`` and ``rewards`` (n2 each; every entry is written).

    The same operations in the same order as Cartographer._unc_rewards_np: maxima over
    the active features in index order (ties keep the earlier), sums over them
    sequentially from the first, the channel sum sequentially from channel 0.
    The output arrays come from the caller: a compiled function returning new arrays
    costs ~3 us a call in boxing them (measured on the AOT module).
    """
    m = s.shape[0]
    k_n = q.shape[0]
    for j in range(n2):
        unc[j] = 0.0
        rewards[j] = 0.0
    acc = np.zeros((n2, k_n))
    n_act = 0
    total = 0.0
    for i in range(m):
        si = s[i]
        if si == 0.0:
            continue
        first = n_act == 0
        n_act += 1
        total = si if first else total + si
        for j in range(n2):
            row = i * n2 + j
            if not zero_u:
                u = si * (1.0 / (1.0 + occ[row]))
                if u > unc[j]:
                    unc[j] = u
            for k in range(k_n):
                v = si * q[k, row]
                if first or (max_rewards and v > acc[j, k]):
                    acc[j, k] = v
                elif not max_rewards:
                    acc[j, k] += v
    if n_act == 0 or k_n == 0:
        return
    for j in range(n2):
        for k in range(k_n):
            if max_rewards:
                v = acc[j, k]
                if n_act < m and not v >= 0.0:  # the inactive features' s_i * Q = 0
                    v = 0.0
            else:
                v = acc[j, k] / total
            rewards[j] = v if k == 0 else rewards[j] + v


@njit(cache=True, error_model="numpy")
def in_unit_interval(v):
    """Whether every value is in [0, 1] (NaN is not; -0.0 is): the test of
    ``protocol.validate.unit_vector`` (``min() >= 0 and max() <= 1``) in one pass instead
    of two numpy reductions (~0.3 us against ~3-4 us for M = 1000)."""
    ok = True
    for i in range(v.shape[0]):
        x = v[i]
        # no early exit: the loop stays branch-free and vectorises
        ok &= (x >= 0.0) & (x <= 1.0)
    return ok
