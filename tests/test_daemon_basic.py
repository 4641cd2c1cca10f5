"""The daemon end to end over real Zenoh: create, stream steps, predict, info, feedback."""

from __future__ import annotations

import numpy as np
import pytest
import zenoh
from support.wire import Events, admin, info, query, step_publisher, wait_for_seq, wait_until

from clients import AdminClient
from fnc_service.model import Cartographer
from protocol import codec, keys
from protocol.errors import ExistsError, InvalidError, NotFoundError, NotReadyError
from protocol.messages import predict_to_wire, reward_to_wire, step_to_wire

M, N, K = 6, 3, 2


def _trace(n: int, seed: int) -> list[tuple[np.ndarray, list, np.ndarray]]:
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        sensors = rng.random(M).round(3)
        sensors[rng.random(M) < 0.4] = 0.0
        rewards = [float(rng.normal()) if rng.random() < 0.7 else None for _ in range(K)]
        actions = (rng.random(N) < 0.4).astype(float)
        out.append((sensors, rewards, actions))
    return out


def _create(session: zenoh.Session, name: str = "a", **extra) -> dict:
    body = {"name": name, "n_features": M, "n_actions": N, "n_rewards": K, **extra}
    return admin(session, "test", "create", **body)


def _reference(trace, **params) -> Cartographer:
    m = Cartographer(n_features=M, n_actions=N, n_rewards=K, **params)
    for sensors, rewards, actions in trace:
        m.observe(sensors, rewards)
        m.act(actions)
    return m


def _assert_prediction_equals(reply: dict, model: Cartographer, sensors=None) -> None:
    p = model.predict(sensors)
    assert len(reply["rewards"]) == N + 2
    np.testing.assert_array_equal(np.array(reply["rewards"]), p.rewards)
    np.testing.assert_array_equal(np.array(reply["uncertainties"]), p.uncertainties)
    np.testing.assert_array_equal(np.array(reply["outcomes"]), p.outcomes)


def test_created_instance_predicts_exactly_like_an_in_process_model(daemon, zsession):
    params = {"trace_memory": 0.5, "learning_rate": 0.05}
    created = _create(zsession, params=params, reward_names=["task", "human"])
    assert (created["n_features"], created["n_actions"], created["n_rewards"]) == (M, N, K)
    assert created["reward_names"] == ["task", "human"]
    assert created["seq"] is None

    trace = _trace(200, seed=1)
    pub = step_publisher(zsession, "a")
    for seq, (s, r, a) in enumerate(trace):
        pub.put(codec.encode(step_to_wire(seq, s, r, a)))
    got = wait_for_seq(zsession, "a", len(trace) - 1)
    assert got["counters"]["steps"] == len(trace)
    assert got["counters"]["actions"] == len(trace)
    assert got["counters"]["rejected"] == 0

    ref = _reference(trace, **params)
    reply = query(zsession, keys.predict("a"), {})
    assert reply["seq"] == len(trace) - 1
    _assert_prediction_equals(reply, ref)
    what_if = np.linspace(0, 1, M)
    reply = query(zsession, keys.predict("a"), predict_to_wire(what_if))
    _assert_prediction_equals(reply, ref, what_if)
    reply = query(zsession, keys.predict("a"), predict_to_wire(outcomes=False))
    assert reply["outcomes"] is None


def test_observe_then_act_in_two_messages_equals_one_message(daemon, zsession):
    _create(zsession)
    trace = _trace(30, seed=2)
    pub = step_publisher(zsession, "a")
    for seq, (s, r, a) in enumerate(trace):
        pub.put(codec.encode(step_to_wire(seq, s, r)))
        pub.put(codec.encode(step_to_wire(seq, actions=a)))
    wait_for_seq(zsession, "a", len(trace) - 1)
    # The last act is a message of its own: it may land after info saw its observation.
    wait_until(lambda: info(zsession, "a")["counters"]["actions"] == len(trace), what="last act")
    i = info(zsession, "a")
    assert i["counters"]["actions"] == len(trace)
    assert i["pending"] is False
    _assert_prediction_equals(query(zsession, keys.predict("a")), _reference(trace))


def test_next_observation_completes_a_pending_step_with_no_action(daemon, zsession):
    _create(zsession)
    trace = _trace(10, seed=3)
    pub = step_publisher(zsession, "a")
    for seq, (s, r, _a) in enumerate(trace):
        pub.put(codec.encode(step_to_wire(seq, s, r)))
    wait_for_seq(zsession, "a", len(trace) - 1)
    ref = Cartographer(n_features=M, n_actions=N, n_rewards=K)
    for i, (s, r, _a) in enumerate(trace):
        if i:
            ref.act(np.zeros(N))
        ref.observe(s, r)
    got = info(zsession, "a")
    assert got["pending"] is True
    assert got["counters"]["auto_completed"] == len(trace) - 1
    _assert_prediction_equals(query(zsession, keys.predict("a")), ref)


def test_duplicate_and_old_steps_are_counted_and_ignored(daemon, zsession):
    _create(zsession)
    trace = _trace(20, seed=4)
    pub = step_publisher(zsession, "a")
    for seq, (s, r, a) in enumerate(trace):
        pub.put(codec.encode(step_to_wire(seq, s, r, a)))
        if seq % 5 == 4:  # resend the last two and one much older step
            for old in (seq - 1, seq, 0):
                s2, r2, a2 = trace[old]
                pub.put(codec.encode(step_to_wire(old, s2, r2, a2)))
    pub.put(codec.encode(step_to_wire(19, actions=trace[19][2])))  # already completed
    wait_for_seq(zsession, "a", 19)
    got = info(zsession, "a")
    assert got["counters"]["steps"] == 20
    assert got["counters"]["duplicates"] == 4 * 3 + 1
    _assert_prediction_equals(query(zsession, keys.predict("a")), _reference(trace))


