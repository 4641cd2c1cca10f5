"""What a follower (SPEC 8.4) costs: throughput, daemon CPU per step, and the time until
a step is acknowledged (``durable_seq``), with and without a follower, in one run.

Two real daemons on loopback (F connects to P). An instance (M=16, N=4, K=1) on P; an
``AgentClient`` connected to P. For each case (no follower, then follower F):

- **flood**: ``--steps`` steps as fast as the client sends them, then ``flush`` (every
  step acknowledged): steps/s to the last acknowledgement, and the CPU seconds P and F
  spent per step (``/proc/<pid>/stat``);
- **paced**: ``--rate`` steps/s for ``--seconds``; each step's time from its send to the
  ``durable`` event that covers it: p50, p99.

Ratios (follower / none) are printed; figures are for the machine it runs on.

::

    .venv/bin/python bench/bench_followers.py
    .venv/bin/python bench/bench_followers.py --steps 20000 --rate 1000 --seconds 5
    .venv/bin/python bench/bench_followers.py --batch 256 --steps 100000   # step batches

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
import zenoh

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
sys.path.insert(0, str(ROOT))

from support.daemon import client_config, start_daemon  # noqa: E402
from support.wire import wait_until  # noqa: E402

from clients import AdminClient, AgentClient  # noqa: E402
from protocol import codec  # noqa: E402

M, N = 16, 4
TICK = os.sysconf("SC_CLK_TCK")


def cpu_s(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / TICK


def rows(n: int, seed: int):
    rng = np.random.default_rng(seed)
    sensors = (rng.random((n, M)) < 0.25).astype(float)
    actions = np.eye(N, dtype=int)[rng.integers(0, N, n)]
    return sensors, rng.random(n), actions


def flood(p, f, name: str, steps: int, batch: int) -> dict:
    sensors, rewards, actions = rows(steps, 1)
    reward_rows = [[float(r)] for r in rewards]
    with AgentClient(name, connect=p.endpoint, timeout=60, outbox=steps + 10) as agent:
        c0p, c0f, t0 = cpu_s(p.proc.pid), cpu_s(f.proc.pid), time.perf_counter()
        if batch:
            for i in range(0, steps, batch):
                j = i + batch
                agent.step_batch(sensors[i:j], reward_rows[i:j], actions[i:j])
        else:
            for i in range(steps):
                agent.step(sensors[i], reward_rows[i], actions[i])
        sent = time.perf_counter()
        agent.flush(timeout=300)
        t1 = time.perf_counter()
        c1p, c1f = cpu_s(p.proc.pid), cpu_s(f.proc.pid)
    return {
        "steps_per_s": steps / (t1 - t0),
        "send_s": sent - t0,
        "ack_tail_ms": (t1 - sent) * 1e3,
        "p_us": (c1p - c0p) / steps * 1e6,
        "f_us": (c1f - c0f) / steps * 1e6,
    }


def paced(p, name: str, rate: float, seconds: float) -> dict:
    n = int(rate * seconds)
    sensors, rewards, actions = rows(n, 2)
    sent_at: dict[int, float] = {}
    lat: list[float] = []
    lock = threading.Lock()
    acked = [-1]

    def on_event(sample: zenoh.Sample) -> None:
        ev = codec.decode(sample.payload.to_bytes())
        if ev.get("kind") != "durable":
            return
        now = time.perf_counter()
        d = ev.get("durable_seq")
        with lock:
            for s in range(acked[0] + 1, (d or -1) + 1):
                if s in sent_at:
                    lat.append(now - sent_at.pop(s))
            acked[0] = max(acked[0], d or -1)

    session = zenoh.open(client_config(p.endpoint))
    sub = session.declare_subscriber(f"fnc/{name}/events", on_event)
    try:
        with AgentClient(name, connect=p.endpoint, timeout=60, outbox=n + 10) as agent:
            start = time.perf_counter()
            for i in range(n):
                target = start + i / rate
                while time.perf_counter() < target:
                    time.sleep(max(0.0, min(0.001, target - time.perf_counter())))
                seq = agent.next_seq
                with lock:
                    sent_at[seq] = time.perf_counter()
                agent.step(sensors[i], [float(rewards[i])], actions[i])
            agent.flush(timeout=120)
            time.sleep(0.3)
    finally:
        sub.undeclare()
        session.close()
    lat.sort()
    if not lat:
        return {"p50_ms": float("nan"), "p99_ms": float("nan"), "n": 0}
    return {
        "p50_ms": lat[len(lat) // 2] * 1e3,
        "p99_ms": lat[min(len(lat) - 1, int(len(lat) * 0.99))] * 1e3,
        "n": len(lat),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, default=20_000, help="steps of the flood")
    ap.add_argument("--rate", type=float, default=1000.0, help="steps/s of the paced run")
    ap.add_argument("--seconds", type=float, default=5.0, help="length of the paced run")
    ap.add_argument(
        "--batch", type=int, default=0, help="flood with AgentClient.step_batch of this many"
    )
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        p = start_daemon(root / "p", service_id="P")
        f = start_daemon(root / "f", service_id="F", extra_args=["--connect", p.endpoint])
        try:
            with AdminClient(connect=p.endpoint, service="P", timeout=30) as adm:
                wait_until(lambda: adm.services() == ["F", "P"], what="two services")
                wait_until(lambda: "other service" in p.log(), what="P sees F")
                results = {}
                for case in ("none", "follower"):
                    name = f"bench-{case}"
                    adm.create(name, n_features=M, n_actions=N)
                    if case == "follower":
                        adm.follow(name, "F")
                        wait_until(
                            lambda n=name: adm.info(n)["follower"].get("state") == "following",
                            what="synced",
                        )
                    results[case] = {**flood(p, f, name, args.steps, args.batch)}
                    results[case].update(paced(p, name, args.rate, args.seconds))
                    adm.delete(name)
        finally:
            f.stop()
            p.stop()
    print(
        f"load average {os.getloadavg()[0]:.1f}; M={M} N={N}; flood {args.steps} steps"
        f"{f' in step_batch of {args.batch}' if args.batch else ''}, "
        f"paced {args.rate:g} steps/s for {args.seconds:g} s"
    )
    print(
        f"{'case':10} {'steps/s':>9} {'P us/step':>10} {'F us/step':>10} "
        f"{'ack tail ms':>12} {'ack p50 ms':>11} {'ack p99 ms':>11}"
    )
    for case, r in results.items():
        print(
            f"{case:10} {r['steps_per_s']:9.0f} {r['p_us']:10.1f} {r['f_us']:10.1f} "
            f"{r['ack_tail_ms']:12.1f} {r['p50_ms']:11.2f} {r['p99_ms']:11.2f}"
        )
    a, b = results["none"], results["follower"]
    print(
        f"ratios follower/none: steps/s {b['steps_per_s'] / a['steps_per_s']:.2f}, "
        f"P CPU per step {b['p_us'] / a['p_us']:.2f}, ack p50 {b['p50_ms'] / a['p50_ms']:.2f}, "
        f"ack p99 {b['p99_ms'] / a['p99_ms']:.2f}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
