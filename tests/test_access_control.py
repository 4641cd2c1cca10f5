"""The ``deploy/secure`` example against the real daemon: TLS, passwords, roles.

The daemon runs with the shipped ``router.json5`` (and, in the last tests,
``router-mtls.json5``), changed only in port, file paths and passwords. Every
client session is built from the shipped ``client-<role>.json5`` through
``clients.config``. Certificates are generated at test time by the shipped
``gen-certs.sh``.

Zenoh denies silently: a refused put is dropped, a refused query gets no reply.
So every refusal is shown by the absence of its effect next to a positive
control in the same test: an allowed message sent after the refused one whose
effect does arrive (then a short grace period for the refused one to show up),
or the same query answered for a role that may ask it.
"""

from __future__ import annotations

import json
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
import zenoh
from support.daemon import Daemon
from support.secure import (
    DEPLOY_DIR,
    SecureSetup,
    make_certs,
    openssl_available,
    start_secure_daemon,
)
from support.wire import Events, admin, info, query, query_replies, step_publisher, wait_until

from clients.admin import AdminClient
from clients.agent import AgentClient
from clients.feedback import FeedbackClient
from clients.planner_client import PlannerClient
from protocol import codec, keys, messages

pytestmark = pytest.mark.skipif(
    not openssl_available(), reason="the openssl CLI is needed to generate test certificates"
)

SERVICE_ID = "secure"
AGENT_INSTANCE = "demo"  # the instance router.json5 lets agent-1 and feedback-1 teach
OTHER_INSTANCE = "spare"  # one they may not teach
M, N = 4, 2
# How long a refused message gets to show an effect after its control has shown its own.
GRACE = 0.5
NO_REPLY_TIMEOUT = 1.0  # a denied query ends at once; this only bounds a wrongly allowed one
WAIT = 10.0  # for an allowed effect to show (the machine is shared and may be busy)


@dataclass
class Env:
    setup: SecureSetup
    daemon: Daemon
    sessions: dict[str, zenoh.Session]

    def __getitem__(self, role: str) -> zenoh.Session:
        return self.sessions[role]

    def info(self, name: str = AGENT_INSTANCE) -> dict:
        return info(self["admin"], name)

    def next_seq(self) -> int:
        last = self.info()["seq"]
        return 0 if last is None else last + 1


def _step(seq: int, *, bad: bool = False) -> bytes:
    sensors = [0.25] * (M + 1 if bad else M)
    return codec.encode(messages.step_to_wire(seq, sensors=sensors, rewards=[0.5], actions=[1, 0]))


def _reward(value: float = 1.0) -> bytes:
    return codec.encode(messages.reward_to_wire(0, value, source="test"))


def _create(session: zenoh.Session, name: str) -> dict:
    return admin(session, SERVICE_ID, "create", name=name, n_features=M, n_actions=N, n_rewards=1)


def _listed(session: zenoh.Session) -> set[str]:
    return {i["name"] for i in admin(session, SERVICE_ID, "list")["instances"]}


def _no_replies(session: zenoh.Session, key: str, body: dict | None = None) -> list:
    payload = None if body is None else codec.encode(body)
    return query_replies(session, key, payload, timeout=NO_REPLY_TIMEOUT)


def _open_all(setup: SecureSetup) -> dict[str, zenoh.Session]:
    sessions: dict[str, zenoh.Session] = {}
    try:
        for role in ("admin", "agent", "feedback", "planner"):
            sessions[role] = zenoh.open(setup.client(role))
    except BaseException:
        for s in sessions.values():
            s.close()
        raise
    return sessions


@pytest.fixture(scope="module")
def env(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Env]:
    root = tmp_path_factory.mktemp("secure")
    setup = SecureSetup.create(root, router_file="router.json5")
    daemon = start_secure_daemon(setup, root / "data", service_id=SERVICE_ID)
    try:
        sessions = _open_all(setup)
        try:
            for name in (AGENT_INSTANCE, OTHER_INSTANCE):
                _create(sessions["admin"], name)
            yield Env(setup, daemon, sessions)
        finally:
            for s in sessions.values():
                s.close()
    finally:
        if daemon.running:
            daemon.stop()


def _learn_one(env: Env) -> int:
    """Positive control: one agent step, waited for until ``info`` shows it."""
    seq = env.next_seq()
    pub = step_publisher(env["agent"], AGENT_INSTANCE)
    try:
        wait_until(
            lambda: pub.matching_status.matching,
            timeout=WAIT,
            what="agent publisher matched by the service's step subscriber",
        )
        pub.put(_step(seq))
    finally:
        pub.undeclare()
    wait_until(lambda: env.info()["seq"] == seq, timeout=WAIT, what=f"agent step {seq}")
    return seq


