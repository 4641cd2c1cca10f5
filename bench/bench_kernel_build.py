"""How the model's compiled kernels should be built (docs/kernels.md): numba.pycc against
its alternatives, measured in one run.

Usage::

    .venv/bin/python bench/bench_kernel_build.py                # 5 repetitions
    .venv/bin/python bench/bench_kernel_build.py --reps 3 --quick

Variants, each in fresh interpreters (nothing shared between runs):

* ``aot``: the numba.pycc module, built here from the current sources into a scratch copy
  of the package (``fnc_service.model.kernels.build --force``, numba's cache cold), the baseline;
* ``jit-cold``: numba JIT (``FNC_NO_AOT=1``) with an empty ``NUMBA_CACHE_DIR`` each run:
  what the first start after an install costs;
* ``jit-warm``: the same with the cache left by a previous run;
* ``numpy``: ``FNC_NO_NUMBA=1``;
* ``c``: the five model kernels (``fnc_service/model/kernels/model_kernels.py``) in C
  (``bench/c_model_kernels.c``, built with gcc here), for measurement only. At M=16 every
  compiled loop of a step is one of them (numba is not imported: ``FNC_NO_AOT=1
  FNC_NO_NUMBA=1``); at M=1000 the sparse store's kernels are not ported, so that row runs
  the C model kernels with the AOT store kernels ("c+aot").

Figures per variant and case: build time (once per variant), start-up to the first applied
step (wall time from spawning the interpreter to the end of the first observe + predict +
act, median of the repetitions), peak RSS of the process (``ru_maxrss``, median), and the
steady time per step after a warm-up (median). Every figure is also given as a ratio to
``aot`` of the same run. The cases are bench_model's: ``small`` (M=16, N=4, K=4, paper
mode) and ``compat`` (M=1000, N=10, K=2, naive-cartographer compatible, sparse store). Each
run also hashes the model's final predictions: every variant must give the same bits.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import statistics
import subprocess
import sys
import sysconfig
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
C_SOURCE = ROOT / "bench" / "c_model_kernels.c"
CASES = {"small": "M=16", "compat": "M=1000"}

# The child: start-up to the first applied step, then steady steps, then a digest.
CHILD = r"""
import json, os, resource, sys, time
import numpy as np
sys.path.insert(0, os.environ["BENCH_DIR"])
from bench_model import _inputs, _ours
from fnc_service.model import kernels
case, variant, trace_file = sys.argv[1:4]
warm, steps = int(sys.argv[4]), int(sys.argv[5])
if variant == "c":
    import types
    import _fnc_ckernels as ck
    def outcomes_dense(td, occ, s, othr, n2):
        out = np.zeros((n2, s.shape[0]))
        ck.outcomes_dense(out, td, occ, s, othr, n2)
        return out
    def act_whole(x, f, a, n2, gr, floor, occ, thr, old, n_old, sel, selx):
        ck.act_whole(x, f, a, n2, gr, floor, occ)
        return -1  # no list of rows: the next observation scans X itself

    def unc_rewards(unc, rewards, occ, s, q, max_rewards, zero_u, n2):
        unc[:] = 0.0
        rewards[:] = 0.0
        ck.unc_rewards(unc, rewards, occ, s, q, max_rewards, zero_u, n2)
    kernels._model = types.SimpleNamespace(  # what kernels.model_table() hands the model
        transitions_dense=ck.transitions_dense, rewards_whole=ck.rewards_whole,
        act_whole=act_whole, outcomes_dense=outcomes_dense, unc_rewards=unc_rewards)
z = np.load(trace_file)
trace = {k: z[k] for k in z.files}
trace.update(m=int(trace["m"]), n=int(trace["n"]), k=int(trace["k"]))
m = _ours(case, trace["m"], trace["n"], trace["k"])
def step(t):
    sensors, rewards, actions = _inputs(trace, t)
    m.observe(sensors, rewards)
    p = m.predict()
    m.act(actions)
    return p
step(0)
first = time.time()
first_cpu = sum(os.times()[:2])  # user + system CPU of this process since it started
for t in range(1, 1 + warm):
    step(t)
t0, c0 = time.perf_counter(), time.process_time()
for t in range(1 + warm, 1 + warm + steps):
    p = step(t)
per_step = (time.perf_counter() - t0) / steps
per_step_cpu = (time.process_time() - c0) / steps
h = __import__("hashlib").sha256()
for a in (p.outcomes, p.rewards, p.uncertainties):
    h.update(np.ascontiguousarray(a).tobytes())
