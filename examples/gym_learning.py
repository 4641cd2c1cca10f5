"""Gymnasium envs learned through the fnc service, against tabular Q-learning.

For each env: an instance with default params, the recommended ``clients.Planner``
driving it through ``clients.gym.run`` (progress bar), and in the same run a tabular
Q-learner of a few lines (epsilon-greedy, alpha 0.5, gamma 0.99, epsilon 0.1) for the
same number of env steps; the return curves (a moving mean over episodes, against env
steps) go to ``<out>/<env>.png``. Run the daemon first (``make serve``), then::

    python examples/gym_learning.py                       # every env, 10,000 steps each
    python examples/gym_learning.py --env frozenlake --steps 5000 --out /tmp/plots
    python examples/gym_learning.py --env cartpole --seed 2

Envs: ``frozenlake`` (4x4, slippery), ``frozenlake-still`` (not slippery),
``cliffwalking`` (episodes cut at 200 steps), ``taxi``, ``cartpole`` (Sutton & Barto's
reward: 0 per step, -1 when the pole falls; the curve shows steps balanced; 4 entries x
6 bins, velocities clipped to +-3 and +-3.5). Needs ``pip install 'fnc-service[gym,plot]'``.
Exit code 0 on success, 1 if the service refused something, 3 if it is unreachable.
"""

from __future__ import annotations

import argparse
import os
import sys
import warnings
from collections import defaultdict
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from clients import AdminClient, AgentClient, Planner  # noqa: E402
from clients.config import add_connection_args, options_from_args  # noqa: E402
from clients.gym import GymAdapter, run  # noqa: E402
from protocol.errors import FncError  # noqa: E402

ENVS = ("frozenlake", "frozenlake-still", "cliffwalking", "taxi", "cartpole")
TITLES = {
    "frozenlake": "FrozenLake 4x4, slippery: success rate",
    "frozenlake-still": "FrozenLake 4x4, not slippery: success rate",
    "cliffwalking": "CliffWalking (200-step episodes): return",
    "taxi": "Taxi: return",
    "cartpole": "CartPole: steps balanced",
}


def make(name: str):
    import gymnasium as gym

    warnings.filterwarnings("ignore", module="gymnasium")
    if name.startswith("frozenlake"):
        env = gym.make("FrozenLake-v1", is_slippery=name == "frozenlake")
    elif name == "cliffwalking":
        env = gym.make("CliffWalking-v1", max_episode_steps=200)
    elif name == "taxi":
        env = gym.make("Taxi-v4")
    else:
        env = gym.make("CartPole-v1", sutton_barto_reward=True)
    if name == "cartpole":
        adapter = GymAdapter(
            env, bins=6, low=[-2.4, -3.0, -0.21, -3.5], high=[2.4, 3.0, 0.21, 3.5], clip=True
        )
    else:
        adapter = GymAdapter(env)
    return env, adapter


def q_learning(env, adapter, steps: int, seed: int, alpha=0.5, gamma=0.99, eps=0.1):
    """Tabular Q-learning on the encoded observation: (returns, lengths) per episode."""
    rng = np.random.default_rng(seed)
    n = adapter.n_actions
    q = defaultdict(lambda: np.zeros(n))
    obs, _ = env.reset(seed=seed)
    s = adapter.encoder.encode(obs).tobytes()
    returns, lengths, total, length = [], [], 0.0, 0
    for _ in range(steps):
        a = (
            int(rng.integers(n))
            if rng.random() < eps
            else int(rng.choice(np.flatnonzero(q[s] >= q[s].max())))
        )
        obs, r, term, trunc, _ = env.step(adapter.actions.to_env(np.eye(n, dtype=int)[a]))
        s2 = adapter.encoder.encode(obs).tobytes()
        q[s][a] += alpha * (r + (0.0 if term else gamma * q[s2].max()) - q[s][a])
        s, total, length = s2, total + float(r), length + 1
        if term or trunc:
            returns.append(total)
            lengths.append(length)
            total, length = 0.0, 0
            obs, _ = env.reset()
            s = adapter.encoder.encode(obs).tobytes()
    return returns, lengths


def curve(returns, lengths, window: int):
    """Moving mean of the last ``window`` episodes, at the env step each episode ended."""
    x = np.cumsum(lengths)
    r = np.asarray(returns, dtype=float)
    c = np.cumsum(np.insert(r, 0, 0.0))
    lo = np.maximum(np.arange(1, len(r) + 1) - window, 0)
    return x, (c[1:] - c[lo]) / (np.arange(1, len(r) + 1) - lo)


def plot(name: str, series: dict, steps: int, out: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4.5), dpi=110)
    colours = {"fnc Planner": "tab:blue", "tabular Q-learning": "tab:orange"}
    for label, (returns, lengths) in series.items():
        if not returns:
            continue
        window = max(10, len(returns) // 20)
        x, y = curve(returns, lengths, window)
        ax.plot(
            x,
            y,
            label=f"{label} ({len(returns)} episodes; mean of {window})",
            color=colours.get(label),
            linewidth=2,
        )
    ax.set_title(TITLES[name], fontsize=13)
    ax.set_xlabel("env steps", fontsize=11)
    ax.set_ylabel("steps balanced" if name == "cartpole" else "episode return", fontsize=11)
    ax.set_xlim(0, steps)
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=10)
    fig.tight_layout()
    path = out / f"{name}.png"
    fig.savefig(path)
    plt.close(fig)
    return path


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_connection_args(ap)
    ap.add_argument("--env", action="append", choices=ENVS, help="repeatable; default: all")
    ap.add_argument("--steps", type=int, default=10_000, help="env steps per learner")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=Path("plots"), help="directory for the PNGs")
    ap.add_argument("--quiet", action="store_true", help="no progress bar")
    args = ap.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    opts = options_from_args(args)
    try:
        with AdminClient(**opts.kwargs()) as admin:
            for name in args.env or ENVS:
                env, adapter = make(name)
                inst = f"gym-{name}-{os.getpid()}"
                admin.create(inst, **adapter.dimensions())
                try:
                    with AgentClient(inst, **opts.kwargs()) as agent:
                        fnc = run(
                            env,
                            agent,
                            Planner(seed=args.seed),
                            args.steps,
                            adapter=adapter,
                            seed=args.seed,
                            progress=not args.quiet,
                            desc=name,
                        )
                finally:
                    admin.delete(inst)
                tab = q_learning(make(name)[0], adapter, args.steps, args.seed)
                series = {"fnc Planner": (list(fnc), fnc.lengths), "tabular Q-learning": tab}
                if name == "cartpole":  # steps balanced, not the -1 at the end
                    series = {k: (list(map(float, v[1])), v[1]) for k, v in series.items()}
                path = plot(name, series, args.steps, args.out)
                late = {
                    k: np.mean(v[0][len(v[0]) // 2 :]) if v[0] else float("nan")
                    for k, v in series.items()
                }
                print(
                    f"{name}: last half of the episodes, mean "
                    + ", ".join(f"{k} {v:.3f}" for k, v in late.items())
                    + f" -> {path}"
                )
    except FncError as exc:
        print(f"gym_learning: error ({exc.code}): {exc.message}", file=sys.stderr)
        return 1
    except (ConnectionError, TimeoutError) as exc:
        print(f"gym_learning: {exc}", file=sys.stderr)
        return 3
    return 0


if __name__ == "__main__":
    sys.exit(main())
