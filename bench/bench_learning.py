"""How well agents built on the service learn (issue 12): a suite of worlds, one table.

Each world runs for ``--steps`` decisions over ``--seeds`` seeds, through a real daemon
started by this script (a subprocess on a free 127.0.0.1 port, data in a temporary
directory), with instances created with **default params**. In the same run, on the
same seeds: a uniformly random agent, a tuned tabular baseline of a few lines (UCB1 for
the bandits, Q-learning for the episodic worlds; "tuned": the best of a small grid of its
settings on separate tuning seeds, ``TUNING_SEEDS``) and the optimum where it is known.

Columns: mean reward per step over the last half of the steps (bandits: the expected
reward of the arm pulled, i.e. pseudo-reward, so luck does not blur the comparison) and
cumulative pseudo-regret over all steps; for the episodic worlds the mean return of the
episodes that ended in the last half (FrozenLake: the success rate; CartPole: steps
balanced).

Worlds:

``bandit``         8 Bernoulli arms (means drawn per seed), one constant feature.
``contextual``     4 arms whose positions are shuffled every step; the sensors say which
                   arm is where (4 slots x 4 one-hot = 16 features); one arm pays 0.9, the
                   others 0.05-0.6.
``channels``       5 arms, 3 reward channels present on 100%, 10% and 5% of steps; the
                   value of an arm is the sum of its channels' means, and the arm best on
                   channel 0 alone is not the best overall.
``nonstationary``  6 Bernoulli arms; at half time the means are permuted (the best arm
                   becomes the worst). Regret against the optimum of each half.
``human``          8 one-hot contexts x 4 arms, no reward in the steps: a simulated person
                   rates 30% of the pulls (+1 / -1, drawn from the arm's mean) through a
                   FeedbackClient with ``at_seq``, 0-5 steps late.
``frozenlake``     FrozenLake-v1 4x4, slippery (Gymnasium, through ``clients.gym``).
``cliffwalking``   CliffWalking-v1, episodes cut at 200 steps.
``taxi``           Taxi-v4 (500 states, 6 actions).
``cartpole``       CartPole-v1 with Sutton & Barto's reward (0 per step, -1 when the pole
                   falls; the model's reward estimates are averages, so a constant +1 per
                   step carries nothing), 4 entries (velocities clipped) as 6 fuzzy
                   memberships each (``GymAdapter(mode="fuzzy")``); the tabular baseline
                   gets 6 crisp bins per entry on the same ranges (its table needs
                   discrete keys).

In every world the reward of a decision reaches the model with the next observation
(the protocol's place for it, one step after the action).

::

    .venv/bin/python bench/bench_learning.py                    # 10,000 steps x 3 seeds
    .venv/bin/python bench/bench_learning.py --quick            # 2,000 steps x 2 seeds
    .venv/bin/python bench/bench_learning.py --worlds bandit,frozenlake --steps 5000 --seeds 5
    .venv/bin/python bench/bench_learning.py --backend model    # in process, no daemon
                                                               # (a fast check; not the figures)
    .venv/bin/python bench/bench_learning.py --params '{"trace_memory": 0.5}'   # other params
    .venv/bin/python bench/bench_learning.py --speed            # lock-step decisions/s only

The planners compared are ``Planner`` (the recommended one, ``clients.Planner(seed=)``)
and ``Curious`` (``CuriousPlanner(seed=, allow_nothing=False)`` with its defaults), both on
default params unless ``--params``. The script prints the table and PASS/MISS against
issue 12's targets; it never fails a build.
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import shutil
import signal
import sys
import tempfile
import threading
import time
import warnings
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
sys.path.insert(0, str(ROOT))

from clients import CuriousPlanner, Planner  # noqa: E402
from clients.gym import _choose  # noqa: E402
from protocol.replies import Prediction  # noqa: E402

__all__ = ["WORLDS", "LocalAgent", "run_bandit", "main"]


# ============================================================== bandit worlds
class BanditWorld:
    """A bandit: ``sense()`` the features, ``pull(arm)`` -> model rewards (K, None =
    absent); ``means()`` the expected value of every arm now."""

    M = N = K = 1
    rated = False  # rewards come from a person (FeedbackClient), not in the steps

    def __init__(self, seed: int) -> None:
        self.rng = np.random.default_rng([seed, 7])
        self.t = 0

    def sense(self) -> np.ndarray:
        return np.ones(self.M)

    def key(self) -> Any:
        """What a tabular learner uses as the state: the sensed vector."""
        return 0

    def means(self) -> np.ndarray:
        raise NotImplementedError

    def pull(self, arm: int) -> list[float | None]:
        raise NotImplementedError

    def advance(self) -> None:
        self.t += 1


class Bernoulli(BanditWorld):
    M, N, K = 1, 8, 1

    def __init__(self, seed: int) -> None:
        super().__init__(seed)
        self.p = self.rng.uniform(0.1, 0.9, self.N)

    def means(self) -> np.ndarray:
        return self.p

    def pull(self, arm: int) -> list[float | None]:
        return [float(self.rng.random() < self.means()[arm])]


class NonStationary(Bernoulli):
    N = 6

    def __init__(self, seed: int, steps: int) -> None:
        super().__init__(seed)
        self.half = steps // 2
        # At half time the ranks are reversed: the best arm becomes the worst.
        order = np.argsort(self.p)
        self.p2 = np.empty_like(self.p)
        self.p2[order] = self.p[order[::-1]]

    def means(self) -> np.ndarray:
        return self.p if self.t < self.half else self.p2


class Shuffled(BanditWorld):
    """4 arm identities in 4 slots, permuted every step, sensed one-hot per slot."""

    SLOTS = 4
    M, N, K = SLOTS * SLOTS, SLOTS, 1

    def __init__(self, seed: int) -> None:
        super().__init__(seed)
        self.p = np.append(0.9, self.rng.uniform(0.05, 0.6, self.SLOTS - 1))
        self.perm = self.rng.permutation(self.SLOTS)

    def sense(self) -> np.ndarray:
        s = np.zeros(self.M)
        s[np.arange(self.SLOTS) * self.SLOTS + self.perm] = 1.0
        return s

    def key(self) -> Any:
        return tuple(self.perm)

    def means(self) -> np.ndarray:
        return self.p[self.perm]

    def pull(self, arm: int) -> list[float | None]:
        return [float(self.rng.random() < self.p[self.perm[arm]])]

    def advance(self) -> None:
        super().advance()
        self.perm = self.rng.permutation(self.SLOTS)


class Channels(BanditWorld):
    """Channel 0 every step (Bernoulli), channels 1 and 2 rarely (+1/-1 values)."""

    M, N, K = 1, 5, 3
    PRESENT = (1.0, 0.1, 0.05)

    def __init__(self, seed: int) -> None:
        super().__init__(seed)
        while True:
            p0 = self.rng.uniform(0.2, 0.8, self.N)
            m1 = self.rng.uniform(-0.5, 0.5, self.N)  # mean of a +1/-1 value
            m2 = self.rng.uniform(-0.5, 0.5, self.N)
            total = p0 + m1 + m2
            if np.argmax(p0) != np.argmax(total):
                break
        self.p0, self.m1, self.m2, self.total = p0, m1, m2, total

    def means(self) -> np.ndarray:
        return self.total

    def pull(self, arm: int) -> list[float | None]:
        r0 = float(self.rng.random() < self.p0[arm])
        out: list[float | None] = [r0, None, None]
        for k, m in ((1, self.m1[arm]), (2, self.m2[arm])):
            if self.rng.random() < self.PRESENT[k]:
                out[k] = 1.0 if self.rng.random() < (1 + m) / 2 else -1.0
        return out


class Human(BanditWorld):
    """8 one-hot contexts x 4 arms; a person rates 30% of pulls, late, with +1/-1."""

    CONTEXTS = 8
    M, N, K = CONTEXTS, 4, 1
    rated = True
    RATE, MAX_DELAY = 0.3, 5

    def __init__(self, seed: int) -> None:
        super().__init__(seed)
        self.p = self.rng.uniform(0.1, 0.5, (self.CONTEXTS, self.N))
        self.p[np.arange(self.CONTEXTS), self.rng.integers(self.N, size=self.CONTEXTS)] = 0.85
        self.c = int(self.rng.integers(self.CONTEXTS))
        self.person = np.random.default_rng([seed, 8])

    def sense(self) -> np.ndarray:
        s = np.zeros(self.M)
        s[self.c] = 1.0
        return s

    def key(self) -> Any:
        return self.c

    def means(self) -> np.ndarray:
        # The expected rating of each arm (+1 with probability p, else -1).
        return 2 * self.p[self.c] - 1

    def pull(self, arm: int) -> list[float | None]:
        return [None]

    def rating(self, arm: int) -> tuple[float, int] | None:
        """The person's rating of this pull and how many steps late it comes, or None."""
        if self.person.random() >= self.RATE:
            return None
        value = 1.0 if self.person.random() < self.p[self.c, arm] else -1.0
        return value, int(self.person.integers(self.MAX_DELAY + 1))

    def advance(self) -> None:
        super().advance()
        self.c = int(self.rng.integers(self.CONTEXTS))


