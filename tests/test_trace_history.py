"""TraceHistory rebuilds the model's feature-action trace of past steps bit for bit."""

from __future__ import annotations

import numpy as np
import pytest

from fnc_service.model import Cartographer
from fnc_service.model.history import HistoryError, TraceHistory

CASES = {
    # whole-array trace path (small model), default floor
    "whole": dict(n_features=12, n_actions=3, n_rewards=1),
    # active-rows path: many rows, a floor
    "active": dict(n_features=30_000, n_actions=2, n_rewards=1),
    # no floor (the naive-cartographer preset's setting): traces never drop
    "no-floor": dict(n_features=20, n_actions=3, n_rewards=1, trace_floor=0.0, trace_memory=0.9),
    # a feature trace that lingers (gamma_f > 0)
    "feature-memory": dict(n_features=15, n_actions=2, n_rewards=1, feature_memory=0.5),
}


def _run(params: dict, steps: int, seed: int, window: int, every: int, ends: float = 0.0):
    rng = np.random.default_rng(seed)
    model = Cartographer(**params)
    p = model.params
    hist = TraceHistory(
        n_features=model.n_features,
        n_actions=model.n_actions,
        window=window,
        gamma=p["trace_memory"],
        floor=p["trace_floor"],
        checkpoint_every=every,
    )
    hist.start(*model.trace())
    m, n = model.n_features, model.n_actions
    exact = {}
    for t in range(steps):
        s = np.zeros(m)
        s[rng.choice(m, size=min(3, m), replace=False)] = rng.random(min(3, m)).round(3)
        model.observe(s, [None])
        a = (rng.random(n) < 0.4).astype(float)
        model.act(a)
        hist.record(10 * t + 3, model.feature_trace_ref(), a, model.trace)  # seqs may skip
        exact[10 * t + 3] = model.trace()
        if rng.random() < ends:  # an episode ends (SPEC 3.3): the traces restart at zero
            hist.restart()
            model.end_episode()
    return model, hist, exact


def _empty_like(hist: TraceHistory) -> TraceHistory:
    """A history of the same shape as those of _run (window 100, blocks of 16)."""
    return TraceHistory(
        n_features=hist.m,
        n_actions=hist.n,
        window=100,
        gamma=hist.gamma,
        floor=hist.floor,
        checkpoint_every=16,
    )


@pytest.mark.parametrize("ends", [0.0, 0.15], ids=["one-episode", "episodes"])
@pytest.mark.parametrize("case", sorted(CASES))
def test_the_trace_after_each_kept_step_is_rebuilt_exactly(case, ends):
    _, hist, exact = _run(CASES[case], steps=300, seed=1, window=200, every=16, ends=ends)
    kept = [seq for seq in exact if seq in hist]
    assert len(kept) >= 200 and kept == sorted(kept) and kept[-1] == max(exact)
    for seq in kept:
        rows, vals = hist.trace_at(seq)
        want_rows, want_vals = exact[seq]
        np.testing.assert_array_equal(rows, want_rows)
        assert vals.tobytes() == want_vals.tobytes(), seq
    oldest = hist.oldest()
    with pytest.raises(HistoryError, match="older than the feedback window"):
        hist.trace_at(oldest - 10)
    with pytest.raises(HistoryError, match="no completed step"):
        hist.trace_at(max(exact) + 1)


def test_the_window_bounds_what_is_kept_and_the_state_round_trips():
    model, hist, exact = _run(CASES["whole"], steps=1000, seed=2, window=100, every=16)
    kept = [seq for seq in exact if seq in hist]
    assert 100 <= len(kept) < 100 + 2 * 16  # evicted a block at a time
    clone = _empty_like(hist)
    clone.load_state(hist.snapshot_state(model.trace()))
    kept = [seq for seq in exact if seq in hist]  # packing may have dropped a block
    assert len(kept) >= 100 and [seq for seq in exact if seq in clone] == kept
    for seq in kept:
        for a, b in zip(clone.trace_at(seq), exact[seq], strict=True):
            assert a.tobytes() == b.tobytes()
    with pytest.raises(ValueError, match="trace history"):
        clone.load_state({"next": 5, "base": [b"", b"x"], "blocks": []})


