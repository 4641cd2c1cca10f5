"""How long a move (SPEC 8.3) pauses an instance, for a small and a large model.

Two real daemons on loopback (B connects to A). For each model size an instance is
created on A (a dense transition store, so its size is fixed: M=150 is about 1 MB,
M=2300 about 250 MB, N=4, K=1; its first three steps make every feature active, so
every transition entry is non-zero: the exports, compressed, are about 0.5 MB and
100 MB); an agent streams steps to it, connected to B (where the instance goes), while
``fnc move`` sends it to B. Printed: the bytes moved, the time the instance refused
steps (``pause_ms``: from the freeze until B serves it) and the transfer's part of it,
and that every step the agent sent was applied exactly once (B's step counter against
what the agent sent). Rounds alternate; medians are printed.

::

    .venv/bin/python bench/bench_move.py                 # 0.5 MB and 100 MB exports, 3 rounds each
    .venv/bin/python bench/bench_move.py --sizes 150 --rounds 1

It prints its figures; it never fails a build.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
sys.path.insert(0, str(ROOT))

from support.daemon import start_daemon  # noqa: E402
from support.wire import wait_until  # noqa: E402

from clients import AdminClient, AgentClient  # noqa: E402

N = 4


def one_move(a, b, m: int, name: str, hops: list[str]) -> dict:
    with AdminClient(connect=a.endpoint, service=hops[0], timeout=60) as adm:
        adm.create(name, n_features=m, n_actions=N, params={"storage": "dense"})
    stop = threading.Event()
    sent = [0]

    def stream() -> None:
        rng = np.random.default_rng(0)
        with AgentClient(name, connect=b.endpoint, timeout=30) as agent:
            for _ in range(3):  # every feature active: every transition entry non-zero
                agent.step(rng.random(m), [1.0], np.eye(N, dtype=int)[0])
                sent[0] += 1
            while not stop.is_set():
                s = np.zeros(m)
                s[rng.integers(0, m, 4)] = 1.0
                agent.step(s, [float(rng.random())], np.eye(N, dtype=int)[sent[0] % N])
                sent[0] += 1
                time.sleep(0.001)
            agent.flush(timeout=120)

    t = threading.Thread(target=stream)
    t.start()
    try:
        wait_until(lambda: sent[0] > 200, timeout=120, what="streaming")
        with AdminClient(connect=a.endpoint, timeout=300) as adm:
            reply = adm.move(name, hops[1], timeout=300)
        time.sleep(0.5)
    finally:
        stop.set()
        t.join()
    with AdminClient(connect=a.endpoint, timeout=30) as adm:
        info = adm.info(name)
        adm.delete(name)
    return {
        "bytes": reply["bytes"],
        "pause_ms": reply["pause_ms"],
        "transfer_ms": reply["transfer_ms"],
        "sent": sent[0],
        "applied": info["counters"]["steps"],
        "host": info["service"],
    }


def run(args: argparse.Namespace) -> int:
    results: dict[int, list[dict]] = {m: [] for m in args.sizes}
    with tempfile.TemporaryDirectory(prefix="fnc-move-") as tmp:
        config = Path(tmp) / "fnc.toml"
        config.write_text("[limits]\nmax_payload_bytes = 4194304\n")
        a = start_daemon(Path(tmp) / "a", service_id="A", config_file=config)
        b = start_daemon(
            Path(tmp) / "b",
            service_id="B",
            config_file=config,
            extra_args=["--connect", a.endpoint],
        )
        try:
            with AdminClient(connect=a.endpoint) as adm:
                wait_until(lambda: adm.services() == ["A", "B"], what="two services")
            for r in range(args.rounds):
                for m in args.sizes:
                    results[m].append(one_move(a, b, m, f"m{m}-r{r}", ["A", "B"]))
            if args.log:
                print(
                    "\n".join(x for x in a.log().splitlines() if "move of" in x or "moved to" in x)
                )
        finally:
            b.stop()
            a.stop()
    print(
        f"\nmoves A -> B on loopback (dense models, N={N}, K=1; an agent streaming ~1,000 "
        f"steps/s through B); {args.rounds} round(s); {os.cpu_count()} cores, load average "
        f"{os.getloadavg()[0]:.2f}"
    )
    print(
        f"{'M':>6} {'MB moved':>9} {'pause ms':>9} {'transfer ms':>12} {'sent':>7} "
        f"{'applied':>8} {'lost':>5}"
    )
    for m, rows in results.items():
        lost = sum(r["sent"] - r["applied"] for r in rows)
        print(
            f"{m:>6} {np.median([r['bytes'] for r in rows]) / 1e6:>9.1f} "
            f"{np.median([r['pause_ms'] for r in rows]):>9.0f} "
            f"{np.median([r['transfer_ms'] for r in rows]):>12.0f} "
            f"{sum(r['sent'] for r in rows):>7} {sum(r['applied'] for r in rows):>8} {lost:>5}"
        )
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument(
        "--sizes",
        type=lambda s: [int(x) for x in s.split(",")],
        default=[150, 2300],
        help="n_features of the models moved (default 150,2300: exports of ~0.5 and ~100 MB)",
    )
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--log", action="store_true", help="print the source's log lines of each move")
    return run(ap.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