print(json.dumps({"first": first, "first_cpu": first_cpu, "per_step": per_step,
                  "per_step_cpu": per_step_cpu, "digest": h.hexdigest()[:16],
                  "kernels": kernels.kernel_path(),
                  "numba_imported": "numba" in sys.modules,
                  "rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))
"""


def _cpu() -> str:
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True).stdout
        for line in out.splitlines():
            if line.startswith("Model name:"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "?"


def build_aot(work: Path) -> float:
    """Copy the package to ``work`` and build its AOT module there; seconds taken."""
    for pkg in ("fnc_service", "protocol"):
        shutil.copytree(
            ROOT / pkg, work / pkg, ignore=shutil.ignore_patterns("_aot_kernels*", "__pycache__")
        )
    cache = work / "numba-cache-build"
    env = dict(os.environ, PYTHONPATH=str(work), NUMBA_CACHE_DIR=str(cache))
    t0 = time.perf_counter()
    r = subprocess.run(
        [sys.executable, "-m", "fnc_service.model.kernels.build", "--force"],
        cwd=work,
        env=env,
        capture_output=True,
        text=True,
    )
    took = time.perf_counter() - t0
    if r.returncode != 0:
        raise SystemExit(f"AOT build failed:\n{r.stdout[-2000:]}{r.stderr[-3000:]}")
    return took


def build_c(out_dir: Path) -> float:
    """Compile bench/c_model_kernels.c into ``out_dir``; seconds taken."""
    cc = shutil.which("gcc") or shutil.which("cc")
    if cc is None:
        raise SystemExit("no C compiler (gcc/cc) on PATH")
    target = out_dir / ("_fnc_ckernels" + (sysconfig.get_config_var("EXT_SUFFIX") or ".so"))
    # -march=native: like the AOT build's target_cpu="host"; no fast-math and no FP
    # contraction (an FMA rounds once, where numba rounds the product and the sum).
    cmd = [
        cc,
        "-O3",
        "-march=native",
        "-ffp-contract=off",
        "-fno-fast-math",
        "-shared",
        "-fPIC",
        f"-I{sysconfig.get_paths()['include']}",
        str(C_SOURCE),
        "-o",
        str(target),
    ]
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True)
    return time.perf_counter() - t0


def run_child(
    case: str,
    variant: str,
    trace_file: Path,
    warm: int,
    steps: int,
    env_extra: dict[str, str],
    pythonpath: list[Path],
) -> dict:
    env = dict(
        os.environ,
        BENCH_DIR=str(ROOT / "bench"),
        PYTHONPATH=os.pathsep.join(str(p) for p in pythonpath),
        **env_extra,
    )
    for key in ("FNC_NO_AOT", "FNC_NO_NUMBA"):
        if key not in env_extra:
            env.pop(key, None)
    t0 = time.time()
    r = subprocess.run(
        [sys.executable, "-c", CHILD, case, variant, str(trace_file), str(warm), str(steps)],
        capture_output=True,
        text=True,
        env=env,
    )
    if r.returncode != 0:
        raise SystemExit(f"{case}/{variant} failed:\n{r.stderr[-3000:]}")
    row = json.loads(r.stdout.strip().splitlines()[-1])
    row["startup"] = row["first"] - t0
    return row


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--reps", type=int, default=5, help="fresh processes per figure")
    ap.add_argument("--quick", action="store_true", help="fewer steady steps")
    args = ap.parse_args(argv)
    sys.path.insert(0, str(ROOT / "bench"))
    sys.path.insert(0, str(ROOT))
    import numpy as np
    from bench_model import make_trace

    steady = {"small": 1000 if args.quick else 5000, "compat": 150 if args.quick else 600}
    warm = 50
    with tempfile.TemporaryDirectory(prefix="fnc-kbuild-") as tmp:
        work = Path(tmp)
        (work / "aot").mkdir()
        (work / "c").mkdir()
        print(
            f"machine: {os.cpu_count()} CPUs, {_cpu()}; Python {platform.python_version()}; "
            f"load average {' '.join(f'{v:.2f}' for v in os.getloadavg())}",
            flush=True,
        )
        builds = {"aot": build_aot(work / "aot"), "c": build_c(work / "c")}
        print(f"build: aot {builds['aot']:.1f} s, c {builds['c']:.2f} s", flush=True)
        traces = {}
        for case in CASES:
            tr = make_trace(case, 1 + warm + steady[case])
            traces[case] = work / f"{case}.npz"
            np.savez(traces[case], **{k: v for k, v in tr.items() if k != "sha256"})
        aot_path = [work / "aot"]
        variants = {
            "aot": ({}, aot_path),
            "jit-cold": ({"FNC_NO_AOT": "1"}, [ROOT]),
            "jit-warm": ({"FNC_NO_AOT": "1"}, [ROOT]),
            "numpy": ({"FNC_NO_NUMBA": "1"}, [ROOT]),
            "c": ({}, [work / "c", *aot_path]),
        }
        # Repetitions outer, variants inner: on a shared machine every variant sees the
        # same spread of load, so the ratios hold even when the absolute figures move.
        results: dict[tuple[str, str], list[dict]] = {
            (case, variant): [] for case in CASES for variant in variants
        }
        for rep in range(args.reps):
            for case in CASES:
                for variant, (extra, path) in variants.items():
                    extra = dict(extra)
                    if variant == "c" and case == "small":
                        extra.update(FNC_NO_AOT="1", FNC_NO_NUMBA="1")
                    if variant == "jit-cold":
                        extra["NUMBA_CACHE_DIR"] = str(work / f"cache-{case}-{rep}")
                    elif variant == "jit-warm":
                        # the cache the cold run of this repetition has just filled
                        extra["NUMBA_CACHE_DIR"] = str(work / f"cache-{case}-{rep}")
                    r = run_child(case, variant, traces[case], warm, steady[case], extra, path)
                    if variant == "aot" and r["kernels"] != "aot":
                        raise SystemExit("the freshly built AOT module was not used")
                    results[case, variant].append(r)
                    print(
                        f"  rep {rep + 1} {case:6s} {variant:8s} kernels={r['kernels']:5s} "
                        f"numba imported={r['numba_imported']!s:5s} "
                        f"start-up {r['startup']:.3f} s ({r['first_cpu']:.2f} s CPU), "
                        f"RSS {r['rss_mb']:.0f} MB, {r['per_step_cpu'] * 1e6:.1f} us/step CPU",
                        flush=True,
                    )

    med = statistics.median
    print()
    print(
        f"reps={args.reps} per figure (median); steady steps: small {steady['small']}, "
        f"compat {steady['compat']} after {warm} warm-up steps; ratios = variant / aot"
    )
    head = (
        f"{'case':13s} {'variant':9s} {'build s':>7s} {'start-up s':>10s} {'x aot':>6s} "
        f"{'CPU s':>6s} {'x aot':>6s} {'RSS MB':>6s} {'x aot':>6s} {'us/step':>7s} "
        f"{'x aot':>6s} {'wall us':>7s} {'store':>5s}  digest"
    )
    print(head)
    print("-" * len(head))
    digests_ok = True
    for case, label in CASES.items():
        base = results[case, "aot"]

        def fig(rows: list[dict], key: str) -> float:
            return med(r[key] for r in rows)

        for variant in variants:
            rows = results[case, variant]
            ratio = {
                k: fig(rows, k) / fig(base, k)
                for k in ("startup", "first_cpu", "rss_mb", "per_step_cpu")
            }
            digests = {r["digest"] for r in rows}
            kernels = ",".join(sorted({r["kernels"] for r in rows}))
            same = digests == {base[0]["digest"]}
            digests_ok &= same
            build = builds.get(variant)
            name = "c+aot" if variant == "c" and case == "compat" else variant
            print(
                f"{case + ' ' + label:13s} {name:9s} "
                f"{(f'{build:.1f}' if build is not None else '-'):>7s} "
                f"{fig(rows, 'startup'):>10.3f} {ratio['startup']:>5.2f}x "
                f"{fig(rows, 'first_cpu'):>6.2f} {ratio['first_cpu']:>5.2f}x "
                f"{fig(rows, 'rss_mb'):>6.0f} {ratio['rss_mb']:>5.2f}x "
                f"{fig(rows, 'per_step_cpu') * 1e6:>7.1f} {ratio['per_step_cpu']:>5.2f}x "
                f"{fig(rows, 'per_step') * 1e6:>7.1f} {kernels:>5s}  "
                f"{'same' if same else 'DIFFERS ' + ','.join(sorted(digests))}"
            )
    print(f"load average at the end: {' '.join(f'{v:.2f}' for v in os.getloadavg())}")
    print(
        "start-up s = wall time from spawning the interpreter to the first step applied; "
        "CPU s = the process's user+system CPU by then (less sensitive to other load)\n"
        "us/step = process CPU time per steady step; wall us = the same by wall clock"
    )
    print(
        "store = kernels.kernel_path() (the sparse store's kernels; at M=16 the c row "
        "runs the model kernels in C and no store kernel)"
    )
    print(
        "build s: aot = fnc_service.model.kernels.build --force (cold numba cache), c = gcc -O3 "
        "of the five model kernels; jit pays its compilation in the cold start-up instead"
    )
    if not digests_ok:
        print("ERROR: some variant gave other bits than aot")
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