def test_writing_the_state_is_a_read_that_leaves_the_history_as_it_was():
    # 1000 steps at 16 a block: 8 steps are pending when the state is written (as a
    # checksum or an export does between two snapshots).
    model, hist, exact = _run(CASES["active"], steps=1000, seed=4, window=100, every=16)
    assert len(hist._pending) == 1000 % 16
    before = (hist.nbytes, len(hist._blocks), len(hist._pending))
    first = hist.snapshot_state(model.trace())
    assert (hist.nbytes, len(hist._blocks), len(hist._pending)) == before
    assert hist.snapshot_state(model.trace()) == first  # and the same bytes each time
    clone = _empty_like(hist)
    clone.load_state(first)
    kept = [seq for seq in exact if seq in hist]
    assert kept[-1] == max(exact) and [seq for seq in exact if seq in clone] == kept
    for seq in kept:  # the pending steps too, in the clone and in the original
        for h in (hist, clone):
            for a, b in zip(h.trace_at(seq), exact[seq], strict=True):
                assert a.tobytes() == b.tobytes(), seq


def test_feedback_with_a_past_trace_equals_feedback_at_that_step():
    """Rating step s later with its trace = rating it at once, when no other update of that
    channel comes between (here: task reward on channel 0, ratings on channel 1), and the
    rate does not depend on the occupancy (no reward_boost: with it, a late rating's rate
    uses the occupancy current when it is applied, SPEC 4)."""
    params = dict(n_features=10, n_actions=3, n_rewards=2, reward_boost=False)
    rng = np.random.default_rng(3)
    now, late = Cartographer(**params), Cartographer(**params)
    p = late.params
    hist = TraceHistory(n_features=10, n_actions=3, gamma=p["trace_memory"], floor=p["trace_floor"])
    hist.start(*late.trace())
    ratings = []
    for t in range(200):
        s = (rng.random(10) < 0.3) * rng.random(10).round(2)
        r = [float(rng.normal()), None]
        a = (rng.random(3) < 0.5).astype(float)
        for m in (now, late):
            m.observe(s, r)
            m.act(a)
        hist.record(t, late.feature_trace_ref(), a, late.trace)
        if t % 7 == 0:
            v = float(rng.normal())
            now.feedback(1, v)  # at once, with the current trace
            ratings.append((t, v))
        if t % 11 == 0:  # ratings arrive late, in order
            for seq, v in ratings:
                late.feedback_trace(1, v, *hist.trace_at(seq))
            ratings.clear()
    for seq, v in ratings:
        late.feedback_trace(1, v, *hist.trace_at(seq))
    assert late.to_bytes() == now.to_bytes()


def test_a_byte_cap_drops_the_oldest_steps_first():
    model = Cartographer(n_features=600, n_actions=1, n_rewards=1)
    p = model.params
    hist = TraceHistory(
        n_features=600,
        n_actions=1,
        gamma=p["trace_memory"],
        floor=p["trace_floor"],
        max_bytes=2_000_000,
    )
    hist.start(*model.trace())
    for t in range(2000):  # every feature on: ~7 KB a step
        model.observe(np.ones(600), [None])
        model.act([1.0])
        hist.record(t, model.feature_trace_ref(), np.array([1.0]), model.trace)
    assert hist.nbytes <= 2_000_000 + 64 * 8 * 600
    assert 1999 in hist and 0 not in hist and len(hist) < 2000
    np.testing.assert_array_equal(hist.trace_at(1999)[1], model.trace()[1])
    with pytest.raises(HistoryError, match="older than the feedback window"):
        hist.trace_at(0)


def test_episode_ends_cost_no_block_and_survive_a_snapshot_of_the_history():
    """An episode end only marks the next step (no block is packed for it), and the
    marks travel with the history's snapshot state, also from a state written before
    episodes existed (blocks of 8 fields)."""
    params = CASES["whole"]
    model, hist, exact = _run(params, steps=640, seed=4, window=10_000, every=64, ends=0.9)
    assert len(hist._blocks) <= 640 // 64  # not one per episode
    state = hist.snapshot_state(model.trace())
    again = TraceHistory(
        n_features=model.n_features,
        n_actions=model.n_actions,
        window=10_000,
        gamma=model.params["trace_memory"],
        floor=model.params["trace_floor"],
        checkpoint_every=64,
    )
    again.load_state(state)
    for seq in list(exact)[::7]:
        rows, vals = again.trace_at(seq)
        np.testing.assert_array_equal(rows, exact[seq][0])
        assert vals.tobytes() == exact[seq][1].tobytes(), seq
    # a state from before episodes: no resets field, no reset_next
    _, old_hist, old_exact = _run(params, steps=200, seed=5, window=10_000, every=16)
    old = old_hist.snapshot_state(old_hist._base)
    old = {"next": old["next"], "base": old["base"], "blocks": [b[:8] for b in old["blocks"]]}
    again.load_state(old)
    for seq in list(old_exact)[::5]:
        assert again.trace_at(seq)[1].tobytes() == old_exact[seq][1].tobytes(), seq
