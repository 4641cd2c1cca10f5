"""Build the AOT kernels, ``fnc_service/model/kernels/_aot_kernels.<ext-suffix>.so``.

Usage: ``fnc-service build-kernels [--force]`` (in the environment the daemon runs in,
after ``pip install``), or ``.venv/bin/python tools/build_kernels.py [--force]`` in a
checkout (``make setup`` runs it). Needs numba and a C compiler; the module is written
next to this file, so the installed package must be writable by whoever runs it.

A process that loads the AOT module never imports numba (~130 MB less RSS, no JIT cache
loading). Signatures are not written by hand: the JIT kernels of ``transition_kernels.py``,
``model_kernels.py`` and ``wire_kernels.py`` are exercised on every variant the package
uses (uint16 and int32 arena columns, dense and sparse stores, models with and without
the reward boost, the daemon's batch scanner...),
then each dispatcher's compiled signatures are exported with ``numba.pycc.CC``. Kernels
taking the arena's columns are exported once per column dtype as ``<name>__u2`` /
``<name>__i4`` (the loader picks one per store); every other kernel must have exactly one
signature. The module also exports ``source_hash()``, the digest of the kernel sources:
the loader ignores a module built from other sources (the JIT path takes over).

Idempotent: nothing is rebuilt when the module present matches the sources (``--force``
rebuilds). Exit status 0 when the module is built or up to date, 1 with a message otherwise.
"""

from __future__ import annotations

import argparse
import inspect
import os
import shutil
import subprocess
import sys
import sysconfig
import tempfile
import time
from pathlib import Path
from typing import Any

__all__ = ["main"]

PKG = Path(__file__).resolve().parent
ROOT = PKG.parents[2]  # the checkout, or site-packages of an installed package
MODULE = "_aot_kernels"


class BuildError(Exception):
    """The AOT module cannot be built (message says why)."""


def _current_hash_of_built() -> int | None:
    """source_hash() of the module present, read in a fresh process (None if unusable)."""
    code = "import fnc_service.model.kernels._aot_kernels as m; print(m.source_hash())"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    r = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=env, cwd=ROOT
    )
    try:
        return int(r.stdout.strip()) if r.returncode == 0 else None
    except ValueError:
        return None


def _exercise() -> None:
    """Run every kernel variant the package calls, through the package's own code."""
    import numpy as np

    from fnc_service.model import kernels
    from fnc_service.model import transitions as tr
    from fnc_service.model.cartographer import Cartographer

    if kernels.kernel_path() != "jit":
        raise BuildError(
            f"expected the numba JIT kernels, got {kernels.kernel_path()!r} (is numba installed?)"
        )
    rng = np.random.default_rng(0)
    for n_cols in (50, (1 << 16) + 10):  # uint16 and int32 arena columns
        t = tr.SparseTransitions(40, n_cols, merge_min=1)
        for _ in range(60):  # long rows: tails merged, rows relocated, arena compacted
            rows = np.sort(rng.choice(40, 8, replace=False))
            cols = np.sort(rng.choice(min(n_cols, 200), 30, replace=False))
            t.add_outer(rows, rng.random(8) + 0.1, cols, rng.random(30) + 0.1)
        t.max_into(np.zeros((4, n_cols)), np.array([0, 3, 9]), np.ones(3), np.zeros((10, 4)))
        t.add_outer_where(rng.random(40), rng.random(n_cols), 0.1)
        t._compact()  # freed blocks are reused, so the warm-up may never compact by itself
        t._relayout()  # the dense rows back in row order (a store this small never is)
        t.max_into_where(np.zeros((4, n_cols)), rng.random(10), 0.1, np.zeros((10, 4)))
        t.get(1, 2)
        t.to_coo()
        # add_outer_where runs in the kernel only for stores of at most CHUNK_WORK cells
        # (larger ones are sliced in Python), so the int32 variant needs a one-row store.
        one = tr.SparseTransitions(1, n_cols, merge_min=1)
        one.add_outer_where(np.array([0.5]), rng.random(n_cols), 0.1)
    for kw in (
        dict(),
        dict(
            reward_boost=True,
            reward_aggregation="max",
            uncertainty_before_first_act="zero",
            trace_floor=0.0,
        ),
        dict(storage="sparse", n_rewards=0),
    ):
        opts: dict[str, Any] = dict(n_features=6, n_actions=2, n_rewards=2)
        opts.update(kw)
        m = Cartographer(**opts)
        for step in range(6):
            rewards = [float(step), None][: m.n_rewards]
            m.observe(rng.random(6), rewards)
            m.predict()
            m.predict(rng.random(6))
            m.act([step % 2, 1])
        if m.steps_in_one_call:  # the fast lane's model call (a dense model)
            k = m.n_rewards
            m.steps_valid(
                rng.random((3, 6)), np.zeros((3, k)), np.ones((3, k), bool), np.ones((3, 2))
            )
    _exercise_fast_lane()


