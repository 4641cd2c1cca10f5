"""What protocol/SPEC.md promises beyond the golden vectors, checked on a real daemon:
``info`` fed back to ``create`` (preset too), int64 bounds in events, the protocol
revision in ``info`` and ``list`` and the clients' rule for a revision they do not know."""

from __future__ import annotations

import pytest
import zenoh
from support.wire import Events, admin, info, query, step_publisher, wait_for_seq, wait_until

import protocol
from clients.planner_client import PlannerClient
from fnc_service.model import Cartographer
from protocol import codec, keys, replies
from protocol.errors import InvalidError

_CREATE_FIELDS = (
    "n_features",
    "n_actions",
    "n_rewards",
    "reward_names",
    "feature_names",
    "params",
    "preset",
)


def _steps(session: zenoh.Session, name: str) -> None:
    pub = step_publisher(session, name)
    for seq, s in enumerate(([1.0, 0.0, 0.3], [0.0, 1.0, 0.6], [0.5, 0.5, 0.0])):
        pub.put(
            codec.encode(
                {"seq": seq, "sensors": s, "rewards": [float(seq)], "actions": [seq % 2, 1]}
            )
        )
    wait_for_seq(session, name, 2)


@pytest.mark.parametrize(
    "create",
    [
        {"preset": "naive-cartographer", "params": {"trace_decay_rate": 0.4}},
        {"preset": "naive-cartographer"},
        {"params": {"trace_memory": 0.4, "reward_boost": True, "storage": "sparse"}},
    ],
    ids=["preset-with-params", "preset-defaults", "paper"],
)
def test_info_fed_back_to_create_makes_the_same_model(daemon, zsession, create):
    first = admin(zsession, "test", "create", name="a", n_features=3, n_actions=2, **create)
    again = admin(zsession, "test", "create", name="b", **{k: first[k] for k in _CREATE_FIELDS})
    assert again["params"] == first["params"]
    assert again["preset"] == first["preset"]
    for name in ("a", "b"):
        _steps(zsession, name)
    assert query(zsession, keys.predict("a"), {}) == query(zsession, keys.predict("b"), {})


def test_preset_info_params_are_its_keywords_with_their_defaults(daemon, zsession):
    got = admin(
        zsession,
        "test",
        "create",
        name="a",
        n_features=2,
        n_actions=1,
        preset="naive-cartographer",
        params={"reward_update_rate": 0.25},
    )
    assert got["params"] == {
        **Cartographer.naive_cartographer_options(),
        "reward_update_rate": 0.25,
    }


def test_preset_keyword_errors_name_the_keyword_sent():
    with pytest.raises(InvalidError, match="reward_update_rate"):
        Cartographer.like_naive_cartographer(2, 1, reward_update_rate=2)
    with pytest.raises(InvalidError, match="storage"):
        Cartographer.like_naive_cartographer(2, 1, storage="paper")
    m = Cartographer.like_naive_cartographer(2, 1, storage="sparse")
    assert m.params["storage"] == "sparse"


def test_an_event_never_echoes_a_seq_outside_int64(daemon, zsession):
    admin(zsession, "test", "create", name="a", n_features=2, n_actions=1)
    with Events(zsession, keys.events("a")) as events:
        pub = step_publisher(zsession, "a")
        pub.put(codec.encode({"seq": 2**63, "sensors": [0.0, 1.0]}))
        ev = events.wait_for(lambda e: e["kind"] == "rejected")
    assert "seq" in ev["reason"]
    assert "seq" not in ev or 0 <= ev["seq"] <= 2**63 - 1, ev
    pub.put(codec.encode({"seq": 2**63 - 1, "sensors": [0.0, 1.0]}))
    assert wait_for_seq(zsession, "a", 2**63 - 1)["seq"] == 2**63 - 1


def test_info_and_list_carry_the_protocol_revision(daemon, zsession):
    created = admin(zsession, "test", "create", name="a", n_features=2, n_actions=1)
    assert created["protocol"] == protocol.PROTOCOL_REVISION
    assert info(zsession, "a")["protocol"] == protocol.PROTOCOL_REVISION
    assert admin(zsession, "test", "list")["protocol"] == protocol.PROTOCOL_REVISION
    major, minor = protocol.PROTOCOL_REVISION.split(".")
    assert (int(major), int(minor)) == (protocol.PROTOCOL_VERSION, protocol.PROTOCOL_MINOR)
    with PlannerClient("a", config=daemon.client_config()) as planner:
        assert replies.protocol_from_reply(planner.info()) == (
            protocol.PROTOCOL_VERSION,
            protocol.PROTOCOL_MINOR,
        )


_INFO = {
    "n_features": 2,
    "n_actions": 1,
    "n_rewards": 1,
    "seq": None,
    "durable_seq": None,
    "counters": {"feedback": 0},
    "feedback_stream": {"writer": "w", "next": 0, "durable": 0},
}


@pytest.mark.parametrize(
    "revision",
    [
        f"{protocol.PROTOCOL_VERSION}.{protocol.PROTOCOL_MINOR}",
        f"{protocol.PROTOCOL_VERSION}.{protocol.PROTOCOL_MINOR + 7}",
        f"{protocol.PROTOCOL_VERSION}.0",
        None,
    ],
)
def test_clients_use_a_reply_of_their_major_revision(revision):
    reply = dict(_INFO) if revision is None else {**_INFO, "protocol": revision}
    assert replies.dims_from_info(reply) == (2, 1, 1)
    assert replies.last_seq_from_info(reply) is None
    assert replies.durability_from_info(reply) is not None
    assert replies.feedback_count_from_info(reply) == 0
    assert replies.feedback_stream_from_info(reply, "w") == (0, 0, 0)


