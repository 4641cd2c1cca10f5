"""The model's snapshot format: a :class:`ModelState` value to bytes and back (no pickle).

An :mod:`fnc_service.model.arrayfile` container with magic ``b"FNCMODEL"`` and version
:data:`SNAPSHOT_VERSION`: a msgpack header (format, dims, params, counters, and each
array's dtype, shape and size), the raw little-endian arrays, and a CRC-32 of everything
before it. :func:`decode` checks every field and array before anything of the sizes a
header claims is allocated, and raises :class:`~protocol.errors.SnapshotError` naming
the defect::

    blob = encode(model.state())
    model = Cartographer.from_state(decode(blob))   # what Cartographer.from_bytes does
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from fnc_service.model import arrayfile
from protocol import validate
from protocol.errors import SnapshotError

__all__ = ["SNAPSHOT_VERSION", "ModelState", "encode", "decode"]

#: Version of the model's snapshot format (the ``fnc-model`` header below).
SNAPSHOT_VERSION = 1
_MAGIC = b"FNCMODEL"


@dataclass(frozen=True)
class ModelState:
    """Everything a model is: dims (M, N, K), params, counters and its arrays.

    ``x_rows``/``x_vals``: the feature-action trace X as its non-zero rows (sorted) and
    values; ``q``: (K, M*(N+2)); ``t_*``: the transition sums as CSR over the
    M*(N+2) rows and M columns.
    """

    dims: tuple[int, int, int]
    params: dict[str, Any]
    steps: int
    acts: int
    f: np.ndarray
    x_rows: np.ndarray
    x_vals: np.ndarray
    occ: np.ndarray
    q: np.ndarray
    t_ptr: np.ndarray
    t_cols: np.ndarray
    t_vals: np.ndarray


def encode(state: ModelState) -> bytes:
    """The snapshot bytes of ``state``."""
    M, N, K = state.dims
    col_dtype = np.uint16 if M <= 1 << 16 else np.int32
    arrays = {
        "f": state.f,
        "xa": state.x_rows.astype(np.int64, copy=False),
        "xv": state.x_vals,
        "occ": state.occ,
        "q": state.q.T.ravel(),  # pair-major, channels innermost
        "t_ptr": state.t_ptr,
        "t_cols": state.t_cols.astype(col_dtype, copy=False),
        "t_vals": state.t_vals,
    }
    header = {
        "format": "fnc-model",
        "dims": [M, N, K],
        "params": state.params,
        "steps": state.steps,
        "acts": state.acts,
    }
    return arrayfile.pack(_MAGIC, SNAPSHOT_VERSION, header, arrays)


def decode(blob: Any) -> ModelState:
    """The state in snapshot bytes; SnapshotError on any defect (params are checked by
    the model's constructor in ``Cartographer.from_state``)."""
    _, header, arrays = arrayfile.unpack(blob, _MAGIC, SNAPSHOT_VERSION)
    if header.get("format") != "fnc-model":
        raise SnapshotError("header is not an fnc-model header")
    try:
        M, N, K = (validate.whole_number(d, "dims") for d in header["dims"])
        steps = validate.whole_number(header["steps"], "steps")
        acts = validate.whole_number(header["acts"], "acts")
        params = dict(header["params"])
    except (KeyError, TypeError, ValueError) as exc:
        raise SnapshotError(f"invalid header ({exc})") from exc
    rows = M * (N + 2)

    def need(name: str, shape: tuple[int, ...], kind: str) -> np.ndarray:
        a = arrays.get(name)
        if a is None or a.shape != shape or a.dtype.kind != kind:
            raise SnapshotError(f"array {name!r}: missing or not of shape {shape}")
        return a

    # The dimensions are checked against the arrays actually present before anything
    # of that size is allocated: a lying header must not make us allocate gigabytes.
    f = arrays.get("f")
    if (
        f is None
        or f.shape != (M,)
        or arrays.get("occ") is None
        or (arrays["occ"].shape != (rows,))
    ):
        raise SnapshotError(f"dims {[M, N, K]} do not match the stored arrays")
    f = need("f", (M,), "f")
    xa = arrays.get("xa")
    if xa is None or xa.ndim != 1 or xa.dtype.kind != "i":
        raise SnapshotError("array 'xa': missing or malformed")
    xv = need("xv", (xa.size,), "f")
    occ = need("occ", (rows,), "f")
    q = need("q", (rows * K,), "f")
    ptr = need("t_ptr", (rows + 1,), "i")
    cols = arrays.get("t_cols")
    vals = arrays.get("t_vals")
    if cols is None or vals is None or cols.shape != vals.shape or cols.ndim != 1:
        raise SnapshotError("transition arrays missing or of different lengths")
    if not (np.all((f >= 0) & (f <= 1)) and np.all((xv > 0) & (xv <= 1))):
        raise SnapshotError("trace values outside [0, 1]")
    if xa.size and (xa[0] < 0 or xa[-1] >= rows or np.any(np.diff(xa) <= 0)):
        raise SnapshotError("trace indices out of range or not sorted")
    if not (np.all(np.isfinite(occ)) and np.all(occ >= 0) and np.all(np.isfinite(q))):
        raise SnapshotError("occurrences or rewards not finite")
    if ptr[0] != 0 or ptr[-1] != cols.size or np.any(np.diff(ptr) < 0):
        raise SnapshotError("transition row pointers inconsistent")
    if cols.dtype.kind not in "iu" or vals.dtype.kind != "f":
        raise SnapshotError("transition arrays of the wrong type")
    if cols.size and (cols.min() < 0 or cols.max() >= M):
        raise SnapshotError("transition columns out of range")
    if not np.all(np.isfinite(vals)) or np.any(vals < 0):
        raise SnapshotError("transition sums not finite and non-negative")
    return ModelState(
        dims=(M, N, K),
        params=params,
        steps=steps,
        acts=acts,
        f=f,
        x_rows=xa,
        x_vals=xv,
        occ=occ,
        q=q.reshape(rows, K).T,
        t_ptr=ptr,
        t_cols=cols,
        t_vals=vals,
    )
