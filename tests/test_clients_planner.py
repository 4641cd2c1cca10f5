"""The planners (pure numpy): curiosity, seeded tie-breaking, the Planner's own counts."""

from __future__ import annotations

from dataclasses import dataclass
from types import SimpleNamespace

import numpy as np
import pytest

from clients.planner import CuriousPlanner, Planner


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


# ------------------------------------------------------------------ Planner
def _pred(q):
    """A prediction without outcomes for N = len(q) actions (average and do-nothing 0)."""
    q = np.asarray([*q, 0.0, 0.0], dtype=np.float64)
    return SimpleNamespace(rewards=q, uncertainties=np.full(q.shape, 0.5), outcomes=None)


def test_planner_counts_are_the_eq12_variance_counts_of_its_own_choices():
    # Three features, two or three sensed at a time with graded values; the planner's
    # counts are checked against c_ij rebuilt here from the choices it made.
    rng = np.random.default_rng(5)
    planner = Planner(seed=1, patience=1e12)  # no idle discount to speak of
    c = np.zeros((3, 2))
    for _ in range(40):
        s = rng.random(3) * (rng.random(3) < 0.8)
        j = planner.choose_index(_pred(rng.random(2)), s)
        c[:, j] += s
    s = np.array([1.0, 0.5, 0.0])
    w = s[:2] / s[:2].sum()
    want = 1.0 / ((w[:, None] ** 2) / (1.0 + c[:2])).sum(axis=0) - 1.0 / (w**2).sum()
    assert np.allclose(planner.bonus_counts(s), np.maximum(want, 0.0), rtol=1e-9)
    # One feature: the count is c_ij itself; nothing sensed: 0.
    assert np.allclose(planner.bonus_counts([0.0, 0.0, 1.0]), c[2], rtol=1e-6, atol=1e-6)
    assert planner.bonus_counts([0.0, 0.0, 0.0]).tolist() == [0.0, 0.0]
    with pytest.raises(ValueError, match="expected 3 finite values"):
        planner.bonus_counts([1.0, 0.0])


def test_planner_tries_again_an_action_left_untried_for_about_patience_decisions():
    # One feature, action 1 predicted 0.5, action 0 predicted 0 (after one try each):
    # UCB alone would not try action 0 again within 1,000 decisions (its bonus
    # 0.15 sqrt(ln t) stays below 0.5 until ln t > 11); with patience 50 its count
    # halves after 50 decisions without it, so it is tried again (measured: at decisions
    # 95, 268, 510 and 817, ever less often as its count grows).
    def run(patience):
        planner = Planner(seed=0, patience=patience)
        return [planner.choose_index(_pred([0.0, 0.5]), [1.0]) for _ in range(1000)]

    slow, quick = run(1e12), run(50.0)
    assert slow[:2] == [1, 0] == quick[:2]  # both tried once first (never tried: huge bonus)
    assert 0 not in slow[2:]
    tries = [t for t, j in enumerate(quick) if j == 0 and t >= 2]
    assert len(tries) >= 3 and tries[0] >= 20, tries
    counts = Planner(seed=0, patience=50.0)
    for _ in range(2):
        counts.choose_index(_pred([0.0, 0.5]), [1.0])
    # One try each; action 1 was taken one decision before action 0: 1 * 50 / (50 + 1).
    assert np.allclose(counts.bonus_counts([1.0]), [1.0, 50 / 51])


def test_planner_refuses_sensors_it_cannot_use():
    planner = Planner(seed=0)
    with pytest.raises(ValueError, match="sensors must be finite"):
        planner.choose_index(_pred([0.0, 1.0]), [np.nan])
    with pytest.raises(ValueError, match="bonus_counts: no decision"):
        planner.bonus_counts([1.0])
    planner.choose_index(_pred([0.0, 1.0]), [1.0, 0.0])
    with pytest.raises(ValueError, match="sensors: expected 2 values, got 3"):
        planner.choose_index(_pred([0.0, 1.0]), [1.0, 0.0, 0.0])


def test_planner_counts_follow_the_action_taken_when_told():
    # An agent that overrides the planner (or a report replaying someone else's actions)
    # says which action was taken; the counts then count that one, or none.
    planner = Planner(seed=0, patience=1e12)
    chosen = [planner.choose_index(_pred([0.0, 0.0, 0.0]), [1.0]) for _ in range(3)]
    assert sorted(chosen) == [0, 1, 2]  # never-tried first: one each
    j = planner.choose_index(_pred([0.0, 0.0, 0.0]), [1.0])
    other = (j + 1) % 3
    planner.taken(other)
    want = np.ones(3)
    want[other] += 1
    assert np.allclose(planner.bonus_counts([1.0]), want)
    planner.taken(j)  # once per decision: a second call changes nothing
    assert np.allclose(planner.bonus_counts([1.0]), want)
    planner.choose_index(_pred([0.0, 0.0, 0.0]), [1.0])
    planner.taken(None)  # no action taken
    assert np.allclose(planner.bonus_counts([1.0]), want)
