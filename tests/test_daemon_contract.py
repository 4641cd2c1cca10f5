"""Protocol holes of issue 9 section 2, against a real daemon over real Zenoh sessions.

Admin ops answer only their concrete key, names match whole strings, create dimensions
are strict integers, every error reply names the service and the op, queries on keys
that take none are answered, info shows no server paths, and a service that does not
host a name stays silent while another service shares its prefix.
"""

from __future__ import annotations

import numpy as np
import pytest
import zenoh
from support.daemon import SharedDaemon, start_daemon
from support.wire import admin, info, query, query_replies, wait_until

from clients import AdminClient, AgentClient
from fnc_service.model import Cartographer
from protocol import codec, keys
from protocol.errors import InvalidError, NotFoundError, error_from_wire

M, N = 3, 2


@pytest.fixture(scope="module")
def _shared(tmp_path_factory):
    shared = SharedDaemon(tmp_path_factory.mktemp("contract"))
    try:
        yield shared
    finally:
        shared.close()


@pytest.fixture
def daemon(_shared):
    """This module's tests leave their daemon running: one daemon serves them all, clean
    (no instance, no directory) before each (support/daemon.py, SharedDaemon)."""
    d = _shared.get()
    try:
        yield d
    finally:
        _shared.after()


def _create(session, name: str = "a", service: str = "test") -> dict:
    return admin(session, service, "create", name=name, n_features=M, n_actions=N)


def _errors(replies: list[zenoh.Reply]) -> list[dict]:
    """The decoded error payloads of ``replies`` (an ok reply fails the test)."""
    out = []
    for r in replies:
        assert r.ok is None, f"unexpected ok reply on {r.ok.key_expr}"
        out.append(codec.decode(r.err.payload.to_bytes()))
    return out


def _state(session) -> tuple[list, dict]:
    listed = admin(session, "test", "list")["instances"]
    return [(i["name"], i["seq"]) for i in listed], info(session, "a")["last_snapshot"]


WILDCARD_ADMIN = [
    ("fnc/@admin/test/*", {"name": "a"}),
    ("fnc/@admin/*/*", {"name": "b", "n_features": M, "n_actions": N}),
    ("fnc/@admin/**", {}),
    ("fnc/@admin/*/delete", {"name": "a"}),
    ("fnc/@admin/*/create", {"name": "b", "n_features": M, "n_actions": N}),
    ("fnc/@admin/*/snapshot", {}),
    ("fnc/@admin/*/list", {}),
    ("fnc/@admin/test/**", {"name": "a"}),
]


@pytest.mark.parametrize("key,body", WILDCARD_ADMIN, ids=[k for k, _ in WILDCARD_ADMIN])
def test_admin_query_on_a_wildcard_key_is_refused_and_changes_nothing(daemon, zsession, key, body):
    _create(zsession)
    before = _state(zsession)
    errs = _errors(query_replies(zsession, key, codec.encode(body)))
    assert errs, f"no reply on {key}"
    for e in errs:
        assert e["error"] == "invalid", e
        assert e["service"] == "test"
        assert "fnc/@admin/test/<op>" in e["message"] or "concrete" in e["message"], e
    assert _state(zsession) == before
    assert not (daemon.data_dir / "b").exists()


def test_unknown_admin_op_is_answered_invalid_naming_the_ops(daemon, zsession):
    (err,) = _errors(query_replies(zsession, "fnc/@admin/test/frobnicate"))
    assert err["error"] == "invalid" and err["service"] == "test" and err["op"] == "frobnicate"
    for op in keys.ADMIN_OPS:
        assert op in err["message"]


@pytest.mark.parametrize("key", ["fnc/a/step", "fnc/a/reward", "fnc/a/events", "fnc/@events/test"])
def test_query_on_a_put_only_key_is_answered_invalid_naming_what_to_query(daemon, zsession, key):
    _create(zsession)
    (err,) = _errors(query_replies(zsession, key))
    assert err["error"] == "invalid" and err["service"] == "test", err
    assert "predict" in err["message"] and "info" in err["message"], err


@pytest.mark.parametrize("name", ["abc\n", "abc\r\n", "\nabc", "ab\nc"])
def test_a_name_with_a_newline_is_refused_everywhere(daemon, zsession, name):
    with pytest.raises(InvalidError, match="name"):
        keys.validate_name(name)
    with pytest.raises(InvalidError, match="name"):
        admin(zsession, "test", "create", name=name, n_features=M, n_actions=N)
    assert admin(zsession, "test", "list")["instances"] == []
    assert sorted(p.name for p in daemon.data_dir.iterdir() if p.is_dir()) == []


@pytest.mark.parametrize("field", ["n_features", "n_actions", "n_rewards"])
@pytest.mark.parametrize("value", [True, "3", 1.0, 2.0])
def test_create_refuses_dimensions_that_are_not_integers(daemon, zsession, field, value):
    body = {"name": "a", "n_features": M, "n_actions": N, field: value}
    with pytest.raises(InvalidError, match=field):
        query(zsession, keys.admin("test", "create"), body)
    assert admin(zsession, "test", "list")["instances"] == []


