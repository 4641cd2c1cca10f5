"""What the feedback window (rewards with ``at_seq``) costs per instance: memory, time per
step, and the time to rebuild an old step's trace. Baseline in the same run: the same
model fed the same steps without keeping the history.

    .venv/bin/python bench/bench_feedback_window.py [--steps 12000] [--window 10000]
"""

from __future__ import annotations

import argparse
import platform
import time
from typing import Any

import msgpack
import numpy as np

from fnc_service.model import Cartographer
from fnc_service.model.history import TraceHistory

CASES = {
    "M=16 N=4 (3 active), paper mode": dict(m=16, n=4, active=3, params={}),
    "M=1000 N=10 (1% active), paper mode": dict(m=1000, n=10, active=10, params={}),
    "M=1000 N=10 (1% active), no floor": dict(m=1000, n=10, active=10, params={"trace_floor": 0.0}),
}


def _trace(m: int, n: int, active: int, steps: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(steps):
        s = np.zeros(m)
        s[rng.choice(m, size=active, replace=False)] = rng.random(active).round(3)
        a = np.zeros(n)
        a[rng.integers(n)] = 1.0
        out.append((s, np.array([rng.normal()]), np.array([True]), a))
    return out


def _run(case: dict, steps: int, window: int, keep: bool) -> tuple[float, Any, Any]:
    model = Cartographer(n_features=case["m"], n_actions=case["n"], n_rewards=1, **case["params"])
    p = model.params
    hist = TraceHistory(
        n_features=model.n_features,
        n_actions=model.n_actions,
        window=window,
        gamma=p["trace_memory"],
        floor=p["trace_floor"],
    )
    hist.start(*model.trace())
    trace = _trace(case["m"], case["n"], case["active"], steps)
    t0 = time.perf_counter()
    for seq, (s, r, present, a) in enumerate(trace):
        model.observe_valid(s, r, present)
        model.act_valid(a)
        if keep:
            hist.record(seq, model.feature_trace_ref(), a, model.trace)
    return time.perf_counter() - t0, hist, model


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--steps", type=int, default=12_000)
    ap.add_argument("--window", type=int, default=10_000)
    args = ap.parse_args()
    cpu = next(
        (
            line.split(":", 1)[1].strip()
            for line in open("/proc/cpuinfo")
            if line.startswith("model name")
        ),
        platform.processor(),
    )
    print(f"machine: {cpu}; steps {args.steps}, window {args.window}")
    print(
        f"{'case':40} {'base us/step':>12} {'with us/step':>12} {'+us':>6} "
        f"{'history MB':>10} {'meta MB':>8} {'rebuild ms':>10}"
    )
    for name, case in CASES.items():
        base, _, _ = _run(case, args.steps, args.window, keep=False)
        with_h, hist, model = _run(case, args.steps, args.window, keep=True)
        held = hist.nbytes
        meta = len(msgpack.packb(hist.snapshot_state(model.trace()), use_bin_type=True))
        newest = args.steps - 1
        oldest = hist.oldest()
        rebuild = []
        for seq in (newest, newest - 1000, oldest):
            t0 = time.perf_counter()
            hist.trace_at(seq)
            rebuild.append((time.perf_counter() - t0) * 1e3)
        b, w = base / args.steps * 1e6, with_h / args.steps * 1e6
        print(
            f"{name:40} {b:12.1f} {w:12.1f} {w - b:6.1f} {held / 1e6:10.2f} "
            f"{meta / 1e6:8.2f} {max(rebuild):10.2f}"
        )


if __name__ == "__main__":
    main()
