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
from model_oracle import Oracle, irregular_calls, random_trace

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
        assert err <= TOL, (
            f"{where}: {name} off by {err:.3e} from the oracle\nmodel ={got!r}\noracle={want!r}"
        )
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
        _check_one_hot(model, oracle, f"step {t} after act")
    assert model.steps == len(trace)


def _check_one_hot(model, oracle, where):
    # predict() weighs each feature by its activity, so a wrong sum behind a weak feature
    # can hide behind the max; one-hot what-ifs expose every feature's sums on its own.
    for i in range(oracle.M):
        e = [0.0] * oracle.M
        e[i] = 1.0
        _check(model, oracle, f"{where}, one-hot what-if e_{i}", e)


PAPER_CONFIGS = [
    # M, N, K, feature_memory, trace_memory, learning_rate
    (5, 2, 1, 0.0, 0.7, 0.01),
    (6, 3, 2, 0.5, 0.7, 0.2),
    (4, 4, 3, 0.9, 0.3, 0.5),
    (7, 1, 1, 0.0, 0.0, 1.0),
    (3, 2, 4, 1.0, 1.0, 0.05),
    (1, 1, 1, 0.3, 0.9, 0.7),
]


# The model keeps transition sums dense for small models and sparse for big ones
# ("storage" option); both layouts must give the oracle's numbers.
STORAGES = ["dense", "sparse"]


def _paper_pair(m, n, k, fm, tm, lr, storage="auto"):
    model = Cartographer(
        n_features=m,
        n_actions=n,
        n_rewards=k,
        feature_memory=fm,
        trace_memory=tm,
        learning_rate=lr,
        trace_floor=0.0,
        storage=storage,
    )
    oracle = Oracle(m, n, k, feature_memory=fm, trace_memory=tm, learning_rate=lr)
    return model, oracle


@pytest.mark.parametrize("storage", STORAGES)
@pytest.mark.parametrize("m,n,k,fm,tm,lr", PAPER_CONFIGS)
@pytest.mark.parametrize("seed", [1, 2])
def test_paper_mode_matches_the_oracle_after_every_step(m, n, k, fm, tm, lr, seed, storage):
    rng = np.random.default_rng(seed)
    model, oracle = _paper_pair(m, n, k, fm, tm, lr, storage)
    _run(model, oracle, random_trace(rng, m, n, k, 50), rng, p_feedback=0.15)


@pytest.mark.parametrize("storage", STORAGES)
@pytest.mark.parametrize("kind", ["never", "always_all", "one_hot_sensors"])
def test_paper_mode_matches_the_oracle_on_degenerate_traces(kind, storage):
    rng = np.random.default_rng(7)
    m, n, k = 5, 3, 2
    model, oracle = _paper_pair(m, n, k, 0.4, 0.6, 0.3, storage)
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


@pytest.mark.parametrize("storage", STORAGES)
@pytest.mark.parametrize("preset", ["paper", "naive"])
def test_irregular_call_order_still_follows_the_equations(preset, storage):
    # Two observes in a row, acts without an observe, an act before the first observe.
    rng = np.random.default_rng(61)
    m, n, k = 5, 2, 2
    if preset == "paper":
        model, oracle = _paper_pair(m, n, k, 0.5, 0.8, 0.3, storage)
    else:
        model = _with_storage(
            Cartographer.like_naive_cartographer(m, n, n_rewards=k, feature_decay_rate=0.5), storage
        )
        oracle = Oracle.like_naive_cartographer(m, n, n_rewards=k, feature_decay_rate=0.5)
    for c, call in enumerate(irregular_calls(rng, random_trace(rng, m, n, k, 60))):
        for x in (model, oracle):
            getattr(x, call[0])(*call[1:])
        _check(model, oracle, f"call {c} ({call[0]})")
        _check_one_hot(model, oracle, f"call {c}")


@pytest.mark.parametrize("m,n,k", [(4, 0, 1), (4, 2, 0), (1, 0, 0), (3, 5, 1)])
def test_edge_dimensions_match_the_oracle(m, n, k):
    # N = 0 leaves only do-nothing and average; K = 0 predicts zero reward.
    rng = np.random.default_rng(71)
    model, oracle = _paper_pair(m, n, k, 0.3, 0.7, 0.2)
    _run(model, oracle, random_trace(rng, m, n, k, 30), rng, p_feedback=0.0)
    if k == 0:
        assert np.all(np.asarray(model.predict().rewards) == 0.0)


