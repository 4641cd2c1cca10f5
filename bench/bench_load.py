"""Predict latency under load: many instances, several agents streaming, planners querying.

The scenario of ``tests/test_load.py`` (``tests/support/load.py``), bigger: ``--instances``
instances with distinct dimensions on one real daemon, ``--agents`` agent processes
streaming ``--steps`` observed steps to each (interleaved, every step form, resends),
``--planners`` planner threads (one Zenoh session each) querying ``predict`` on random
instances back to back. Prints query p50/p99 with the daemon idle and under that load,
the ingestion rate, and the result of the same exactness check as the test (every
instance equal to an in-process Cartographer fed its own messages)::

    .venv/bin/python bench/bench_load.py                 # 200 instances x 300 steps
    .venv/bin/python bench/bench_load.py --quick         # 200 x 50, a smoke run
    .venv/bin/python bench/bench_load.py --instances 500 --steps 200 --planners 6
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
sys.path.insert(0, str(ROOT))

from support.daemon import start_daemon  # noqa: E402
from support.load import make_plans, percentiles, run_scenario, verify  # noqa: E402

__all__ = ["main"]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--instances", type=int, default=200)
    ap.add_argument("--steps", type=int, default=300, help="observed steps per instance")
    ap.add_argument("--agents", type=int, default=4, help="agent processes")
    ap.add_argument("--planners", type=int, default=4, help="planner threads (own sessions)")
    ap.add_argument(
        "--idle-seconds",
        type=float,
        default=3.0,
        help="planners query this long before the stream (idle baseline)",
    )
    ap.add_argument("--seed", type=int, default=11)
    ap.add_argument(
        "--timeout", type=float, default=120.0, help="longest wait for every step to be counted (s)"
    )
    ap.add_argument("--daemon-config", metavar="TOML", help="service config for the daemon")
    ap.add_argument(
        "--zenoh-runtime",
        metavar="RON",
        help="ZENOH_RUNTIME for the daemon only, e.g. '(rx: (worker_threads: 8))'",
    )
    ap.add_argument(
        "--planner-interval-ms",
        type=float,
        default=0.0,
        help="pause of each planner between queries (default 0: back to back)",
    )
    ap.add_argument("--quick", action="store_true", help="50 steps, 1 s idle baseline")
    args = ap.parse_args(argv)
    if args.quick:
        args.steps, args.idle_seconds = 50, 1.0
    plans = make_plans(args.instances, seed=args.seed)
    with tempfile.TemporaryDirectory(prefix="fnc-load-") as tmp:
        env = {"ZENOH_RUNTIME": args.zenoh_runtime} if args.zenoh_runtime else None
        d = start_daemon(
            Path(tmp) / "data", service_id="load", config_file=args.daemon_config, env=env
        )
        try:
            run = run_scenario(
                d,
                plans,
                steps=args.steps,
                agents=args.agents,
                planners=args.planners,
                idle_seconds=args.idle_seconds,
                timeout=args.timeout,
                planner_interval=args.planner_interval_ms / 1000.0,
            )
        except TimeoutError as exc:  # steps lost (or a daemon far too slow): say so, exit 1
            print(f"FAILED: {exc}\ndaemon log tail:\n{d.log()[-2000:]}")
            return 1
        finally:
            try:
                code = d.stop()
            except TimeoutError as exc:
                print(f"daemon did not stop on SIGTERM: {str(exc)[:300]}")
                code = -9
    problems = verify(run)
    i50, i99 = percentiles(run.idle_latencies)
    l50, l99 = percentiles(run.latencies)
    steps = sum(i["counters"]["steps"] for i in run.infos.values())
    dups = sum(i["counters"]["duplicates"] for i in run.infos.values())
    rejected = sum(i["counters"]["rejected"] for i in run.infos.values())
    print(
        f"\nfnc-service under load: {args.instances} instances, {args.agents} agent processes, "
        f"{args.planners} planner sessions (pause {args.planner_interval_ms:g} ms), "
        f"{os.cpu_count()} cores"
        + (f", daemon ZENOH_RUNTIME={args.zenoh_runtime}" if args.zenoh_runtime else "")
    )
    print(
        f"stream   {run.sent:,} messages ({steps:,} steps, {dups:,} resends recognised, "
        f"{rejected} rejected) in {run.stream_seconds:.2f} s = "
        f"{run.sent / run.stream_seconds:,.0f} msgs/s, {steps / run.stream_seconds:,.0f} "
        f"steps/s"
    )
    print(
        f"predict  idle        p50 {i50:7.2f} ms  p99 {i99:7.2f} ms  "
        f"({len(run.idle_latencies):,} queries)"
    )
    print(
        f"predict  under load  p50 {l50:7.2f} ms  p99 {l99:7.2f} ms  "
        f"({len(run.latencies):,} queries, {len(run.latencies) / run.stream_seconds:,.0f}/s)"
    )
    print(
        f"exactness: {len(run.replies):,} replies and {len(run.infos)} final states checked "
        f"against in-process models: "
        + ("all equal" if not problems else f"{len(problems)} PROBLEMS")
    )
    for p in problems[:20]:
        print("  " + p)
    if code != 0:
        print(f"daemon exited with {code}")
    return 1 if problems or code != 0 else 0


if __name__ == "__main__":
    sys.exit(main())
