"""First steps and peak RSS of a fresh process on each kernel path (aot, jit, numpy).

Usage: ``.venv/bin/python bench/bench_kernel_paths.py [--features 3000] [--actions 4]``

What an operator sees after ``pip install`` without ``fnc-service build-kernels`` (the
JIT path, with numba's on-disk cache cold: a fresh ``NUMBA_CACHE_DIR``) against the AOT
module and the numpy path, each in its own interpreter so that nothing is shared. Prints
one line per path: the time of each of the first steps (observe + act + predict) and the
process's peak RSS; the AOT line is the baseline the others are compared with.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

CHILD = """
import json, resource, sys, time
import numpy as np
from fnc_service.model import kernels
from fnc_service.model import Cartographer
m_feat, n_act, steps = int(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3])
t0 = time.perf_counter()
m = Cartographer(n_features=m_feat, n_actions=n_act)
build = time.perf_counter() - t0
rng = np.random.default_rng(0)
times = []
for i in range(steps):
    s = time.perf_counter()
    m.observe(rng.random(m_feat), [1.0])
    a = np.zeros(n_act); a[i % n_act] = 1
    m.act(a)
    m.predict()
    times.append(time.perf_counter() - s)
print(json.dumps({"path": kernels.kernel_path(), "build": build, "steps": times,
                  "rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))
"""


def run(env_extra: dict[str, str], m: int, n: int, steps: int) -> dict:
    env = dict(os.environ, PYTHONPATH=str(ROOT), **env_extra)
    out = subprocess.run(
        [sys.executable, "-c", CHILD, str(m), str(n), str(steps)],
        capture_output=True,
        text=True,
        env=env,
        check=True,
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--features", type=int, default=3000)
    ap.add_argument("--actions", type=int, default=4)
    ap.add_argument("--steps", type=int, default=5)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="fnc-numba-cache-") as cache:
        cases = [
            ("aot", {}),
            ("jit, cold cache", {"FNC_NO_AOT": "1", "NUMBA_CACHE_DIR": cache}),
            ("jit, warm cache", {"FNC_NO_AOT": "1", "NUMBA_CACHE_DIR": cache}),
            ("numpy", {"FNC_NO_NUMBA": "1"}),
        ]
        print(
            f"M={args.features} N={args.actions}: first {args.steps} steps "
            "(observe+act+predict) of a fresh process"
        )
        base = None
        for label, extra in cases:
            r = run(extra, args.features, args.actions, args.steps)
            first = sum(r["steps"])
            base = first if base is None else base
            steps = " ".join(f"{t:.3f}" for t in r["steps"])
            print(
                f"  {label:16s} path={r['path']:5s} steps [{steps}] s, sum {first:.2f} s "
                f"({first / base:.1f}x the first line), peak RSS {r['rss_mb']:.0f} MB"
            )
            if label == "aot" and r["path"] != "aot":
                print(
                    "    (no usable AOT module: run `fnc-service build-kernels`; the line "
                    "above is the JIT path)"
                )
    return 0


if __name__ == "__main__":
    sys.exit(main())
