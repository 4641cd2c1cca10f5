"""Numeric validation shared by the model, the service and the clients.

Each function returns a fresh float64 array (never a view of the caller's data)
or raises an :class:`~protocol.errors.InvalidError` subclass naming the field,
what was expected and what was received.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from .errors import DimensionError, FieldTypeError, ValueRangeError

__all__ = [
    "unit_vector",
    "binary_vector",
    "reward_vector",
    "finite_number",
    "reward_value",
    "REWARD_MAX",
    "whole_number",
    "SEQ_MAX",
    "seq_number",
]

#: The largest seq, message number or other counter on the wire: int64 (SPEC 17).
SEQ_MAX = 2**63 - 1

_NUMERIC_KINDS = frozenset("biuf")
_BINARY = frozenset((0.0, 1.0))


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, str)


def _to_float(v: Any) -> float:
    # A Python int beyond float range makes float() raise OverflowError; treat it as
    # "not finite" so callers raise their ValueRangeError instead.
    try:
        return float(v)
    except OverflowError:
        return math.inf


def _as_array(values: Any, n: int, field: str) -> np.ndarray:
    if isinstance(values, (str, bytes, dict)) or values is None:
        raise FieldTypeError(field, f"a list of {n} numbers", values)
    try:
        arr = np.array(values, copy=True)
    except (TypeError, ValueError) as exc:
        raise FieldTypeError(field, f"a flat list of {n} numbers", values) from exc
    if arr.ndim != 1:
        if arr.ndim == 0:
            raise FieldTypeError(field, f"a list of {n} numbers", values)
        for i, v in enumerate(values):  # name the first entry that is not a number
            if not _is_number(v):
                raise FieldTypeError(field, "a number", v, index=i)
        raise FieldTypeError(field, f"a flat list of {n} numbers", values)
    if arr.shape[0] != n:
        raise DimensionError(field, n, int(arr.shape[0]))
    if arr.dtype.kind not in _NUMERIC_KINDS:
        for i, v in enumerate(values):
            if not _is_number(v):
                raise FieldTypeError(field, "a number", v, index=i)
        raise FieldTypeError(field, f"a list of {n} numbers", values)
    if arr.dtype != np.float64:
        arr = arr.astype(np.float64)
    return arr


def unit_vector(values: Any, n: int, field: str = "sensors") -> np.ndarray:
    """``n`` numbers, each in [0, 1] (NaN and inf rejected)."""
    arr = _as_array(values, n, field)
    if n and not (arr.min() >= 0.0 and arr.max() <= 1.0):
        bad = np.flatnonzero(~((arr >= 0.0) & (arr <= 1.0)))[0]
        raise ValueRangeError(field, "a number in [0, 1]", float(arr[bad]), index=int(bad))
    return arr


def binary_vector(values: Any, n: int, field: str = "actions") -> np.ndarray:
    """``n`` values, each 0 or 1."""
    arr = _as_array(values, n, field)
    # a set test is ~6x cheaper than three ufuncs for the few actions of a step
    # (NaN is in no set; -0.0 == 0.0 is, as with ==)
    if n <= 256 and _BINARY.issuperset(arr.tolist()):
        return arr
    ok = (arr == 0.0) | (arr == 1.0)
    if not ok.all():
        bad = np.flatnonzero(~ok)[0]
        raise ValueRangeError(field, "0 or 1", float(arr[bad]), index=int(bad))
    return arr


def reward_vector(values: Any, k: int, field: str = "rewards") -> tuple[np.ndarray, np.ndarray]:
    """``k`` entries, each a finite number or None (absent).

    Returns ``(values, present)``: float64 values (0 where absent) and a bool mask.
    """
    if values is None and k == 0:
        return np.zeros(0), np.zeros(0, dtype=bool)
    if isinstance(values, np.ndarray):
        values = values.tolist()
    if type(values) not in (list, tuple) and (
        not isinstance(values, Sequence) or isinstance(values, (str, bytes))
    ):
        raise FieldTypeError(field, f"a list of {k} numbers or nil", values)
    if len(values) != k:
        raise DimensionError(field, k, len(values))
    out = [0.0] * k
    present = [False] * k
    for i, v in enumerate(values):
        if v is None:
            continue
        if type(v) is float:  # the common case, checked first: this runs every step
            fv = v
        elif _is_number(v):
            fv = _to_float(v)
        else:
            raise FieldTypeError(field, "a number or nil", v, index=i)
        if not math.isfinite(fv) or abs(fv) > REWARD_MAX:
            got = v if isinstance(v, int) and not math.isfinite(fv) else fv
            raise ValueRangeError(
                field, f"a finite number within +-{REWARD_MAX:g} or nil", got, index=i
            )
        out[i] = fv
        present[i] = True
    return np.array(out, dtype=np.float64), np.array(present, dtype=bool)


#: The largest reward magnitude (SPEC 1): eq 11 moves an estimate by a rate of at most 2
#: times the difference between the reward and it, and eq 12 sums channels, so rewards
#: within +-1e100 keep every estimate and prediction finite, where two rewards near the
#: float64 limit (1.7e308) of opposite sign would overflow to inf and then NaN.
REWARD_MAX = 1e100


def reward_value(value: Any, field: str = "value", index: int | None = None) -> float:
    """A reward: a finite number with magnitude <= REWARD_MAX."""
    if not _is_number(value) or isinstance(value, bool):
        raise FieldTypeError(field, "a number", value, index=index)
    fv = _to_float(value)
    if not math.isfinite(fv) or abs(fv) > REWARD_MAX:
        got = value if isinstance(value, int) and not math.isfinite(fv) else fv
        raise ValueRangeError(field, f"a finite number within +-{REWARD_MAX:g}", got, index=index)
    return fv


def finite_number(value: Any, field: str) -> float:
    if not _is_number(value) or isinstance(value, bool):
        raise FieldTypeError(field, "a number", value)
    fv = _to_float(value)
    if not math.isfinite(fv):
        raise ValueRangeError(field, "a finite number", value if isinstance(value, int) else fv)
    return fv


def whole_number(value: Any, field: str, minimum: int = 0, maximum: int | None = None) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise FieldTypeError(field, "an integer", value)
    iv = int(value)
    if iv < minimum or (maximum is not None and iv > maximum):
        hi = "" if maximum is None else f" and <= {maximum}"
        raise ValueRangeError(field, f"an integer >= {minimum}{hi}", iv)
    return iv


def seq_number(value: Any, field: str) -> int:
    """A seq, stream message number, ``min_seq``, ``at_seq``, ``timeout_ms``...: an integer
    in [0, 2^63-1] (SPEC 17), else an error naming ``field``."""
    return whole_number(value, field, 0, SEQ_MAX)
