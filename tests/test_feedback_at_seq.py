"""Feedback tied to its step (``at_seq``, SPEC section 4), against a real daemon.

A person's ratings come late and from another process. With ``at_seq`` each one is an
eq (11) update with the trace X as it stood right after the step it rates: the model
equals the equations fed in order (the loop-by-loop oracle, 1e-9) and the in-process
Cartographer (bit for bit), however the rating and the steps race on the wire.
"""

from __future__ import annotations

import copy
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from model_oracle import Oracle
from support.daemon import start_daemon

from clients import AdminClient, AgentClient, FeedbackClient
from fnc_service.model import Cartographer
from fnc_service.storage.store import read_snapshot
from protocol.errors import DeliveryError, InvalidError, NotReadyError, TooLargeError

M, N, K = 6, 2, 2  # channel 0: the task's reward in the steps; channel 1: a person
# Exact, so that the oracle (no floor) applies; the plain rate, so that a reference that
# applies a rating at its step equals the service applying it on arrival (with the boosted
# default the rate uses the occupancy current on arrival, SPEC 4).
PARAMS = {"trace_floor": 0.0, "reward_boost": False}


def _steps(n: int, seed: int):
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        s = ((rng.random(M) < 0.4) * rng.random(M)).round(3)
        r = [float(rng.normal()) if rng.random() < 0.6 else None, None]
        a = (rng.random(N) < 0.5).astype(int)
        out.append((s, r, a))
    return out


class _Twins:
    """The in-process model and the oracle, fed in order, with the trace kept per step."""

    def __init__(self) -> None:
        self.model = Cartographer(n_features=M, n_actions=N, n_rewards=K, **PARAMS)
        self.oracle = Oracle(M, N, K, reward_boost=PARAMS["reward_boost"])
        self.traces: dict[int, tuple] = {}
        self.oracle_traces: dict[int, list] = {}

    def step(self, seq: int, s, r, a) -> None:
        self.model.observe(s, r)
        self.model.act(a)
        self.oracle.observe(list(s), r)
        self.oracle.act(list(a))
        self.traces[seq] = self.model.trace()
        self.oracle_traces[seq] = copy.deepcopy(self.oracle.X)

    def rate(self, value: float, at_seq: int) -> None:
        self.model.feedback_trace(1, value, *self.traces[at_seq])
        o, x = self.oracle, self.oracle_traces[at_seq]
        for i in range(M):
            for j in range(N + 2):
                q = o.Q[i][j][1]
                o.Q[i][j][1] = q + o.alpha * x[i][j] * (value - q)


def _blob(daemon, name: str) -> bytes:
    with AdminClient(connect=daemon.endpoint) as admin:
        [record] = admin.snapshot(name)
    return read_snapshot(Path(record["path"]), record["generation"])[0]


def _check(daemon, name: str, twins: _Twins) -> None:
    assert _blob(daemon, name) == twins.model.to_bytes()
    with AdminClient(connect=daemon.endpoint) as admin:
        got = admin.predict(name, outcomes=False).rewards
    _, want, _ = twins.oracle.predict()
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-9)


def _create(daemon, name: str) -> None:
    with AdminClient(connect=daemon.endpoint) as admin:
        admin.create(name, n_features=M, n_actions=N, n_rewards=K, params=PARAMS)


def test_ratings_from_their_own_session_land_on_the_step_they_rate(daemon):
    """Right after the step (they race the next steps on another session) and late (20
    steps back, in bursts): every rating uses its step's trace."""
    _create(daemon, "pet")
    steps = _steps(300, seed=1)
    twins = _Twins()
    rng = np.random.default_rng(2)
    late: list[tuple[float, int]] = []
    with (
        AgentClient("pet", connect=daemon.endpoint) as agent,
        FeedbackClient("pet", connect=daemon.endpoint) as fb,
    ):
        for s, r, a in steps:
            seq = agent.step(s, r, a)
            twins.step(seq, s, r, a)
            if rng.random() < 0.3:  # at once, while the agent goes on
                v = float(rng.normal())
                fb.send(v, channel=1, at_seq=seq)
                twins.rate(v, seq)
            if seq >= 20 and rng.random() < 0.2:
                late.append((float(rng.normal()), seq - 20))
            if len(late) >= 5:
                for v, at in late:
                    fb.send(v, channel=1, at_seq=at)
                    twins.rate(v, at)
                late.clear()
        assert fb.confirm(timeout=30) == fb.sent
        agent.flush()
    _check(daemon, "pet", twins)


def test_a_rating_sent_before_its_step_waits_for_it_and_order_is_kept(daemon):
    _create(daemon, "early")
    steps = _steps(40, seed=3)
    twins = _Twins()
    with (
        AgentClient("early", connect=daemon.endpoint) as agent,
        FeedbackClient("early", connect=daemon.endpoint) as fb,
    ):
        for seq, (s, r, a) in enumerate(steps[:10]):
            agent.step(s, r, a)
            twins.step(seq, s, r, a)
        agent.flush()
        # Ratings of steps 15 and 12 (not sent yet), then one of step 3: all wait, in
        # order, behind the first (the third could go at once, but order is kept).
        for v, at in ((0.5, 15), (-1.0, 12), (2.0, 3)):
            fb.send(v, channel=1, at_seq=at)
        time.sleep(0.3)
        assert agent.info()["counters"]["feedback"] == 0
        for seq, (s, r, a) in enumerate(steps[10:], start=10):
            agent.step(s, r, a)
            twins.step(seq, s, r, a)
            if seq == 15:
                for v, at in ((0.5, 15), (-1.0, 12), (2.0, 3)):
                    twins.rate(v, at)
        assert fb.confirm(timeout=10) == 3
        agent.flush()
    _check(daemon, "early", twins)


