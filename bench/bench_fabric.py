"""A fabric of daemons on loopback: what one namespace costs as it grows (issue 13).

Starts ``--daemons`` real ``fnc-service serve`` processes (the first listens, every
other one connects to it: a star of Zenoh routers), creates ``--instances`` instances
on each (M=16, N=4, K=1, placed explicitly), then measures from one client connected to
the last daemon:

- ``list`` of the whole fabric (every service asked at once) and ``services_load``;
- the liveliness tokens visible (one per service, one per instance);
- a ``create`` with a service named: it claims the name and waits ``create_settle_ms``
  (SPEC 8.2) because other services are up;
- a predict round trip to an instance hosted on the first daemon (two router hops);
- each daemon's resident memory.

::

    .venv/bin/python bench/bench_fabric.py                        # 8 daemons x 50 instances
    .venv/bin/python bench/bench_fabric.py --daemons 4 --instances 10

It prints its figures; it never fails a build.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
sys.path.insert(0, str(ROOT))

from support.daemon import start_daemon  # noqa: E402
from support.wire import wait_until  # noqa: E402

from clients import AdminClient, PlannerClient  # noqa: E402


def _rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def _timed(fn, repeat: int) -> list[float]:
    out = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t)
    return out


def run(args: argparse.Namespace) -> int:
    daemons = []
    with tempfile.TemporaryDirectory(prefix="fnc-fabric-") as tmp:
        config = Path(tmp) / "fnc.toml"
        config.write_text(f"[service]\ncreate_settle_ms = {args.settle_ms}\n")
        try:
            first = start_daemon(Path(tmp) / "d0", service_id="d0", config_file=config)
            daemons.append(first)
            for i in range(1, args.daemons):
                daemons.append(
                    start_daemon(
                        Path(tmp) / f"d{i}",
                        service_id=f"d{i}",
                        config_file=config,
                        extra_args=["--connect", first.endpoint],
                    )
                )
            ids = [d.service_id for d in daemons]
            edge = daemons[-1].endpoint
            with AdminClient(connect=edge, timeout=10) as adm:
                wait_until(lambda: adm.services() == sorted(ids), timeout=30, what="services")
                t0 = time.perf_counter()
                for d in daemons:
                    with AdminClient(connect=edge, service=d.service_id, timeout=10) as on:
                        for j in range(args.instances):
                            on.create(f"{d.service_id}-i{j}", n_features=16, n_actions=4)
                created = time.perf_counter() - t0
                total = args.daemons * args.instances
                wait_until(lambda: len(adm.live_instances()) == total, timeout=30, what="tokens")
                tokens = len(adm.live_instances()) + len(adm.services())
                lists = _timed(lambda: adm.list(), args.repeat)
                loads = _timed(lambda: adm.services_load(), args.repeat)
                with AdminClient(connect=edge, service=ids[0], timeout=10) as on:
                    claims = _timed(
                        lambda: on.create(
                            f"claimed-{time.monotonic_ns()}", n_features=2, n_actions=1
                        ),
                        5,
                    )
            with PlannerClient(f"{ids[0]}-i0", connect=edge) as planner:
                planner.predict()
                rtt = _timed(lambda: planner.predict(outcomes=False), 200)
            rss = [_rss_mb(d.proc.pid) for d in daemons]
        finally:
            for d in daemons:
                if d.running:
                    d.stop()
    ms = 1e3
    print(
        f"\nfabric of {args.daemons} daemons (a star on loopback) x {args.instances} "
        f"instances (M=16 N=4 K=1); {os.cpu_count()} cores, load average "
        f"{os.getloadavg()[0]:.2f}"
    )
    print(
        f"  creates, {total} with a service named:        {created:.1f} s "
        f"({created / total * ms:.0f} ms each; settle {args.settle_ms} ms)"
    )
    print(f"  liveliness tokens seen from the edge:        {tokens}")
    print(f"  list of the whole fabric (median of {args.repeat}):   {np.median(lists) * ms:.1f} ms")
    print(f"  services_load (median of {args.repeat}):             {np.median(loads) * ms:.1f} ms")
    print(f"  create with a claim (median of 5):           {np.median(claims) * ms:.0f} ms")
    print(
        f"  predict via 2 router hops, p50 / p99:        "
        f"{np.percentile(rtt, 50) * ms:.2f} / {np.percentile(rtt, 99) * ms:.2f} ms"
    )
    print(f"  daemon RSS, MB: min {min(rss):.0f}, max {max(rss):.0f}, sum {sum(rss):.0f}")
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--daemons", type=int, default=8)
    ap.add_argument("--instances", type=int, default=50, help="instances per daemon")
    ap.add_argument("--repeat", type=int, default=20)
    ap.add_argument("--settle-ms", type=int, default=300, help="create_settle_ms of each")
    return run(ap.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
