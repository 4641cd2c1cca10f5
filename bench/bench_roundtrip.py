"""The agent's round trip: a lock-step loop with the shipped clients against bare Zenoh.

One decision is what a planning agent does each step: ``observe`` (a step message),
``predict(min_seq=seq)`` (a query the service answers once that step is applied), then
``act`` (a second step message) with the action it chose. The loop runs against a real
``fnc-service serve`` subprocess (M=16, N=4, K=2, one instance) through
``clients.AgentClient``; the baseline is bare Zenoh in the same run: a plain router
subprocess with a subscriber and a queryable replying a payload the size of the real
predict reply, driven by one session doing ``get`` alone (the ceiling of any design with
one message a decision, e.g. a query that carries the step), ``put`` + ``get``, and
``put`` + ``get`` + ``put`` (the same messages the agent sends). Rounds alternate
between the two so that load from elsewhere on the machine hits both alike.

::

    .venv/bin/python bench/bench_roundtrip.py                  # 3 rounds of 2,000 decisions
    .venv/bin/python bench/bench_roundtrip.py --decisions 500 --rounds 1   # a smoke run
    .venv/bin/python bench/bench_roundtrip.py --profile /tmp/rt.txt   # py-spy on the daemon

Prints decisions/s, p50 and p99 of one decision, the daemon's CPU per decision, and the
ratio to the bare loop; target (issue 14): >= 2,500 decisions/s. It never fails a build.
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
from support.wire import admin  # noqa: E402

from clients import AgentClient  # noqa: E402
from protocol import codec  # noqa: E402
from protocol.messages import predict_to_wire, step_to_wire  # noqa: E402

M, N, K = bs.M, bs.N, bs.K
SERVICE_ID = "bench"
TARGET = 2_500


def _inputs(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    return rng.random((n, M)).round(4), rng.random((n, K))


def agent_loop(agent: AgentClient, n: int, seed: int) -> list[float]:
    """``n`` decisions: observe, predict(min_seq), act on the best predicted reward."""
    sensors, rewards = _inputs(n, seed)
    times = []
    clock = time.perf_counter
    for i in range(n):
        t = clock()
        seq = agent.observe(sensors[i], rewards[i])
        p = agent.predict(min_seq=seq, outcomes=False)
        best = int(np.argmax(p.rewards[:N]))
        actions = [0] * N
        actions[best] = 1
        agent.act(actions)
        times.append(clock() - t)
    return times


def bare_loop(
    session: zenoh.Session, pub: zenoh.Publisher, n: int, seed: int, act: bool, put: bool = True
):
    """The same messages on bare Zenoh: put the step, get a reply, (put the act).
    ``put=False``: the get alone (what any design of one message a decision could reach
    at best, e.g. a query carrying the step)."""
    sensors, rewards = _inputs(n, seed)
    query = codec.encode(predict_to_wire(min_seq=0, outcomes=False, timeout_ms=1000))
    times = []
    clock = time.perf_counter
    for i in range(n):
        t = clock()
        if put:
            pub.put(codec.encode(step_to_wire(i, sensors[i], rewards[i].tolist())))
        replies = list(session.get(bs.BARE_PREDICT, payload=query, timeout=10.0))
        bs._ok_payload(replies)  # (zero bytes of the real reply's size: not decoded)
        if act:
            pub.put(codec.encode(step_to_wire(i, None, None, [1, 0, 0, 0])))
        times.append(clock() - t)
    return times


def thread_cpu(pid: int) -> dict[str, float]:
    """CPU seconds (user + system) of each thread of ``pid``, by thread name (Linux)."""
    out: dict[str, float] = {}
    tick = os.sysconf("SC_CLK_TCK")
    for task in Path(f"/proc/{pid}/task").iterdir():
        try:
            stat = (task / "stat").read_text()
        except OSError:
            continue
        name = stat[stat.index("(") + 1 : stat.rindex(")")]
        fields = stat[stat.rindex(")") + 2 :].split()
        out[name] = out.get(name, 0.0) + (int(fields[11]) + int(fields[12])) / tick
    return out


def _summary(times: list[float]) -> tuple[float, float, float]:
    p50, p99 = bs.percentiles(times)
    return len(times) / sum(times), p50, p99


def run(args: argparse.Namespace) -> int:
    n = args.decisions
    with tempfile.TemporaryDirectory(prefix="fnc-bench-") as tmp:
        d = start_daemon(Path(tmp) / "data", service_id=SERVICE_ID)
        bare = None
        try:
            with zenoh.open(d.client_config()) as s:
                admin(s, SERVICE_ID, "create", name="rt", n_features=M, n_actions=N, n_rewards=K)
            with AgentClient("rt", connect=d.endpoint) as agent:
                agent_loop(agent, 200, seed=99)  # warm-up: sessions, caches, a history
                p = agent.predict(outcomes=False)
                reply_bytes = len(
                    codec.encode(
                        {"rewards": list(p.rewards), "uncertainties": list(p.uncertainties)}
                    )
                )
                bare_ep = f"tcp/127.0.0.1:{free_port()}"
                bare = bs._Child("--bare-server", bare_ep, str(reply_bytes))
                cases = ("agent", "bare1", "bare2", "bare3")
                results: dict[str, list[float]] = {k: [] for k in cases}
                cpu: list[float] = []
                bare_cpu: list[float] = []
                agent_cpu: list[float] = []
                threads: dict[str, float] = {}
                with zenoh.open(client_config(bare_ep)) as bs_session:
                    bpub = bs_session.declare_publisher(
                        bs.BARE_STEP,
                        congestion_control=zenoh.CongestionControl.BLOCK,
                        reliability=zenoh.Reliability.RELIABLE,
                    )
                    bs._wait_matching(bpub)
                    bare_loop(bs_session, bpub, 200, 98, True)
                    for r in range(args.rounds):
                        spy = bs._start_profile(args.profile if r == 0 else None, d.proc.pid)
                        c0, t0 = bs.cpu_seconds(d.proc.pid), thread_cpu(d.proc.pid)
                        a0 = time.process_time()
                        results["agent"] += agent_loop(agent, n, seed=r)
                        agent_cpu.append((time.process_time() - a0) / n)
                        cpu.append((bs.cpu_seconds(d.proc.pid) - c0) / n)
                        t1 = thread_cpu(d.proc.pid)
                        for name, v in t1.items():
                            threads[name] = threads.get(name, 0.0) + v - t0.get(name, 0.0)
                        bs._stop_profile(spy, args.profile)
                        results["bare1"] += bare_loop(bs_session, bpub, n, r, False, put=False)
                        results["bare2"] += bare_loop(bs_session, bpub, n, r, False)
                        b0 = bs.cpu_seconds(bare.proc.pid)
                        results["bare3"] += bare_loop(bs_session, bpub, n, r, True)
                        bare_cpu.append((bs.cpu_seconds(bare.proc.pid) - b0) / n)
                    bpub.undeclare()
                last = agent.info()["seq"]
        finally:
            if bare is not None:
                bare.finish()
            d.stop()
    rate, p50, p99 = _summary(results["agent"])
    rate1, p50_1, p99_1 = _summary(results["bare1"])
    rate2, p50_2, p99_2 = _summary(results["bare2"])
    rate3, p50_3, p99_3 = _summary(results["bare3"])
    print(
        f"\nlock-step round trip (M={M} N={N} K={K}; {args.rounds} round(s) of {n:,} decisions "
        f"each, interleaved; predict outcomes=false, reply {reply_bytes} B; last seq {last}; "
        f"{os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f})"
    )
    rows = [
        ("", "decisions/s", "p50 (us)", "p99 (us)", "vs agent"),
        ("agent (observe+predict+act)", f"{rate:,.0f}", f"{p50:,.0f}", f"{p99:,.0f}", ""),
        (
            "bare get alone",
            f"{rate1:,.0f}",
            f"{p50_1:,.0f}",
            f"{p99_1:,.0f}",
            f"{rate1 / rate:.2f}x",
        ),
        (
            "bare put + get",
            f"{rate2:,.0f}",
            f"{p50_2:,.0f}",
            f"{p99_2:,.0f}",
            f"{rate2 / rate:.2f}x",
        ),
        (
            "bare put + get + put",
            f"{rate3:,.0f}",
            f"{p50_3:,.0f}",
            f"{p99_3:,.0f}",
            f"{rate3 / rate:.2f}x",
        ),
    ]
    for row in rows:
        print("  ".join(c.ljust(w) for c, w in zip(row, (30, 12, 10, 10, 10), strict=True)))
    busy = sorted(threads.items(), key=lambda kv: -kv[1])[:6]
    per = ", ".join(f"{k} {v / (n * args.rounds) * 1e6:.0f}" for k, v in busy if v > 0)
    print(
        f"daemon CPU per decision: {np.median(cpu) * 1e6:.0f} us (median of rounds; by "
        f"thread, us: {per}); agent process: {np.median(agent_cpu) * 1e6:.0f} us; bare server "
        f"per put+get+put: {np.median(bare_cpu) * 1e6:.0f} us; "
        f"target >= {TARGET:,} decisions/s: {'PASS' if rate >= TARGET else 'MISS'}"
    )
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--decisions", type=int, default=2_000, help="decisions per round")
    ap.add_argument("--rounds", type=int, default=3, help="rounds (agent, bare, bare+act)")
    ap.add_argument(
        "--profile",
        metavar="FILE",
        help="py-spy on the daemon during the first agent round (.txt raw, .svg, .json; "
        "py-spy on PATH or in .venv/bin, not a project dependency)",
    )
    return run(ap.parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