def test_any_numeric_sequence_type_is_accepted_alike():
    rng = np.random.default_rng(81)
    m, n, k = 4, 3, 2
    ref, _ = _paper_pair(m, n, k, 0.2, 0.7, 0.3)
    alt, oracle = _paper_pair(m, n, k, 0.2, 0.7, 0.3)
    for step in random_trace(rng, m, n, k, 25):
        s32 = np.asarray(step["sensors"], dtype=np.float32)
        sensors = [float(v) for v in s32]  # what float32 inputs mean exactly
        ref.observe(sensors, step["rewards"])
        alt.observe(s32, tuple(step["rewards"]))
        oracle.observe(sensors, step["rewards"])
        _check(alt, oracle, "float32 / tuple inputs")
        ref.act(step["actions"])
        alt.act(np.asarray(step["actions"], dtype=np.int8))
        oracle.act(step["actions"])
    assert alt.to_bytes() == ref.to_bytes()


# -- compat semantics (like_naive_cartographer) vs the oracle's compat flags ---------------

COMPAT_CONFIGS = [
    # M, N, K, feature_decay_rate, trace_decay_rate, reward_update_rate
    (6, 3, 1, 1.0, 0.3, 0.01),
    (5, 2, 3, 0.4, 0.5, 0.1),
    (4, 1, 2, 0.0, 1.0, 0.3),
    (7, 4, 2, 0.75, 0.05, 0.5),
]


def _with_storage(model, storage):
    """The same configuration with another transition layout (``storage`` option)."""
    params = {**model.params, "storage": storage}
    return Cartographer(model.n_features, model.n_actions, model.n_rewards, **params)


@pytest.mark.parametrize("storage", STORAGES)
@pytest.mark.parametrize("m,n,k,fdr,tdr,rur", COMPAT_CONFIGS)
@pytest.mark.parametrize("seed", [4, 5])
def test_like_naive_cartographer_matches_the_compat_oracle(m, n, k, fdr, tdr, rur, seed, storage):
    rng = np.random.default_rng(seed)
    kw = dict(feature_decay_rate=fdr, trace_decay_rate=tdr, reward_update_rate=rur)
    model = _with_storage(Cartographer.like_naive_cartographer(m, n, n_rewards=k, **kw), storage)
    oracle = Oracle.like_naive_cartographer(m, n, n_rewards=k, **kw)
    _run(model, oracle, random_trace(rng, m, n, k, 50), rng, p_feedback=0.15)


# Each compat difference is its own named option of Cartographer (issue 2); the oracle has
# a flag for each.  One at a time, on top of paper mode:
SINGLE_OPTIONS = {
    "reward_boost": ({"reward_boost": True}, {"reward_boost": True}),
    "transition_threshold": ({"transition_threshold": 0.1}, {"transition_threshold": 0.1}),
    "outcome_threshold": ({"outcome_threshold": 0.1}, {"outcome_threshold": 0.1}),
    "reward_aggregation": ({"reward_aggregation": "max"}, {"reward_aggregation": "max"}),
    "uncertainty_before_first_act": (
        {"uncertainty_before_first_act": "zero"},
        {"uncertainty_zero_before_act": True},
    ),
}


@pytest.mark.parametrize("storage", STORAGES)
@pytest.mark.parametrize("option", list(SINGLE_OPTIONS))
def test_each_compat_option_alone_matches_the_oracle(option, storage):
    ours, theirs = SINGLE_OPTIONS[option]
    rng = np.random.default_rng(91)
    m, n, k = 5, 2, 2
    kw = dict(feature_memory=0.3, trace_memory=0.6, learning_rate=0.2)
    model = Cartographer(m, n, k, **kw, trace_floor=0.0, storage=storage, **ours)
    oracle = Oracle(m, n, k, **kw, **theirs)
    _run(model, oracle, random_trace(rng, m, n, k, 40), rng, p_feedback=0.2)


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
#
# The model documents (module docstring, "Trace floor (sparsity)"): a trace value that comes
# from decay and falls below ``trace_floor`` is dropped, fresh inputs never are; each drop
# loses less than ``trace_floor / (1 - gamma)`` of that trace's all-time sum, i.e. for an
# activation at strength 1 at most a fraction ``trace_floor`` of its mass ``1 / (1 - gamma)``;
# transition sums lose no more than the occurrences do.  The tests below check exactly those
# statements against the exact oracle, reading the model's occurrence and transition sums
# back through one-hot what-if queries (uncertainty = 1 / (occ + 1) and
# outcome = trans / (occ + 1) when s = e_i), and check the prediction errors that follow
# from them.


