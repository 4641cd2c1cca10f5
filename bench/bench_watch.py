"""What watching costs the agent: step throughput with and without the web console.

An ``AgentClient`` streams ``--steps`` steps (M=``--m``, N=4, one message each, then
``flush()``: every step durable) into a real daemon, three ways in one run, each
``--repeat`` times, interleaved:

``alone``    nobody watches;
``console``  ``fnc-feedback --web`` runs with a live page open on the instance (an SSE
             client reading ``/api/live``), so the console subscribes to the step key,
             decodes what it shows and queries ``predict``/``info`` after new steps;
``stopped``  the same, but the console process is SIGSTOPped (a watcher that stops
             reading: the service forwards it steps as droppable, README Isolation).

Prints steps/s per run, the median of each way and its ratio to ``alone``, and the
console's CPU seconds over its runs.

::

    .venv/bin/python bench/bench_watch.py [--steps 5000] [--m 64] [--repeat 3]
"""

from __future__ import annotations

import argparse
import http.client
import os
import signal
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path
from urllib.parse import urlsplit

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
sys.path.insert(0, str(ROOT))

from support.daemon import start_daemon  # noqa: E402
from support.web import start_console  # noqa: E402

from clients import AdminClient, AgentClient  # noqa: E402


def _page(url: str, name: str, stop: threading.Event, pushes: list[int]) -> None:
    """A live page: reads the SSE stream until told to stop."""
    u = urlsplit(url)
    conn = http.client.HTTPConnection(u.hostname, u.port, timeout=60)
    conn.request("GET", f"/api/live?name={name}")
    r = conn.getresponse()
    try:
        while not stop.is_set():
            line = r.fp.readline()
            if not line:
                return
            if line.startswith(b"data: "):
                pushes[0] += 1
    finally:
        conn.close()


def _stream(endpoint: str, name: str, steps: int, m: int, seed: int) -> float:
    rng = np.random.default_rng(seed)
    data = [
        (
            (rng.random(m) < 0.2) * rng.random(m),
            [float(rng.normal())],
            (rng.random(4) < 0.5).astype(int),
        )
        for _ in range(steps)
    ]
    with AgentClient(name, connect=endpoint) as agent:
        t0 = time.perf_counter()
        for s, r, a in data:
            agent.step(s, r, a)
        agent.flush()
        return steps / (time.perf_counter() - t0)


def _cpu(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--steps", type=int, default=5000)
    ap.add_argument("--m", type=int, default=64)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        daemon = start_daemon(Path(tmp) / "data", service_id="bench")
        try:
            with AdminClient(connect=daemon.endpoint) as admin:
                for way in ("alone", "console", "stopped"):
                    for i in range(args.repeat):
                        admin.create(f"{way}{i}", n_features=args.m, n_actions=4)
            console = start_console(daemon.endpoint)
            rates: dict[str, list[float]] = {"alone": [], "console": [], "stopped": []}
            pushes_total = 0
            cpu = 0.0
            try:
                for i in range(args.repeat):
                    for way in ("alone", "console", "stopped"):
                        name = f"{way}{i}"
                        stop, pushes = threading.Event(), [0]
                        page = None
                        if way != "alone":
                            page = threading.Thread(
                                target=_page, daemon=True, args=(console.url, name, stop, pushes)
                            )
                            page.start()
                            time.sleep(1.0)  # the console opens the instance's watch
                        if way == "stopped":
                            console.proc.send_signal(signal.SIGSTOP)
                        before = _cpu(console.proc.pid)
                        rate = _stream(daemon.endpoint, name, args.steps, args.m, seed=i)
                        if way == "stopped":
                            console.proc.send_signal(signal.SIGCONT)
                        if way == "console":
                            cpu += _cpu(console.proc.pid) - before
                        stop.set()
                        if page is not None:
                            page.join(timeout=15)
                        pushes_total += pushes[0]
                        rates[way].append(rate)
                        print(
                            f"run {i} {way:>8}: {rate:8.0f} steps/s"
                            + (f"  ({pushes[0]} pushes to the page)" if page else ""),
                            flush=True,
                        )
            finally:
                console.proc.send_signal(signal.SIGCONT)
                console.stop()
        finally:
            daemon.stop()
    base = statistics.median(rates["alone"])
    print(f"\nM={args.m}, N=4, {args.steps} steps a run, {args.repeat} runs each")
    for way, xs in rates.items():
        med = statistics.median(xs)
        print(f"  {way:>8}: median {med:8.0f} steps/s  ({med / base:.2f}x alone)")
    print(
        f"  console CPU while a page watched: {cpu:.2f} s over {args.repeat} runs of "
        f"{args.steps} steps"
    )


if __name__ == "__main__":
    main()
