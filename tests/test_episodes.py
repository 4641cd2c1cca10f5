"""Episodes (SPEC 3.3, revision 1.2): a step with ``end: true`` closes its episode.

Nothing is learned from the last observation of one episode to the first of the next,
the traces do not carry over, rewards tied to steps still land on their own step, and a
restart replays the journal to the same model.
"""

from __future__ import annotations

import numpy as np
import pytest
from support.daemon import Daemon

from clients import AdminClient, AgentClient
from fnc_service.daemon.config import InstanceSpec
from fnc_service.daemon.instance import Instance
from fnc_service.model import Cartographer
from protocol import messages
from protocol.errors import FieldTypeError, InvalidError

M, N, K = 4, 2, 1


def _model(**kw) -> Cartographer:
    return Cartographer(n_features=M, n_actions=N, n_rewards=K, trace_floor=0.0, **kw)


def _two_episodes(model: Cartographer, *, end: bool) -> None:
    """Episode 1 ends on feature 0; episode 2 starts on feature 3 with a big reward."""
    model.observe([1, 0, 0, 0], [0.0])
    model.act([1, 0])
    model.observe([1, 0, 0, 0], [1.0])
    if end:
        model.end_episode()
    else:
        model.act([0, 0])
    model.observe([0, 0, 0, 1], [50.0])
    model.act([0, 1])


def test_no_transition_or_reward_crosses_an_episode_boundary():
    ended, carried = _model(), _model()
    _two_episodes(ended, end=True)
    _two_episodes(carried, end=False)
    first = np.array([1.0, 0, 0, 0])
    # From feature 0, only feature 0 ever followed within an episode.
    assert ended.predict(first).outcomes[:, 3].max() == 0.0
    assert carried.predict(first).outcomes[:, 3].max() > 0.0  # the test can fail
    # The 50 of episode 2's first observation rated nothing of episode 1: what the model
    # knows of feature 0 is what episode 1 alone taught it, to the bit.
    alone = _model()
    alone.observe([1, 0, 0, 0], [0.0])
    alone.act([1, 0])
    alone.observe([1, 0, 0, 0], [1.0])
    for field in ("rewards", "uncertainties", "outcomes"):
        assert (
            getattr(ended.predict(first), field).tobytes()
            == getattr(alone.predict(first), field).tobytes()
        ), field
    assert carried.predict(first).rewards.max() > alone.predict(first).rewards.max()


def test_an_ended_model_predicts_nothing_until_it_observes_again():
    m = _model()
    _two_episodes(m, end=True)
    m.observe([0, 1, 0, 0], [None])
    m.end_episode()
    p = m.predict()
    assert not p.rewards.any() and not p.uncertainties.any() and not p.outcomes.any()
    # learning stays: a what-if of a seen feature still predicts
    assert m.predict([0, 0, 0, 1.0]).uncertainties[1] < 1.0


def _instance() -> Instance:
    spec = InstanceSpec(
        name="e", n_features=M, n_actions=N, n_rewards=K, params={"trace_floor": 0.0}
    )
    return Instance(spec, _model())


def test_the_instance_applies_end_exactly_as_the_model_and_counts_episodes():
    inst, ref = _instance(), _model()
    rng = np.random.default_rng(3)
    seq = 0
    for _ in range(40):
        length = int(rng.integers(1, 6))
        for t in range(length):
            s = rng.random(M).round(2)
            r = [float(rng.normal())]
            last = t == length - 1
            if last and rng.random() < 0.5:  # the end step with no action
                inst.apply_message(messages.step_to_wire(seq, s, r, end=True))
                ref.observe(s, r)
                ref.end_episode()
            else:
                a = (rng.random(N) < 0.5).astype(int)
                inst.apply_message(messages.step_to_wire(seq, s, r, a, end=last))
                ref.observe(s, r)
                ref.act(a)
                if last:
                    ref.end_episode()
            seq += 1
    assert inst.model.to_bytes() == ref.to_bytes()
    assert inst.counters["episodes"] == 40 and not inst.pending


def test_end_is_checked_and_a_bad_one_changes_nothing():
    inst = _instance()
    inst.apply_message(messages.step_to_wire(0, [0.5] * M, [1.0]))
    before = inst.model.to_bytes()
    for bad, err in (
        ({"seq": 1, "actions": [1, 0], "end": True}, InvalidError),
        ({"seq": 1, "sensors": [0.5] * M, "end": 1}, FieldTypeError),
        ({"seq": 1, "sensors": [0.5] * M, "end": "yes"}, FieldTypeError),
        ({"seq": 1, "sensors": [0.5] * M, "end": [True]}, FieldTypeError),
    ):
        with pytest.raises(err, match="end"):
            inst.apply_message(bad)
    assert inst.model.to_bytes() == before and inst.pending
    assert inst.counters["rejected"] == 4 and inst.counters["episodes"] == 0
    with pytest.raises(InvalidError, match="needs 'sensors'"):
        messages.step_to_wire(1, None, None, [1, 0], end=True)
    # nil is the field left out (SPEC 1): no episode ends
    assert inst.apply_message({"seq": 1, "sensors": [0.5] * M, "end": None}) == "applied"
    assert inst.apply_message({"seq": 1, "actions": [1, 0], "end": None}) == "applied"
    assert inst.counters["episodes"] == 0


