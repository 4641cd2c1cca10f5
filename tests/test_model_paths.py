"""The model's internal paths give the same bytes: whole-array vs active-row traces.

Large models with a trace floor keep a list of active feature-action rows instead of
updating whole arrays; small ones (and every oracle test) take the whole-array path.
Forcing the active-row path on small models here shows both compute the same model,
bit for bit, on random fuzzy traces with absent rewards, feedback and what-if queries.
"""

from __future__ import annotations

import numpy as np
import pytest
from model_oracle import irregular_calls, random_trace

import fnc_service.model.cartographer as model_module
from fnc_service.model import Cartographer, kernels


def _pair(monkeypatch, **kw):
    whole = Cartographer(**kw)
    monkeypatch.setattr(model_module, "WHOLE_TRACE_ROWS", 0)
    active = Cartographer(**kw)
    monkeypatch.undo()
    assert whole._whole and not active._whole  # the paths really differ
    return whole, active


@pytest.mark.parametrize("seed", [1, 2, 3])
@pytest.mark.parametrize(
    "kw",
    [
        dict(n_features=7, n_actions=3, n_rewards=2, trace_floor=0.05, storage="sparse"),
        dict(
            n_features=6,
            n_actions=2,
            n_rewards=3,
            trace_floor=0.2,
            feature_memory=0.6,
            trace_memory=0.9,
            storage="sparse",
        ),
        dict(
            n_features=5,
            n_actions=4,
            n_rewards=1,
            trace_floor=0.01,
            reward_boost=True,
            transition_threshold=0.1,
            outcome_threshold=0.1,
            reward_aggregation="max",
            storage="sparse",
        ),
    ],
)
def test_active_row_traces_equal_whole_array_traces_bit_for_bit(monkeypatch, kw, seed):
    rng = np.random.default_rng(seed)
    whole, active = _pair(monkeypatch, **kw)
    trace = random_trace(rng, kw["n_features"], kw["n_actions"], kw["n_rewards"], 80)
    for t, step in enumerate(trace):
        for m in (whole, active):
            m.observe(step["sensors"], step["rewards"])
        for sensors in (None, step["whatif"]):
            pw, pa = whole.predict(sensors), active.predict(sensors)
            for name in ("outcomes", "rewards", "uncertainties"):
                assert np.array_equal(getattr(pw, name), getattr(pa, name)), (t, name)
        if t % 7 == 3:
            for m in (whole, active):
                m.feedback(t % kw["n_rewards"], 0.5 - t / 80)
        for m in (whole, active):
            m.act(step["actions"])
        assert whole.to_bytes() == active.to_bytes(), f"models diverged at step {t}"


def test_the_floor_really_prunes_the_active_rows(monkeypatch):
    whole, active = _pair(
        monkeypatch,
        n_features=4,
        n_actions=1,
        n_rewards=1,
        trace_floor=0.1,
        trace_memory=0.5,
        storage="sparse",
    )
    active.observe([1, 0, 0, 0], [None])
    active.act([1])
    assert active._xa.size == 2  # feature 0 with the action and with "average"
    for _ in range(3):  # 0.5, 0.25, 0.125: still at or above the floor
        active.observe([0, 0, 0, 0], [None])
        active.act([0])
    assert active._xa.size == 2
    active.observe([0, 0, 0, 0], [None])
    active.act([0])  # 0.0625 < 0.1: dropped
    assert active._xa.size == 0


