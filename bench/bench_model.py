"""Benchmark of the FNC model core (issue 2): steps/s and peak memory for three cases.

Usage::

    .venv/bin/python bench/bench_model.py                 # all cases, full lengths
    .venv/bin/python bench/bench_model.py --quick         # short runs, for a smoke check
    .venv/bin/python bench/bench_model.py --case drift --steps 2000
    .venv/bin/python bench/bench_model.py --repeat 3      # keep the fastest of 3 timing runs

Cases (each step is observe + predict + act, timed around those three calls only):

* ``compat``: ``Cartographer.like_naive_cartographer``, M=1000, N=10, K=2, 1% of the
  features active at random each step (fuzzy values), one random action, 30% rewards absent.
  Where ``.venv-ref`` exists (``tools/ref_env.py --ensure``), the reference library
  ``naive-cartographer==3.0.1`` runs the identical seeded trace *in its own process* under
  Python 3.12 (the bridge's pipe would make it look slower than it is), warmed up so numba's
  compile time is excluded, and the ratio is printed.  Target: >= 10x the library.
* ``drift``: "drifting bins", paper mode with the default ``trace_floor``: 20 sensors each
  one-hot over 500 bins (M=10,000), every bin moving -1/0/+1 at random each step, N=10 with
  one random action per step, K=2 with 30% absent, 10,000 steps.
  Target: >= 1,000 steps/s and < 300 MB peak.
* ``small``: M=16, N=4, K=4, paper mode, fuzzy sensors.  Target: >= 20,000 steps/s.

Our model runs twice per case by default: ``ours`` (numba kernels for the sparse store, when
numba is importable) and ``ours-np`` (``FNC_NO_NUMBA=1``, the pure-numpy path), so the table
shows whether the compiled helper earns its place (``--numba on|off|both``).

Memory, per case, each in a fresh subprocess so the peaks do not mix:

* ``peak RSS``: ``resource.getrusage(RUSAGE_SELF).ru_maxrss`` of the timing process (the
  whole process: interpreter, numpy, numba if loaded, the compact trace and the model);
  ``base RSS`` is the current RSS (``VmRSS``) just before the measured model is built, after
  a same-size warm-up model has been dropped.
* ``tracemalloc``: peak of Python + numpy allocations (numpy reports its buffers to
  tracemalloc) in a second run of the same trace; tracemalloc slows the run, so it is not
  the timing run.  ``--no-tracemalloc`` skips it; with ``--numba both`` only the numba run
  gets one (the pure-numpy path is slow under tracemalloc).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

__all__ = ["CASES", "make_trace", "main"]

ROOT = Path(__file__).resolve().parent.parent
SEED = 20260501

CASES = {
    # name: (M, N, K, default steps, quick steps)
    "compat": (1000, 10, 2, 2000, 300),
    "drift": (10_000, 10, 2, 10_000, 1000),
    "small": (16, 4, 4, 20_000, 3000),
}
TARGETS = {
    "compat": ">= 10x reference (wall)",
    "drift": ">= 1,000 steps/s, < 300 MB",
    "small": ">= 20,000 steps/s",
}


def make_trace(case: str, steps: int, seed: int = SEED) -> dict:
    """The case's seeded trace in compact arrays (shared by our run and the library's)."""
    import numpy as np

    m, n, k, _, _ = CASES[case]
    rng = np.random.default_rng(seed)
    if case == "compat":
        active = max(1, m // 100)
        idx = np.stack([rng.choice(m, size=active, replace=False) for _ in range(steps)])
        val = rng.uniform(0.05, 1.0, size=(steps, active))
    elif case == "drift":
        sensors, bins = 20, 500
        pos = np.empty((steps, sensors), dtype=np.int64)
        cur = rng.integers(0, bins, size=sensors)
        for t in range(steps):
            cur = np.clip(cur + rng.integers(-1, 2, size=sensors), 0, bins - 1)
            pos[t] = cur
        idx = pos + np.arange(sensors) * bins
        val = np.ones((steps, sensors))
    else:
        idx = np.tile(np.arange(m), (steps, 1))
        val = rng.random((steps, m))
        val[rng.random((steps, m)) < 0.4] = 0.0
    action = rng.integers(0, n, size=steps)
    rewards = rng.uniform(-1.0, 1.0, size=(steps, k))
    rewards[rng.random((steps, k)) < 0.3] = np.nan
    digest = hashlib.sha256()
    for arr in (
        idx.astype(np.int64),
        val.astype(np.float64),
        action.astype(np.int64),
        np.nan_to_num(rewards, nan=-99.0),
    ):
        digest.update(np.ascontiguousarray(arr).tobytes())
    return {
        "m": m,
        "n": n,
        "k": k,
        "idx": idx,
        "val": val,
        "action": action,
        "rewards": rewards,
        "sha256": digest.hexdigest()[:16],
    }


def _inputs(trace: dict, t: int):
    import numpy as np

    sensors = np.zeros(trace["m"])
    sensors[trace["idx"][t]] = trace["val"][t]
    actions = np.zeros(trace["n"])
    actions[trace["action"][t]] = 1.0
    rewards = [None if np.isnan(r) else float(r) for r in trace["rewards"][t]]
    return sensors, rewards, actions


def _rss_mb() -> float:
    """Peak RSS so far (ru_maxrss, KiB on Linux)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _current_rss_mb() -> float:
    """RSS right now (VmRSS), for the baseline before the measured model exists."""
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return float("nan")