def test_a_completion_after_an_end_is_a_duplicate_and_an_at_seq_of_it_is_refused():
    inst = _instance()
    inst.apply_message(messages.step_to_wire(0, [1, 0, 0, 0], [0.0], [1, 0]))
    inst.apply_message(messages.step_to_wire(1, [0, 1, 0, 0], [1.0], end=True))
    before = inst.model.to_bytes()
    assert inst.apply_message({"seq": 1, "actions": [0, 1]}) == "duplicate"
    assert inst.model.to_bytes() == before
    with pytest.raises(InvalidError, match="ended its episode with no action"):
        inst.feedback(messages.Reward(channel=0, value=1.0, at_seq=1))
    # the step before it can still be rated, with its own trace
    assert inst.feedback(messages.Reward(channel=0, value=2.0, at_seq=0)) == 0


def test_at_seq_rewards_across_episodes_rate_their_own_step():
    inst, ref = _instance(), _model()
    traces = {}
    seq = 0
    for episode in range(30):
        for t in range(3):
            s = np.zeros(M)
            s[(episode + t) % M] = 1.0
            a = np.array([t % 2, 1 - t % 2])
            inst.apply_message(messages.step_to_wire(seq, s, [None], a, end=t == 2))
            ref.observe(s, [None])
            ref.act(a)
            traces[seq] = ref.trace()
            if t == 2:
                ref.end_episode()
            seq += 1
    rng = np.random.default_rng(9)
    for at in rng.choice(seq, 25, replace=False).tolist():
        v = float(rng.normal())
        assert inst.feedback(messages.Reward(channel=0, value=v, at_seq=at)) == 0
        ref.feedback_trace(0, v, *traces[at])
    assert inst.model.to_bytes() == ref.to_bytes()


def test_a_daemon_learns_episodes_like_the_model_and_a_restart_replays_them(daemon: Daemon):
    with AdminClient(connect=daemon.endpoint) as admin:
        admin.create("ep", n_features=M, n_actions=N, n_rewards=K, params={"trace_floor": 0.0})
    ref = _model()
    rng = np.random.default_rng(11)
    with AgentClient("ep", connect=daemon.endpoint) as agent:
        for episode in range(25):
            length = int(rng.integers(1, 7))
            for t in range(length):
                s, r = rng.random(M).round(2), [float(rng.normal())]
                last = t == length - 1
                ref.observe(s, r)
                if last and episode % 2:
                    agent.observe(s, r, end=True)  # terminal: no action
                    assert agent.pending_seq is None
                elif t % 2:
                    a = (rng.random(N) < 0.5).astype(int)
                    agent.step(s, r, a, end=np.bool_(last))  # a Gymnasium env's type
                    ref.act(a)
                else:
                    a = (rng.random(N) < 0.5).astype(int)
                    agent.observe(s, r)
                    agent.act(a)
                    ref.act(a)
                    if last:  # an end after the act: the next message says so
                        s2 = rng.random(M).round(2)
                        agent.observe(s2, [1.0], end=True)
                        ref.observe(s2, [1.0])
                if last:
                    ref.end_episode()
        info = agent.flush()
        assert info["counters"]["episodes"] == 25 and info["counters"]["rejected"] == 0
        p = agent.predict(min_seq=agent.last_seq)
        np.testing.assert_array_equal(p.rewards, ref.predict().rewards)
        np.testing.assert_array_equal(p.outcomes, ref.predict().outcomes)
        last = agent.last_seq
    daemon.kill()  # SIGKILL: no final snapshot, the journal is replayed
    daemon.restart()
    with AgentClient("ep", connect=daemon.endpoint) as agent:
        p = agent.predict(min_seq=last)
        np.testing.assert_array_equal(p.rewards, ref.predict().rewards)
        np.testing.assert_array_equal(p.uncertainties, ref.predict().uncertainties)
        np.testing.assert_array_equal(p.outcomes, ref.predict().outcomes)
        assert agent.info()["counters"]["episodes"] == 25


def test_an_end_step_needs_no_completion_to_be_durable(daemon: Daemon):
    """durable_completed is true once an end step without actions is durable, while the
    daemon runs and after a restart alike (found by an outside attack: false until then)."""
    import time

    with AdminClient(connect=daemon.endpoint) as admin:
        admin.create("d", n_features=M, n_actions=N, n_rewards=K)
    with AgentClient("d", connect=daemon.endpoint) as agent:
        agent.step([0.5] * M, [1.0], [1, 0])
        seq = agent.observe([0.25] * M, [0.5], end=True)
        agent.flush()
        deadline = time.monotonic() + 10
        while True:
            info = agent.info()
            if info["durable_seq"] == seq and info["durable_completed"]:
                break
            assert time.monotonic() < deadline, info
            time.sleep(0.05)
        assert info["pending"] is False
    daemon.kill()
    daemon.restart()
    with AdminClient(connect=daemon.endpoint) as admin:
        info = admin.info("d")
    assert (info["durable_seq"], info["durable_completed"], info["pending"]) == (seq, True, False)