@pytest.mark.skipif(
    kernels.model_table() is None,
    reason="numba kernels unavailable (not installed, or FNC_NO_NUMBA=1)",
)
@pytest.mark.parametrize("seed", [4, 5])
@pytest.mark.parametrize(
    "kw",
    [
        dict(n_features=9, n_actions=3, n_rewards=2, trace_floor=0.05),
        dict(n_features=6, n_actions=2, n_rewards=3, trace_floor=0.0, feature_memory=0.5),
        dict(
            n_features=5,
            n_actions=4,
            n_rewards=2,
            trace_floor=0.0,
            reward_boost=True,
            transition_threshold=0.1,
            outcome_threshold=0.1,
            reward_aggregation="max",
            uncertainty_before_first_act="zero",
        ),
        dict(n_features=7, n_actions=3, n_rewards=1, storage="sparse", trace_floor=0.0),
    ],
)
def test_compiled_and_numpy_whole_array_paths_agree(monkeypatch, kw, seed):
    compiled = Cartographer(**kw)
    monkeypatch.setattr(kernels, "_model", False)  # as if numba were missing
    plain = Cartographer(**kw)
    monkeypatch.undo()
    assert compiled._k is not None and plain._k is None
    rng = np.random.default_rng(seed)
    trace = random_trace(rng, kw["n_features"], kw["n_actions"], kw["n_rewards"], 80)
    for t, step in enumerate(trace):
        for m in (compiled, plain):
            m.observe(step["sensors"], step["rewards"])
        for sensors in (None, step["whatif"]):
            pc, pp = compiled.predict(sensors), plain.predict(sensors)
            assert np.array_equal(pc.outcomes, pp.outcomes), t
            assert np.array_equal(pc.uncertainties, pp.uncertainties), t
            # reward means are sums: numpy's BLAS may add in another order
            np.testing.assert_allclose(pc.rewards, pp.rewards, rtol=1e-12, atol=1e-15)
        for m in (compiled, plain):
            m.act(step["actions"])
        assert compiled.to_bytes() == plain.to_bytes(), f"state diverged at step {t}"


@pytest.mark.skipif(
    kernels.model_table() is None,
    reason="numba kernels unavailable (not installed, or FNC_NO_NUMBA=1)",
)
@pytest.mark.parametrize("seed", [6, 7, 8])
@pytest.mark.parametrize(
    "kw",
    [
        # the naive-cartographer preset's options: thresholds 0.1, no floor
        dict(
            n_features=40,
            n_actions=3,
            n_rewards=2,
            storage="sparse",
            trace_floor=0.0,
            trace_memory=0.7,
            transition_threshold=0.1,
            outcome_threshold=0.1,
            reward_aggregation="max",
            uncertainty_before_first_act="zero",
        ),
        dict(
            n_features=30,
            n_actions=2,
            n_rewards=1,
            storage="sparse",
            trace_floor=0.05,
            trace_memory=0.8,
            feature_memory=0.5,
            transition_threshold=0.2,
        ),
        dict(n_features=30, n_actions=2, n_rewards=1, storage="sparse", trace_memory=0.9),
    ],
)
def test_the_rows_act_lists_give_the_bits_of_scanning_x(kw, seed):
    """The compiled act lists the rows of X above the transition threshold for the next
    observation (from its previous list and the fresh rows only); a model made to scan X
    at every observation computes the same bytes, through skipped and doubled acts,
    episode ends, feedback and a snapshot round trip."""
    listed, scanning = Cartographer(**kw), Cartographer(**kw)
    assert listed._k is not None and listed._t.grows
    rng = np.random.default_rng(seed)
    m_, n_, k_ = kw["n_features"], kw["n_actions"], kw["n_rewards"]
    calls = irregular_calls(rng, random_trace(rng, m_, n_, k_, 150))
    used = 0
    for i, call in enumerate(calls):
        if call[0] == "observe":
            used += listed._sel is not None
            for m in (listed, scanning):
                m.observe(call[1], call[2])
        else:
            for m in (listed, scanning):
                m.act(call[1])
            rows, vals, n = listed._sel
            want = np.flatnonzero(listed._x > kw.get("transition_threshold", 0.0))
            assert np.array_equal(rows[:n], want) and np.array_equal(vals[:n], listed._x[want])
        scanning._sel = None  # forgets the list: its next observation scans X
        if i % 37 == 36:
            for m in (listed, scanning):
                m.end_episode()
        if i % 23 == 22:
            value = float(rng.uniform(-1, 1))
            for m in (listed, scanning):
                m.feedback(0, value)
        if i == 101:
            listed = Cartographer.from_bytes(listed.to_bytes())
            assert listed._sel is None  # a restored model scans X once, then lists again
        assert listed.to_bytes() == scanning.to_bytes(), f"diverged at call {i}"
    assert used > len(calls) // 4  # the listed rows really were what eq 7 took


