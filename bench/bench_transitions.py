"""Benchmark of the transition stores (``fnc_service.model.transitions``) on model-like traces.

Times only ``add_outer`` + ``max_into`` (what the model calls per step) and prints per-step
CPU and wall times, stored entries, bytes held by the store, and peak memory (tracemalloc
peak, which also counts the benchmark's own trace arrays, ~3 MB, and the process's
ru_maxrss, which includes numba/LLVM, ~150 MB). Each case runs in its own subprocess so
that the numba and numpy paths do not share a peak.

    .venv/bin/python bench/bench_transitions.py                 # all cases
    .venv/bin/python bench/bench_transitions.py --case drift --path numba --steps 10000

Cases:
- ``drift``: 20 sensors one-hot over 500 bins (M=10,000), each bin moving -1/0/+1 a
  step, N=10 (12 action columns), one action a step, trace decaying by 0.7 and dropped
  below 0.01 (the paper-mode default floor);
- ``compat``: M=1000, N=10, 10 random features active a step, naive-cartographer
  thresholds (trace > 0.1 updates, decay 0.7).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
import tracemalloc

import numpy as np

CASES = {"drift": 10_000, "compat": 5_000}


def _drift_trace(steps: int, seed: int):
    """Yield (rows, xs, cols, svals, feats, weights, occ) for each step."""
    rng = np.random.default_rng(seed)
    n_sensors, n_bins, n_actions = 20, 500, 10
    m, na2 = n_sensors * n_bins, n_actions + 2
    x = np.zeros(m * na2)
    occ = np.zeros((m, na2))
    bins = rng.integers(0, n_bins, n_sensors)
    offs = np.arange(n_sensors) * n_bins
    ones = np.ones(n_sensors)
    for _ in range(steps):
        bins = np.clip(bins + rng.integers(-1, 2, n_sensors), 0, n_bins - 1)
        feats = offs + bins  # sorted: one block of bins per sensor
        rows = np.flatnonzero(x)
        yield rows, x[rows], feats, ones, feats, ones, occ
        a = rng.integers(n_actions)
        x *= 0.7
        x[x < 0.01] = 0.0
        x[feats * na2 + a] = 1.0
        x[feats * na2 + n_actions + 1] = 1.0
        occ += x.reshape(m, na2)


def _compat_trace(steps: int, seed: int):
    rng = np.random.default_rng(seed)
    m, n_actions, n_active = 1000, 10, 10
    na2 = n_actions + 2
    x = np.zeros(m * na2)
    occ = np.zeros((m, na2))
    ones = np.ones(n_active)
    for _ in range(steps):
        feats = np.sort(rng.choice(m, n_active, replace=False))
        rows = np.flatnonzero(x > 0.1)
        yield rows, x[rows], feats, ones, feats, ones, occ
        a = rng.integers(n_actions)
        x *= 0.7
        x[feats * na2 + a] = 1.0
        x[feats * na2 + n_actions + 1] = 1.0
        occ += x.reshape(m, na2)


def run_case(case: str, steps: int, use_numba: bool, traced: bool) -> dict:
    from fnc_service.model.transitions import SparseTransitions, warm_up

    if use_numba:
        warm_up()
    base_rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    m = 10_000 if case == "drift" else 1000
    na2 = 12
    trace = _drift_trace if case == "drift" else _compat_trace
    if traced:
        tracemalloc.start()
    t = SparseTransitions(m * na2, m, use_numba=use_numba)
    out = np.zeros((na2, m))
    times = np.empty(steps)
    cpu = np.empty(steps)  # CPU time: the 2 shared cores make wall time noisy
    pairs = 0
    for n, (rows, xs, cols, sv, feats, w, occ) in enumerate(trace(steps, seed=1)):
        pairs += rows.shape[0] * cols.shape[0]
        out.fill(0.0)  # the model's job, as is building the trace: not timed here
        c0, t0 = time.thread_time(), time.perf_counter()
        t.add_outer(rows, xs, cols, sv)
        t.max_into(out, feats, w, occ)
        times[n] = time.perf_counter() - t0
        cpu[n] = time.thread_time() - c0
    res = {
        "case": case,
        "path": "numba" if use_numba else "numpy",
        "steps": steps,
        "pairs_per_step": pairs / steps,
        "nnz": t.nnz,
        "nbytes": t.nbytes,
        "cpu_mean_us": cpu.mean() * 1e6,
        "cpu_last1000_us": cpu[-1000:].mean() * 1e6,
        "mean_us": times.mean() * 1e6,
        "p50_us": np.median(times) * 1e6,
        "p99_us": np.percentile(times, 99) * 1e6,
        "max_us": times.max() * 1e6,
        "last1000_us": times[-1000:].mean() * 1e6,
        "maxrss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "base_rss_mb": base_rss,
    }
    if traced:
        res["tracemalloc_peak_mb"] = tracemalloc.get_traced_memory()[1] / 2**20
        tracemalloc.stop()
    t0 = time.perf_counter()
    coo = t.to_coo()
    res["to_coo_ms"] = (time.perf_counter() - t0) * 1e3
    res["check"] = float(coo[2].sum())  # both paths must print the same checksum
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--case", choices=sorted(CASES))
    ap.add_argument("--path", choices=["numba", "numpy"])
    ap.add_argument("--steps", type=int)
    ap.add_argument("--traced", action="store_true", help="run under tracemalloc")
    args = ap.parse_args()
    if args.case and args.path:
        steps = args.steps or CASES[args.case]
        print(json.dumps(run_case(args.case, steps, args.path == "numba", args.traced)))
        return
    cases = [args.case] if args.case else sorted(CASES)
    paths = [args.path] if args.path else ["numba", "numpy"]
    print(
        f"{'case':7} {'path':6} {'steps':>6} {'pairs':>6} {'cpu us':>7} {'cpu1k':>7} "
        f"{'mean us':>8} {'p50':>7} "
        f"{'p99':>7} {'max':>9} {'last1k':>7} {'nnz':>10} {'MB held':>8} {'trace MB':>8} "
        f"{'rss MB':>7} {'base':>5} {'to_coo ms':>9} check"
    )
    for case in cases:
        for path in paths:
            env = dict(os.environ)
            if path == "numpy":
                env["FNC_NO_NUMBA"] = "1"
            cmd = [sys.executable, __file__, "--case", case, "--path", path, "--traced"]
            cmd += ["--steps", str(args.steps or CASES[case])]
            out = subprocess.run(cmd, env=env, check=True, capture_output=True, text=True)
            r = rt = json.loads(out.stdout)
            print(
                f"{case:7} {path:6} {r['steps']:6d} {r['pairs_per_step']:6.0f} "
                f"{r['cpu_mean_us']:7.1f} {r['cpu_last1000_us']:7.1f} "
                f"{r['mean_us']:8.1f} {r['p50_us']:7.1f} {r['p99_us']:7.1f} "
                f"{r['max_us']:9.0f} {r['last1000_us']:7.1f} {r['nnz']:10d} "
                f"{r['nbytes'] / 2**20:8.1f} {rt['tracemalloc_peak_mb']:8.1f} "
                f"{r['maxrss_mb']:7.1f} {r['base_rss_mb']:5.0f} {r['to_coo_ms']:9.1f} "
                f"{r['check']!r}",
                flush=True,
            )


if __name__ == "__main__":
    main()