def _ours(case: str, m: int, n: int, k: int):
    from fnc_service.model import Cartographer

    if case == "compat":
        return Cartographer.like_naive_cartographer(m, n, n_rewards=k)
    return Cartographer(n_features=m, n_actions=n, n_rewards=k)


def _worker(case: str, impl: str, steps: int, measure: str) -> dict:
    """Runs inside a fresh subprocess; returns one result row."""
    trace = make_trace(case, steps)
    m, n, k = trace["m"], trace["n"], trace["k"]
    if impl == "ref":
        from cartographer.model import NaiveCartographer

        def build(mm, nn, kk):
            return NaiveCartographer(n_sensors=mm, n_actions=nn, n_rewards=kk)

        def step(model, sensors, rewards, actions):
            model.update_sensors_and_rewards(sensors, rewards if k > 1 else rewards[0])
            model.predict()
            model.update_actions(actions)
    else:

        def build(mm, nn, kk):
            return _ours(case, mm, nn, kk)

        def step(model, sensors, rewards, actions):
            model.observe(sensors, rewards)
            model.predict()
            model.act(actions)

    # Warm up on a model of the same size (so the same code paths run: numba compiles or
    # loads its kernels on first call, in the library and in ours), then throw it away.
    warm = build(m, n, k)
    for t in range(3):
        step(warm, *_inputs(trace, t))
    del warm

    if measure == "mem":
        import tracemalloc

        tracemalloc.start()
    base_rss = _current_rss_mb()
    model = build(m, n, k)
    elapsed = cpu = 0.0
    for t in range(steps):
        sensors, rewards, actions = _inputs(trace, t)
        c0, t0 = time.process_time(), time.perf_counter()
        step(model, sensors, rewards, actions)
        elapsed += time.perf_counter() - t0
        cpu += time.process_time() - c0
    row = {
        "case": case,
        "impl": impl,
        "steps": steps,
        "trace": trace["sha256"],
        "python": f"{sys.version_info[0]}.{sys.version_info[1]}",
    }
    if impl != "ref":
        from fnc_service.model import kernels

        # which compiled kernels ran: "aot" (no numba import), "jit" or "numpy"
        row["kernels"] = kernels.kernel_path()
        row["numba"] = row["kernels"] == "jit"
    if measure == "mem":
        _, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        row["tracemalloc_mb"] = peak / 2**20
    else:
        row.update(
            seconds=elapsed,
            steps_per_s=steps / elapsed,
            peak_rss_mb=_rss_mb(),
            cpu_steps_per_s=steps / max(cpu, 1e-9),
            base_rss_mb=base_rss,
        )
        nbytes = getattr(model, "nbytes", None)
        if nbytes is None and impl == "ref":
            nbytes = sum(v.nbytes for v in vars(model).values() if hasattr(v, "nbytes"))
        row["model_mb"] = (nbytes or 0) / 2**20
    return row