def _settled(env: Env, name: str = AGENT_INSTANCE) -> dict:
    time.sleep(GRACE)
    return env.info(name)


# --------------------------------------------------------------------------- admin


def test_admin_creates_lists_and_snapshots_and_no_other_role_can(env: Env) -> None:
    adm = env["admin"]
    assert _create(adm, "extra")["name"] == "extra"
    for role in ("agent", "feedback", "planner"):
        s = env[role]
        assert _no_replies(s, keys.admin(SERVICE_ID, "list")) == [], role
        assert _no_replies(s, keys.admin_any("list")) == [], role
        assert (
            _no_replies(
                s,
                keys.admin(SERVICE_ID, "create"),
                {"name": f"by-{role}", "n_features": M, "n_actions": N},
            )
            == []
        ), role
        assert _no_replies(s, keys.admin(SERVICE_ID, "delete"), {"name": "extra"}) == [], role
        assert _no_replies(s, keys.admin(SERVICE_ID, "snapshot"), {}) == [], role
    # Control: the same queries from admin are answered, and nothing they asked happened.
    assert _listed(adm) == {AGENT_INSTANCE, OTHER_INSTANCE, "extra"}
    assert admin(adm, SERVICE_ID, "snapshot")["service"] == SERVICE_ID
    assert len(query_replies(adm, keys.admin_any("list"))) == 1
    assert admin(adm, SERVICE_ID, "delete", name="extra")["deleted"] is True
    assert _listed(adm) == {AGENT_INSTANCE, OTHER_INSTANCE}


# --------------------------------------------------------------------------- agent


def test_agent_steps_are_learned_and_its_events_reach_it(env: Env) -> None:
    before = env.info()["counters"]["steps"]
    seq = _learn_one(env)
    after = env.info()
    assert after["seq"] == seq and after["counters"]["steps"] == before + 1
    # The planner sees what the agent taught; the agent may read its instance too.
    pred = query(env["planner"], keys.predict(AGENT_INSTANCE), {})
    assert pred["seq"] == seq and len(pred["rewards"]) == N + 2
    assert query(env["agent"], keys.info(AGENT_INSTANCE))["seq"] == seq
    # A malformed step is rejected with an event, which the agent may subscribe to.
    with Events(env["agent"], keys.events(AGENT_INSTANCE)) as events:
        time.sleep(0.2)  # let the subscriber declaration reach the router
        env["agent"].put(keys.step(AGENT_INSTANCE), _step(env.next_seq(), bad=True))
        events.wait_for(lambda e: e.get("kind") == "rejected")


def test_agent_cannot_teach_other_instances_nor_impersonate_the_service(env: Env) -> None:
    agent, adm = env["agent"], env["admin"]
    spare0, demo0 = env.info(OTHER_INSTANCE), env.info()
    # Refused: another instance's steps, a fake event, a fake liveliness token, a
    # fake predict queryable.
    agent.put(keys.step(OTHER_INSTANCE), _step(10**6))
    fake_token = agent.liveliness().declare_token(keys.live_instance("ghost"))
    fake_q = agent.declare_queryable(
        keys.predict(AGENT_INSTANCE), lambda q: q.reply(q.key_expr, b"fake")
    )
    with Events(adm, keys.events(AGENT_INSTANCE)) as events:
        time.sleep(0.2)
        agent.put(
            keys.events(AGENT_INSTANCE),
            codec.encode(messages.event_to_wire("rejected", "forged by the agent")),
        )
        # Controls: a real step is learned, a real rejection event reaches the admin.
        seq = _learn_one(env)
        agent.put(keys.step(AGENT_INSTANCE), _step(env.next_seq(), bad=True))
        events.wait_for(lambda e: e.get("kind") == "rejected")
        time.sleep(GRACE)
        assert not any("forged" in str(e.get("reason")) for e in events.items), events.items
    try:
        demo1, spare1 = env.info(), _settled(env, OTHER_INSTANCE)
        assert spare1["counters"] == spare0["counters"] and spare1["seq"] == spare0["seq"]
        assert demo1["seq"] == seq
        assert demo1["counters"]["steps"] == demo0["counters"]["steps"] + 1
        assert demo1["counters"]["duplicates"] == demo0["counters"]["duplicates"]
        live = {
            str(r.ok.key_expr)
            for r in adm.liveliness().get(keys.live_all(), timeout=2)
            if r.ok is not None
        }
        assert keys.live_service(SERVICE_ID) in live, live  # control
        assert keys.live_instance(AGENT_INSTANCE) in live, live
        assert keys.live_instance("ghost") not in live, live
        # Nor read other instances (control: the admin does, above).
        assert _no_replies(agent, keys.info(OTHER_INSTANCE)) == []
        # Exactly one answer, the daemon's: query() fails on two replies or a fake body.
        assert query(env["planner"], keys.predict(AGENT_INSTANCE), {})["seq"] == seq
    finally:
        fake_token.undeclare()
        fake_q.undeclare()


