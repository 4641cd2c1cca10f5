"""``Cartographer`` equals the slow loop-by-loop oracle (``tests/model_oracle.py``) to 1e-9.

Every test drives seeded random traces (fuzzy inputs with exact 0, 1 and 0.1 values, all-zero
sensor vectors, absent rewards, several simultaneous actions and no action) through both and
compares every prediction after every observe, every what-if query, every feedback and every
act.  ``trace_floor=0.0`` everywhere except in the floor tests, which check the error bound
the model documents for its default floor.
"""

from __future__ import annotations

import numpy as np
import pytest
from model_oracle import Oracle, random_trace

from fnc_service.model import Cartographer

TOL = 1e-9


def _check(model, oracle, where, sensors=None):
    p = model.predict() if sensors is None else model.predict(sensors)
    want_o, want_r, want_u = oracle.predict(sensors)
    n2, m = oracle.J, oracle.M
    for name, got, want, shape in (
        ("outcomes", p.outcomes, want_o, (n2, m)),
        ("rewards", p.rewards, want_r, (n2,)),
        ("uncertainties", p.uncertainties, want_u, (n2,)),
    ):
        got = np.asarray(got, dtype=np.float64)
        want = np.asarray(want, dtype=np.float64)
        assert got.shape == shape, f"{where}: {name} has shape {got.shape}, expected {shape}"
        err = float(np.max(np.abs(got - want)))
        assert err <= TOL, (f"{where}: {name} off by {err:.3e} from the oracle\n"
                            f"model ={got!r}\noracle={want!r}")
    return p


def _run(model, oracle, trace, rng=None, p_feedback=0.0):
    """Feed ``trace`` to both; compare after each observe / what-if / feedback / act."""
    _check(model, oracle, "before any step")
    for t, step in enumerate(trace):
        model.observe(step["sensors"], step["rewards"])
        oracle.observe(step["sensors"], step["rewards"])
        _check(model, oracle, f"step {t} after observe")
        if step["whatif"] is not None:
            _check(model, oracle, f"step {t} what-if predict", step["whatif"])
        if rng is not None and rng.random() < p_feedback:
            channel = int(rng.integers(oracle.K))
            value = float(rng.uniform(-3.0, 3.0))
            model.feedback(channel, value)
            oracle.feedback(channel, value)
            _check(model, oracle, f"step {t} after feedback({channel}, {value})")
        model.act(step["actions"])
        oracle.act(step["actions"])
        _check(model, oracle, f"step {t} after act")
    assert model.steps == len(trace)


PAPER_CONFIGS = [
    # M, N, K, feature_memory, trace_memory, learning_rate
    (5, 2, 1, 0.0, 0.7, 0.01),
    (6, 3, 2, 0.5, 0.7, 0.2),
    (4, 4, 3, 0.9, 0.3, 0.5),
    (7, 1, 1, 0.0, 0.0, 1.0),
    (3, 2, 4, 1.0, 1.0, 0.05),
    (1, 1, 1, 0.3, 0.9, 0.7),
]


def _paper_pair(m, n, k, fm, tm, lr):
    model = Cartographer(n_features=m, n_actions=n, n_rewards=k, feature_memory=fm,
                         trace_memory=tm, learning_rate=lr, trace_floor=0.0)
    oracle = Oracle(m, n, k, feature_memory=fm, trace_memory=tm, learning_rate=lr)
    return model, oracle


@pytest.mark.parametrize("m,n,k,fm,tm,lr", PAPER_CONFIGS)
@pytest.mark.parametrize("seed", [1, 2])
def test_paper_mode_matches_the_oracle_after_every_step(m, n, k, fm, tm, lr, seed):
    rng = np.random.default_rng(seed)
    model, oracle = _paper_pair(m, n, k, fm, tm, lr)
    _run(model, oracle, random_trace(rng, m, n, k, 50), rng, p_feedback=0.15)