@pytest.mark.parametrize(
    "revision",
    [f"{protocol.PROTOCOL_VERSION + 1}.0", "0.9", "1", "1.x", "v1.1", 1.1, 2, "", " 1.1"],
)
def test_clients_refuse_a_reply_of_another_major_or_malformed_revision(revision):
    reply = {**_INFO, "protocol": revision}
    readers = (
        replies.dims_from_info,
        replies.last_seq_from_info,
        replies.durability_from_info,
        replies.feedback_count_from_info,
        lambda r: replies.feedback_stream_from_info(r, "w"),
    )
    for read in readers:
        with pytest.raises(protocol.ProtocolVersionError, match="protocol") as err:
            read(reply)
        assert repr(revision)[:20] in str(err.value) or str(revision) in str(err.value)


def test_nil_fields_mean_absent(daemon, zsession):
    """SPEC 1: an optional field set to nil is the field left out."""
    created = admin(
        zsession,
        "test",
        "create",
        name="a",
        n_features=2,
        n_actions=1,
        reward_names=None,
        preset=None,
        max_model_bytes=None,
    )
    assert created["reward_names"] == ["0"] and created["preset"] is None
    pub = step_publisher(zsession, "a")
    pub.put(
        codec.encode(
            {
                "seq": 0,
                "sensors": [1.0, 0.0],
                "rewards": None,
                "actions": None,
                "writer": None,
                "n": None,
            }
        )
    )
    pub.put(codec.encode({"seq": 0, "sensors": None, "rewards": None, "actions": [1]}))
    wait_for_seq(zsession, "a", 0)
    rewards = zsession.declare_publisher(keys.reward("a"))
    rewards.put(
        codec.encode(
            {"channel": 0, "value": 1.0, "source": None, "writer": None, "n": None, "at_seq": None}
        )
    )
    wait_until(lambda: info(zsession, "a")["counters"]["feedback"] == 1, what="reward")
    got = info(zsession, "a")
    assert (got["pending"], got["counters"]["actions"], got["counters"]["rejected"]) == (
        False,
        1,
        0,
    )
    assert got["writer"] is None
    nil = {"sensors": None, "min_seq": None, "outcomes": None, "timeout_ms": None}
    assert query(zsession, keys.predict("a"), nil) == query(zsession, keys.predict("a"), {})
    assert query(zsession, keys.info("a"), {"writer": None})["counters"] == got["counters"]
    snaps = admin(zsession, "test", "snapshot", name=None)["snapshots"]
    assert [s["name"] for s in snaps] == ["a"]
    with Events(zsession, keys.events("a")) as events:
        pub.put(b"\xc0")  # a step must be a map: nil is not {}
        ev = events.wait_for(lambda e: e["kind"] == "rejected")
    assert "map" in ev["reason"]


def test_clients_refuse_a_service_of_another_major(daemon, zsession):
    """A second, real Zenoh session answers like a service of the next major (instance
    ``v2``, service ``v2svc``): every client refuses it with ProtocolVersionError, and
    still works with the real daemon."""
    from clients.admin import AdminClient
    from clients.agent import AgentClient
    from clients.feedback import FeedbackClient

    other = f"{protocol.PROTOCOL_VERSION + 1}.0"
    body = {
        **_INFO,
        "service": "v2svc",
        "protocol": other,
        "name": "v2",
        "pending": False,
        "next_n": 0,
    }

    def answer(query: zenoh.Query) -> None:
        query.reply(str(query.key_expr), codec.encode(body))

    def answer_list(query: zenoh.Query) -> None:
        query.reply(
            str(query.key_expr),
            codec.encode({"service": "v2svc", "prefix": "fnc", "protocol": other, "instances": []}),
        )

    with zenoh.open(daemon.client_config()) as fake:
        q1 = fake.declare_queryable(keys.info("v2"), answer)
        q2 = fake.declare_queryable(keys.admin("v2svc", "list"), answer_list)
        token = fake.liveliness().declare_token(keys.live_service("v2svc"))  # found by fnc list
        try:
            wait_until(
                lambda: any(r.ok is not None for r in zsession.get(keys.info("v2"), timeout=1.0)),
                what="the fake service's queryable",
            )
            with (
                PlannerClient("v2", config=daemon.client_config()) as planner,
                pytest.raises(protocol.ProtocolVersionError, match=other),
            ):
                planner.info()
            with pytest.raises(protocol.ProtocolVersionError, match=other):
                AgentClient("v2", connect=daemon.endpoint).close()
            with pytest.raises(protocol.ProtocolVersionError, match=other):
                FeedbackClient("v2", connect=daemon.endpoint).close()
            with AdminClient(config=daemon.client_config()) as adm:
                with pytest.raises(protocol.ProtocolVersionError, match=other):
                    adm.info("v2")
                with pytest.raises(protocol.ProtocolVersionError, match=other):
                    adm.list()
            with AdminClient(config=daemon.client_config(), service="test") as adm:
                assert (
                    adm.create("a", n_features=2, n_actions=1)["protocol"]
                    == protocol.PROTOCOL_REVISION
                )
                assert [i["name"] for i in adm.list()] == ["a"]
        finally:
            q1.undeclare()
            q2.undeclare()
            token.undeclare()
