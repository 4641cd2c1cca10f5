"""Step batches (SPEC 3.4) against single step messages and bare Zenoh, in one run.

Into one instance (M=16, N=4, K=2, as ``bench_service.py``) of a real ``fnc-service
serve`` subprocess, from one client process, the same recorded steps go in as:

- ``single``: one pre-encoded step message per put (today's stream);
- ``batch B``: pre-encoded batches of B messages (``codec.batch_payload``);
- ``step_batch``: ``AgentClient.step_batch`` end to end (checks, encodes, numbers each
  message for its writer stream, keeps it in the outbox, sends batches of 256);

and, in the same run, to a bare Zenoh router subprocess whose subscriber only counts
(``bench_service.py --bare-server``) the same single messages and batches: what Zenoh
alone carries. Rounds alternate between the cases so that load from elsewhere hits all
alike. A case's steps/s is the steps the instance counted (``info``) over the time from
the first put until they all were; the daemon CPU per step is its process CPU over the
same interval. The target (issue 13): >= 100,000 steps/s into one M=16 instance from one
client. It never fails a build.

::

    .venv/bin/python bench/bench_batch.py                     # 3 rounds of 50,000 steps
    .venv/bin/python bench/bench_batch.py --steps 20000 --rounds 1   # a smoke run
    .venv/bin/python bench/bench_batch.py --profile /tmp/batch.txt   # py-spy on the daemon
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import zenoh

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import bench_service as bs  # noqa: E402  (its helpers and its --bare-server child)
from support.daemon import client_config, free_port, start_daemon  # noqa: E402
from support.wire import admin, info, step_publisher  # noqa: E402

from clients import AgentClient  # noqa: E402
from protocol import codec  # noqa: E402

M, N, K = bs.M, bs.N, bs.K
SERVICE_ID = "bench"
TARGET = 100_000


def _batches(msgs: list[bytes], size: int) -> list[bytes]:
    return [codec.batch_payload(msgs[i : i + size]) for i in range(0, len(msgs), size)]


def _steps_of(session: zenoh.Session, name: str) -> int:
    c = info(session, name)["counters"]
    return c["steps"] + c["duplicates"] + c["rejected"]


def into_daemon(qs: zenoh.Session, pub: zenoh.Publisher, name: str, payloads, steps, pid):
    """Put ``payloads`` (holding ``steps`` steps) and wait until the instance counted them."""
    base = _steps_of(qs, name)
    cpu0, t0 = bs.cpu_seconds(pid), time.perf_counter()
    for p in payloads:
        pub.put(p)
    t_done, (got,) = bs._wait_counted(lambda: (_steps_of(qs, name) - base,), steps)
    return got / (t_done - t0), (bs.cpu_seconds(pid) - cpu0) / max(got, 1) * 1e6, steps - got


def into_bare(qs: zenoh.Session, pub: zenoh.Publisher, payloads, per: int, pid):
    """The same payloads to the bare subscriber (it counts payloads; ``per`` steps each)."""

    def read() -> int:
        return codec.decode(bs._ok_payload(list(qs.get(bs.BARE_COUNT, timeout=5.0))))

    base = read()
    cpu0, t0 = bs.cpu_seconds(pid), time.perf_counter()
    for p in payloads:
        pub.put(p)
    t_done, (got,) = bs._wait_counted(lambda: (read() - base,), len(payloads))
    steps = got * per
    return steps / (t_done - t0), (bs.cpu_seconds(pid) - cpu0) / max(steps, 1) * 1e6, 0


def with_agent(endpoint: str, name: str, qs: zenoh.Session, steps: int, seed: int, pid):
    rng = np.random.default_rng(seed)
    sensors, rewards = rng.random((steps, M)), rng.random((steps, K)).tolist()
    actions = np.eye(N, dtype=int)[rng.integers(0, N, steps)]
    with AgentClient(name, connect=endpoint, outbox=max(10_000, steps)) as agent:
        base = _steps_of(qs, name)
        cpu0, t0 = bs.cpu_seconds(pid), time.perf_counter()
        agent.step_batch(sensors, rewards, actions)
        t_done, (got,) = bs._wait_counted(lambda: (_steps_of(qs, name) - base,), steps)
        agent.flush()
    return got / (t_done - t0), (bs.cpu_seconds(pid) - cpu0) / max(got, 1) * 1e6, steps - got


def run(args: argparse.Namespace) -> int:
    n, sizes = args.steps, args.batch
    results: dict[str, list[tuple[float, float, int]]] = {}
    with tempfile.TemporaryDirectory(prefix="fnc-bench-") as tmp:
        d = start_daemon(Path(tmp) / "data", service_id=SERVICE_ID)
        bare_ep = f"tcp/127.0.0.1:{free_port()}"
        bare = bs._Child("--bare-server", bare_ep, "8")
        try:
            with zenoh.open(d.client_config()) as qs, zenoh.open(client_config(bare_ep)) as bq:
                for name in ("single", "batched", "agent"):
                    admin(
                        qs, SERVICE_ID, "create", name=name, n_features=M, n_actions=N, n_rewards=K
                    )
                pubs = {name: step_publisher(qs, name) for name in ("single", "batched")}
                bpub = bq.declare_publisher(
                    bs.BARE_STEP,
                    congestion_control=zenoh.CongestionControl.BLOCK,
                    reliability=zenoh.Reliability.RELIABLE,
                )
                for p in (*pubs.values(), bpub):
                    bs._wait_matching(p)
                seq = {"single": 0, "batched": 0}

                def fresh(key: str, count: int, seed: int) -> list[bytes]:
                    msgs = bs.make_steps(count, seed=seed, start=seq[key])
                    seq[key] += count
                    return msgs

                for r in range(args.rounds + 1):  # round 0 warms up (sessions, caches)
                    steps = n if r else min(n, 5_000)
                    cases = [("daemon single", "single", fresh("single", steps, r), 1)]
                    for b in sizes:
                        cases.append(
                            (
                                f"daemon batch {b}",
                                "batched",
                                _batches(fresh("batched", steps, r), b),
                                b,
                            )
                        )
                    for label, key, payloads, b in cases:
                        profile = args.profile if r == 1 and b == sizes[-1] else None
                        spy = bs._start_profile(profile, d.proc.pid)
                        got = into_daemon(qs, pubs[key], key, payloads, steps, d.proc.pid)
                        bs._stop_profile(spy, profile)
                        if r:
                            results.setdefault(label, []).append(got)
                    got = with_agent(d.endpoint, "agent", qs, steps, r, d.proc.pid)
                    if r:
                        results.setdefault("AgentClient.step_batch", []).append(got)
                    msgs = bs.make_steps(steps, seed=r)
                    got = into_bare(bq, bpub, msgs, 1, bare.proc.pid)
                    if r:
                        results.setdefault("bare Zenoh single", []).append(got)
                    for b in sizes:
                        got = into_bare(bq, bpub, _batches(msgs, b), b, bare.proc.pid)
                        if r:
                            results.setdefault(f"bare Zenoh batch {b}", []).append(got)
                bpub.undeclare()
        finally:
            bare.finish()
            d.stop()
    print(
        f"\nsteps into one instance (M={M} N={N} K={K}) from one client; {args.rounds} "
        f"round(s) of {n:,} steps per case, interleaved; median of rounds; "
        f"{os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f}"
    )
    single = float(np.median([g[0] for g in results["daemon single"]]))
    print(f"{'case':<26}{'steps/s':>12}{'CPU/step (us)':>15}{'vs single':>11}{'lost':>6}")
    for label, got in results.items():
        rate = float(np.median([g[0] for g in got]))
        cpu = float(np.median([g[1] for g in got]))
        lost = sum(g[2] for g in got)
        print(f"{label:<26}{rate:>12,.0f}{cpu:>15.1f}{rate / single:>10.1f}x{lost:>6}")
    best = max(
        float(np.median([g[0] for g in got]))
        for label, got in results.items()
        if label.startswith("daemon batch")
    )
    agent = float(np.median([g[0] for g in results["AgentClient.step_batch"]]))
    print(
        f"target >= {TARGET:,} steps/s into one instance: raw batches "
        f"{'PASS' if best >= TARGET else 'MISS'} ({best:,.0f}), AgentClient.step_batch "
        f"{'PASS' if agent >= TARGET else 'MISS'} ({agent:,.0f})"
    )
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, default=50_000, help="steps per case per round")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument(
        "--batch",
        type=lambda s: [int(x) for x in s.split(",")],
        default=[16, 256, 1024],
        help="batch sizes, comma-separated (default 16,256,1024)",
    )
    ap.add_argument(
        "--profile", help="write a py-spy profile of the daemon (first round, largest batch)"
    )
    return run(ap.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