def test_error_replies_to_wildcard_queries_name_the_service_and_the_op(daemon, zsession):
    _create(zsession)
    for key, op in (
        ("fnc/*/predict", "predict"),
        ("fnc/*/info", "info"),
        ("fnc/@admin/*/list", "list"),
    ):
        (err,) = _errors(query_replies(zsession, key))
        assert (err["service"], err["op"]) == ("test", op), err
    # A concrete query's error names them too, and the client keeps them.
    (raw,) = _errors(query_replies(zsession, keys.predict("a"), codec.encode({"x": 1})))
    assert (raw["service"], raw["op"]) == ("test", "predict")
    rebuilt = error_from_wire(raw)
    assert (rebuilt.service, rebuilt.op) == ("test", "predict")


def _strings(obj) -> list[str]:
    if isinstance(obj, str):
        return [obj]
    if isinstance(obj, dict):
        return [s for v in obj.values() for s in _strings(v)] + list(obj)
    if isinstance(obj, list):
        return [s for v in obj for s in _strings(v)]
    return []


def test_info_shows_no_server_paths_but_admin_replies_do(daemon, zsession):
    created = _create(zsession)
    snap = admin(zsession, "test", "snapshot", name="a")["snapshots"][0]
    root = str(daemon.data_dir.resolve())
    assert snap["path"].startswith(root)  # the admin reply keeps the path
    assert created["last_snapshot"]["path"].startswith(root)
    public = info(zsession, "a")
    assert public["last_snapshot"]["generation"] == snap["generation"]
    assert "path" not in public["last_snapshot"]
    leaked = [s for s in _strings(public) if root in s or str(daemon.data_dir) in s]
    assert leaked == []


def _fabric(tmp_path, cfg_a: str = "", cfg_b: str = ""):
    """Service A (a router) and B (connected to A) on one prefix."""
    fa, fb = tmp_path / "a.toml", tmp_path / "b.toml"
    fa.write_text(cfg_a)
    fb.write_text(cfg_b)
    a = start_daemon(tmp_path / "data-a", service_id="A", config_file=fa)
    try:
        b = start_daemon(
            tmp_path / "data-b",
            service_id="B",
            config_file=fb,
            extra_args=["--connect", a.endpoint],
        )
    except BaseException:
        a.stop()
        raise
    return a, b


def test_a_service_that_does_not_host_a_name_stays_silent_beside_another(tmp_path):
    a, b = _fabric(tmp_path)
    try:
        with zenoh.open(a.client_config()) as s:
            _create(s, "on-b", service="B")
            # A logs when it sees B's service token; from then on it is silent for B's names.
            wait_until(lambda: "other service on prefix fnc: B" in a.log(), what="A sees B")
            replies = query_replies(s, keys.info("on-b"))
            assert len(replies) == 1 and replies[0].ok is not None
            assert codec.decode(replies[0].ok.payload.to_bytes())["service"] == "B"
            # Default consolidation (what a raw client uses) gets the real answer too.
            got = list(s.get(keys.info("on-b"), timeout=5.0))
            assert [r.ok is not None for r in got] == [True]
            # A name nobody hosts: no reply at all (the client calls that unreachable).
            assert query_replies(s, keys.info("ghost"), timeout=2.0) == []
    finally:
        b.stop()
        a.stop()


def test_serve_unknown_true_answers_not_found_even_beside_another_service(tmp_path):
    a, b = _fabric(tmp_path, cfg_a="[service]\nserve_unknown = true\n")
    try:
        with zenoh.open(b.client_config()) as s:
            wait_until(lambda: "other service on prefix fnc: B" in a.log(), what="A sees B")
            with pytest.raises(NotFoundError, match="ghost"):
                query(s, keys.info("ghost"))
    finally:
        b.stop()
        a.stop()


def test_a_lone_service_answers_not_found_for_names_it_does_not_host(daemon, zsession):
    with pytest.raises(NotFoundError, match="ghost"):
        query(zsession, keys.info("ghost"))


def test_admin_client_takes_numpy_integers_and_scalars(daemon):
    with AdminClient(connect=daemon.endpoint) as adm:
        made = adm.create(
            "np",
            n_features=np.int64(M),
            n_actions=np.int32(N),
            n_rewards=np.uint8(1),
            params={"learning_rate": np.float32(0.25)},
        )
        assert (made["n_features"], made["n_actions"], made["n_rewards"]) == (M, N, 1)
        assert made["params"]["learning_rate"] == pytest.approx(0.25)
        with pytest.raises(InvalidError, match="n_features"):
            adm.create("np2", n_features=3.0, n_actions=N)


def test_agent_client_takes_a_scalar_reward_for_one_channel(daemon):
    with AdminClient(connect=daemon.endpoint) as adm:
        adm.create("one", n_features=M, n_actions=N)
        adm.create("two", n_features=M, n_actions=N, n_rewards=2)
    ref = Cartographer(n_features=M, n_actions=N)
    with AgentClient("one", connect=daemon.endpoint) as agent:
        agent.step([1.0, 0.0, 0.5], 1.0, [1, 0])
        agent.observe([0.0, 1.0, 0.5], np.float64(-0.5))
        agent.act([0, 1])
        agent.flush()
        got = agent.predict()
    for sv, r, a in (([1.0, 0.0, 0.5], [1.0], [1, 0]), ([0.0, 1.0, 0.5], [-0.5], [0, 1])):
        ref.observe(sv, r)
        ref.act(a)
    np.testing.assert_array_equal(got.rewards, ref.predict().rewards)
    with AgentClient("two", connect=daemon.endpoint) as agent:
        with pytest.raises(InvalidError, match="rewards"):
            agent.step([1.0, 0.0, 0.5], 1.0, [1, 0])