def _ref_python() -> Path | None:
    import importlib.util

    spec = importlib.util.spec_from_file_location("ref_env", ROOT / "tools" / "ref_env.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.ref_python()


def _spawn(python: str, case: str, impl: str, steps: int, measure: str) -> dict:
    cmd = [
        python,
        str(Path(__file__).resolve()),
        "--worker",
        case,
        "--impl",
        impl,
        "--steps",
        str(steps),
        "--measure",
        measure,
    ]
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    if impl == "ours-np":
        env["FNC_NO_NUMBA"] = "1"  # fnc_service.model.transitions then takes its pure-numpy path
    res = subprocess.run(cmd, capture_output=True, text=True, env=env)
    if res.returncode != 0:
        raise RuntimeError(f"{case}/{impl}/{measure} failed:\n{res.stderr[-3000:]}")
    return json.loads(res.stdout.strip().splitlines()[-1])


def _best(python: str, case: str, impl: str, steps: int, repeat: int) -> dict:
    runs = [_spawn(python, case, impl, steps, "time") for _ in range(max(1, repeat))]
    return max(runs, key=lambda r: r["steps_per_s"])


def _fmt(v, spec):
    return "-" if v is None else format(v, spec)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="FNC model benchmark (issue 2)")
    parser.add_argument("--case", choices=[*CASES, "all"], default="all")
    parser.add_argument(
        "--steps",
        type=int,
        default=None,
        help="steps per case (default: compat 2000, drift 10000, small 20000)",
    )
    parser.add_argument("--quick", action="store_true", help="short runs (smoke check)")
    parser.add_argument("--no-ref", action="store_true", help="skip the reference library")
    parser.add_argument("--no-tracemalloc", action="store_true", help="skip the tracemalloc run")
    parser.add_argument(
        "--repeat",
        type=int,
        default=1,
        help="timing runs per case; the fastest is kept (shared machines)",
    )
    parser.add_argument("--worker", choices=list(CASES), help=argparse.SUPPRESS)
    parser.add_argument(
        "--numba",
        choices=["both", "on", "off"],
        default="both",
        help="our model with numba kernels (on), the pure-numpy path (off, "
        "FNC_NO_NUMBA=1) or both (default), so numba must earn its place",
    )
    parser.add_argument(
        "--impl", choices=["ours", "ours-np", "ref"], default="ours", help=argparse.SUPPRESS
    )
    parser.add_argument(
        "--measure", choices=["time", "mem"], default="time", help=argparse.SUPPRESS
    )
    args = parser.parse_args(argv)

    if args.worker:
        print(json.dumps(_worker(args.worker, args.impl, args.steps, args.measure)))
        return 0

    cases = list(CASES) if args.case == "all" else [args.case]
    ref_py = None if args.no_ref else _ref_python()
    rows = []
    impls = {"both": ["ours", "ours-np"], "on": ["ours"], "off": ["ours-np"]}[args.numba]
    for case in cases:
        steps = args.steps or CASES[case][4 if args.quick else 3]
        mine = []
        for impl in impls:
            row = _best(sys.executable, case, impl, steps, args.repeat)
            # The pure-numpy path is slow under tracemalloc; its peak RSS is still printed.
            if not args.no_tracemalloc and (impl == "ours" or args.numba == "off"):
                row["tracemalloc_mb"] = _spawn(sys.executable, case, impl, steps, "mem")[
                    "tracemalloc_mb"
                ]
            rows.append(row)
            mine.append(row)
            print(
                f"{case:7s} {impl} ({row.get('kernels', 'numpy')}): "
                f"{row['steps_per_s']:,.0f} steps/s over {steps} steps, "
                f"peak RSS {row['peak_rss_mb']:.1f} MB",
                flush=True,
            )
        if case == "compat":
            if ref_py is None:
                print(
                    "compat  reference: skipped ("
                    + (
                        "--no-ref"
                        if args.no_ref
                        else ".venv-ref absent: run `python tools/ref_env.py --ensure`"
                    )
                    + ")"
                )
            else:
                ref = _best(str(ref_py), case, "ref", steps, args.repeat)
                if not args.no_tracemalloc:
                    ref["tracemalloc_mb"] = _spawn(str(ref_py), case, "ref", steps, "mem")[
                        "tracemalloc_mb"
                    ]
                rows.append(ref)
                for row in mine:
                    same = "same trace" if ref["trace"] == row["trace"] else "TRACE DIFFERS"
                    row["ratio"] = row["steps_per_s"] / ref["steps_per_s"]
                    row["cpu_ratio"] = row["cpu_steps_per_s"] / ref["cpu_steps_per_s"]
                    print(
                        f"compat  naive-cartographer 3.0.1 (Python {ref['python']}, own "
                        f"process): {ref['steps_per_s']:,.0f} steps/s, {same}; "
                        f"{row['impl']}/ref = {row['ratio']:.1f}x wall, "
                        f"{row['cpu_ratio']:.1f}x CPU",
                        flush=True,
                    )

    print()
    print(
        "steps/s = wall clock around observe+predict+act; CPU st/s = the same by process "
        "CPU time (less sensitive to other load); ratio = ours/reference, wall clock\n"
        "peak RSS = ru_maxrss of the timing process; base RSS = VmRSS before the model; "
        "tracemalloc = peak Python+numpy allocations (separate run); model = nbytes"
    )
    head = (
        f"{'case':7s} {'impl':7s} {'steps':>6s} {'steps/s':>10s} {'CPU st/s':>10s} "
        f"{'ratio':>6s} "
        f"{'peak RSS MB':>11s} {'base RSS':>8s} {'tracemalloc MB':>14s} "
        f"{'model MB':>8s}  target"
    )
    print(head)
    print("-" * len(head))
    for r in rows:
        print(
            f"{r['case']:7s} {r['impl']:7s} {r['steps']:>6d} {r['steps_per_s']:>10,.0f} "
            f"{r['cpu_steps_per_s']:>10,.0f} "
            f"{_fmt(r.get('ratio'), '>5.1f') + ('x' if r.get('ratio') else ''):>6s} "
            f"{r['peak_rss_mb']:>11.1f} {r['base_rss_mb']:>8.1f} "
            f"{_fmt(r.get('tracemalloc_mb'), '>14.1f'):>14s} {r['model_mb']:>8.1f}  "
            f"{'(reference)' if r['impl'] == 'ref' else TARGETS[r['case']]}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
