"""Agents that learn (issue 12) and the Gymnasium adapter (issue 11), on a real daemon.

The learning checks are small seeded runs of worlds from ``bench/bench_learning.py``
against a random agent on the same world; the margins were measured before they were
set (see each test). The encoders are checked value by value, edges included.
"""

from __future__ import annotations

import sys

import numpy as np
import pytest
from support.daemon import REPO_ROOT

from clients import AdminClient, AgentClient, CuriousPlanner, Planner
from clients.gym import (
    ActionError,
    ActionMap,
    BoxEncoder,
    GymAdapter,
    ObservationError,
    encoder_for,
    run,
)

gym = pytest.importorskip("gymnasium", reason="gymnasium is in the test extra")
spaces = gym.spaces

sys.path.insert(0, str(REPO_ROOT / "bench"))
import bench_learning as bl  # noqa: E402


# ------------------------------------------------------------------ encoders
def test_discrete_is_one_hot_from_its_start_and_refuses_values_outside():
    enc = encoder_for(spaces.Discrete(5, start=-2))
    assert enc.n_features == 5
    assert enc.encode(-2).tolist() == [1, 0, 0, 0, 0]
    assert enc.encode(np.int64(2)).tolist() == [0, 0, 0, 0, 1]
    for bad in (-3, 3):
        with pytest.raises(ObservationError, match=rf"{bad} is outside Discrete\(5, start=-2\)"):
            enc.encode(bad)
    with pytest.raises(ObservationError, match="expected an integer"):
        enc.encode(1.5)


def test_multidiscrete_is_one_block_per_entry():
    enc = encoder_for(spaces.MultiDiscrete([2, 3]))
    assert enc.n_features == 5
    assert enc.encode([0, 0]).tolist() == [1, 0, 1, 0, 0]
    assert enc.encode(np.array([1, 2])).tolist() == [0, 1, 0, 0, 1]
    with pytest.raises(ObservationError, match=r"observation\[1\]: 3 is outside \[0, 2\]"):
        enc.encode([0, 3])
    with pytest.raises(ObservationError, match="expected 2 integers"):
        enc.encode([0, 1, 1])


def test_box_bins_cover_the_range_edges_included():
    enc = encoder_for(
        spaces.Box(low=np.array([0.0, -1.0]), high=np.array([1.0, 1.0]), dtype=np.float64), bins=4
    )
    assert enc.n_features == 8
    assert enc.encode([0.0, -1.0]).tolist() == [1, 0, 0, 0, 1, 0, 0, 0]  # low: first bin
    assert enc.encode([1.0, 1.0]).tolist() == [0, 0, 0, 1, 0, 0, 0, 1]  # high: last bin
    assert enc.encode([0.25, 0.0]).tolist() == [0, 1, 0, 0, 0, 0, 1, 0]  # a bin's left edge
    assert enc.encode([np.nextafter(0.25, 0), 0.0])[:4].tolist() == [1, 0, 0, 0]
    with pytest.raises(ObservationError, match=r"observation\[0\]: 1.5 is outside \[0, 1\]"):
        enc.encode([1.5, 0.0])
    with pytest.raises(ObservationError, match="not finite"):
        enc.encode([np.nan, 0.0])
    with pytest.raises(ObservationError, match=r"expected shape \(2,\)"):
        enc.encode([0.5])
    clipped = encoder_for(spaces.Box(0.0, 1.0, shape=(1,), dtype=np.float64), bins=4, clip=True)
    assert clipped.encode([7.0]).tolist() == [0, 0, 0, 1]
    assert clipped.encode([-7.0]).tolist() == [1, 0, 0, 0]


def test_box_fuzzy_memberships_are_triangles_that_sum_to_one():
    enc = BoxEncoder(0.0, 1.0, shape=(1,), bins=3, mode="fuzzy")  # centres 0, 0.5, 1
    assert enc.encode([0.0]).tolist() == [1, 0, 0]
    assert enc.encode([0.5]).tolist() == [0, 1, 0]
    assert enc.encode([1.0]).tolist() == [0, 0, 1]
    assert np.allclose(enc.encode([0.25]), [0.5, 0.5, 0])
    assert np.allclose(enc.encode([0.9]), [0, 0.2, 0.8])
    rng = np.random.default_rng(0)
    for x in rng.random(50):
        f = enc.encode([x])
        assert f.min() >= 0 and f.max() <= 1 and f.sum() == pytest.approx(1.0)


