"""AgentClient and PlannerClient against the real daemon process (one daemon per module)."""

from __future__ import annotations

import itertools
import json
import time

import numpy as np
import pytest
from support.daemon import Daemon, free_port, start_daemon

from clients import AdminClient, AgentClient, PlannerClient, Prediction
from fnc_service.model import Cartographer
from protocol.errors import (
    DimensionError,
    FieldTypeError,
    InvalidError,
    NotFoundError,
    NotReadyError,
    UnreachableError,
    ValueRangeError,
)

M, N, K = 5, 3, 2
_names = (f"agent{i}" for i in itertools.count())


@pytest.fixture(scope="module")
def shared_daemon(tmp_path_factory):
    d = start_daemon(tmp_path_factory.mktemp("clients") / "data", service_id="clients")
    try:
        yield d
    finally:
        if d.running:
            d.stop()


@pytest.fixture
def instance(shared_daemon: Daemon):
    """A fresh instance name on the shared daemon (M=5, N=3, K=2, default params)."""
    name = next(_names)
    with AdminClient(connect=shared_daemon.endpoint) as admin:
        admin.create(name, n_features=M, n_actions=N, n_rewards=K, params={"trace_memory": 0.5})
    return name


def _trace(n: int, seed: int):
    rng = np.random.default_rng(seed)
    for _ in range(n):
        sensors = rng.random(M).round(3)
        sensors[rng.random(M) < 0.4] = 0.0
        rewards = [float(rng.normal()) if rng.random() < 0.7 else None for _ in range(K)]
        actions = (rng.random(N) < 0.4).astype(int)
        yield sensors, rewards, actions


def _assert_same(p: Prediction, model: Cartographer, sensors=None) -> None:
    ref = model.predict(sensors)
    np.testing.assert_array_equal(p.rewards, ref.rewards)
    np.testing.assert_array_equal(p.uncertainties, ref.uncertainties)
    np.testing.assert_array_equal(p.outcomes, ref.outcomes)


def test_steps_streamed_by_the_agent_predict_like_an_in_process_model(shared_daemon, instance):
    ref = Cartographer(n_features=M, n_actions=N, n_rewards=K, trace_memory=0.5)
    with AgentClient(instance, connect=shared_daemon.endpoint) as agent:
        assert agent.next_seq == 0
        assert agent._planner.connection is agent.connection  # one config, two sessions
        for t, (s, r, a) in enumerate(_trace(300, seed=1)):
            ref.observe(s, r)
            if t % 2:  # both ways to send a step: one message, or observe then act
                assert agent.step(s, r, a) == t
            else:
                assert agent.observe(s, r) == t
                assert agent.pending_seq == t
                assert agent.act(a) == t
            ref.act(a)
        info = agent.flush()
        assert info["counters"]["steps"] == 300 and info["counters"]["rejected"] == 0
        p = agent.predict(min_seq=299)
        assert isinstance(p, Prediction) and p.seq == 299
        assert p.rewards.shape == (N + 2,) and p.outcomes.shape == (N + 2, M)
        assert (p.n_actions, p.do_nothing, p.average) == (N, N, N + 1)
        _assert_same(p, ref)
    what_if = np.linspace(0, 1, M)
    with PlannerClient(instance, connect=shared_daemon.endpoint) as planner:
        _assert_same(planner.predict(what_if), ref, what_if)
        light = planner.predict(outcomes=False)
        assert light.outcomes is None
        np.testing.assert_array_equal(light.rewards, ref.predict().rewards)


def test_a_restarted_agent_continues_after_the_last_seq(shared_daemon, instance):
    trace = list(_trace(20, seed=2))
    with AgentClient(instance, connect=shared_daemon.endpoint) as agent:
        for s, r, a in trace[:10]:
            agent.step(s, r, a)
    # close() waited for the service: the next client reads seq 9 from info.
    with AgentClient(instance, connect=shared_daemon.endpoint) as agent:
        assert agent.next_seq == 10
        for s, r, a in trace[10:]:
            agent.step(s, r, a)
        info = agent.flush()
    assert info["seq"] == 19
    assert info["counters"]["steps"] == 20 and info["counters"]["duplicates"] == 0


def test_an_observed_step_left_pending_is_completed_by_the_next_observation(
    shared_daemon, instance
):
    ref = Cartographer(n_features=M, n_actions=N, n_rewards=K, trace_memory=0.5)
    (s0, r0, _), (s1, r1, a1) = list(_trace(2, seed=3))
    with AgentClient(instance, connect=shared_daemon.endpoint) as agent:
        agent.observe(s0, r0)
        agent.observe(s1, r1)  # step 0 never acted: the service completes it with no action
        agent.act(a1)
        agent.flush()
        ref.observe(s0, r0)
        ref.act(np.zeros(N))
        ref.observe(s1, r1)
        ref.act(a1)
        _assert_same(agent.predict(), ref)