BANDITS = {
    "bandit": lambda seed, steps: Bernoulli(seed),
    "contextual": lambda seed, steps: Shuffled(seed),
    "channels": lambda seed, steps: Channels(seed),
    "nonstationary": lambda seed, steps: NonStationary(seed, steps),
    "human": lambda seed, steps: Human(seed),
}


# ============================================================== gym worlds
def _gym():
    import gymnasium as gym

    warnings.filterwarnings("ignore", module="gymnasium")
    return gym


def make_env(world: str) -> Any:
    gym = _gym()
    if world == "frozenlake":
        return gym.make("FrozenLake-v1", is_slippery=True)
    if world == "frozenlake-still":
        return gym.make("FrozenLake-v1", is_slippery=False)
    if world == "cliffwalking":
        return gym.make("CliffWalking-v1", max_episode_steps=200)
    if world == "taxi":
        return gym.make("Taxi-v4")
    if world == "cartpole":
        return gym.make("CartPole-v1", sutton_barto_reward=True)
    raise KeyError(world)


def make_adapter(world: str, env: Any, *, tabular: bool = False) -> Any:
    """The observation encoding of ``world``: CartPole's 4 entries as 6 fuzzy (triangular)
    memberships each for the service's agents, 6 crisp bins each for the tabular
    baseline (``tabular=True``: its table needs discrete keys; the same ranges)."""
    from clients.gym import GymAdapter

    if world == "cartpole":
        return GymAdapter(
            env,
            bins=6,
            mode="bins" if tabular else "fuzzy",
            low=[-2.4, -3.0, -0.21, -3.5],
            high=[2.4, 3.0, 0.21, 3.5],
            clip=True,
        )
    return GymAdapter(env)