def test_ratings_survive_a_crash_and_a_restart_exactly(tmp_path):
    """A rating journalled after a snapshot, of a step before it, replays exactly."""
    d = start_daemon(tmp_path / "data")
    try:
        _create(d, "pet")
        steps = _steps(120, seed=4)
        twins = _Twins()
        with (
            AgentClient("pet", connect=d.endpoint) as agent,
            FeedbackClient("pet", connect=d.endpoint) as fb,
        ):
            for seq, (s, r, a) in enumerate(steps[:100]):
                agent.step(s, r, a)
                twins.step(seq, s, r, a)
            agent.flush()
            with AdminClient(connect=d.endpoint) as admin:
                admin.snapshot("pet")
            for v, at in ((1.0, 50), (-0.5, 99), (0.25, 7)):
                fb.send(v, channel=1, at_seq=at)
                twins.rate(v, at)
            for seq, (s, r, a) in enumerate(steps[100:], start=100):
                agent.step(s, r, a)
                twins.step(seq, s, r, a)
            fb.confirm(timeout=10)
            agent.flush()
        d.kill()  # SIGKILL: the journal after the snapshot is all there is
        d.restart()
        with FeedbackClient("pet", connect=d.endpoint) as fb:  # old steps still rateable
            fb.send(0.75, channel=1, at_seq=60)
            twins.rate(0.75, 60)
            fb.confirm(timeout=10)
        _check(d, "pet", twins)
        assert d.stop() == 0
        d.restart()
        _check(d, "pet", twins)
    finally:
        if d.running:
            d.stop()


def test_ratings_of_steps_that_do_not_come_or_are_too_old_are_refused_with_reasons(tmp_path):
    config = tmp_path / "fnc.toml"
    config.write_text("[limits]\nmax_wait_ms = 500\nfeedback_window = 50\n")
    d = start_daemon(tmp_path / "data", config_file=config)
    try:
        _create(d, "pet")
        with AgentClient("pet", connect=d.endpoint) as agent:
            for s, r, a in _steps(200, seed=5):
                agent.step(s, r, a)
            agent.flush()
            before = agent.info()["counters"]
        with FeedbackClient("pet", connect=d.endpoint) as fb:
            fb.send(1.0, channel=1, at_seq=5)
            with pytest.raises(InvalidError, match="older than the feedback window"):
                fb.confirm(timeout=10)
        with FeedbackClient("pet", connect=d.endpoint) as fb:
            t0 = time.monotonic()
            fb.send(1.0, channel=1, at_seq=500)
            with pytest.raises(NotReadyError, match="at_seq 500.*not completed"):
                fb.confirm(timeout=10)
            assert 0.4 < time.monotonic() - t0 < 5
        with AdminClient(connect=d.endpoint) as admin:
            after = admin.info("pet")["counters"]
        assert after["feedback"] == before["feedback"]  # nothing applied
        assert after["rejected"] == before["rejected"] + 2
    finally:
        d.stop()


def test_a_rating_waiting_when_its_step_arrives_from_another_thread(daemon):
    """The step and the rating that waits for it cross on two sessions, many times."""
    _create(daemon, "race")
    steps = _steps(60, seed=6)
    twins = _Twins()
    with (
        AgentClient("race", connect=daemon.endpoint) as agent,
        FeedbackClient("race", connect=daemon.endpoint) as fb,
    ):
        for seq, (s, r, a) in enumerate(steps):
            twins.step(seq, s, r, a)
            v = float(seq % 5) - 2.0
            sender = threading.Thread(
                target=fb.send, args=(v,), kwargs={"channel": 1, "at_seq": seq}
            )
            sender.start()
            agent.step(s, r, a)
            sender.join()
            twins.rate(v, seq)
        fb.confirm(timeout=10)
        agent.flush()
    _check(daemon, "race", twins)


def test_one_senders_waiting_ratings_do_not_hold_up_anothers(daemon):
    _create(daemon, "two")
    steps = _steps(10, seed=7)
    twins = _Twins()
    with AgentClient("two", connect=daemon.endpoint) as agent:
        for seq, (s, r, a) in enumerate(steps):
            agent.step(s, r, a)
            twins.step(seq, s, r, a)
        agent.flush()
    slow = FeedbackClient("two", connect=daemon.endpoint, timeout=2)
    try:
        with FeedbackClient("two", connect=daemon.endpoint) as quick:
            for _ in range(200):  # all wait for a step that has not come
                slow.send(1.0, channel=1, at_seq=10_000)
            quick.send(0.5, channel=1, at_seq=4)
            twins.rate(0.5, 4)
            assert quick.confirm(timeout=5) == 1  # not queued behind the slow sender
        with pytest.raises(TooLargeError, match="one writer waiting"):
            for _ in range(100):
                slow.send(1.0, channel=1, at_seq=10_000)
            slow.confirm(timeout=5)
    finally:
        # Its ratings still wait (for 10 s) or were refused for now: it says so.
        with pytest.raises(DeliveryError, match="300 feedback message"):
            slow.close()
    _check(daemon, "two", twins)