def test_bad_steps_are_refused_locally_and_nothing_is_sent(shared_daemon, instance):
    with AgentClient(instance, connect=shared_daemon.endpoint) as agent:
        with pytest.raises(InvalidError, match="observe"):
            agent.act([1, 0, 0])
        with pytest.raises(DimensionError, match="sensors: expected 5 values, got 4"):
            agent.observe([0.1, 0.2, 0.3, 0.4])
        with pytest.raises(ValueRangeError, match=r"sensors\[1\]"):
            agent.observe([0.1, float("nan"), 0.3, 0.4, 0.5])
        with pytest.raises(ValueRangeError, match=r"sensors\[0\]"):
            agent.observe([1.5, 0, 0, 0, 0])
        with pytest.raises(DimensionError, match="rewards"):
            agent.observe([0] * M, [1.0])
        with pytest.raises(FieldTypeError, match="rewards"):
            agent.observe([0] * M, ["good", None])
        agent.observe([0] * M)
        with pytest.raises(ValueRangeError, match=r"actions\[0\]"):
            agent.act([2, 0, 0])
        with pytest.raises(DimensionError, match="actions"):
            agent.act([1, 0])
        assert agent.next_seq == 1  # no seq was burnt by the refused observations
        agent.act([0, 1, 0])
        info = agent.flush()
    assert info["counters"]["steps"] == 1 and info["counters"]["rejected"] == 0


def test_the_service_reports_what_it_rejected_on_the_events_stream(shared_daemon, instance):
    seen = []
    with AgentClient(
        instance, connect=shared_daemon.endpoint, validate_steps=False, on_event=seen.append
    ) as agent:
        agent.observe([0.5] * (M + 1))  # wrong length: only the service can tell
        event = agent.events.get(timeout=5)
        assert event is not None and event.kind == "rejected"
        assert event.seq == 0 and "sensors" in event.reason and "5" in event.reason
        assert seen and seen[0] == event
        assert agent.info()["counters"]["rejected"] == 1


def test_an_unknown_instance_is_a_not_found_error(shared_daemon):
    with pytest.raises(NotFoundError, match="nosuch"):
        AgentClient("nosuch", connect=shared_daemon.endpoint)
    with PlannerClient("nosuch", connect=shared_daemon.endpoint) as planner:
        with pytest.raises(NotFoundError):
            planner.predict()


def test_predict_for_a_step_not_yet_observed_is_not_ready(shared_daemon, instance):
    with PlannerClient(instance, connect=shared_daemon.endpoint) as planner:
        with pytest.raises(NotReadyError, match="not observed"):
            planner.predict(min_seq=5, timeout=0.5)
        with pytest.raises(InvalidError, match="expected 5 values, got 7"):
            planner.predict(np.zeros(M + 2))  # only the service knows M
        with pytest.raises(ValueRangeError):
            planner.predict([0.5, 2.0])  # range is checked before anything is sent


def test_no_queryable_at_all_is_unreachable_not_a_timeout(shared_daemon):
    # A prefix nobody serves: Zenoh ends the query at once with zero replies. That is
    # "nothing serves it", said at once, not a "no reply within 5 s" after 4 ms.
    with PlannerClient("x", connect=shared_daemon.endpoint, prefix="nobody") as planner:
        t0 = time.monotonic()
        with pytest.raises(UnreachableError, match="no fnc service answered") as err:
            planner.predict(timeout=5)
        assert time.monotonic() - t0 < 2.5
        assert isinstance(err.value, ConnectionError) and "within 5" not in str(err.value)


def test_nothing_listening_is_a_connection_error():
    with pytest.raises(ConnectionError, match="cannot open a Zenoh session"):
        PlannerClient("x", connect=f"tcp/127.0.0.1:{free_port()}")


def test_a_zenoh_config_file_is_enough_to_connect(shared_daemon, instance, tmp_path):
    path = tmp_path / "client.json5"
    path.write_text(json.dumps({"connect": {"endpoints": [shared_daemon.endpoint]}}))
    with PlannerClient(instance, zenoh_config=path) as planner:
        assert planner.info()["name"] == instance


def test_a_closed_client_refuses_work(shared_daemon, instance):
    planner = PlannerClient(instance, connect=shared_daemon.endpoint)
    planner.close()
    planner.close()  # idempotent
    with pytest.raises(RuntimeError, match="closed"):
        planner.predict()
