"""The dense transition store: every sum ``sum[i, j, k]`` in one ``(M * (N+2), M)`` array.

Chosen by the model for small models (``storage="auto"`` up to 32 MiB, or ``"dense"``):
every operation then runs on whole arrays, the fastest way at M ~ 16. It has the
interface of :class:`fnc_service.model.transitions.SparseTransitions` that the model
uses (see :class:`fnc_service.model.cartographer.TransitionStore`), with the same bits
(the compiled loops of :mod:`fnc_service.model.kernels.model_kernels` when available,
else numpy expressions evaluated in the same order).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from fnc_service.model import kernels

__all__ = ["DenseStore"]


class DenseStore:
    """All ``n_rows * n_cols`` transition sums in one float64 array (absent reads 0.0)."""

    #: A dense store's size is fixed at creation: it never grows with what it learns.
    grows = False

    def __init__(self, n_rows: int, n_cols: int) -> None:
        self.n_rows, self.n_cols = int(n_rows), int(n_cols)
        self._a = np.zeros((self.n_rows, self.n_cols))
        self._k = kernels.model_table()

    def add_outer(self, rows: Any, xs: Any, cols: Any, svals: Any) -> None:
        """``sum[rows[a], cols[b]] += xs[a] * svals[b]``; rows and cols sorted, unique."""
        rows, cols = np.asarray(rows, np.int64), np.asarray(cols, np.int64)
        xs, svals = np.asarray(xs, np.float64), np.asarray(svals, np.float64)
        self._a[rows[:, None], cols[None, :]] += xs[:, None] * svals

    def add_outer_where_valid(
        self,
        x: np.ndarray,
        s: np.ndarray,
        thr: float,
        selected: tuple[np.ndarray, np.ndarray, int] | None = None,
    ) -> None:
        """``sum[r, k] += x[r] * s[k]`` where ``x[r] > thr`` and ``s[k] > thr`` (eq 7).
        ``selected`` (the rows of x > thr, listed by the model's act) is not needed: a
        dense table takes whole rows."""
        if self._k is not None:
            self._k.transitions_dense(self._a, x, s, thr)
            return
        if thr > 0.0:
            x = np.where(x > thr, x, 0.0)
            s = np.where(s > thr, s, 0.0)
        self._a += x[:, None] * s[None, :]

    def outcomes(self, s: np.ndarray, thr: float, occ: np.ndarray, n2: int) -> np.ndarray:
        """``out[j, k] = max_i s_i * (sum[i, j, k] * (1 / (occ[i, j] + 1)))`` over the
        features with ``s_i > thr`` (eq 7-8); a new ``(n2, n_cols)`` array."""
        if self._k is not None:
            return self._k.outcomes_dense(self._a, occ, s, thr, n2)
        m = self.n_cols
        # features with s_i = 0 (or under the outcome threshold) add exact zeros
        so = np.where(s > thr, s, 0.0) if thr > 0.0 else s
        occ2 = occ.reshape(-1, n2)
        ratio = self._a.reshape(-1, n2, m) * (1.0 / (1.0 + occ2))[:, :, None]
        return (so[:, None, None] * ratio).max(axis=0)

    def growth_bytes(self, rows: np.ndarray, n_c: int) -> int:
        return 0

    def to_csr(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        rows, cols = np.nonzero(self._a)
        ptr = np.zeros(self.n_rows + 1, dtype=np.int64)
        np.cumsum(np.bincount(rows, minlength=self.n_rows), out=ptr[1:])
        return ptr, cols, self._a[rows, cols]

    @classmethod
    def from_csr(
        cls,
        n_rows: int,
        n_cols: int,
        indptr: np.ndarray,
        cols: np.ndarray,
        vals: np.ndarray,
        **_: Any,
    ) -> DenseStore:
        """From CSR arrays already checked by the model's snapshot codec."""
        t = cls(n_rows, n_cols)
        rows = np.repeat(np.arange(n_rows, dtype=np.int64), np.diff(indptr))
        t._a[rows, cols.astype(np.int64)] = vals
        return t

    @property
    def nnz(self) -> int:
        return int(np.count_nonzero(self._a))

    @property
    def nbytes(self) -> int:
        return int(self._a.nbytes)
