"""End-to-end demo: an agent learns a contextual bandit through the fnc service.

The world: 16 contexts (one-hot sensors), 4 arms. In each context one arm pays 1 with
probability 0.9, the others with a probability drawn from [0.05, 0.45]; everything is
drawn from ``--seed``. Each step the agent

1. observes the context, with the reward its previous pull earned (eq 11 credits it to
   the previous context-arm pair: ``trace_memory=0``, ``feature_memory=0``),
2. asks the service for predictions (``min_seq`` = the step just observed),
3. picks an arm with the reference :class:`~clients.planner.CuriousPlanner`
   (predicted reward + curiosity x uncertainty) and completes the step with it.

At the end it prints its mean reward next to a random agent's on the same world
(and the best possible). Run the daemon first (``make serve``), then::

    python examples/bandit_demo.py [--steps 1500] [--seed 0] [--json]

Exit code 0 on success, 1 if the service refused something, 3 if it is unreachable.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

# Runnable from a checkout without installing: the repository root holds `clients`.
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from clients import AdminClient, AgentClient, CuriousPlanner  # noqa: E402
from clients.config import add_connection_args, options_from_args  # noqa: E402
from protocol.errors import FncError  # noqa: E402

__all__ = ["ContextualBandit", "run_random", "run_agent", "main"]


class ContextualBandit:
    """``n_contexts`` contexts x ``n_arms`` Bernoulli arms, one good arm per context."""

    def __init__(self, *, n_contexts: int = 16, n_arms: int = 4, seed: int = 0) -> None:
        rng = np.random.default_rng([seed, 0])
        self.p = rng.uniform(0.05, 0.45, size=(n_contexts, n_arms))
        self.best = rng.integers(n_arms, size=n_contexts)
        self.p[np.arange(n_contexts), self.best] = 0.9
        self.n_contexts, self.n_arms = n_contexts, n_arms
        # Contexts and payouts come from their own stream, so every agent sees the same
        # sequence of contexts and the same luck for the same (step, arm).
        self._seed = seed

    def stream(self) -> np.random.Generator:
        return np.random.default_rng([self._seed, 1])

    def sensors(self, context: int) -> np.ndarray:
        s = np.zeros(self.n_contexts)
        s[context] = 1.0
        return s

    @property
    def random_mean(self) -> float:
        return float(self.p.mean())

    @property
    def best_mean(self) -> float:
        return float(self.p.max(axis=1).mean())


class Progress:
    """A plain-text progress bar on stderr (redrawn in place on a terminal)."""

    def __init__(self, total: int, *, width: int = 30, stream=sys.stderr) -> None:
        self.total, self.width, self.stream = total, width, stream
        self.tty = stream.isatty()
        self._last = -1

    def update(self, done: int, mean: float) -> None:
        pct = 100 * done // self.total
        step = 1 if self.tty else 10  # a log file gets ten lines, a terminal a smooth bar
        if pct == self._last or (pct % step and done != self.total):
            return
        self._last = pct
        fill = self.width * done // self.total
        bar = "#" * fill + "." * (self.width - fill)
        end = "\r" if self.tty and done != self.total else "\n"
        self.stream.write(f"[{bar}] {pct:3d}% {done}/{self.total} mean reward {mean:.3f}{end}")
        self.stream.flush()


def run_random(env: ContextualBandit, steps: int, *, seed: int) -> float:
    """Mean reward of uniformly random pulls on the same context/payout stream."""
    world, rng = env.stream(), np.random.default_rng([seed, 2])
    total = 0.0
    for _ in range(steps):
        c = int(world.integers(env.n_contexts))
        luck = world.random(env.n_arms)
        arm = int(rng.integers(env.n_arms))
        total += float(luck[arm] < env.p[c, arm])
    return total / steps


def run_agent(
    agent: AgentClient,
    env: ContextualBandit,
    steps: int,
    planner: CuriousPlanner,
    progress: Progress | None = None,
) -> tuple[float, float]:
    """Mean reward of the agent over all steps and over the last half."""
    world = env.stream()
    rewards = np.zeros(steps)
    last_reward: float | None = None
    for t in range(steps):
        c = int(world.integers(env.n_contexts))
        luck = world.random(env.n_arms)
        seq = agent.observe(env.sensors(c), [last_reward])
        prediction = agent.predict(min_seq=seq, outcomes=False)
        actions = planner.choose(prediction)
        agent.act(actions)
        arm = int(np.flatnonzero(actions)[0]) if actions.any() else None
        last_reward = 0.0 if arm is None else float(luck[arm] < env.p[c, arm])
        rewards[t] = last_reward
        if progress is not None:
            progress.update(t + 1, float(rewards[: t + 1].mean()))
    # Deliver the last pull's reward too, so the model's state matches what happened.
    agent.observe(env.sensors(int(world.integers(env.n_contexts))), [last_reward])
    return float(rewards.mean()), float(rewards[steps // 2 :].mean())


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_connection_args(parser)
    parser.add_argument("--steps", type=int, default=1500, help="bandit pulls (default 1500)")
    parser.add_argument("--seed", type=int, default=0, help="seeds the world and the planner")
    parser.add_argument("--contexts", type=int, default=16)
    parser.add_argument("--arms", type=int, default=4)
    parser.add_argument("--curiosity", type=float, default=0.5)
    parser.add_argument("--epsilon", type=float, default=0.0)
    parser.add_argument("--learning-rate", type=float, default=0.1)
    parser.add_argument("--name", help="instance name (default bandit-demo-<pid>)")
    parser.add_argument("--keep", action="store_true", help="keep the instance afterwards")
    parser.add_argument("--json", action="store_true", help="print the result as JSON")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.steps < 2:
        print("bandit_demo: --steps must be at least 2", file=sys.stderr)
        return 2
    name = args.name or f"bandit-demo-{os.getpid()}"
    env = ContextualBandit(n_contexts=args.contexts, n_arms=args.arms, seed=args.seed)
    planner = CuriousPlanner(
        curiosity=args.curiosity, epsilon=args.epsilon, allow_nothing=False, seed=args.seed
    )
    try:
        opts = options_from_args(args)
        with AdminClient(**opts.kwargs()) as admin:
            admin.create(
                name,
                n_features=args.contexts,
                n_actions=args.arms,
                n_rewards=1,
                params={
                    "feature_memory": 0.0,
                    "trace_memory": 0.0,
                    "learning_rate": args.learning_rate,
                },
            )
            try:
                t0 = time.monotonic()
                with AgentClient(name, **opts.kwargs()) as agent:
                    progress = None if args.quiet else Progress(args.steps)
                    mean, late = run_agent(agent, env, args.steps, planner, progress)
                elapsed = time.monotonic() - t0
            finally:
                if not args.keep:
                    admin.delete(name)
    except FncError as exc:
        print(f"bandit_demo: error ({exc.code}): {exc.message}", file=sys.stderr)
        return 1
    except (ConnectionError, TimeoutError) as exc:
        print(f"bandit_demo: {exc}", file=sys.stderr)
        return 3
    random_mean = run_random(env, args.steps, seed=args.seed)
    result = {
        "steps": args.steps,
        "seed": args.seed,
        "agent_mean": mean,
        "agent_late_mean": late,
        "random_mean": random_mean,
        "random_expected": env.random_mean,
        "best_expected": env.best_mean,
        "steps_per_s": args.steps / elapsed,
    }
    if args.json:
        print(json.dumps(result))
    else:
        print(
            f"agent  mean reward {mean:.3f} (last half {late:.3f}), {result['steps_per_s']:.0f} "
            "steps/s through the service"
        )
        print(
            f"random mean reward {random_mean:.3f} (expected {env.random_mean:.3f}); "
            f"best possible {env.best_mean:.3f}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
