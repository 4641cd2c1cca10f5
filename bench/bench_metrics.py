"""What the Prometheus metrics cost, measured in process against the same work without
them, in the same run (README "Metrics").

- a step (``Instance.apply_message``, M=16 N=4 K=2, no store): the step path has no
  metrics code at all, so both columns run the same function; the figure shows the
  noise floor of the machine;
- a predict with and without the timing the service adds (``Metrics.observe_predict``
  around ``Instance.predict``);
- a journal fsync on a real file with and without the fsync observer;
- one scrape (the collector's text for ``instances`` instances).

Figures are the minimum over repeats (the least disturbed run)::

    .venv/bin/python bench/bench_metrics.py [--instances 100]
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
import timeit
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from prometheus_client.exposition import generate_latest  # noqa: E402

from fnc_service.daemon.config import Config, InstanceSpec  # noqa: E402
from fnc_service.daemon.instance import Instance  # noqa: E402
from fnc_service.daemon.metrics import Metrics  # noqa: E402
from fnc_service.storage import journal  # noqa: E402
from protocol import messages  # noqa: E402

M, N, K = 16, 4, 2


class _Service:
    """What the collector reads of a Service, without Zenoh."""

    def __init__(self, instances: list[Instance]) -> None:
        self.config = Config()
        self.id, self.prefix = "bench", "fnc"
        self.counters = {"bad_key": 0, "unknown_instance": 0, "events": 0}
        self.storage_errors = 0

        class Registry:
            def __len__(self) -> int:
                return len(instances)

            def instances(self) -> list[Instance]:
                return list(instances)

            def failed(self) -> dict:
                return {}

        class Waiters:
            def __len__(self) -> int:
                return 0

            def parked(self, name: str) -> int:
                return 0

        self.registry, self.waiters = Registry(), Waiters()
        self.zenoh_sessions = lambda: {"client": 1, "peer": 0, "router": 0}


def _best(fn, number: int, repeat: int) -> float:
    return min(timeit.repeat(fn, number=number, repeat=repeat)) / number * 1e6


def _pair(fa, fb, number: int, rounds: int) -> tuple[float, float]:
    """Minimum microseconds per call of each, the two measured in alternation (load from
    elsewhere on the machine hits both alike)."""
    a = b = float("inf")
    for _ in range(rounds):
        a = min(a, timeit.timeit(fa, number=number) / number * 1e6)
        b = min(b, timeit.timeit(fb, number=number) / number * 1e6)
    return a, b


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--instances", type=int, default=100, help="instances in the scrape")
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    insts = [
        Instance.create(InstanceSpec(name=f"i{n}", n_features=M, n_actions=N, n_rewards=K))
        for n in range(args.instances)
    ]
    inst = insts[0]
    metrics = Metrics(_Service(insts))
    seq = iter(range(10**9))
    sensors = [list(rng.random(M)) for _ in range(64)]

    def step() -> None:
        s = next(seq)
        inst.apply_message(
            {"seq": s, "sensors": sensors[s % 64], "rewards": [0.1, 0.2], "actions": [1, 0, 0, 0]}
        )

    for _ in range(500):
        step()
    req = messages.check_predict(messages.parse_predict({}), M)

    def predict() -> None:
        inst.predict(req)

    def predict_timed() -> None:
        start = time.perf_counter()
        inst.predict(req)
        metrics.observe_predict(inst, time.perf_counter() - start)

    print(f"fnc-service metrics cost (M={M} N={N} K={K}; {os.cpu_count()} cores; min over repeats)")
    a, b = _pair(step, step, 1000, 15)
    print(
        f"step (same code with or without metrics)   {a:8.2f} us   {b:8.2f} us   "
        f"(noise floor x{b / a:.3f})"
    )
    a, b = _pair(predict, predict_timed, 1000, 15)
    print(
        f"predict without / with latency timing      {a:8.2f} us   {b:8.2f} us   "
        f"(+{b - a:.2f} us, x{b / a:.3f})"
    )
    with tempfile.TemporaryDirectory() as tmp:
        fd = os.open(Path(tmp) / "seg", os.O_WRONLY | os.O_CREAT)
        try:

            def write_sync() -> None:
                os.write(fd, b"x" * 64)
                journal.fsync_segment(fd)

            def write_sync_timed() -> None:
                journal.set_fsync_observer(metrics.fsync.observe)
                try:
                    write_sync()
                finally:
                    journal.set_fsync_observer(None)

            a, b = _pair(write_sync, write_sync_timed, 100, 10)
        finally:
            os.close(fd)
    print(
        f"journal write+fsync without / with timing  {a:8.2f} us   {b:8.2f} us   "
        f"(x{b / a:.3f}; fsync dominates)"
    )
    scrape = _best(lambda: generate_latest(metrics.registry), 5, 5)
    size = len(generate_latest(metrics.registry))
    print(
        f"one scrape of {args.instances} instances                 {scrape / 1000:8.2f} ms"
        f"   ({size:,} bytes of text)"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