def test_box_with_infinite_bounds_needs_a_range():
    space = spaces.Box(low=-np.inf, high=np.inf, shape=(2,))
    with pytest.raises(ValueError, match=r"observation\[0\].*not finite: give the range"):
        encoder_for(space)
    enc = encoder_for(space, low=-2.0, high=2.0, bins=2)
    assert enc.encode([-2.0, 2.0]).tolist() == [1, 0, 0, 1]


def test_tuple_and_dict_concatenate_their_parts():
    enc = encoder_for(spaces.Dict({"a": spaces.Discrete(2), "b": spaces.Discrete(3)}))
    assert enc.encode({"a": 1, "b": 0}).tolist() == [0, 1, 1, 0, 0]
    with pytest.raises(ObservationError, match=r"observation\['b'\]"):
        enc.encode({"a": 1, "b": 5})
    with pytest.raises(TypeError, match="no encoder for Text"):
        encoder_for(spaces.Text(5))


def test_action_maps_round_trip_and_refuse_what_the_env_cannot_take():
    am = ActionMap(spaces.Discrete(3, start=1))
    assert am.n_actions == 3
    assert am.to_env([0, 0, 1]) == 3 and am.to_binary(1).tolist() == [1, 0, 0]
    with pytest.raises(ActionError, match="all zero"):
        am.to_env([0, 0, 0])
    with pytest.raises(ActionError, match="2 actions set"):
        am.to_env([1, 1, 0])
    assert ActionMap(spaces.Discrete(3), noop=1).to_env([0, 0, 0]) == 1
    md = ActionMap(spaces.MultiDiscrete([2, 3]))
    assert md.n_actions == 6
    for j in range(6):
        a = md.to_env(np.eye(6, dtype=int)[j])
        assert md.to_binary(a).tolist() == np.eye(6, dtype=int)[j].tolist()
    assert md.to_env([0, 0, 0, 0, 0, 1]).tolist() == [1, 2]
    with pytest.raises(ActionError, match="not in the action space"):
        md.to_binary([2, 0])
    with pytest.raises(TypeError, match="Box spaces cannot be mapped"):
        ActionMap(spaces.Box(0, 1, shape=(1,)))


def test_planner_settings_are_checked():
    for bad in (
        {"gamma": 1.0},
        {"bonus": -1},
        {"step": 2.0},
        {"sample": float("nan")},
        {"patience": 0},
        {"patience": float("inf")},
    ):
        with pytest.raises(ValueError):
            Planner(seed=0, **bad)


# ------------------------------------------------------------------ against the daemon
class Recorder(gym.Wrapper):
    """Records the env's own rewards per episode, to check what run() returns."""

    def __init__(self, env):
        super().__init__(env)
        self.episodes: list[list[float]] = []
        self.current: list[float] = []

    def step(self, action):
        obs, r, term, trunc, info = self.env.step(action)
        self.current.append(float(r))
        if term or trunc:
            self.episodes.append(self.current)
            self.current = []
        return obs, r, term, trunc, info


def _instance(daemon, name, adapter):
    with AdminClient(connect=daemon.endpoint) as admin:
        admin.create(name, **adapter.dimensions())


def test_run_returns_the_returns_the_env_gave(daemon):
    env = Recorder(gym.make("CliffWalking-v1", max_episode_steps=40))
    adapter = GymAdapter(env)
    _instance(daemon, "cliff", adapter)
    with AgentClient("cliff", connect=daemon.endpoint) as agent:
        returns = run(env, agent, Planner(seed=0), 300, adapter=adapter, seed=0, progress=False)
        info = agent.flush()  # every step applied (the last ones may still be in flight)
    assert len(returns) == len(env.episodes) >= 5
    assert returns == [sum(e) for e in env.episodes]
    assert returns.lengths == [len(e) for e in env.episodes]
    assert returns.partial == sum(env.current)
    assert returns.steps == 300 == sum(returns.lengths) + len(env.current)
    # One observation per decision, one per episode end, one for the last reward.
    assert info["counters"]["steps"] == 300 + len(returns) + (1 if env.current else 0)


