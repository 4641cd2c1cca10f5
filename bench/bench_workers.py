"""Total steps/s of ``serve --workers N`` against one process and bare Zenoh (issue 13).

Four agent processes (each a shipped ``AgentClient``, one M=16, N=4, K=2 instance each,
``step()`` one message at a time, then ``flush()`` until every step is durable) stream
into, in turn:

- ``bare``: a bare Zenoh router process with one counting subscriber (the agents use a
  plain BLOCK + RELIABLE publisher instead of the AgentClient: what Zenoh alone carries
  on this machine with four publishing processes);
- ``single``: ``fnc-service serve`` (one process, today's default);
- ``workers=1`` and ``workers=2``: ``fnc-service serve --workers N`` (placement puts two
  of the four instances on each worker when N = 2).

Total steps/s = all agents' steps / the time from "go" until the last agent's steps are
durable (the agents start together after each has connected). The server's CPU per step
is the CPU time of the server's processes (parent and workers) over the same interval,
the agents' CPU per step that of the four agent processes (on a 2-core machine they
compete with the server for the same cores).
Configurations alternate over ``--rounds`` rounds, so load from elsewhere on the machine
hits them alike. Prints each round and the medians, and the ratio workers=2 / workers=1.

::

    .venv/bin/python bench/bench_workers.py                 # 4 agents x 10,000 steps, 3 rounds
    .venv/bin/python bench/bench_workers.py --quick         # a smoke run
    .venv/bin/python bench/bench_workers.py --steps 20000 --rounds 5 --configs workers=1,workers=2
    .venv/bin/python bench/bench_workers.py --batch 256      # agents use step_batch
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import zenoh

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
sys.path.insert(0, str(ROOT))

from support.daemon import client_config, free_port, start_daemon  # noqa: E402

from protocol import codec  # noqa: E402

__all__ = ["main"]

M, N, K = 16, 4, 2
AGENTS = 4
BARE_STEP, BARE_COUNT = "bare/*/step", "bare/count"


def _steps(n: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    sensors = (rng.random((n, M)) < 0.25).astype(float)
    rewards = rng.random((n, K)).round(3)
    actions = np.zeros((n, N))
    actions[np.arange(n), rng.integers(0, N, n)] = 1.0
    return sensors, rewards, actions


# ---------------------------------------------------------------------- child modes
def agent(endpoint: str, name: str, steps: int, seed: int, bare: bool, batch: int = 0) -> None:
    """Connect, print ready, wait for a line on stdin, stream, print the result (JSON)."""
    sensors, rewards, actions = _steps(steps, seed)
    if bare:
        from protocol.messages import step_to_wire

        payloads = [
            codec.encode(step_to_wire(i, sensors[i], list(rewards[i]), actions[i]))
            for i in range(steps)
        ]
        with zenoh.open(client_config(endpoint)) as s:
            pub = s.declare_publisher(
                f"bare/{name}/step",
                congestion_control=zenoh.CongestionControl.BLOCK,
                reliability=zenoh.Reliability.RELIABLE,
            )
            deadline = time.monotonic() + 10
            while not pub.matching_status.matching and time.monotonic() < deadline:
                time.sleep(0.01)
            print("ready", flush=True)
            sys.stdin.readline()
            t0 = time.perf_counter()
            for p in payloads:
                pub.put(p)
            print(json.dumps({"steps": steps, "seconds": time.perf_counter() - t0}), flush=True)
            sys.stdin.readline()  # keep the session until the parent has counted
        return
    from clients import AgentClient

    rows = [(sensors[i], list(rewards[i]), actions[i]) for i in range(steps)]
    with AgentClient(name, connect=[endpoint], timeout=120) as a:
        print("ready", flush=True)
        sys.stdin.readline()
        t0 = time.perf_counter()
        if batch:
            for i in range(0, steps, batch):
                a.step_batch(sensors[i : i + batch], rewards[i : i + batch], actions[i : i + batch])
        else:
            for s, r, act in rows:
                a.step(s, r, act)
        a.flush(timeout=300)
        print(json.dumps({"steps": steps, "seconds": time.perf_counter() - t0}), flush=True)


def bare_server(endpoint: str) -> None:
    count = [0]

    def on_sample(_sample: zenoh.Sample) -> None:
        count[0] += 1

    def on_count(query: zenoh.Query) -> None:
        query.reply(query.key_expr, codec.encode(count[0]))

    conf = zenoh.Config()
    conf.insert_json5("mode", '"router"')
    conf.insert_json5("listen/endpoints", json.dumps([endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    with zenoh.open(conf) as s:
        s.declare_subscriber(BARE_STEP, on_sample)
        s.declare_queryable(BARE_COUNT, on_count)
        print("ready", flush=True)
        sys.stdin.read()


# ---------------------------------------------------------------------- measuring
def _tree(pid: int) -> list[int]:
    """``pid`` and its descendants now."""
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        out.append(p)
        try:
            for tid in os.listdir(f"/proc/{p}/task"):
                with open(f"/proc/{p}/task/{tid}/children") as f:
                    todo.extend(int(c) for c in f.read().split())
        except OSError:
            pass
    return out


def _cpu(pids: list[int]) -> float:
    total = 0.0
    tick = os.sysconf("SC_CLK_TCK")
    for p in pids:
        try:
            with open(f"/proc/{p}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
            total += (int(fields[11]) + int(fields[12])) / tick
        except OSError:
            pass
    return total


def _spawn_agents(endpoint: str, steps: int, bare: bool, batch: int = 0) -> list[subprocess.Popen]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), *filter(None, [env.get("PYTHONPATH")])])
    procs = []
    for k in range(AGENTS):
        cmd = [sys.executable, __file__, "agent", endpoint, f"a{k}", str(steps), str(k)]
        if bare:
            cmd.append("--bare")
        elif batch:
            cmd += ["--batch", str(batch)]
        procs.append(
            subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env)
        )
    for p in procs:
        line = p.stdout.readline()  # type: ignore[union-attr]
        if not line.startswith("ready"):
            for q in procs:
                q.kill()
            raise RuntimeError(f"agent did not start: {line!r}")
    return procs


def _go(procs: list[subprocess.Popen]) -> list[dict]:
    for p in procs:
        p.stdin.write("go\n")  # type: ignore[union-attr]
        p.stdin.flush()  # type: ignore[union-attr]
    return [json.loads(p.stdout.readline()) for p in procs]  # type: ignore[union-attr]


def _finish(procs: list[subprocess.Popen]) -> None:
    for p in procs:
        try:
            p.communicate(input="\n", timeout=60)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


def run_bare(steps: int) -> dict:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), *filter(None, [env.get("PYTHONPATH")])])
    server = subprocess.Popen(
        [sys.executable, __file__, "bare-server", endpoint],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
        env=env,
    )
    try:
        assert server.stdout is not None and server.stdout.readline().startswith("ready")
        procs = _spawn_agents(endpoint, steps, bare=True)
        total = steps * AGENTS
        cpu0 = _cpu([server.pid])
        t0 = time.perf_counter()
        _go(procs)
        with zenoh.open(client_config(endpoint)) as s:
            got = 0
            deadline = time.monotonic() + 60
            while time.monotonic() < deadline:
                reply = list(s.get(BARE_COUNT, timeout=5))[0]
                got = codec.decode(reply.ok.payload.to_bytes())
                if got >= total:
                    break
                time.sleep(0.002)
        wall = time.perf_counter() - t0
        cpu = _cpu([server.pid]) - cpu0
        _finish(procs)
        return {"steps_per_s": got / wall, "lost": total - got, "cpu_us": cpu / got * 1e6}
    finally:
        server.stdin.close()  # type: ignore[union-attr]
        server.wait(timeout=30)


def run_service(steps: int, workers: int | None, root: Path, batch: int = 0) -> dict:
    data = root / f"data-{workers}-{time.monotonic_ns()}"
    extra = [] if workers is None else ["--workers", str(workers)]
    config = root / "fnc.toml"
    config.write_text("[service]\ncreate_settle_ms = 50\n")
    d = start_daemon(
        data, service_id="bench", config_file=config, extra_args=extra, ready_timeout=60
    )
    try:
        from clients import AdminClient

        with AdminClient(connect=d.endpoint) as adm:
            hosts = [
                adm.create(f"a{k}", n_features=M, n_actions=N, n_rewards=K)["service"]
                for k in range(AGENTS)
            ]
        procs = _spawn_agents(d.endpoint, steps, bare=False, batch=batch)
        pids = _tree(d.proc.pid)
        agents = [p.pid for p in procs]
        cpu0, agents0 = _cpu(pids), _cpu(agents)
        t0 = time.perf_counter()
        results = _go(procs)
        wall = time.perf_counter() - t0
        cpu, agents_cpu = _cpu(pids) - cpu0, _cpu(agents) - agents0
        _finish(procs)
        with AdminClient(connect=d.endpoint) as adm:
            applied = sum(
                i["counters"]["steps"] for i in (adm.info(f"a{k}") for k in range(AGENTS))
            )
        total = steps * AGENTS
        return {
            "steps_per_s": total / wall,
            "lost": total - applied,
            "cpu_us": cpu / total * 1e6,
            "agents_cpu_us": agents_cpu / total * 1e6,
            "hosts": ",".join(sorted(set(hosts))),
            "slowest_agent_s": max(r["seconds"] for r in results),
        }
    finally:
        d.stop(timeout=120)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["agent"]:
        batch = int(argv[argv.index("--batch") + 1]) if "--batch" in argv else 0
        agent(argv[1], argv[2], int(argv[3]), int(argv[4]), "--bare" in argv, batch)
        return 0
    if argv[:1] == ["bare-server"]:
        bare_server(argv[1])
        return 0
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--steps", type=int, default=10_000, help="steps per agent")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--configs", default="bare,single,workers=1,workers=2")
    ap.add_argument("--quick", action="store_true", help="2,000 steps per agent, 1 round")
    ap.add_argument(
        "--batch",
        type=int,
        default=0,
        help="agents send AgentClient.step_batch of this many steps (SPEC 3.4) instead "
        "of step() one at a time: less CPU per step on both sides",
    )
    args = ap.parse_args(argv)
    if args.quick:
        args.steps, args.rounds = 2_000, 1
    configs = [c.strip() for c in args.configs.split(",") if c.strip()]
    print(
        f"{AGENTS} agent processes x {args.steps:,} steps (M={M}, N={N}, K={K}, "
        f"{'step_batch of ' + str(args.batch) if args.batch else 'step() one at a time'}), "
        f"{args.rounds} round(s); nproc {os.cpu_count()}; load average "
        f"{' '.join(f'{x:.2f}' for x in os.getloadavg())}",
        flush=True,
    )
    figures: dict[str, list[dict]] = {c: [] for c in configs}
    root = Path(tempfile.mkdtemp(prefix="bench-workers-"))
    try:
        for r in range(args.rounds):
            for c in configs:
                if c == "bare":
                    fig = run_bare(args.steps)
                elif c == "single":
                    fig = run_service(args.steps, None, root, args.batch)
                elif c.startswith("workers="):
                    fig = run_service(args.steps, int(c.split("=", 1)[1]), root, args.batch)
                else:
                    raise SystemExit(f"unknown config {c!r}")
                figures[c].append(fig)
                extra = ""
                if "hosts" in fig:
                    extra = f", agents {fig['agents_cpu_us']:.1f} us/step, on {fig['hosts']}"
                print(
                    f"round {r + 1} {c:10s} {fig['steps_per_s']:>10,.0f} steps/s  lost "
                    f"{fig['lost']}  server CPU {fig['cpu_us']:.1f} us/step{extra}",
                    flush=True,
                )
    finally:
        shutil.rmtree(root, ignore_errors=True)
    print("\nmedians:")
    med = {}
    for c, figs in figures.items():
        med[c] = statistics.median(f["steps_per_s"] for f in figs)
        cpu = statistics.median(f["cpu_us"] for f in figs)
        print(
            f"  {c:10s} {med[c]:>10,.0f} steps/s  server CPU {cpu:.1f} us/step  "
            f"lost {sum(f['lost'] for f in figs)}"
        )
    if "workers=1" in med and "workers=2" in med:
        print(f"  workers=2 / workers=1: {med['workers=2'] / med['workers=1']:.2f}x")
    if "single" in med and "workers=1" in med:
        print(f"  workers=1 / single: {med['workers=1'] / med['single']:.2f}x")
    if "bare" in med and "workers=2" in med:
        print(f"  workers=2 / bare Zenoh: {med['workers=2'] / med['bare']:.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