@pytest.mark.skipif(
    kernels.model_table() is None,
    reason="numba kernels unavailable (not installed, or FNC_NO_NUMBA=1)",
)
@pytest.mark.parametrize("seed", [9, 10])
def test_dense_rows_relaid_at_every_step_give_the_bits_of_never(monkeypatch, seed):
    """The sparse store puts its dense rows back in row order when that is due
    (SparseTransitions._relayout); a model whose store does it after every observation
    and one whose store never does compute the same bytes: state, snapshots and every
    prediction (the preset's options, so rows fill and turn dense)."""
    import fnc_service.model.transitions as tr

    kw = dict(n_sensors=40, n_actions=3, n_rewards=2, storage="sparse")
    always, never = (Cartographer.like_naive_cartographer(**kw) for _ in range(2))
    rng = np.random.default_rng(seed)
    trace = random_trace(rng, 40, 3, 2, 200)
    relaid = 0
    for t, step in enumerate(trace):
        for m, payback in ((always, 0), (never, 10**12)):
            monkeypatch.setattr(tr, "RELAYOUT_PAYBACK", payback)
            before = m._t._slot.copy()
            m.observe(step["sensors"], step["rewards"])
            if m is always:
                relaid += int(not np.array_equal(before, m._t._slot))
        monkeypatch.undo()
        for sensors in (None, step["whatif"]):
            pa, pn = always.predict(sensors), never.predict(sensors)
            for a, b in zip(
                (pa.outcomes, pa.rewards, pa.uncertainties),
                (pn.outcomes, pn.rewards, pn.uncertainties),
                strict=True,
            ):
                assert a.tobytes() == b.tobytes(), t
        for m in (always, never):
            m.act(step["actions"])
        assert always.to_bytes() == never.to_bytes(), f"state diverged at step {t}"
    dense = np.flatnonzero(never._t._slot >= 0)
    assert relaid >= 5 and dense.size > 30  # rows really turned dense and really moved
    assert not np.array_equal(never._t._slot[dense], np.arange(dense.size))


@pytest.mark.skipif(
    kernels.model_table() is None,
    reason="numba kernels unavailable (not installed, or FNC_NO_NUMBA=1)",
)
def test_the_compiled_sensor_check_accepts_and_rejects_as_validate_does():
    """observe and predict check a float64 vector of M values with a compiled loop; the
    array they keep and every error are those of validate.unit_vector."""
    from protocol import validate
    from protocol.errors import InvalidError

    m = Cartographer(n_features=4, n_actions=2, n_rewards=1)
    base = np.array([0.0, 0.25, 1.0, 0.5])
    cases = [
        base,
        np.array([-0.0, 1.0, 0.0, 0.0]),
        np.array([0.5, np.nan, 0.0, 0.0]),
        np.array([0.5, 1.0 + 2**-52, 0.0, 0.0]),
        np.array([0.5, -5e-324, 0.0, 0.0]),
        np.array([0.5, np.inf, 0.0, 0.0]),
        np.array([0.1, 0.2, 0.3]),  # wrong length
        np.arange(8, dtype=np.float64)[::2] / 8,  # not contiguous
        np.array([0, 1, 1, 0]),  # int64
        np.array([0.5, 0.5, 0.5, 0.5], dtype=np.float32),
        [0.0, 0.5, 1.0, 0.25],
        [0.0, 0.5, 2.0, 0.25],
    ]
    for v in cases:
        try:
            want = validate.unit_vector(v, 4, "sensors")
        except InvalidError as exc:
            with pytest.raises(type(exc)) as got:
                m._unit_vector(v, "sensors")
            assert str(got.value) == str(exc)
            continue
        arr = m._unit_vector(v, "sensors")
        assert arr.dtype == want.dtype and arr.tobytes() == want.tobytes()
        assert arr is not v and (not isinstance(v, np.ndarray) or not np.shares_memory(arr, v))
    good = base.copy()
    m.observe(good, [1.0])
    good[1] = 0.75  # the model kept its own copy
    assert m.feature_trace_ref()[1] == 0.25
