"""How closely ``fnc apprentice`` follows an agent, and how fast ``fnc evaluate`` replays.

Starts a real daemon (``tests/support/daemon.py``). On a 4-arm contextual bandit (4
contexts sensed one-hot, the matching arm pays 0.8, the others 0.3, reward one step
late), lock-step agents (observe, predict, act) each run ``--steps`` decisions on their
own instance while an :class:`clients.apprentice.Apprentice` listens:

- ``twin``: the agent's policy is ``Planner(seed=3)``, the apprentice's too; it thinks
  0, 2 and 15 ms between its prediction and its action (the apprentice's prediction is
  the agent's exactly when its query arrives before the action);
- ``eps``: ``Planner(seed=5)`` with a random action one time in ten, apprentice seed 0;
- ``random``: uniformly random actions (agreement about 1/N expected).

Then ``fnc evaluate`` of a uniformly random 10,000-step log of a 3-arm bandit
(``bandit_log`` of ``tests/test_evaluate.py``) with 5 candidates and ``--planner-replay``,
against the baseline of the same command with 1 candidate and no planner replay.

::

    .venv/bin/python bench/bench_apprentice.py              # 500 decisions per agent
    .venv/bin/python bench/bench_apprentice.py --steps 200  # a smoke run

Prints figures; asserts nothing.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
sys.path.insert(0, str(ROOT))

from support.daemon import start_daemon  # noqa: E402
from test_evaluate import bandit_log  # noqa: E402

from clients import AdminClient, AgentClient, Planner  # noqa: E402
from clients.apprentice import Apprentice  # noqa: E402


def run_case(daemon, name: str, steps: int, policy, think: float, app_seed: int) -> dict:
    with AdminClient(config=daemon.client_config()) as admin:
        admin.create(name, n_features=4, n_actions=4)
    rng = np.random.default_rng(1)
    with Apprentice(
        name, planner=Planner(seed=app_seed), window=100, config=daemon.client_config()
    ) as app:
        time.sleep(0.3)  # the subscription reaches the router
        reward = None
        started = time.perf_counter()
        with AgentClient(name, config=daemon.client_config()) as agent:
            for _ in range(steps):
                s = np.zeros(4)
                s[rng.integers(4)] = 1.0
                seq = agent.observe(s, None if reward is None else [reward])
                action = policy(agent, seq, s, rng)
                if think:
                    time.sleep(think)
                agent.act(action)
                arm = int(np.argmax(action))
                reward = float(rng.random() < (0.8 if arm == int(s.argmax()) else 0.3))
        seconds = time.perf_counter() - started
        app.wait(steps - 1, timeout=10)
        return {"rate_per_s": steps / seconds, **app.report()}


def planner_policy(planner: Planner, eps: float):
    def policy(agent, seq, s, rng):
        p = agent.predict(min_seq=seq)
        a = planner.choose(p, s)
        if eps and rng.random() < eps:
            a = np.eye(4, dtype=int)[rng.integers(4)]
        return a

    return policy


def random_policy(agent, seq, s, rng):
    return np.eye(4, dtype=int)[rng.integers(4)]


def timed(cmd: list[str]) -> float:
    started = time.perf_counter()
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, cwd=ROOT)
    return time.perf_counter() - started


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--steps", type=int, default=500)
    ap.add_argument("--log-steps", type=int, default=10_000)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="fnc-bench-apprentice-") as tmp:
        d = start_daemon(Path(tmp) / "data", service_id="bench")
        try:
            rows = []
            for think in (0.0, 0.002, 0.015):
                r = run_case(
                    d,
                    f"twin{int(think * 1000)}",
                    args.steps,
                    planner_policy(Planner(seed=3), 0.0),
                    think,
                    3,
                )
                rows.append((f"twin, think {think * 1000:.0f} ms", r))
            r = run_case(d, "eps", args.steps, planner_policy(Planner(seed=5), 0.1), 0.0, 0)
            rows.append(("Planner(seed=5) + 10% random", r))
            rows.append(("random", run_case(d, "random", args.steps, random_policy, 0.0, 0)))
        finally:
            d.stop()
        print(f"apprentice, {args.steps} decisions per agent, 4-arm contextual bandit")
        print(f"{'agent':32} {'decisions/s':>11} {'agreement':>9} {'late':>5} {'missed':>6}")
        for label, r in rows:
            print(
                f"{label:32} {r['rate_per_s']:11.0f} {r['rate']:9.3f} {r['late']:5d} "
                f"{r['missed']:6d}"
            )
        log = Path(tmp) / "bandit.jsonl"
        bandit_log(log, args.log_steps, seed=0)
        fnc = [sys.executable, "-m", "clients.admin_cli", "evaluate", str(log)]
        base = timed(fnc)
        full = timed(
            fnc
            + ["--planner-replay", "--grid", "learning_rate=0.005,0.1"]
            + ["--grid", "trace_memory=0,0.7"]
        )
        print(
            f"\nfnc evaluate, {args.log_steps}-step log: 1 candidate (agreement only) "
            f"{base:.1f} s; 5 candidates with --planner-replay {full:.1f} s "
            f"(x{full / base:.1f}; {1000 * full / (5 * args.log_steps):.2f} ms per "
            "candidate and step)"
        )


if __name__ == "__main__":
    main()
