"""A dense transition table in plain numpy: the oracle the sparse store is held to.

``DenseTransitions`` has the sparse store's interface (add_outer, max_into, to/from COO
and CSR) over one ``(n_rows, n_cols)`` float64 array, with numpy expressions only; the
tests compare :class:`fnc_service.model.transitions.SparseTransitions` (every kernel path)
against it bit for bit. It is test code: the model's own dense store is
:class:`fnc_service.model.dense.DenseStore`.
"""

from __future__ import annotations

import numpy as np

from fnc_service.model.transitions import (
    SparseTransitions,
    _check_coo,
    _check_shape,
    _col_dtype,
    _max_into_args,
    _outer_args,
)

__all__ = ["DenseTransitions", "make_transitions"]

_I64 = np.int64
_F64 = np.float64
#: make_transitions picks the dense table up to this size.
DENSE_LIMIT_BYTES = 32 * 2**20


class DenseTransitions:
    """All ``n_rows * n_cols`` sums in one float64 array (absent entries read 0.0)."""

    def __init__(self, n_rows: int, n_cols: int) -> None:
        self.n_rows, self.n_cols = _check_shape(n_rows, n_cols)
        self._a = np.zeros((self.n_rows, self.n_cols), dtype=_F64)

    def add_outer(self, rows, xs, cols, svals) -> None:
        """``sum[rows[a], cols[b]] += xs[a] * svals[b]``; rows and cols sorted, unique."""
        rows, xs, cols, svals = _outer_args(self, rows, xs, cols, svals)
        # indices are unique, so fancy-index += adds each product exactly once
        self._a[rows[:, None], cols[None, :]] += xs[:, None] * svals

    def max_into(self, out, feats, weights, occ) -> None:
        """``out[j, k] = max(out[j, k], w_i * (sum[i, j, k] * (1 / (occ[i, j] + 1))))``.

        ``out`` must start >= 0: absent entries count as 0.0 here.
        """
        args = _max_into_args(self, out, feats, weights, occ)
        if args is None:
            return
        n_a2, feats, weights, occ = args
        blk = self._a.reshape(-1, n_a2, self.n_cols)[feats]
        blk *= (1.0 / (occ[feats] + 1.0))[:, :, None]
        blk *= weights[:, None, None]
        np.maximum(out, blk.max(axis=0), out=out)

    def to_coo(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        rows, cols = np.nonzero(self._a)
        return rows.astype(_I64), cols.astype(_I64), self._a[rows, cols]

    def to_csr(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        rows, cols, vals = self.to_coo()
        indptr = np.zeros(self.n_rows + 1, dtype=_I64)
        np.cumsum(np.bincount(rows, minlength=self.n_rows), out=indptr[1:])
        return indptr, cols.astype(_col_dtype(self.n_cols)), vals

    @classmethod
    def from_csr(cls, n_rows, n_cols, indptr, cols, vals, **options) -> DenseTransitions:
        sp = SparseTransitions.from_csr(n_rows, n_cols, indptr, cols, vals, use_numba=False)
        return cls.from_coo(n_rows, n_cols, *sp.to_coo())

    @classmethod
    def from_coo(cls, n_rows, n_cols, rows, cols, vals, **_) -> DenseTransitions:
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


def make_transitions(n_rows: int, n_cols: int, storage: str = "auto", **options):
    """A dense table when small (or ``storage="dense"``), else a sparse store."""
    if storage == "auto":
        storage = "dense" if n_rows * n_cols * 8 <= DENSE_LIMIT_BYTES else "sparse"
    if storage == "dense":
        return DenseTransitions(n_rows, n_cols)
    if storage == "sparse":
        return SparseTransitions(n_rows, n_cols, **options)
    raise ValueError(f"storage must be 'auto', 'dense' or 'sparse', got {storage!r}")
