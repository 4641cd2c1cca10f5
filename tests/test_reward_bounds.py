"""Rewards are bounded (SPEC 1: |r| <= 1e100) so that no valid input can make the model
non-finite: two rewards near the float64 limit of opposite sign overflowed Q to inf, the
next to NaN, and a snapshot of it was then refused at restore (found by an outside
attack)."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from fnc_service.model import Cartographer
from protocol import messages, validate
from protocol.errors import ValueRangeError


@pytest.mark.parametrize("value", [1.7e308, -1.7e308, 1e101, -(10**200), 2**1100])
def test_rewards_beyond_the_bound_are_refused_everywhere_and_change_nothing(value):
    model = Cartographer(n_features=3, n_actions=2, n_rewards=1)
    model.observe([1.0, 0.5, 0.0], [1.0])
    model.act([1, 0])
    before = model.to_bytes()
    with pytest.raises(ValueRangeError, match="rewards\\[0\\]"):
        model.observe([1.0, 0.5, 0.0], [value])
    with pytest.raises(ValueRangeError, match="value"):
        model.feedback(0, value)
    with pytest.raises(ValueRangeError, match="value"):
        messages.parse_reward({"channel": 0, "value": value})
    step = messages.Step(1, [1.0, 0.5, 0.0], [value], None)
    with pytest.raises(ValueRangeError, match="rewards\\[0\\]"):
        messages.check_step(step, 3, 2, 1)
    assert model.to_bytes() == before


@pytest.mark.parametrize("boost", [True, False])
def test_the_largest_rewards_of_both_signs_keep_every_estimate_finite(boost):
    big = validate.REWARD_MAX
    model = Cartographer(
        n_features=3, n_actions=2, n_rewards=2, learning_rate=1.0, reward_boost=boost
    )
    signs = itertools.cycle([1.0, -1.0, -1.0, 1.0, 1.0])
    for t in range(200):
        s = [1.0, (t % 3) / 2, 1.0 if t % 2 else 0.0]
        model.observe(s, [next(signs) * big, -next(signs) * big])
        model.act([t % 2, 1 - t % 2])
        model.feedback(1, next(signs) * big)
        p = model.predict()
        for field in (p.rewards, p.uncertainties, p.outcomes):
            assert np.all(np.isfinite(field)), t
    assert Cartographer.from_bytes(model.to_bytes()).to_bytes() == model.to_bytes()