GYMS = ("frozenlake", "cliffwalking", "taxi", "cartpole")
WORLDS = tuple(BANDITS) + GYMS


def gym_optimum(env: Any) -> float | None:
    """Expected return of the optimal policy from the initial state distribution, by
    finite-horizon dynamic programming on the env's own table (toy-text envs only)."""
    u = env.unwrapped
    if not hasattr(u, "P"):
        return None
    horizon = env.spec.max_episode_steps or 200
    ns, na = u.observation_space.n, u.action_space.n
    v = np.zeros(ns)
    for _ in range(horizon):
        q = np.zeros((ns, na))
        for s in range(ns):
            for a in range(na):
                q[s, a] = sum(p * (r + (0.0 if done else v[s2])) for p, s2, r, done in u.P[s][a])
        v = q.max(axis=1)
    return float(u.initial_state_distrib @ v)


# ============================================================== the model in process
class LocalAgent:
    """The ``AgentClient`` calls the suite makes, on an in-process model (``--backend
    model``): for fast checks while tuning. Ratings with ``at_seq`` use the trace kept
    after that step, as the service does."""

    def __init__(self, m: int, n: int, k: int, params: dict) -> None:
        from fnc_service.model import Cartographer

        self.model = Cartographer(m, n, k, **params)
        self.dims = (m, n, k)
        self.seq = -1
        self.pending = False
        self.traces: dict[int, tuple[np.ndarray, np.ndarray]] = {}

    def observe(self, sensors: Any, rewards: Any = None, *, end: bool = False) -> int:
        if self.pending:
            self.act(np.zeros(self.dims[1]))
        self.seq += 1
        self.model.observe(sensors, rewards)
        self.pending = not end
        if end:
            self.model.end_episode()
        return self.seq

    def act(self, actions: Any) -> int:
        self.model.act(actions)
        self.pending = False
        self.traces[self.seq] = self.model.trace()
        self.traces.pop(self.seq - 64, None)
        return self.seq

    def predict(
        self,
        sensors: Any = None,
        *,
        min_seq: int | None = None,
        outcomes: bool = True,
        timeout: float | None = None,
    ) -> Prediction:
        p = self.model.predict(sensors)
        return Prediction(
            outcomes=p.outcomes if outcomes else None,
            rewards=p.rewards,
            uncertainties=p.uncertainties,
            seq=self.seq,
        )

    def rate(self, value: float, at_seq: int) -> None:
        rows, values = self.traces[at_seq]
        self.model.feedback_trace(0, value, rows, values)


