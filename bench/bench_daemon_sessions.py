"""Does a step flood delay predict queries? The daemon with one Zenoh session vs two.

Runs the real daemon three times (``[service] sessions = "single"``, ``"split-queries"``,
``"split-intake"``), and in each: predict round trips while idle, then while one client
floods steps (M=16, N=4, BLOCK + RELIABLE publisher on its own session); prints p50/p99
and the ingestion rate::

    .venv/bin/python bench/bench_daemon_sessions.py [--steps 20000] [--queries 300]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import zenoh

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

from support.daemon import start_daemon  # noqa: E402
from support.wire import admin, info, step_publisher  # noqa: E402

from protocol import codec, keys  # noqa: E402
from protocol.messages import step_to_wire  # noqa: E402

M, N = 16, 4


def _pcts(xs: list[float]) -> str:
    a = np.array(xs) * 1e6
    return f"p50 {np.percentile(a, 50):7.0f} us  p99 {np.percentile(a, 99):7.0f} us  (n={len(a)})"


def _ask(session: zenoh.Session, n: int, stop: threading.Event | None = None) -> list[float]:
    out = []
    payload = codec.encode({"outcomes": False})
    for _ in range(n):
        if stop is not None and stop.is_set():
            break
        t = time.perf_counter()
        replies = list(session.get(keys.predict("bench"), payload=payload, timeout=10))
        out.append(time.perf_counter() - t)
        assert replies and replies[0].ok is not None
        time.sleep(0.002)
    return out


def run(split: str, steps: int, queries: int) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        cfg = Path(tmp) / "svc.toml"
        cfg.write_text(f"[service]\nsessions = '{split}'\n"
                       "[snapshot]\nevery_steps = 0\nevery_seconds = 0\n")
        with start_daemon(Path(tmp) / "data", config_file=cfg) as d, \
                zenoh.open(d.client_config()) as qs, zenoh.open(d.client_config()) as ps:
            admin(qs, "test", "create", name="bench", n_features=M, n_actions=N)
            rng = np.random.default_rng(0)
            msgs = [codec.encode(step_to_wire(i, rng.random(M), [float(rng.random())],
                                              (rng.random(N) < 0.5).astype(int)))
                    for i in range(steps)]
            _ask(qs, 20)  # warm up
            idle = _ask(qs, queries)
            pub = step_publisher(ps, "bench")
            stop = threading.Event()
            busy: list[float] = []
            t_ask = threading.Thread(target=lambda: busy.extend(_ask(qs, queries, stop)))
            t0 = time.perf_counter()
            t_ask.start()
            for m in msgs:
                pub.put(m)
            sent = time.perf_counter() - t0
            while info(qs, "bench")["seq"] != steps - 1:
                time.sleep(0.01)
            applied = time.perf_counter() - t0
            stop.set()
            t_ask.join()
            print(f"sessions={split:13}  idle : {_pcts(idle)}")
            print(f"sessions={split:13}  flood: {_pcts(busy)}")
            print(f"sessions={split:13}  ingest {steps} steps: sent in {sent:.2f} s, "
                  f"applied in {applied:.2f} s = {steps / applied:,.0f} steps/s")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=20_000)
    ap.add_argument("--queries", type=int, default=300)
    args = ap.parse_args()
    for split in ("single", "split-queries", "split-intake"):
        run(split, args.steps, args.queries)


if __name__ == "__main__":
    main()
