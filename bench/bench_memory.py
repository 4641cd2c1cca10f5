"""Memory of one instance as a function of M, N, K and the co-activations it observes.

In process (no daemon): for each case a model (default params) is fed ``--steps``
random steps with a given fraction of the M features active, and its ``nbytes`` (what the
service's memory budgets count, ``info.model_bytes`` minus the feedback window) is
printed with the formula's prediction for a dense model, the transition entries held,
and a fresh process's resident memory for one such model. The figures feed
``deploy/SCALING.md``.

::

    .venv/bin/python bench/bench_memory.py
    .venv/bin/python bench/bench_memory.py --steps 2000

It prints its figures; it never fails a build.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from fnc_service.model import Cartographer  # noqa: E402
from fnc_service.model.cartographer import initial_bytes  # noqa: E402

#: (M, N, K, fraction of features active per step)
CASES = [
    (16, 4, 1, 0.25),
    (100, 4, 2, 0.1),
    (500, 6, 1, 0.01),
    (1000, 4, 1, 0.01),
    (1000, 4, 1, 0.05),
    (5000, 4, 1, 0.002),
    (5000, 4, 1, 0.01),
]


def _rss_mb() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def one(m: int, n: int, k: int, active: float, steps: int, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    model = Cartographer(n_features=m, n_actions=n, n_rewards=k)
    start = int(model.nbytes)
    hot = max(1, round(active * m))
    for t in range(steps):
        s = np.zeros(m)
        s[rng.choice(m, hot, replace=False)] = rng.random(hot)
        model.observe(s, rng.random(k).tolist())
        a = np.zeros(n)
        a[t % n] = 1
        model.act(a)
    return {
        "start": start,
        "end": int(model.nbytes),
        "dense_formula": initial_bytes(m, n, k, "dense"),
        "grows": model.grows,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, default=5000)
    args = ap.parse_args(argv)
    base = _rss_mb()
    print(
        f"one model per case, {args.steps:,} steps each; process RSS before: {base:.0f} MB; "
        f"{os.cpu_count()} cores"
    )
    print(
        f"{'M':>5} {'N':>2} {'K':>2} {'active':>7} {'store':>6} {'at create':>11} "
        f"{'after steps':>12} {'dense would be':>15}"
    )
    for m, n, k, active in CASES:
        r = one(m, n, k, active, args.steps)
        store = "sparse" if r["grows"] else "dense"
        print(
            f"{m:>5} {n:>2} {k:>2} {active:>7.1%} {store:>6} {r['start'] / 1e6:>9.2f}MB "
            f"{r['end'] / 1e6:>10.2f}MB {r['dense_formula'] / 1e6:>13.1f}MB"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