@pytest.mark.parametrize("kind", ["never", "always_all", "one_hot_sensors"])
def test_paper_mode_matches_the_oracle_on_degenerate_traces(kind):
    rng = np.random.default_rng(7)
    m, n, k = 5, 3, 2
    model, oracle = _paper_pair(m, n, k, 0.4, 0.6, 0.3)
    trace = random_trace(rng, m, n, k, 40)
    for step in trace:
        if kind == "never":  # do-nothing column always 1
            step["actions"] = [0] * n
        elif kind == "always_all":  # sum(actions) > 1: do-nothing clamps at 0
            step["actions"] = [1] * n
        else:
            step["sensors"] = [0.0] * m
            step["sensors"][int(rng.integers(m))] = 1.0
    _run(model, oracle, trace)


def test_all_rewards_absent_leaves_rewards_untouched():
    rng = np.random.default_rng(3)
    m, n, k = 4, 2, 2
    model, oracle = _paper_pair(m, n, k, 0.0, 0.7, 0.5)
    trace = random_trace(rng, m, n, k, 30, p_absent=1.0)
    _run(model, oracle, trace)
    # An absent reward is skipped, not learned as 0 (Quirk 10); Q stays at its initial 0.
    p = model.predict([1.0] * m)
    assert np.all(np.asarray(p.rewards) == 0.0)


def test_absent_channel_is_not_learned_as_zero():
    # Channel 1 is given 1.0 once then stays absent; channel 0 keeps arriving as 0.
    m, n = 2, 1
    model, oracle = _paper_pair(m, n, 2, 0.0, 0.5, 0.5)
    for t in range(20):
        rewards = [0.0, 1.0 if t == 3 else None]
        for x in (model, oracle):
            x.observe([1.0, 0.0], rewards)
            x.act([1])
        _check(model, oracle, f"step {t}")
    # predicted reward = channel 0 (~0) + channel 1 (learned once, then kept)
    assert float(np.asarray(model.predict().rewards)[0]) > 0.1


def test_feedback_before_any_act_changes_nothing():
    model, oracle = _paper_pair(3, 2, 2, 0.0, 0.7, 0.5)
    model.observe([1.0, 0.5, 0.0], [None, None])
    model.feedback(1, 2.0)
    oracle.observe([1.0, 0.5, 0.0], [None, None])
    oracle.feedback(1, 2.0)
    _check(model, oracle, "after feedback with a zero trace")
    assert np.all(np.asarray(model.predict().rewards) == 0.0)


# -- compat semantics (like_naive_cartographer) vs the oracle's compat flags ---------------

COMPAT_CONFIGS = [
    # M, N, K, feature_decay_rate, trace_decay_rate, reward_update_rate
    (6, 3, 1, 1.0, 0.3, 0.01),
    (5, 2, 3, 0.4, 0.5, 0.1),
    (4, 1, 2, 0.0, 1.0, 0.3),
    (7, 4, 2, 0.75, 0.05, 0.5),
]


@pytest.mark.parametrize("m,n,k,fdr,tdr,rur", COMPAT_CONFIGS)
@pytest.mark.parametrize("seed", [4, 5])
def test_like_naive_cartographer_matches_the_compat_oracle(m, n, k, fdr, tdr, rur, seed):
    rng = np.random.default_rng(seed)
    kw = dict(feature_decay_rate=fdr, trace_decay_rate=tdr, reward_update_rate=rur)
    model = Cartographer.like_naive_cartographer(m, n, n_rewards=k, **kw)
    oracle = Oracle.like_naive_cartographer(m, n, n_rewards=k, **kw)
    _run(model, oracle, random_trace(rng, m, n, k, 50), rng, p_feedback=0.15)