# --------------------------------------------------------------------------- feedback


def test_feedback_reward_arrives_but_its_step_and_predict_are_refused(env: Env) -> None:
    fb = env["feedback"]
    before = env.info()
    fb.put(keys.step(AGENT_INSTANCE), _step(10**7))  # refused
    fb.put(keys.reward(AGENT_INSTANCE), _reward())  # control, same session, sent after
    wait_until(
        lambda: env.info()["counters"]["feedback"] == before["counters"]["feedback"] + 1,
        timeout=WAIT,
        what="feedback reward applied",
    )
    after = _settled(env)
    assert after["seq"] == before["seq"]
    for counter in ("steps", "duplicates", "rejected"):
        assert after["counters"][counter] == before["counters"][counter], counter
    assert after["counters"]["feedback"] == before["counters"]["feedback"] + 1
    # It may read info (FeedbackClient needs it), not predictions (control: planner).
    assert query(fb, keys.info(AGENT_INSTANCE))["name"] == AGENT_INSTANCE
    assert _no_replies(fb, keys.predict(AGENT_INSTANCE), {}) == []
    assert query(env["planner"], keys.predict(AGENT_INSTANCE), {})["seq"] == after["seq"]
    # Nor another instance's info or rewards (control: admin reads it).
    spare = env.info(OTHER_INSTANCE)
    fb.put(keys.reward(OTHER_INSTANCE), _reward())
    assert _no_replies(fb, keys.info(OTHER_INSTANCE)) == []
    assert _settled(env, OTHER_INSTANCE)["counters"] == spare["counters"]


# --------------------------------------------------------------------------- planner


def test_planner_predicts_but_cannot_teach_or_administer(env: Env) -> None:
    pl = env["planner"]
    pred = query(pl, keys.predict(AGENT_INSTANCE), {"sensors": [1.0, 0.0, 0.0, 0.0]})
    assert len(pred["rewards"]) == N + 2 and len(pred["uncertainties"]) == N + 2
    before = env.info()
    pl.put(keys.step(AGENT_INSTANCE), _step(10**8))  # refused
    pl.put(keys.reward(AGENT_INSTANCE), _reward(-1.0))  # refused
    # Controls: the roles that may teach do, after the planner tried.
    seq = _learn_one(env)
    env["feedback"].put(keys.reward(AGENT_INSTANCE), _reward())
    wait_until(
        lambda: env.info()["counters"]["feedback"] == before["counters"]["feedback"] + 1,
        timeout=WAIT,
        what="feedback reward applied",
    )
    after = _settled(env)
    assert after["seq"] == seq
    assert after["counters"]["steps"] == before["counters"]["steps"] + 1
    assert after["counters"]["feedback"] == before["counters"]["feedback"] + 1
    assert after["counters"]["duplicates"] == before["counters"]["duplicates"]
    assert _no_replies(pl, keys.admin(SERVICE_ID, "list")) == []
    assert len(query_replies(env["admin"], keys.admin(SERVICE_ID, "list"))) == 1  # control


# --------------------------------------------------------------------------- real clients


def test_the_real_clients_work_with_their_role_configs(env: Env) -> None:
    """AgentClient, FeedbackClient, PlannerClient and AdminClient need more than the
    raw operations above (info at start, events, matching listeners, liveliness):
    with the shipped role configs each must still do its job."""
    setup = env.setup
    before = env.info()
    with AdminClient(service=SERVICE_ID, config=setup.client("admin")) as adm:
        assert SERVICE_ID in adm.services()
        assert adm.info(AGENT_INSTANCE)["name"] == AGENT_INSTANCE
    with AgentClient(AGENT_INSTANCE, config=setup.client("agent")) as agent:
        seq = agent.step([0.5] * M, [1.0], [0, 1])
        agent.flush(timeout=10)
    with FeedbackClient(AGENT_INSTANCE, config=setup.client("feedback")) as fb:
        fb.send(-1.0)
    with PlannerClient(AGENT_INSTANCE, config=setup.client("planner")) as planner:
        wait_until(
            lambda: planner.info()["counters"]["feedback"] == before["counters"]["feedback"] + 1,
            timeout=WAIT,
            what="feedback applied",
        )
        pred = planner.predict()
        assert pred.rewards.shape == (N + 2,)
    after = env.info()
    assert after["seq"] == seq
    assert after["counters"]["steps"] == before["counters"]["steps"] + 1