def test_run_refuses_an_instance_of_other_dimensions(daemon):
    env = gym.make("FrozenLake-v1")
    with AdminClient(connect=daemon.endpoint) as admin:
        admin.create("other", n_features=5, n_actions=4)
    with (
        AgentClient("other", connect=daemon.endpoint) as agent,
        pytest.raises(ValueError, match=r"\(5, 4, 1\), but this env needs \(16, 4, 1\)"),
    ):
        run(env, agent, Planner(seed=0), 10, progress=False)


def test_planner_beats_random_on_the_shuffled_contextual_bandit(daemon):
    # 1,500 decisions, seed 3: last-half mean reward measured 0.898-0.900 (optimum 0.9)
    # in process over seeds 0-4 against 0.47-0.52 for random; the test asks for random +
    # 0.25.
    steps = 1500
    world = bl.Shuffled(3)
    with AdminClient(connect=daemon.endpoint) as admin:
        admin.create("ctx", n_features=world.M, n_actions=world.N, n_rewards=world.K)
    with AgentClient("ctx", connect=daemon.endpoint) as agent:
        got = bl.run_bandit(world, agent, Planner(seed=3), steps)
    rand = bl.random_bandit(bl.Shuffled(3), steps, 3)
    assert got[steps // 2 :].mean() >= rand[steps // 2 :].mean() + 0.25


def test_planner_learns_the_non_stationary_bandit_again_after_the_switch(daemon):
    # 2,000 decisions; at 1,000 the arms' means are reversed (the best becomes the worst).
    # In process on seeds 0-9 the Planner's second-half mean closed 53-97% of the
    # distance from random to the second half's best arm (seed 2: 92%, 0.325 above
    # random); the test (seed 2) asks for 70% and a margin of 0.2 over random.
    steps, seed = 2000, 2
    world = bl.NonStationary(seed, steps)
    with AdminClient(connect=daemon.endpoint) as admin:
        admin.create("switch", n_features=world.M, n_actions=world.N, n_rewards=world.K)
    with AgentClient("switch", connect=daemon.endpoint) as agent:
        got = bl.run_bandit(world, agent, Planner(seed=seed), steps)
    rand = bl.random_bandit(bl.NonStationary(seed, steps), steps, seed)
    half = steps // 2
    mine, chance, best = got[half:].mean(), rand[half:].mean(), world.p2.max()
    assert mine >= chance + 0.2, (mine, chance)
    assert mine - chance >= 0.7 * (best - chance), (mine, chance, best)


def test_planner_beats_random_and_the_one_step_planner_on_slippery_frozenlake(daemon):
    # 3,000 steps: success rate of the last half of the episodes measured in process
    # 0.16-0.28 over seeds 0-4 (0.28 for seed 3; random about 0.015; the one-step
    # CuriousPlanner on the same instance defaults 0.005-0.031); the test (seed 3) asks
    # for 0.2 and for beating CuriousPlanner. The run is deterministic (seeded env,
    # planner and model).
    steps = 3000
    results = {}
    for name, planner in (
        ("lake-p", Planner(seed=3)),
        ("lake-c", CuriousPlanner(seed=3, allow_nothing=False)),
    ):
        env = gym.make("FrozenLake-v1", is_slippery=True)
        adapter = GymAdapter(env)
        _instance(daemon, name, adapter)
        returns = run(
            env,
            name,
            planner,
            steps,
            adapter=adapter,
            seed=3,
            progress=False,
            connect=daemon.endpoint,
        )
        late = returns[len(returns) // 2 :]
        results[name] = sum(late) / len(late)
    rand, ends = bl.random_gym(
        gym.make("FrozenLake-v1", is_slippery=True), GymAdapter(env), steps, 3
    )
    random_rate = sum(rand) / len(rand)
    assert results["lake-p"] >= max(0.2, random_rate + 0.1), (results, random_rate)
    assert results["lake-p"] > results["lake-c"], results