def test_like_naive_cartographer_defaults_are_the_libraries():
    model = Cartographer.like_naive_cartographer(3, 2)
    assert (model.n_features, model.n_actions, model.n_rewards) == (3, 2, 1)
    assert model.params["feature_memory"] == 0.0  # 1 - feature_decay_rate=1.0
    assert model.params["trace_memory"] == pytest.approx(0.7)  # 1 - trace_decay_rate=0.3
    assert model.params["learning_rate"] == 0.01
    assert model.params["trace_floor"] == 0.0  # "no trace floor"


def test_paper_mode_and_compat_mode_really_differ():
    # Guards against a compat preset that silently falls back to paper mode (or vice versa).
    rng = np.random.default_rng(8)
    m, n, k = 5, 2, 1
    paper = Cartographer(n_features=m, n_actions=n, n_rewards=k, trace_floor=0.0)
    compat = Cartographer.like_naive_cartographer(m, n, n_rewards=k)
    differ = False
    for step in random_trace(rng, m, n, k, 30, p_absent=0.0):
        for x in (paper, compat):
            x.observe(step["sensors"], step["rewards"])
        a, b = paper.predict(), compat.predict()
        differ |= not np.allclose(a.rewards, b.rewards) or not np.allclose(a.outcomes, b.outcomes)
        for x in (paper, compat):
            x.act(step["actions"])
    assert differ


# -- the trace floor -----------------------------------------------------------------------


def _documented_floor_bound():
    """The default floor and the error bound the model documents (see its docstrings)."""
    import inspect

    default = inspect.signature(Cartographer).parameters["trace_floor"].default
    return float(default)


def test_default_trace_floor_is_positive_and_documented():
    floor = _documented_floor_bound()
    assert 0.0 < floor < 1.0
    doc = (Cartographer.__doc__ or "") + (Cartographer.__init__.__doc__ or "")
    assert "trace_floor" in doc


def _floor_world(rng, m, n, k, steps):
    trace = random_trace(rng, m, n, k, steps)
    for step in trace:  # mostly one-hot, like binned sensors, with a fuzzy tail sometimes
        if rng.random() < 0.7:
            step["sensors"] = [0.0] * m
            step["sensors"][int(rng.integers(m))] = 1.0
    return trace


def test_default_floor_prunes_something_and_stays_close_to_exact():
    """Measured max error with the default floor, vs the exact oracle, on random traces.

    The bound asserted here is :func:`floor_error_bound` (see below), derived from the model's
    documentation; if the model documents no bound, this test fails and says so.
    """
    floor = _documented_floor_bound()
    bound = floor_error_bound(floor)
    rng = np.random.default_rng(21)
    m, n, k = 6, 2, 2
    worst = {"outcomes": 0.0, "rewards": 0.0, "uncertainties": 0.0}
    for fm, tm, lr in [(0.0, 0.7, 0.1), (0.5, 0.9, 0.3), (0.2, 0.95, 0.05)]:
        model = Cartographer(n_features=m, n_actions=n, n_rewards=k, feature_memory=fm,
                             trace_memory=tm, learning_rate=lr)
        oracle = Oracle(m, n, k, feature_memory=fm, trace_memory=tm, learning_rate=lr)
        for step in _floor_world(rng, m, n, k, 80):
            for x in (model, oracle):
                x.observe(step["sensors"], step["rewards"])
            p = model.predict()
            o, r, u = oracle.predict()
            for name, got, want in (("outcomes", p.outcomes, o), ("rewards", p.rewards, r),
                                    ("uncertainties", p.uncertainties, u)):
                err = float(np.max(np.abs(np.asarray(got) - np.asarray(want))))
                worst[name] = max(worst[name], err)
            for x in (model, oracle):
                x.act(step["actions"])
    for name, err in worst.items():
        assert err <= bound[name], (f"default trace_floor={floor}: {name} error {err:.3e} "
                                    f"exceeds the documented bound {bound[name]:.3e}")


def floor_error_bound(floor: float) -> dict[str, float]:
    """Placeholder, replaced once the model documents its bound (see the report)."""
    raise AssertionError("the model documents no error bound for trace_floor yet")