def test_router_configs_listen_on_tls_only() -> None:
    for name in ("router.json5", "router-mtls.json5"):
        conf = zenoh.Config.from_file(str(DEPLOY_DIR / name))
        endpoints = json.loads(conf.get_json("listen/endpoints"))
        assert endpoints and all(e.startswith("tls/") for e in endpoints), (name, endpoints)


# --------------------------------------------------------------------------- authentication


@pytest.mark.parametrize(
    "how", ["wrong password", "no credentials", "unknown user", "plain tcp", "untrusted CA"]
)
def test_unauthenticated_clients_are_refused_at_open(env: Env, how: str, tmp_path: Path) -> None:
    setup = env.setup
    if how == "wrong password":
        conf = setup.client("agent", password="not-" + setup.passwords["agent-1"])
    elif how == "no credentials":
        conf = setup.client("agent", credentials=False)
    elif how == "unknown user":
        conf = setup.client("agent")
        conf.insert_json5("transport/auth/usrpwd/user", '"mallory"')
    elif how == "plain tcp":
        conf = setup.client("agent", endpoint=f"tcp/127.0.0.1:{setup.port}")
    else:
        other = make_certs(tmp_path / "other-ca")
        conf = setup.client("agent", ca=other / "ca.pem")
    with pytest.raises(zenoh.ZError):
        zenoh.open(conf).close()
    # Control: the right configuration opens (and is served) in the same test.
    with zenoh.open(setup.client("agent")) as ok:
        assert query(ok, keys.info(AGENT_INSTANCE))["name"] == AGENT_INSTANCE


# --------------------------------------------------------------------------- mTLS


def test_mtls_config_has_the_same_rules_and_policies() -> None:
    def acl(name: str) -> dict:
        conf = zenoh.Config.from_file(str(DEPLOY_DIR / name))
        return json.loads(conf.get_json("access_control"))

    plain, mtls = acl("router.json5"), acl("router-mtls.json5")
    assert plain["rules"] == mtls["rules"]
    assert plain["policies"] == mtls["policies"]
    assert plain["default_permission"] == mtls["default_permission"] == "deny"
    assert [s["id"] for s in plain["subjects"]] == [s["id"] for s in mtls["subjects"]]


def test_mtls_needs_the_roles_own_certificate_and_password(tmp_path: Path) -> None:
    setup = SecureSetup.create(tmp_path, router_file="router-mtls.json5")
    assert setup.mtls
    daemon = start_secure_daemon(setup, tmp_path / "data", service_id=SERVICE_ID)
    try:
        with pytest.raises(zenoh.ZError):  # no client certificate at all
            zenoh.open(setup.client("agent", client_cert=False)).close()
        with (
            zenoh.open(setup.client("admin")) as adm,
            zenoh.open(setup.client("agent")) as agent,
            zenoh.open(setup.client("agent", cert_of="planner")) as mixed,
        ):
            admin(
                adm,
                SERVICE_ID,
                "create",
                name=AGENT_INSTANCE,
                n_features=M,
                n_actions=N,
                n_rewards=1,
            )
            # Refused: agent-1's password with planner-1's certificate matches no subject.
            mixed.put(keys.step(AGENT_INSTANCE), _step(10**6))
            assert _no_replies(mixed, keys.info(AGENT_INSTANCE)) == []
            # Control: the agent's own certificate and password teach.
            pub = step_publisher(agent, AGENT_INSTANCE)
            wait_until(lambda: pub.matching_status.matching, timeout=WAIT, what="agent matched")
            pub.put(_step(1))
            wait_until(
                lambda: info(adm, AGENT_INSTANCE)["seq"] == 1, timeout=WAIT, what="agent step 1"
            )
            time.sleep(GRACE)
            got = info(adm, AGENT_INSTANCE)
            assert got["seq"] == 1 and got["counters"]["steps"] == 1
            assert got["counters"]["duplicates"] == 0
    finally:
        if daemon.running:
            daemon.stop()
