"""The reference planner (pure numpy): lookahead + curiosity, seeded, tie-breaking."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

from clients.planner import CuriousPlanner


@dataclass
class P:  # anything with rewards / uncertainties of N+2 entries will do
    rewards: np.ndarray
    uncertainties: np.ndarray


def pred(rewards, uncertainties):
    return P(np.asarray(rewards, float), np.asarray(uncertainties, float))


def test_the_best_predicted_reward_is_chosen_as_a_one_hot_vector():
    planner = CuriousPlanner(curiosity=0.0, seed=0)
    actions = planner.choose(pred([0.1, 0.7, 0.3, 0.0, 0.2], [0, 0, 0, 0, 0]))
    assert actions.tolist() == [0, 1, 0]
    assert actions.dtype.kind == "i"


def test_curiosity_prefers_an_uncertain_action_over_a_slightly_better_known_one():
    p = pred([0.5, 0.45, 0.0, 0.0, 0.3], [0.05, 0.5, 0.05, 0.05, 0.05])
    assert CuriousPlanner(curiosity=0.0, seed=0).choose(p).tolist() == [1, 0, 0]
    assert CuriousPlanner(curiosity=0.5, seed=0).choose(p).tolist() == [0, 1, 0]


def test_no_action_is_chosen_when_doing_nothing_scores_best():
    p = pred([0.1, 0.2, 0.9, 0.5], [0, 0, 0, 0])  # N=2: column 2 is do-nothing
    planner = CuriousPlanner(curiosity=0.0, seed=0)
    assert planner.choose(p).tolist() == [0, 0]
    assert planner.last_choice == 2
    assert CuriousPlanner(curiosity=0.0, allow_nothing=False, seed=0).choose(p).tolist() == [0, 1]


def test_the_average_column_is_never_a_candidate():
    p = pred([0.1, 0.2, 0.0, 5.0], [0, 0, 0, 9.0])
    assert CuriousPlanner(curiosity=1.0, seed=0).choose(p).tolist() == [0, 1]


def test_ties_are_broken_at_random_over_all_tied_actions():
    p = pred([0, 0, 0, 0, 0, 0], [1, 1, 1, 1, 1, 1])  # untrained: everything ties
    planner = CuriousPlanner(seed=3)
    picks = {planner.choose_index(p) for _ in range(200)}
    assert picks == {0, 1, 2, 3, 4}


def test_the_same_seed_gives_the_same_choices():
    rng = np.random.default_rng(7)
    preds = [pred(rng.random(6).round(1), rng.random(6).round(1)) for _ in range(100)]
    planner_a = CuriousPlanner(epsilon=0.3, seed=11)
    planner_b = CuriousPlanner(epsilon=0.3, seed=11)
    a = [planner_a.choose_index(p) for p in preds]
    assert a == [planner_b.choose_index(p) for p in preds]
    assert a != [CuriousPlanner(epsilon=0.3, seed=12).choose_index(p) for p in preds]


def test_epsilon_one_explores_uniformly_even_with_a_clear_winner():
    p = pred([1.0, 0, 0, 0, 0, 0], [0, 0, 0, 0, 0, 0])
    planner = CuriousPlanner(epsilon=1.0, seed=5)
    counts = np.bincount([planner.choose_index(p) for _ in range(2000)], minlength=5)
    assert counts.min() > 300  # 5 candidates, ~400 each


def test_choosing_does_not_mutate_the_prediction():
    p = pred([0.3, 0.1, 0.2, 0.0], [0.5, 0.5, 0.1, 0.1])
    before = (p.rewards.copy(), p.uncertainties.copy())
    CuriousPlanner(seed=0).choose(p)
    assert np.array_equal(p.rewards, before[0]) and np.array_equal(p.uncertainties, before[1])


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"curiosity": -1}, "curiosity"),
        ({"curiosity": float("nan")}, "curiosity"),
        ({"epsilon": 1.5}, "epsilon"),
        ({"tie_tolerance": -1}, "tie_tolerance"),
    ],
)
def test_bad_options_are_rejected_naming_them(kwargs, match):
    with pytest.raises(ValueError, match=match):
        CuriousPlanner(**kwargs)


def test_a_prediction_of_the_wrong_shape_is_rejected():
    planner = CuriousPlanner(seed=0)
    with pytest.raises(ValueError, match="N\\+2"):
        planner.choose(pred([0.1, 0.2, 0.3], [0.1, 0.2]))
    with pytest.raises(ValueError, match="finite"):
        planner.choose(pred([0.1, np.nan, 0.3], [0.1, 0.2, 0.3]))