# ============================================================== runs
def run_bandit(
    world: BanditWorld, agent: Any, planner: Any, steps: int, feedback: Any = None
) -> np.ndarray:
    """Expected reward of each pull (pseudo-reward) of ``planner`` on ``world``.

    The reward of a pull goes out with the next observation; a rated world's ratings go
    out through ``feedback`` (a FeedbackClient, or ``agent.rate`` in process) with
    ``at_seq``, as many steps late as the world says.
    """
    got = np.zeros(steps)
    rewards: list[float | None] | None = None
    due: dict[int, list[tuple[float, int]]] = defaultdict(list)
    for t in range(steps):
        sensors = world.sense()
        seq = agent.observe(sensors, rewards)
        wants = getattr(planner, "wants_outcomes", False)
        p = agent.predict(min_seq=seq, outcomes=wants)
        arm = int(np.flatnonzero(_choose(planner, p, sensors))[0])
        agent.act(_one_hot(world.N, arm))
        got[t] = world.means()[arm]
        rewards = world.pull(arm)
        if world.rated:
            r = world.rating(arm)
            if r is not None:
                due[t + r[1]].append((r[0], seq))
            for value, at in due.pop(t, ()):
                if feedback is None:
                    agent.rate(value, at)
                else:
                    feedback.send(value, channel=0, at_seq=at)
        world.advance()
    agent.observe(world.sense(), rewards)
    return got


def _one_hot(n: int, j: int) -> np.ndarray:
    a = np.zeros(n, dtype=np.int64)
    a[j] = 1
    return a


