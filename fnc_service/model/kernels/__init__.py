"""The model's compiled loops (and the daemon's step-batch scanner), and the one place
that chooses which ones run.

Three paths give the same bits; the first available is used, once per process:

- ``"aot"``: ``_aot_kernels.<ext-suffix>.so`` in this folder, built ahead of time by
  :mod:`.build` (``make setup``, ``fnc-service build-kernels``); a process that loads it
  never imports numba (about 130 MB less RSS, no JIT cache to read). It is used only if it
  was built from the current kernel sources (its ``source_hash()`` matches) and exports
  every kernel.
- ``"jit"``: the numba kernels of :mod:`.transition_kernels`, :mod:`.model_kernels` and
  :mod:`.wire_kernels`, imported (and compiled, or read from numba's cache) by the first
  model that needs them.
- ``"numpy"``: no compiled kernels; the stores and the model run numpy code.

``FNC_NO_NUMBA=1`` selects numpy, ``FNC_NO_AOT=1`` the JIT.

::

    from fnc_service.model import kernels
    kernels.kernel_path()                    # "aot" | "jit" | "numpy"
    table = kernels.transition_table(np.uint16)   # the sparse store's kernels, or None
    k = kernels.model_table()                # the model's whole-array loops, or None
"""

from __future__ import annotations

import hashlib
import importlib
import importlib.util
import os
import types
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "HAVE_NUMBA",
    "SOURCES",
    "kernel_path",
    "source",
    "source_hash",
    "transition_table",
    "model_table",
    "wire_table",
]

_HERE = Path(__file__).resolve().parent
#: The kernel sources an AOT module is built from (its ``source_hash()`` digests them).
SOURCES = ("transition_kernels.py", "model_kernels.py", "wire_kernels.py")
AOT_MODULE = __name__ + "._aot_kernels"
# kernels taking the arena's columns: exported once per column dtype, "<name>__u2" / "__i4"
TYPED_KERNELS = (
    "add_outer_kernel",
    "add_outer_where_kernel",
    "max_into_kernel",
    "max_into_where_kernel",
    "compact_kernel",
    "get_kernel",
)
PLAIN_KERNELS = ("room_kernel", "permute_rows_kernel")
MODEL_KERNELS = (
    "transitions_dense",
    "rewards_whole",
    "act_whole",
    "steps_whole",
    "outcomes_dense",
    "unc_rewards",
    "in_unit_interval",
)
#: The daemon's step-batch scanner (:mod:`.wire_kernels`).
WIRE_KERNELS = ("scan_step_batch",)
COL_TAGS = ("u2", "i4")  # np.dtype(...).str[1:] of the two column dtypes

_disabled = os.environ.get("FNC_NO_NUMBA", "") not in ("", "0")
_tables: dict[str, Any] = {}  # AOT kernel tables by column tag
_source: tuple[str, Any] | None = None  # set by source()
_model: Any = None  # set by model_table(): a module, or False for numpy
_wire: Any = None  # set by wire_table(): a module, or False for numpy


def source_hash() -> int:
    """63-bit digest of the kernel sources: an AOT module built from other sources is stale."""
    h = hashlib.sha256()
    for name in SOURCES:
        h.update((_HERE / name).read_bytes())
    return int.from_bytes(h.digest()[:8], "little") >> 1


def _load_aot() -> Any:
    """The AOT module if built from the current sources and complete, else None."""
    if _disabled or os.environ.get("FNC_NO_AOT", "") not in ("", "0"):
        return None
    try:
        mod = importlib.import_module(AOT_MODULE)
        if mod.source_hash() != source_hash():
            return None  # kernels edited since the build: the JIT path takes over
    except (ImportError, OSError, AttributeError):
        return None
    names = list(PLAIN_KERNELS) + list(MODEL_KERNELS) + list(WIRE_KERNELS)
    names += [f"{n}__{t}" for n in TYPED_KERNELS for t in COL_TAGS]
    return mod if all(hasattr(mod, n) for n in names) else None


_aot = _load_aot()
#: numba's JIT will be imported by the first model that needs kernels: numba is importable,
#: not disabled, and there is no usable AOT module. Read it after :func:`source`.
HAVE_NUMBA = _aot is None and not _disabled and importlib.util.find_spec("numba") is not None


def source() -> tuple[str, Any]:
    """("aot" | "jit" | "numpy", module or None): the kernels this process runs."""
    global _source, HAVE_NUMBA
    if _source is None:
        if _aot is not None:
            _source = ("aot", _aot)
        elif HAVE_NUMBA:
            try:
                from fnc_service.model.kernels import transition_kernels
            except ImportError:  # a broken numba install: the numpy path takes over
                HAVE_NUMBA = False
                _source = ("numpy", None)
            else:
                _source = ("jit", transition_kernels)
        else:
            _source = ("numpy", None)
    return _source


def kernel_path() -> str:
    """Which kernels stores and models run: "aot", "jit" (numba imported) or "numpy"."""
    return source()[0]


def transition_table(col_dtype: Any = None, use_numba: bool | None = None) -> Any:
    """The sparse store's kernels for arena columns of ``col_dtype``, or None (numpy path).

    AOT functions are typed: each exported variant is picked here, once per store, by the
    store's column dtype (the other arguments have fixed dtypes), never per call.
    ``use_numba=False`` asks for numpy; ``True`` requires compiled kernels.
    """
    if use_numba is False:
        return None
    path, mod = source()
    if mod is None:
        if use_numba:
            raise RuntimeError(
                "use_numba=True but no compiled kernels are available "
                "(numba not importable, or FNC_NO_NUMBA=1)"
            )
        return None
    if path == "jit":
        return mod  # dispatchers type each call themselves
    tag = np.dtype(col_dtype if col_dtype is not None else np.uint16).str[1:]
    table = _tables.get(tag)
    if table is None:
        table = types.SimpleNamespace(
            **{n: getattr(mod, n) for n in PLAIN_KERNELS},
            **{n: getattr(mod, f"{n}__{tag}") for n in TYPED_KERNELS},
        )
        _tables[tag] = table
    return table


def model_table() -> Any:
    """The model's whole-array loops (AOT module or :mod:`.model_kernels`), or None."""
    global _model
    if _model is None:
        _model = False
        path, aot = source()
        if path == "aot":
            _model = aot  # one exported variant each: the arguments' dtypes never vary
        elif path == "jit":
            try:
                from fnc_service.model.kernels import model_kernels
            except ImportError:  # a broken numba install: numpy takes over
                pass
            else:
                _model = model_kernels
    return _model or None


def wire_table() -> Any:
    """The daemon's step-batch scanner (AOT module or :mod:`.wire_kernels`), or None
    (the daemon then judges every batch on its general path)."""
    global _wire
    if _wire is None:
        _wire = False
        path, aot = source()
        if path == "aot":
            _wire = aot
        elif path == "jit":
            try:
                from fnc_service.model.kernels import wire_kernels
            except ImportError:
                pass
            else:
                _wire = wire_kernels
    return _wire or None
