"""Numba loops for the model's whole-array path (small models), optional.

:mod:`fnc_service.model` uses them when numba is available (and not disabled with
``FNC_NO_NUMBA=1``); otherwise its numpy expressions run. Each loop evaluates the
same expression, in the same order, as the numpy code it replaces, so the model's
state is bit-identical on both paths (predicted reward means may differ in the
last bits, because numpy sums through BLAS in another order). No fastmath.

Arrays are those of :class:`~fnc_service.model.Cartographer`: ``x``, ``occ`` are
(M * n2,) with row ``r = i * n2 + j``; ``q`` is (M * n2, K); ``td`` is (M * n2, M).
"""

from __future__ import annotations

import numpy as np
from numba import njit

__all__ = ["transitions_dense", "rewards_whole", "act_whole", "predict_dense"]


@njit(cache=True)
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


@njit(cache=True)
def rewards_whole(x, q, r, present, occ, alpha, boost):
    """Reward estimates, eq (11), for the channels present.

    Branch-free over rows: where x = 0 the update adds an exact zero, as on the numpy path.
    """
    n_rows, k_n = q.shape
    everything = True
    for k in range(k_n):
        if not present[k]:
            everything = False
    for row in range(n_rows):
        xr = x[row]
        rate = alpha + 1.0 / (1.0 + occ[row]) if boost else alpha
        if everything:
            for k in range(k_n):
                qv = q[row, k]
                q[row, k] = qv + (r[k] - qv) * xr * rate
        else:
            for k in range(k_n):
                if present[k]:
                    qv = q[row, k]
                    q[row, k] = qv + (r[k] - qv) * xr * rate


@njit(cache=True)
def act_whole(x, f, a, n2, gr, floor, occ):
    """Feature-action trace (eq 5-6) with the internal actions, and occurrences."""
    m = f.shape[0]
    n = a.shape[0]
    nothing = 1.0
    for j in range(n):
        if a[j] != 0.0:
            nothing = 0.0
    for i in range(m):
        fi = f[i]
        for j in range(n2):
            row = i * n2 + j
            v = x[row] * gr
            if floor > 0.0 and v < floor:
                v = 0.0
            if j < n:
                fresh = fi * a[j]
            elif j == n:
                fresh = fi * nothing
            else:
                fresh = fi * 1.0
            if fresh > v:
                v = fresh
            x[row] = v
            occ[row] += v


@njit(cache=True)
def predict_dense(td, occ, s, othr, q, max_rewards, zero_u, n2):
    """Outcomes (eq 7-8), uncertainties (eq 9-10) and rewards (eq 12 or max)."""
    m = s.shape[0]
    k_n = q.shape[1]
    outcomes = np.zeros((n2, m))
    unc = np.zeros(n2)
    rewards = np.zeros(n2)
    total = 0.0
    for i in range(m):
        total += s[i]
    for i in range(m):
        si = s[i]
        if si == 0.0:
            continue
        so = si if si > othr else 0.0
        for j in range(n2):
            row = i * n2 + j
            inv = 1.0 / (occ[row] + 1.0)  # one division a row, not one an entry
            if so > 0.0:
                for k in range(m):
                    v = so * (td[row, k] * inv)
                    if v > outcomes[j, k]:
                        outcomes[j, k] = v
            if not zero_u:
                u = si * inv
                if u > unc[j]:
                    unc[j] = u
    if k_n == 0:
        return outcomes, unc, rewards
    # Row-major over q (i outer) for cache locality; per (j, k) the same order over i.
    if max_rewards:
        best = np.full((n2, k_n), -np.inf)
        for i in range(m):
            si = s[i]
            for j in range(n2):
                row = i * n2 + j
                for k in range(k_n):
                    v = si * q[row, k]
                    if v > best[j, k]:
                        best[j, k] = v
        for j in range(n2):
            acc = 0.0
            for k in range(k_n):
                acc += best[j, k]
            rewards[j] = acc
    elif total > 0.0:
        num = np.zeros((n2, k_n))
        for i in range(m):
            si = s[i]
            if si == 0.0:
                continue  # adds exact zeros
            for j in range(n2):
                row = i * n2 + j
                for k in range(k_n):
                    num[j, k] += si * q[row, k]
        for j in range(n2):
            acc = 0.0
            for k in range(k_n):
                acc += num[j, k] / total
            rewards[j] = acc
    return outcomes, unc, rewards