def _exercise_fast_lane() -> None:
    """The daemon's step-batch scanner, through the fast lane's own code."""
    from fnc_service.daemon import fastlane
    from protocol import codec
    from protocol.messages import step_to_wire

    msgs = [
        codec.encode(step_to_wire(i, [0.5] * 6, [1.0, None], [1, 0], writer="w", n=i))
        for i in range(3)
    ]
    if fastlane.scan(codec.batch_payload(msgs), 6, 2, 2, 16) is None:
        raise BuildError("the step-batch scanner refused a plain batch in the warm-up")


def _signatures() -> list[tuple[str, object, object]]:
    """(exported name, python function, signature) for every kernel variant used."""
    from fnc_service.model.kernels import model_kernels as _model_kernels
    from fnc_service.model.kernels import transition_kernels as _kernels
    from fnc_service.model.kernels import wire_kernels as _wire_kernels

    exports = []
    for mod in (_kernels, _model_kernels, _wire_kernels):
        for name in mod.__all__:
            disp = getattr(mod, name)
            params = list(inspect.signature(disp.py_func).parameters)
            cres = list(disp.overloads.values())
            if not cres:
                raise BuildError(f"{mod.__name__}.{name} was not exercised by the warm-up")
            by_tag: dict[str, list] = {}
            for c in cres:
                tag = ""
                if "acols" in params:
                    dt = c.signature.args[params.index("acols")].dtype
                    tag = "__" + {"uint16": "u2", "int32": "i4"}.get(str(dt), str(dt))
                by_tag.setdefault(tag, []).append(c.signature)
            for tag, sigs in by_tag.items():
                if len(sigs) != 1:
                    raise BuildError(
                        f"{name}{tag} is called with {len(sigs)} signatures "
                        f"({sigs}): the loader could not pick one"
                    )
                exports.append((name + tag, disp.py_func, sigs[0]))
    return exports


def _numpy_error_model() -> None:
    """Compile the exports with ``error_model="numpy"``, as the kernels' ``@njit`` does.

    numba.pycc compiles each export with default flags (the "python" error model: every
    float division checks its divisor for zero, which keeps the loops from vectorising;
    7x slower on the reward update's 12k divisions). The kernels never divide by zero
    (every divisor is 1 + occurrences), so both models give the same bits.
    """
    from numba.pycc import compiler

    base: Any = compiler.Flags
    if getattr(base, "_fnc_numpy_errors", False):
        return

    class Flags(base):  # numba's class (Any here), patched at build time
        _fnc_numpy_errors = True

        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            self.error_model = "numpy"

    compiler.Flags = Flags  # type: ignore[misc]


def build(force: bool = False) -> int:
    sys.path.insert(0, str(ROOT))
    # the JIT kernels must run here, whatever the caller's environment selects
    os.environ.pop("FNC_NO_NUMBA", None)
    os.environ["FNC_NO_AOT"] = "1"
    try:
        import numba
        from numba.pycc import CC
    except ImportError as exc:
        raise BuildError(f"numba is not importable ({exc})") from None
    from fnc_service.model import kernels

    want = kernels.source_hash()
    suffix = sysconfig.get_config_var("EXT_SUFFIX") or ".so"
    target = PKG / (MODULE + suffix)
    if not force and target.exists() and _current_hash_of_built() == want:
        print(f"build_kernels: {target.relative_to(ROOT)} is up to date")
        return 0
    t0 = time.perf_counter()
    _exercise()
    exports = _signatures()
    _numpy_error_model()
    cc = CC(MODULE)
    cc.target_cpu = "host"  # built on the machine that runs it: same code as the JIT
    for name, func, sig in exports:
        cc.export(name, sig)(func)

    def source_hash():
        return want

    cc.export("source_hash", "i8()")(source_hash)
    with tempfile.TemporaryDirectory(prefix="fnc-aot-") as tmp:
        cc.output_dir = tmp
        cc.compile()
        built = Path(tmp) / cc.output_file
        if not built.exists():
            raise BuildError(f"numba.pycc produced no {built.name}")
        # replace atomically: a running process keeps the module it mapped
        staged = PKG / (MODULE + suffix + ".tmp")
        shutil.copyfile(built, staged)
        os.replace(staged, target)
    if _current_hash_of_built() != want:
        target.unlink(missing_ok=True)
        raise BuildError("the built module does not import (removed)")
    print(
        f"build_kernels: built {target.relative_to(ROOT)} with numba {numba.__version__} "
        f"in {time.perf_counter() - t0:.0f} s, {len(exports)} kernels:"
    )
    for name, _, sig in exports:
        print(f"  {name}{sig}")
    return 0


def main(argv: list[str] | None = None, prog: str | None = None) -> int:
    ap = argparse.ArgumentParser(prog=prog, description=__doc__.split("\n")[0])
    ap.add_argument("--force", action="store_true", help="rebuild even if up to date")
    args = ap.parse_args(argv)
    try:
        return build(force=args.force)
    except BuildError as exc:
        print(
            f"build_kernels: FAILED: {exc}; the JIT kernels (or numpy) will be used",
            file=sys.stderr,
        )
        return 1
    except Exception as exc:  # a numba/compiler failure: say so, never a silent success
        print(
            f"build_kernels: FAILED: {type(exc).__name__}: {exc}; the JIT kernels (or numpy) "
            "will be used",
            file=sys.stderr,
        )
        return 1


if __name__ == "__main__":
    sys.exit(main())