def test_feedback_moves_the_predicted_reward_of_that_channel(daemon, zsession):
    _create(zsession, reward_names=["task", "human"])
    trace = _trace(40, seed=5)
    pub = step_publisher(zsession, "a")
    for seq, (s, r, a) in enumerate(trace):
        pub.put(codec.encode(step_to_wire(seq, s, r, a)))
    wait_for_seq(zsession, "a", 39)
    before = query(zsession, keys.predict("a"))
    ref = _reference(trace)
    with Events(zsession, keys.events("a")) as ev:
        for _ in range(5):
            zsession.put(keys.reward("a"), codec.encode(reward_to_wire("human", 10.0, "test")))
            ref.feedback(1, 10.0)
        zsession.put(keys.reward("a"), codec.encode(reward_to_wire(7, 1.0)))  # no channel 7
        ev.wait_for(lambda e: e.get("topic") == "reward" and "channel" in e["reason"])

    def fed() -> bool:
        return info(zsession, "a")["counters"]["feedback"] == 5

    from support.wire import wait_until

    wait_until(fed, what="5 feedback messages applied")
    after = query(zsession, keys.predict("a"))
    _assert_prediction_equals(after, ref)
    assert after["rewards"] != before["rewards"]
    assert info(zsession, "a")["counters"]["rejected"] == 1


def test_predict_with_min_seq_waits_for_that_step(daemon, zsession):
    _create(zsession)
    import threading

    trace = _trace(3, seed=6)
    pub = step_publisher(zsession, "a")
    pub.put(codec.encode(step_to_wire(0, *trace[0])))
    wait_for_seq(zsession, "a", 0)
    result: dict = {}

    def ask() -> None:
        result["reply"] = query(
            zsession, keys.predict("a"), predict_to_wire(min_seq=2), timeout=8.0
        )

    t = threading.Thread(target=ask)
    t.start()
    pub.put(codec.encode(step_to_wire(1, *trace[1])))
    pub.put(codec.encode(step_to_wire(2, *trace[2])))
    t.join(10)
    assert result["reply"]["seq"] == 2
    with pytest.raises(NotReadyError, match="step 9"):
        query(zsession, keys.predict("a"), predict_to_wire(min_seq=9, timeout_ms=300))


def test_admin_errors_are_typed(daemon, zsession):
    _create(zsession)
    with pytest.raises(ExistsError):
        _create(zsession)
    with pytest.raises(NotFoundError):
        admin(zsession, "test", "delete", name="nope")
    with pytest.raises(NotFoundError):
        query(zsession, keys.info("nope"))
    with pytest.raises(InvalidError, match="n_features"):
        admin(zsession, "test", "create", name="b", n_features=0, n_actions=2)
    with pytest.raises(InvalidError, match="name"):
        admin(zsession, "test", "create", name="../x", n_features=2, n_actions=2)
    with pytest.raises(InvalidError, match="bogus"):
        admin(zsession, "test", "create", name="b", n_features=2, n_actions=2, bogus=1)
    with pytest.raises(InvalidError, match="params"):
        admin(
            zsession,
            "test",
            "create",
            name="b",
            n_features=2,
            n_actions=2,
            params={"no_such_option": 1},
        )
    with pytest.raises(InvalidError, match="msgpack"):
        query(zsession, keys.admin("test", "create"), raw=b"\xc1\xc1")
    listed = admin(zsession, "test", "list")
    assert [i["name"] for i in listed["instances"]] == ["a"]


def test_admin_ops_answer_only_their_concrete_key(daemon, zsession):
    # SPEC 8: a wildcard admin query (here the one that reaches every service) is refused
    # and runs nothing; the AdminClient reaches every service on its concrete key instead.
    _create(zsession)
    for op, body in (("list", {}), ("delete", {"name": "a"})):
        with pytest.raises(InvalidError, match="concrete key") as refused:
            query(zsession, keys.admin_any(op), body)
        assert (refused.value.service, refused.value.op) == ("test", op)
    assert [i["name"] for i in admin(zsession, "test", "list")["instances"]] == ["a"]
    with AdminClient(connect=daemon.endpoint) as adm:
        assert [i["name"] for i in adm.list()] == ["a"]
        assert adm.delete("a")["deleted"] is True
    with pytest.raises(NotFoundError):
        query(zsession, keys.info("a"))


def test_the_removed_sessions_option_is_refused_naming_it(tmp_path):
    """``[service] sessions`` (two-session modes, removed) is an unknown key now: a config
    that still has it is refused at start, naming it, with the config exit code."""
    from support.daemon import free_port

    from fnc_service.daemon.cli import EXIT_CONFIG, main

    cfg = tmp_path / "svc.toml"
    cfg.write_text("[service]\nsessions = 'split-intake'\n")
    code = main(
        [
            "serve",
            "--config",
            str(cfg),
            "--data-dir",
            str(tmp_path / "data"),
            "--listen",
            f"tcp/127.0.0.1:{free_port()}",
        ]
    )
    assert code == EXIT_CONFIG