def _default_floor():
    import inspect

    return float(inspect.signature(Cartographer).parameters["trace_floor"].default)


def test_default_trace_floor_is_positive_and_its_bound_is_documented():
    import fnc_service.model.cartographer as model_module

    floor = _default_floor()
    assert 0.0 < floor < 1.0
    doc = " ".join(filter(None, (model_module.__doc__, Cartographer.__doc__)))
    assert "trace_floor" in doc and "bound" in doc.lower(), "the floor's bound is undocumented"


def _read_back_sums(model, m, n2):
    """(occ[i][j], trans[i][j][k]) of ``model`` via one-hot what-if predictions."""
    occ = np.zeros((m, n2))
    trans = np.zeros((m, n2, m))
    for i in range(m):
        e = [0.0] * m
        e[i] = 1.0
        p = model.predict(e)
        occ[i] = 1.0 / np.asarray(p.uncertainties) - 1.0
        trans[i] = np.asarray(p.outcomes) * (occ[i][:, None] + 1.0)
    return occ, trans


def _floor_run(trace, m, n, k, fm, tm, lr, storage="auto"):
    model = Cartographer(
        n_features=m,
        n_actions=n,
        n_rewards=k,
        feature_memory=fm,
        trace_memory=tm,
        learning_rate=lr,
        storage=storage,
    )  # default floor
    oracle = Oracle(m, n, k, feature_memory=fm, trace_memory=tm, learning_rate=lr)
    activations = np.zeros((m, n + 2))  # acts with a fresh f_i * A_j > 0, per pair
    errs = {"outcomes": 0.0, "rewards": 0.0, "uncertainties": 0.0}
    for step in trace:
        for x in (model, oracle):
            x.observe(step["sensors"], step["rewards"])
        p = model.predict()
        for name, got, want in zip(
            ("outcomes", "rewards", "uncertainties"),
            (p.outcomes, p.rewards, p.uncertainties),
            oracle.predict(),
            strict=True,
        ):
            errs[name] = max(errs[name], float(np.max(np.abs(np.asarray(got) - np.asarray(want)))))
        a = list(step["actions"]) + [max(1 - sum(step["actions"]), 0), 1]
        activations += (np.asarray(oracle.f)[:, None] * np.asarray(a)[None, :]) > 0
        for x in (model, oracle):
            x.act(step["actions"])
    return model, oracle, activations, errs