def random_bandit(world: BanditWorld, steps: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng([seed, 9])
    got = np.zeros(steps)
    for t in range(steps):
        arm = int(rng.integers(world.N))
        got[t] = world.means()[arm]
        world.pull(arm)
        if world.rated:
            world.rating(arm)
        world.advance()
    return got


def optimum_bandit(world: BanditWorld, steps: int) -> np.ndarray:
    got = np.zeros(steps)
    for t in range(steps):
        m = world.means()
        got[t] = m.max()
        world.pull(int(m.argmax()))
        if world.rated:
            world.rating(int(m.argmax()))
        world.advance()
    return got


def ucb_bandit(world: BanditWorld, steps: int, c: float, gamma: float, seed: int) -> np.ndarray:
    """Tabular UCB1 per sensed state, per channel means summed; ``gamma < 1``:
    discounted UCB (counts and sums decay by gamma each pull of that state) for worlds
    that change. Rated worlds: each rating is applied to its cell when it arrives."""
    rng = np.random.default_rng([seed, 10])
    k = world.K
    cnt: dict[Any, np.ndarray] = defaultdict(lambda: np.zeros((k, world.N)))
    tot: dict[Any, np.ndarray] = defaultdict(lambda: np.zeros((k, world.N)))
    pulls: dict[Any, np.ndarray] = defaultdict(lambda: np.zeros(world.N))
    due: dict[int, list[tuple[float, Any, int]]] = defaultdict(list)
    got = np.zeros(steps)
    for t in range(steps):
        key = world.key()
        n, s, pl = cnt[key], tot[key], pulls[key]
        if (pl == 0).any():
            arm = int(rng.choice(np.flatnonzero(pl == 0)))
        else:
            mean = np.where(n > 0, s / np.maximum(n, 1e-12), 0.0).sum(axis=0)
            score = mean + c * np.sqrt(np.log(pl.sum()) / pl)
            arm = int(rng.choice(np.flatnonzero(score >= score.max() - 1e-12)))
        got[t] = world.means()[arm]
        rewards = world.pull(arm)
        if gamma < 1:
            n *= gamma
            s *= gamma
            pl *= gamma
        pl[arm] += 1
        for ch, r in enumerate(rewards):
            if r is not None:
                n[ch, arm] += 1
                s[ch, arm] += r
        if world.rated:
            r = world.rating(arm)
            if r is not None:
                due[t + r[1]].append((r[0], key, arm))
            for value, kk, a in due.pop(t, ()):
                cnt[kk][0, a] += 1
                tot[kk][0, a] += value
        world.advance()
    return got


#: Seeds the baselines' settings are chosen on (the grid point doing best there); the
#: seeds reported are 0, 1, ... so the choice is not fitted to them.
TUNING_SEEDS = (100, 101)
UCB_GRID = [(c, g) for c in (0.1, 0.3, 1.0, 2.0) for g in (1.0, 0.99, 0.95)]


def q_learning(
    env: Any, adapter: Any, steps: int, seed: int, alpha: float, gamma: float, eps: float
) -> tuple[list[float], list[int]]:
    """Tabular Q-learning (epsilon-greedy, Q = 0 initially) on the encoded observation;
    returns each finished episode's return and the step it ended at."""
    rng = np.random.default_rng([seed, 11])
    q: dict[bytes, np.ndarray] = defaultdict(lambda: np.zeros(adapter.n_actions))
    obs, _ = env.reset(seed=seed)
    s = adapter.encoder.encode(obs).tobytes()
    returns, ends, total = [], [], 0.0
    for t in range(steps):
        qs = q[s]
        if rng.random() < eps:
            a = int(rng.integers(adapter.n_actions))
        else:
            a = int(rng.choice(np.flatnonzero(qs >= qs.max() - 1e-12)))
        obs, r, term, trunc, _ = env.step(adapter.actions.to_env(_one_hot(adapter.n_actions, a)))
        total += float(r)
        s2 = adapter.encoder.encode(obs).tobytes()
        target = r + (0.0 if term else gamma * q[s2].max())
        qs[a] += alpha * (target - qs[a])
        s = s2
        if term or trunc:
            returns.append(total)
            ends.append(t)
            total = 0.0
            obs, _ = env.reset()
            s = adapter.encoder.encode(obs).tobytes()
    return returns, ends


Q_GRID = [(a, g, e) for a in (0.1, 0.5) for g in (0.95, 0.99) for e in (0.05, 0.1)]


def random_gym(env: Any, adapter: Any, steps: int, seed: int) -> tuple[list[float], list[int]]:
    rng = np.random.default_rng([seed, 12])
    env.reset(seed=seed)
    returns, ends, total = [], [], 0.0
    for t in range(steps):
        a = int(rng.integers(adapter.n_actions))
        _, r, term, trunc, _ = env.step(adapter.actions.to_env(_one_hot(adapter.n_actions, a)))
        total += float(r)
        if term or trunc:
            returns.append(total)
            ends.append(t)
            total = 0.0
            env.reset()
    return returns, ends


def late_mean(returns: list[float], ends: list[int], steps: int) -> float:
    """Mean return of the episodes that ended in the last half of the steps."""
    late = [r for r, e in zip(returns, ends, strict=True) if e >= steps // 2]
    return float(np.mean(late)) if late else float("nan")


def cartpole_lengths(returns: Any) -> list[float]:
    return [float(n) for n in returns.lengths]


# ============================================================== backends
class Daemon:
    """The real daemon in a subprocess, and instances on it."""

    def __init__(self) -> None:
        from support.daemon import start_daemon

        self.tmp = Path(tempfile.mkdtemp(prefix="fnc-bench-learning-"))
        self.d = start_daemon(self.tmp / "data", service_id="learn", ready_timeout=60)
        self.opts = {"connect": [self.d.endpoint]}
        from clients import AdminClient

        self.admin = AdminClient(**self.opts)
        self.count = 0

    def instance(self, m: int, n: int, k: int, params: dict) -> str:
        self.count += 1
        name = f"w{self.count}"
        self.admin.create(name, n_features=m, n_actions=n, n_rewards=k, params=params)
        return name

    def delete(self, name: str) -> None:
        self.admin.delete(name)

    def close(self) -> None:
        try:
            self.admin.close()
        finally:
            self.d.stop()
            shutil.rmtree(self.tmp, ignore_errors=True)


class FnCRunner:
    """Runs a planner on a world through the daemon or in process."""

    def __init__(self, backend: str, params: dict) -> None:
        self.backend, self.params = backend, params
        self.daemon = Daemon() if backend == "daemon" else None

    def close(self) -> None:
        if self.daemon is not None:
            self.daemon.close()

    def _agent(self, m: int, n: int, k: int):
        """A context manager yielding (agent, feedback) for a fresh instance."""
        runner = self

        class _Ctx:
            def __enter__(self_inner):
                if runner.daemon is None:
                    self_inner.agent = LocalAgent(m, n, k, runner.params)
                    return self_inner.agent, None
                from clients import AgentClient, FeedbackClient

                self_inner.name = runner.daemon.instance(m, n, k, runner.params)
                self_inner.agent = AgentClient(self_inner.name, **runner.daemon.opts)
                self_inner.fb = FeedbackClient(self_inner.name, **runner.daemon.opts)
                return self_inner.agent, self_inner.fb

            def __exit__(self_inner, *exc):
                if runner.daemon is not None:
                    try:
                        self_inner.fb.close()
                        self_inner.agent.close()
                    finally:
                        runner.daemon.delete(self_inner.name)
                return False

        return _Ctx()

    def bandit(self, world: BanditWorld, planner: Any, steps: int) -> np.ndarray:
        with self._agent(world.M, world.N, world.K) as (agent, fb):
            return run_bandit(world, agent, planner, steps, feedback=fb)

    def gym(self, world: str, planner: Any, steps: int, seed: int) -> Any:
        from clients.gym import run

        env = make_env(world)
        adapter = make_adapter(world, env)
        with self._agent(adapter.n_features, adapter.n_actions, 1) as (agent, _):
            return run(env, agent, planner, steps, adapter=adapter, seed=seed, progress=False)


# ============================================================== the suite
PLANNERS = {
    "Planner": lambda seed: Planner(seed=seed),
    "Curious": lambda seed: CuriousPlanner(seed=seed, allow_nothing=False),
}


def evaluate_world(
    world: str, runner: FnCRunner, planners: list[str], steps: int, seeds: list[int], log: Any
) -> dict:
    """Every agent on ``world`` for every seed: {agent: {"score": [..], "regret": [..]}}."""
    res: dict[str, dict[str, list[float]]] = defaultdict(lambda: defaultdict(list))
    half = steps // 2
    if world in BANDITS:
        make = BANDITS[world]
        for seed in seeds:
            opt = optimum_bandit(make(seed, steps), steps)

            def add(name: str, got: np.ndarray, opt: np.ndarray = opt) -> None:
                res[name]["score"].append(float(got[half:].mean()))
                res[name]["regret"].append(float((opt - got).sum()))

            add("optimum", opt)
            add("random", random_bandit(make(seed, steps), steps, seed))
            for p in planners:
                t0 = time.monotonic()
                got = runner.bandit(make(seed, steps), PLANNERS[p](seed), steps)
                add(p, got)
                log(
                    f"  {world} seed {seed} {p}: {got[half:].mean():.3f} "
                    f"({steps / (time.monotonic() - t0):.0f} decisions/s)"
                )

        # The tuned baseline: the grid point with the least mean regret on the tuning
        # seeds (not the seeds reported), then run on the seeds reported.
        def regret(g: tuple, s: int) -> float:
            return float(
                (
                    optimum_bandit(make(s, steps), steps)
                    - ucb_bandit(make(s, steps), steps, g[0], g[1], s)
                ).sum()
            )

        best = min(UCB_GRID, key=lambda g: np.mean([regret(g, s) for s in TUNING_SEEDS]))
        for s in seeds:
            o = optimum_bandit(make(s, steps), steps)
            r = ucb_bandit(make(s, steps), steps, best[0], best[1], s)
            res["baseline"]["score"].append(float(r[half:].mean()))
            res["baseline"]["regret"].append(float((o - r).sum()))
        res["baseline"]["setting"] = [
            f"UCB c={best[0]:g}" + (f" discount {best[1]:g}" if best[1] < 1 else "")
        ]  # type: ignore[list-item]
        return res
    env = make_env(world)
    adapter = make_adapter(world, env, tabular=True)  # the baseline's (and random's)
    measure = cartpole_lengths if world == "cartpole" else list
    opt = gym_optimum(env)
    if world == "cartpole":
        opt = float(env.spec.max_episode_steps)

    def q_score(g: tuple, s: int) -> float:
        r, e = q_learning(make_env(world), adapter, steps, s, *g)
        return late_mean(_lengths(world, r, e), e, steps)

    best = max(Q_GRID, key=lambda g: np.nanmean([q_score(g, s) for s in TUNING_SEEDS]))
    res["baseline"]["setting"] = [f"Q a={best[0]:g} g={best[1]:g} e={best[2]:g}"]  # type: ignore
    for seed in seeds:
        if opt is not None:
            res["optimum"]["score"].append(opt)
        r, e = random_gym(make_env(world), adapter, steps, seed)
        res["random"]["score"].append(late_mean(_lengths(world, r, e), e, steps))
        res["baseline"]["score"].append(q_score(best, seed))
        for p in planners:
            t0 = time.monotonic()
            rets = runner.gym(world, PLANNERS[p](seed), steps, seed)
            ends = list(itertools.accumulate(rets.lengths))
            ends = [x - 1 for x in ends]
            score = late_mean(measure(rets), ends, steps)
            res[p]["score"].append(score)
            log(
                f"  {world} seed {seed} {p}: {score:.3f} ({len(rets)} episodes, "
                f"{steps / (time.monotonic() - t0):.0f} decisions/s)"
            )
    return res


def _lengths(world: str, returns: list[float], ends: list[int]) -> list[float]:
    if world != "cartpole":
        return returns
    starts = [-1, *ends[:-1]]
    return [float(e - s) for s, e in zip(starts, ends, strict=True)]


METRIC = {
    "bandit": "reward/step",
    "contextual": "reward/step",
    "channels": "value/step",
    "nonstationary": "reward/step",
    "human": "rating/step",
    "frozenlake": "success rate",
    "frozenlake-still": "success rate",
    "cliffwalking": "return/episode",
    "taxi": "return/episode",
    "cartpole": "steps balanced",
}


def fmt(values: list[float] | None) -> str:
    if not values:
        return "-"
    v = [x for x in values if not math.isnan(x)]
    if not v:
        return "n/a"
    return f"{np.mean(v):.3f}" if abs(np.mean(v)) < 100 else f"{np.mean(v):.0f}"


def print_table(results: dict, planners: list[str], steps: int, seeds: list[int]) -> None:
    cols = ["random", "baseline", *planners, "optimum"]
    print(
        f"\n{steps:,} steps x {len(seeds)} seeds {seeds}; mean over seeds of the last-half "
        "mean (bandits: also cumulative pseudo-regret over all steps)\n"
    )
    head = f"| world | metric | {' | '.join(cols)} | baseline setting |"
    print(head)
    print("|" + "---|" * (len(cols) + 3))
    for world, res in results.items():
        cells = [fmt(res.get(c, {}).get("score")) for c in cols]
        print(
            f"| {world} | {METRIC[world]} | {' | '.join(cells)} | {res['baseline']['setting'][0]} |"
        )
        if world in BANDITS:
            cells = [fmt(res.get(c, {}).get("regret")) for c in cols]
            print(f"| {world} | regret | {' | '.join(cells)} | |")


def check_targets(results: dict) -> None:
    print("\nTargets (issue 12), recommended Planner on default params:")

    def line(ok: bool, text: str) -> None:
        print(f"  {'PASS' if ok else 'MISS'}  {text}")

    for world, res in results.items():
        if "Planner" not in res:
            continue
        p = np.mean(res["Planner"]["score"])
        if world == "contextual":
            o = np.mean(res["optimum"]["score"])
            line(p >= 0.9 * o, f"contextual: {p:.3f} >= 90% of optimum {o:.3f} ({p / o:.1%})")
        if world in BANDITS:
            pr, br = np.mean(res["Planner"]["regret"]), np.mean(res["baseline"]["regret"])
            line(pr <= br, f"{world}: regret {pr:.0f} <= tuned baseline's {br:.0f}")
        if world == "frozenlake":
            r, b = np.mean(res["random"]["score"]), np.mean(res["baseline"]["score"])
            line(
                p >= b and p > 3 * r + 0.05,
                f"frozenlake: success {p:.3f} >= tabular {b:.3f}, well above random {r:.3f}",
            )
        if world == "cartpole":
            r = np.mean(res["random"]["score"])
            line(p > 1.5 * r, f"cartpole: {p:.1f} steps balanced, random {r:.1f}")


# ============================================================== speed
def speed(runner: FnCRunner, steps: int) -> None:
    """Lock-step decisions/s (observe, predict, choose, act) of each planner."""
    print(
        f"\nLock-step decisions/s over loopback ({runner.backend}), contextual world, "
        f"{steps:,} decisions:"
    )

    class Fixed:
        """No planning at all (always action 0, no outcomes): the loop's own cost."""

        def choose(self, prediction: Any) -> np.ndarray:
            return _one_hot(prediction.rewards.shape[0] - 2, 0)

    for p, make in [("no planner (baseline)", lambda seed: Fixed()), *PLANNERS.items()]:
        world = Shuffled(0)
        t0 = time.monotonic()
        runner.bandit(world, make(0), steps)
        rate = steps / (time.monotonic() - t0)
        print(f"  {p}: {rate:,.0f} decisions/s ({'PASS' if rate >= 1000 else 'MISS'} >= 1,000)")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, default=10_000)
    ap.add_argument("--seeds", type=int, default=3, help="number of seeds (0, 1, ...)")
    ap.add_argument("--worlds", default=",".join(WORLDS), help=f"comma list of {WORLDS}")
    ap.add_argument("--planners", default=",".join(PLANNERS))
    ap.add_argument("--backend", choices=("daemon", "model"), default="daemon")
    ap.add_argument("--params", default="{}", help="instance params (JSON); default: none")
    ap.add_argument(
        "--planner-args",
        default="{}",
        help="keyword arguments of Planner (JSON), to measure other settings",
    )
    ap.add_argument("--quick", action="store_true", help="2,000 steps x 2 seeds")
    ap.add_argument("--speed", action="store_true", help="only the decisions/s figures")
    ap.add_argument("--json", help="also write the results to this file")
    args = ap.parse_args(argv)
    if args.quick:
        args.steps, args.seeds = 2000, 2
    worlds = [w for w in args.worlds.split(",") if w]
    planners = [p for p in args.planners.split(",") if p]
    for w in worlds:
        if w not in WORLDS:
            ap.error(f"unknown world {w!r}; known: {', '.join(WORLDS)}")
    for p in planners:
        if p not in PLANNERS:
            ap.error(f"unknown planner {p!r}; known: {', '.join(PLANNERS)}")
    # A SIGTERM stops the run like Ctrl-C does: the daemon started here is stopped too.
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    params = json.loads(args.params)
    extra = json.loads(args.planner_args)
    if extra:
        PLANNERS["Planner"] = lambda seed: Planner(seed=seed, **extra)
    seeds = list(range(args.seeds))
    runner = FnCRunner(args.backend, params)
    lock = threading.Lock()

    def log(msg: str) -> None:
        with lock:
            print(msg, file=sys.stderr, flush=True)

    try:
        if args.speed:
            speed(runner, args.steps)
            return 0
        results = {}
        t0 = time.monotonic()
        for w in worlds:
            results[w] = evaluate_world(w, runner, planners, args.steps, seeds, log)
        print_table(results, planners, args.steps, seeds)
        print(
            f"\nbackend {args.backend}, params {params or 'default'}; {time.monotonic() - t0:.0f} s"
        )
        check_targets(results)
        if args.json:
            Path(args.json).write_text(json.dumps(results, indent=1, default=str))
    finally:
        runner.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