def _binary_trace(rng, m, n, k, steps, phase=60):
    """One- or two-hot sensors (every activation at strength 1), like binned sensors.

    The active features come from one half of the features for ``phase`` steps, then from
    the other half, so traces of the quiet half decay through the floor and get dropped.
    """
    trace = random_trace(rng, m, n, k, steps, p_whatif=0.0)
    half = m // 2
    for t, step in enumerate(trace):
        base = 0 if (t // phase) % 2 == 0 else half
        step["sensors"] = [0.0] * m
        for i in rng.choice(half, size=int(rng.integers(1, 3)), replace=False):
            step["sensors"][base + int(i)] = 1.0
    return trace


@pytest.mark.parametrize("storage", STORAGES)
@pytest.mark.parametrize("tm", [0.7, 0.9, 0.97])
def test_default_floor_on_binary_features_loses_at_most_the_documented_fraction(tm, storage):
    floor = _default_floor()
    rng = np.random.default_rng(int(tm * 100))
    m, n, k, lr = 6, 2, 2, 0.2
    # Quiet phases long enough for gamma^t to fall through the floor (t > log(floor)/log(tm)).
    phase = int(np.log(floor) / np.log(tm)) + 20
    model, oracle, _, errs = _floor_run(
        _binary_trace(rng, m, n, k, 3 * phase, phase), m, n, k, 0.0, tm, lr, storage
    )
    occ_f, trans_f = _read_back_sums(model, m, n + 2)
    occ_e, trans_e = np.asarray(oracle.occ), np.asarray(oracle.trans)
    lost = occ_e - occ_f
    slack = 1e-9 * (1.0 + occ_e)
    assert np.all(lost >= -slack), "the floor must only ever remove trace mass"
    assert np.all(lost <= floor * occ_e + slack), (
        f"occurrences lost {np.max(lost / np.maximum(occ_e, 1e-300)):.4f} of their mass, "
        f"more than the documented fraction trace_floor={floor}"
    )
    tlost = trans_e - trans_f
    assert np.all(tlost >= -1e-9 * (1.0 + trans_e))
    assert np.all(tlost <= lost[:, :, None] + slack[:, :, None]), (
        "transition sums lost more than the occurrences did"
    )
    # What those sums imply for predictions (see the derivation in the report):
    # |d outcome| and |d uncertainty| <= floor / (1 - floor).
    pred_bound = floor / (1.0 - floor)
    assert errs["outcomes"] <= pred_bound + 1e-9, errs
    assert errs["uncertainties"] <= pred_bound + 1e-9, errs
    # Rewards: each eq-11 weight alpha * X shrinks by alpha * (X_exact - X_floored), so a
    # Q moves by at most alpha * |r - Q| * (occ lost) in all (rewards and Q stay in
    # [-1, 2], so |r - Q| <= 3), and eq (12) sums K channel means of such Qs.
    assert errs["rewards"] <= k * lr * 3.0 * float(np.max(lost)) + 1e-9, errs
    assert np.max(lost) > 1e-6, "the default floor dropped nothing: is it applied?"


@pytest.mark.parametrize("storage", STORAGES)
def test_a_decayed_value_exactly_at_the_floor_is_kept_and_below_it_dropped(storage):
    # "falls below trace_floor" is strict: 0.02 * 0.5 == 0.01 exactly in binary floating
    # point, so with trace_floor=0.01 that value stays and the next one (0.005) goes.
    m, n, k = 2, 1, 1
    model = Cartographer(
        m,
        n,
        k,
        feature_memory=0.5,
        trace_memory=0.5,
        learning_rate=0.5,
        trace_floor=0.01,
        storage=storage,
    )
    oracle = Oracle(m, n, k, feature_memory=0.5, trace_memory=0.5, learning_rate=0.5)
    assert 0.02 * 0.5 == 0.01
    steps = [([0.02, 1.0], [1.0], [1]), ([0.0, 1.0], [1.0], [0]), ([0.0, 1.0], [1.0], [0])]
    for t, (s, r, a) in enumerate(steps):
        for x in (model, oracle):
            x.observe(s, r)
        if t == 1:  # f_0 = 0.01 (kept), X_0j = 0.01 (kept): still the exact numbers
            _check(model, oracle, "one decay, landing exactly on the floor")
            assert model.feature_trace[0] == 0.01
        for x in (model, oracle):
            x.act(a)
        if t == 1:
            _check(model, oracle, "after the act that decays X to 0.01")
            # predict() weighs feature 0 by 0.01 only; read the sums back one-hot instead.
            occ_f, trans_f = _read_back_sums(model, m, n + 2)
            assert np.max(np.abs(occ_f - np.asarray(oracle.occ))) <= 1e-12
            assert np.max(np.abs(trans_f - np.asarray(oracle.trans))) <= 1e-12
    assert model.feature_trace[0] == 0.0  # 0.005 < floor: dropped
    occ_f, _ = _read_back_sums(model, m, n + 2)
    assert occ_f[0, 0] < oracle.occ[0][0]  # the 0.005 of X_00 was dropped too


@pytest.mark.parametrize("storage", STORAGES)
def test_fresh_values_below_the_floor_are_never_dropped(storage):
    # A steady activity of 0.004 < floor: each act sets X = 0.004 afresh (the decayed
    # gamma * 0.004 is smaller), so nothing decays through the floor and the floored model
    # must keep the exact sums.
    floor = _default_floor()
    tiny = floor * 0.4
    m, n, k = 2, 1, 1
    model = Cartographer(m, n, k, trace_memory=0.7, learning_rate=0.3, storage=storage)
    oracle = Oracle(m, n, k, trace_memory=0.7, learning_rate=0.3)
    for t in range(20):
        for x in (model, oracle):
            x.observe([tiny, 1.0], [float(t % 3)])
            x.act([1])
    occ_f, trans_f = _read_back_sums(model, m, n + 2)
    assert np.max(np.abs(occ_f - np.asarray(oracle.occ))) <= 1e-12
    assert np.max(np.abs(trans_f - np.asarray(oracle.trans))) <= 1e-12
    _check_one_hot(model, oracle, "steady sub-floor activity")


@pytest.mark.parametrize("storage", STORAGES)
@pytest.mark.parametrize("tm", [0.5, 0.9])
def test_default_floor_on_fuzzy_features_loses_less_than_documented_per_drop(tm, storage):
    floor = _default_floor()
    rng = np.random.default_rng(31)
    m, n, k = 5, 3, 1
    trace = random_trace(rng, m, n, k, 100, p_whatif=0.0)
    model, oracle, activations, _ = _floor_run(trace, m, n, k, 0.0, tm, 0.1, storage)
    occ_f, _ = _read_back_sums(model, m, n + 2)
    lost = np.asarray(oracle.occ) - occ_f
    # At most one drop per activation, each losing less than floor / (1 - gamma_r).
    assert np.all(lost >= -1e-9)
    assert np.all(lost <= activations * floor / (1.0 - tm) + 1e-9)


def test_default_floor_on_the_feature_trace_drops_only_values_below_it():
    floor = _default_floor()
    rng = np.random.default_rng(41)
    m, n, k = 6, 2, 1
    model = Cartographer(n_features=m, n_actions=n, n_rewards=k, feature_memory=0.8)
    oracle = Oracle(m, n, k, feature_memory=0.8)
    for step in random_trace(rng, m, n, k, 80):
        for x in (model, oracle):
            x.observe(step["sensors"], step["rewards"])
        f_model = np.asarray(model.feature_trace)
        f_exact = np.asarray(oracle.f)
        assert np.all(f_model <= f_exact + 1e-12)
        assert np.all((f_exact - f_model <= 1e-12) | (f_exact < floor)), (
            "a feature-trace value at or above the floor was dropped"
        )
        for x in (model, oracle):
            x.act(step["actions"])


# -- sparse storage at scale ------------------------------------------------------------------
#
# The oracle is too slow for M in the hundreds, where the sparse store grows, merges its
# delta and rehashes; there the dense layout (itself checked against the oracle above)
# is the reference.


def sparse_matches_dense(m=300, n=4, k=2, steps=90, seed=51, floor=None, preset="paper"):
    """Drive one trace through storage="sparse" and storage="dense"; compare every step.

    Every 30 steps the sparse model is replaced by its own restored snapshot, so restoring
    in the middle of growth is covered too.
    """
    rng = np.random.default_rng(seed)
    if preset == "paper":
        kw = dict(feature_memory=0.6, trace_memory=0.9, learning_rate=0.2)
        if floor is not None:
            kw["trace_floor"] = floor
    else:
        kw = Cartographer.like_naive_cartographer(m, n, n_rewards=k, feature_decay_rate=0.4).params
    kw.pop("storage", None)
    sparse = Cartographer(m, n, k, **kw, storage="sparse")
    dense = Cartographer(m, n, k, **kw, storage="dense")
    for t in range(steps):
        s = np.zeros(m)
        hot = rng.choice(m, size=m // 10, replace=False)
        s[hot] = rng.choice([1.0, 0.1, 0.05, 0.5, 0.9], size=hot.size)
        rewards = [None if rng.random() < 0.3 else float(rng.uniform(-1, 1)) for _ in range(k)]
        actions = [int(v) for v in rng.random(n) < 0.3]
        whatif = np.where(rng.random(m) < 0.05, rng.random(m), 0.0)
        for x in (sparse, dense):
            x.observe(s, rewards)
        for query in (None, whatif):
            a, b = sparse.predict(query), dense.predict(query)
            for name in ("outcomes", "rewards", "uncertainties"):
                err = float(
                    np.max(np.abs(np.asarray(getattr(a, name)) - np.asarray(getattr(b, name))))
                )
                assert err <= TOL, f"step {t}: sparse {name} off dense by {err:.3e}"
        if t % 7 == 3:
            for x in (sparse, dense):
                x.feedback(t % k, 0.5)
        for x in (sparse, dense):
            x.act(actions)
        if t % 30 == 29:  # restore in the middle of growth, then carry on with the copy
            blob = sparse.to_bytes()
            sparse = Cartographer.from_bytes(blob)
            assert sparse.to_bytes() == blob
    assert sparse.n_transitions == dense.n_transitions
    return sparse.n_transitions


@pytest.mark.parametrize(
    "preset,floor",
    [("paper", 0.0), ("paper", None), ("naive", None)],
    ids=["exact", "default_floor", "naive"],
)
def test_sparse_storage_matches_dense_at_scale(preset, floor):
    n_entries = sparse_matches_dense(floor=floor, preset=preset)
    assert n_entries > (1 << 16 if preset == "paper" else 1 << 12)  # enough to force merges


def test_sparse_storage_matches_dense_without_numba():
    # FNC_NO_NUMBA=1 selects the pure-numpy path (read at import, hence a fresh process).
    import os
    import subprocess
    import sys
    from pathlib import Path

    here = Path(__file__).resolve().parent
    code = (
        f"import sys; sys.path.insert(0, {str(here)!r}); import test_model_oracle as t; "
        "import fnc_service.model.kernels as k; assert not k.HAVE_NUMBA; "
        "print(t.sparse_matches_dense(steps=60))"
    )
    res = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        env={**os.environ, "FNC_NO_NUMBA": "1"},
        timeout=300,
    )
    assert res.returncode == 0, res.stderr[-3000:]


# -- the same comparison, driven by hypothesis ----------------------------------------------

from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

_unit = st.one_of(st.sampled_from([0.0, 0.1, 1.0, 0.5]), st.floats(0.0, 1.0))


@st.composite
def _worlds(draw):
    m, n, k = draw(st.integers(1, 4)), draw(st.integers(0, 3)), draw(st.integers(0, 2))
    rates = st.one_of(st.sampled_from([0.0, 1.0]), st.floats(0.0, 1.0))
    a, b, c = draw(rates), draw(rates), draw(rates)
    storage = draw(st.sampled_from(STORAGES))
    if draw(st.booleans()):
        model = _with_storage(
            Cartographer.like_naive_cartographer(
                m, n, n_rewards=k, feature_decay_rate=a, trace_decay_rate=b, reward_update_rate=c
            ),
            storage,
        )
        oracle = Oracle.like_naive_cartographer(
            m, n, n_rewards=k, feature_decay_rate=a, trace_decay_rate=b, reward_update_rate=c
        )
    else:
        model, oracle = _paper_pair(m, n, k, a, b, c, storage)
    calls = draw(
        st.lists(
            st.one_of(
                st.tuples(
                    st.just("observe"),
                    st.lists(_unit, min_size=m, max_size=m),
                    st.lists(st.one_of(st.none(), st.floats(-5, 5)), min_size=k, max_size=k),
                ),
                st.tuples(
                    st.just("act"), st.lists(st.sampled_from([0, 1]), min_size=n, max_size=n)
                ),
                st.tuples(st.just("predict"), st.lists(_unit, min_size=m, max_size=m)),
                *(
                    [st.tuples(st.just("feedback"), st.integers(0, k - 1), st.floats(-5, 5))]
                    if k
                    else []
                ),
            ),
            min_size=1,
            max_size=25,
        )
    )
    return model, oracle, calls


@settings(max_examples=80, deadline=None)
@given(_worlds())
def test_any_call_sequence_matches_the_oracle(world):
    model, oracle, calls = world
    for c, call in enumerate(calls):
        if call[0] == "predict":
            _check(model, oracle, f"call {c} what-if", call[1])
            continue
        for x in (model, oracle):
            getattr(x, call[0])(*call[1:])
        _check(model, oracle, f"call {c} ({call[0]})")
    _check_one_hot(model, oracle, "at the end")
