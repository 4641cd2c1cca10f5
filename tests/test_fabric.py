"""A fabric of daemons (issue 13, SPEC 8.2): one namespace over several services.

Three real daemons on loopback: A listens, B and C connect to A (Zenoh routers mesh).
A client connected to any of them reaches every instance by name with the same keys;
``list`` shows each instance with the service hosting it; ``services`` their load;
names are unique across the fabric, also when two creates of one name race on two
daemons (exactly one instance and one ``exists``, every time); ``create`` without a
service goes to the service with the fewest model bytes.
"""

from __future__ import annotations

import concurrent.futures
import json
import os
import signal
import time
from collections import Counter

import numpy as np
import pytest
import zenoh
from support.daemon import start_daemon
from support.wire import step_publisher, wait_until

from clients import AdminClient, AgentClient, PlannerClient
from clients.admin_cli import main as fnc_main
from protocol import codec
from protocol.errors import ExistsError, FncError, InvalidError, NotFoundError, NotReadyError
from protocol.messages import step_to_wire

SETTLE_MS = 100  # create_settle_ms of these daemons (loopback: tokens travel in ~ms)


@pytest.fixture(scope="module")
def fabric(tmp_path_factory):
    root = tmp_path_factory.mktemp("fabric")
    config = root / "fnc.toml"
    config.write_text(f"[service]\ncreate_settle_ms = {SETTLE_MS}\n")
    started = []
    try:
        a = start_daemon(root / "a", service_id="A", config_file=config)
        started.append(a)
        for sid in ("B", "C"):
            started.append(
                start_daemon(
                    root / sid.lower(),
                    service_id=sid,
                    config_file=config,
                    extra_args=["--connect", a.endpoint],
                )
            )
        with AdminClient(connect=a.endpoint) as adm:
            wait_until(lambda: adm.services() == ["A", "B", "C"], what="three services")
        for d in started:  # each has seen the other two (they stay silent for their names)
            wait_until(lambda d=d: d.log().count("other service on prefix") >= 2, what="peers")
        yield {d.service_id: d for d in started}
    finally:
        for d in started:
            if d.running:
                d.stop()


def test_a_client_on_any_daemon_reaches_every_instance_and_list_names_its_host(fabric, capsys):
    a, c = fabric["A"], fabric["C"]
    with AdminClient(connect=a.endpoint, service="C") as on_c:
        on_c.create("far", n_features=4, n_actions=2)
    rng = np.random.default_rng(0)
    with AgentClient("far", connect=a.endpoint) as agent:  # connected to A, the host is C
        for _ in range(200):
            agent.step(rng.random(4), [float(rng.random())], [1, 0])
        agent.flush()
    with PlannerClient("far", connect=fabric["B"].endpoint) as planner:
        p = planner.predict(min_seq=199)
        assert p.seq == 199 and p.rewards.shape == (4,)
        assert planner.info()["service"] == "C"
    with AdminClient(connect=c.endpoint) as adm:
        hosts = {i["name"]: i["service"] for i in adm.list()}
        assert hosts["far"] == "C"
        load = {e["service"]: e["load"] for e in adm.services_load()}
    assert set(load) == {"A", "B", "C"}
    assert load["C"]["instances"] >= 1 and load["C"]["model_bytes"] > 0
    assert all(v["steps_per_s"] >= 0 for v in load.values())
    assert fnc_main(["--connect", a.endpoint, "services"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0].split() == ["SERVICE", "INSTANCES", "MODEL", "BYTES", "STEPS/S", "PROTOCOL"]
    assert [line.split()[0] for line in out[1:]] == ["A", "B", "C"]
    assert fnc_main(["--connect", a.endpoint, "--json", "list"]) == 0
    listed = json.loads(capsys.readouterr().out)
    assert {"name": "far", "service": "C"}.items() <= next(
        i for i in listed if i["name"] == "far"
    ).items()


def test_create_refuses_a_name_that_another_service_hosts(fabric):
    a = fabric["A"]
    with AdminClient(connect=a.endpoint, service="C") as on_c:
        on_c.create("taken", n_features=2, n_actions=1)
    for sid in ("A", "B"):
        with AdminClient(connect=a.endpoint, service=sid) as adm:
            with pytest.raises(ExistsError, match=r"'taken' exists on another service.*'C'"):
                adm.create("taken", n_features=2, n_actions=1)
    with AdminClient(connect=a.endpoint) as adm:
        assert [i["service"] for i in adm.list() if i["name"] == "taken"] == ["C"]
        # The same holds for the other ops that make a name: fork and import.
        with AdminClient(connect=a.endpoint, service="B") as on_b:
            on_b.create("src", n_features=2, n_actions=1)
            with pytest.raises(ExistsError, match="exists on another service"):
                on_b.fork("src", "taken")
        data = adm.export("taken")
        with pytest.raises(ExistsError, match="exists on another service"):
            AdminClient(connect=a.endpoint, service="A").import_("taken", data)


def test_two_simultaneous_creates_of_one_name_end_with_exactly_one_instance(fabric):
    a, b = fabric["A"], fabric["B"]
    rounds = 100
    clients = {sid: AdminClient(connect=fabric[sid].endpoint, service=sid) for sid in ("A", "B")}

    def create(sid: str, name: str) -> str:
        try:
            clients[sid].create(name, n_features=2, n_actions=1)
        except ExistsError:
            return "exists"
        return "created"

    try:
        with concurrent.futures.ThreadPoolExecutor(max_workers=16) as pool:
            futures = {
                f"race{i}": (
                    pool.submit(create, "A", f"race{i}"),
                    pool.submit(create, "B", f"race{i}"),
                )
                for i in range(rounds)
            }
            results = {name: sorted(f.result() for f in pair) for name, pair in futures.items()}
    finally:
        for c in clients.values():
            c.close()
    assert all(r == ["created", "exists"] for r in results.values()), {
        n: r for n, r in results.items() if r != ["created", "exists"]
    }
    with AdminClient(connect=a.endpoint) as adm:
        hosted = [i for i in adm.list() if i["name"].startswith("race")]
    assert len(hosted) == rounds and len({i["name"] for i in hosted}) == rounds
    # Of two creates of one name at the same time, the lower service id wins.
    assert {i["service"] for i in hosted} <= {"A", "B"}
    del b


def test_create_without_a_service_goes_where_the_fewest_model_bytes_are(fabric):
    a = fabric["A"]
    with AdminClient(connect=a.endpoint) as adm:
        load = {e["service"]: e["load"]["model_bytes"] for e in adm.services_load()}
        want = min(load, key=lambda sid: (load[sid], sid))
        reply = adm.create("placed", n_features=2, n_actions=1)
        assert reply["service"] == want
        # Make that service the biggest: the next one goes elsewhere.
        AdminClient(connect=a.endpoint, service=want).create(
            "placed-big", n_features=200, n_actions=4
        )
        load = {e["service"]: e["load"]["model_bytes"] for e in adm.services_load()}
        nxt = min(load, key=lambda sid: (load[sid], sid))
        assert nxt != want
        assert adm.create("placed-2", n_features=2, n_actions=1)["service"] == nxt


def test_a_killed_daemon_leaves_the_list_and_a_frozen_one_is_named(tmp_path, capsys):
    """SIGKILL: the dead service's tokens vanish (its link closes) and ``list`` stops
    showing its instances within a second; SIGSTOP: ``list`` still answers (every service
    is asked at once, a frozen one costs one timeout) and names the one that did not."""
    a = start_daemon(tmp_path / "a", service_id="A")
    others = []
    try:
        for sid in ("B", "C"):
            others.append(
                start_daemon(tmp_path / sid, service_id=sid, extra_args=["--connect", a.endpoint])
            )
        b, c = others
        with AdminClient(connect=a.endpoint) as adm:
            wait_until(lambda: adm.services() == ["A", "B", "C"], what="three services")
            AdminClient(connect=a.endpoint, service="B").create("on-b", n_features=2, n_actions=1)
            AdminClient(connect=a.endpoint, service="C").create("on-c", n_features=2, n_actions=1)
            assert {"on-b", "on-c"} <= {i["name"] for i in adm.list()}
            b.kill()
            t0 = time.monotonic()
            wait_until(lambda: "B" not in adm.services(), timeout=5, what="B's token gone")
            gone_after = time.monotonic() - t0
            assert gone_after < 1.0, gone_after
            assert "on-b" not in {i["name"] for i in adm.list()}
            assert "on-b" not in adm.live_instances()
        os.kill(c.proc.pid, signal.SIGSTOP)
        try:
            t0 = time.monotonic()
            code = fnc_main(["--connect", a.endpoint, "--timeout", "1", "--json", "list"])
            took = time.monotonic() - t0
            captured = capsys.readouterr()
        finally:
            os.kill(c.proc.pid, signal.SIGCONT)
        assert code == 0 and took < 4.0, took
        assert "service 'C' did not answer within 1 s" in captured.err
        assert "on-c" not in {i["name"] for i in json.loads(captured.out)}
    finally:
        for d in (*others, a):
            if d.running:
                d.stop()


def _stream(name: str, endpoint: str, sensors, rewards, actions, progress: list) -> None:
    with AgentClient(name, connect=endpoint, timeout=10) as agent:
        for i in range(len(sensors)):
            if i % 50 == 25:  # some steps in batches (SPEC 3.4), the rest one by one
                continue
            if i % 50 == 24:
                agent.step_batch(sensors[i : i + 2], rewards[i : i + 2], actions[i : i + 2])
            else:
                agent.step(sensors[i], rewards[i], actions[i])
            progress.append(i)
            time.sleep(0.0005)
        agent.flush(timeout=30)


def test_an_instance_moves_under_load_with_nothing_lost_or_applied_twice(fabric):
    a = fabric["A"]
    rng = np.random.default_rng(5)
    t = 3000
    sensors = rng.random((t, 6)).round(3)
    rewards = [[float(v)] for v in rng.random(t).round(3)]
    actions = np.eye(3, dtype=int)[rng.integers(0, 3, t)]
    with AdminClient(connect=a.endpoint, service="B") as on_b:
        on_b.create("mover", n_features=6, n_actions=3)
    with AdminClient(connect=a.endpoint, service="A") as on_a:
        on_a.create("twin", n_features=6, n_actions=3)
    progress: list[int] = []
    errors: list[str] = []
    stop = False

    def plan() -> None:
        with PlannerClient("mover", connect=a.endpoint, timeout=2) as planner:
            while not stop:
                try:
                    planner.predict(outcomes=False)
                except Exception as exc:  # noqa: BLE001 - counted by kind
                    errors.append(type(exc).__name__)
                    time.sleep(0.01)

    with concurrent.futures.ThreadPoolExecutor(max_workers=3) as pool:
        agent = pool.submit(_stream, "mover", a.endpoint, sensors, rewards, actions, progress)
        twin = pool.submit(_stream, "twin", a.endpoint, sensors, rewards, actions, [])
        planner = pool.submit(plan)
        wait_until(lambda: len(progress) > t // 3, timeout=60, what="a third streamed")
        with AdminClient(connect=a.endpoint, timeout=30) as adm:
            moved = adm.move("mover", "C")
        assert moved["service"] == "B" and moved["to"] == "C" and moved["info"]["service"] == "C"
        assert moved["tail"] > 0  # messages came during the transfer: the tail path ran
        assert len(progress) < t, "the stream ended before the move: nothing was tested"
        agent.result(timeout=60)
        twin.result(timeout=60)
        stop = True
        planner.result(timeout=30)
    with AdminClient(connect=a.endpoint) as adm:
        assert [i["service"] for i in adm.list() if i["name"] == "mover"] == ["C"]
        got, want = adm.checksum("mover"), adm.checksum("twin")
        assert got["model_sha256"] == want["model_sha256"]  # 0 lost, 0 applied twice
        assert got["seq"] == want["seq"] == t - 1
        assert adm.info("mover")["counters"]["steps"] == t
    # Planners saw at most not-ready answers (or a timeout) around the switch.
    assert set(errors) <= {"NotReadyError", "TimeoutError", "UnreachableError"}, Counter(errors)
    assert moved["pause_ms"] < 5000


def test_a_move_that_fails_leaves_the_instance_where_it_was(fabric, tmp_path):
    a = fabric["A"]
    with AdminClient(connect=a.endpoint, service="B") as on_b:
        on_b.create("stayer", n_features=3, n_actions=2)
    with AdminClient(connect=a.endpoint) as adm:
        with pytest.raises(NotFoundError, match="no service 'Z' is alive"):
            adm.move("stayer", "Z")
        with pytest.raises(InvalidError, match="is this service"):
            adm.move("stayer", "B")
        # A target that refuses it: a small daemon joins with a tiny memory budget.
        cfg = tmp_path / "small.toml"
        cfg.write_text("[limits]\nmax_model_bytes = 1024\n")
        small = start_daemon(
            tmp_path / "small",
            service_id="S",
            config_file=cfg,
            extra_args=["--connect", a.endpoint],
        )
        try:
            wait_until(lambda: "S" in adm.services(), what="S up")
            wait_until(
                lambda: "other service on prefix fnc: S" in fabric["B"].log(), what="B sees S"
            )
            with AgentClient("stayer", connect=a.endpoint) as agent:
                agent.step([0.5, 0.5, 0.5], [1.0], [1, 0])
                agent.flush()
                with pytest.raises(FncError):
                    adm.move("stayer", "S")
                agent.step([0.25, 0.5, 0.5], [0.0], [0, 1])  # still taken, on B
                agent.flush(timeout=20)
            got = adm.info("stayer")
            assert got["service"] == "B" and got["seq"] == 1 and got["storage_error"] is None
        finally:
            small.stop()


def test_drain_moves_every_instance_away_and_a_restart_does_not_bring_them_back(fabric):
    a, c = fabric["A"], fabric["C"]
    with AdminClient(connect=a.endpoint, service="C") as on_c:
        for i in range(3):
            on_c.create(f"drained{i}", n_features=2, n_actions=1)
    assert fnc_main(["--connect", a.endpoint, "--json", "drain", "C"]) == 0
    with AdminClient(connect=a.endpoint) as adm:
        hosts = {i["name"]: i["service"] for i in adm.list()}
        assert all(hosts[f"drained{i}"] in ("A", "B") for i in range(3)), hosts
        assert not [n for n, sid in hosts.items() if sid == "C"]
    c.restart()  # its data directory no longer holds them
    with AdminClient(connect=a.endpoint) as adm:
        wait_until(lambda: "C" in adm.services(), what="C back")
        hosts = [(i["name"], i["service"]) for i in adm.list()]
        assert not [h for h in hosts if h[1] == "C"], hosts


def test_a_move_carries_the_steps_the_source_took_while_it_sent_the_export(fabric):
    """A raw writer stream (no outbox: it never resends) streams while a model of a few
    MB moves: the target starts exactly where the source froze (the tail's steps
    included), not where the export was taken. (What the stream sends after the freeze is
    refused for storage, then as a gap: it stays out, so the state stays the frozen one.)"""
    a = fabric["A"]
    m = 400
    with AdminClient(connect=a.endpoint, service="B") as on_b:
        on_b.create("carried", n_features=m, n_actions=2, params={"storage": "dense"})
    rng = np.random.default_rng(9)
    stop = False
    sent = [0]

    def stream() -> None:
        with zenoh.open(a.client_config()) as s:
            pub = step_publisher(s, "carried")
            seq = 0
            while not stop:
                sensors = rng.random(m) if seq < 3 else (rng.random(m) < 0.02).astype(float)
                msg = step_to_wire(seq, sensors.tolist(), [1.0], [1, 0], writer="raw", n=seq)
                pub.put(codec.encode(msg))
                seq += 1
                sent[0] = seq
                time.sleep(0.001)

    with concurrent.futures.ThreadPoolExecutor(max_workers=1) as pool:
        job = pool.submit(stream)
        with AdminClient(connect=a.endpoint, timeout=60) as adm:
            wait_until(lambda: (adm.info("carried")["seq"] or 0) > 50, what="streaming")
            moved = adm.move("carried", "C")
            stop = True
        job.result(timeout=30)
    with AdminClient(connect=a.endpoint) as adm:
        got = adm.info("carried")
    assert moved["parts"] >= 2 and moved["tail"] > 0, moved
    assert moved["frozen_seq"] > moved["seq"], moved
    # The target's state is the frozen source's, tail included.
    assert got["service"] == "C" and sent[0] > got["seq"] + 1
    assert got["seq"] == moved["frozen_seq"] and got["next_n"] == got["seq"] + 1


def test_a_create_refused_by_its_own_checks_claims_nothing(fabric):
    """A create that service A refuses anyway (bad params, over a limit) is refused before
    it claims the name, so it cannot block B's create of that name."""
    a = fabric["A"]
    stop = False

    def spoil() -> int:
        refused = 0
        with AdminClient(connect=a.endpoint, service="A") as on_a:
            while not stop:
                with pytest.raises(InvalidError):
                    on_a.create("victim", n_features=2, n_actions=1, params={"learning_rate": 5})
                refused += 1
        return refused

    with concurrent.futures.ThreadPoolExecutor(max_workers=1) as pool:
        job = pool.submit(spoil)
        time.sleep(0.2)
        try:
            with AdminClient(connect=a.endpoint, service="B") as on_b:
                assert on_b.create("victim", n_features=2, n_actions=1)["service"] == "B"
        finally:
            stop = True
        assert job.result(timeout=30) > 0


def test_the_claim_rules_with_tokens_played_by_the_test(fabric):
    """The rules of SPEC 8.2 step 3, each with the tokens of a service played by this
    test: a name another service has won (its ``.../won`` token: it passed its check
    and is creating) is refused whatever the ids, also to a lower id; a rival's claim
    refuses only a higher id; a service's own check does not count its own tokens."""
    a = fabric["A"]
    with zenoh.open(a.client_config()) as s, AdminClient(connect=a.endpoint) as adm:
        tokens = [
            s.liveliness().declare_token("fnc/@claim/won-name/Z/won"),
            s.liveliness().declare_token("fnc/@claim/won-name/Z"),
            s.liveliness().declare_token("fnc/@claim/low-name/0"),  # "0" < "A" < "Zz"
            s.liveliness().declare_token("fnc/@claim/high-name/Zz"),
        ]
        try:
            time.sleep(0.2)
            for sid in ("A", "B"):
                with pytest.raises(ExistsError, match="being created on service 'Z'"):
                    AdminClient(connect=a.endpoint, service=sid).create(
                        "won-name", n_features=2, n_actions=1
                    )
            with pytest.raises(ExistsError, match="being created on service '0' at the same"):
                AdminClient(connect=a.endpoint, service="A").create(
                    "low-name", n_features=2, n_actions=1
                )
            got = AdminClient(connect=a.endpoint, service="A").create(
                "high-name", n_features=2, n_actions=1
            )
            assert got["service"] == "A"
        finally:
            for t in tokens:
                t.undeclare()
        # With the tokens gone, the names are free again.
        assert adm.create("won-name", n_features=2, n_actions=1)["name"] == "won-name"


def test_a_restarted_daemon_does_not_serve_a_name_created_elsewhere_meanwhile(tmp_path):
    """A hosts ``dup`` and is SIGKILLed; B, alone, creates ``dup``; A restarts: it lists
    its copy failed (files kept) and serves nothing under that name. A second daemon
    under a live service id refuses to start."""
    a = start_daemon(tmp_path / "a", service_id="A")
    b = start_daemon(tmp_path / "b", service_id="B", extra_args=["--connect", a.endpoint])
    try:
        with AdminClient(connect=b.endpoint) as adm:
            wait_until(lambda: adm.services() == ["A", "B"], what="two services")
            AdminClient(connect=b.endpoint, service="A").create("dup", n_features=2, n_actions=1)
        a.kill()
        with AdminClient(connect=b.endpoint) as adm:
            wait_until(lambda: adm.services() == ["B"], what="A gone")
            AdminClient(connect=b.endpoint, service="B").create("dup", n_features=3, n_actions=1)
        # A comes back connecting out to the fabric (as every host of deploy/fabric/ does):
        # it sees B's tokens before it serves anything.
        port = int(a.endpoint.rsplit(":", 1)[1])
        a = start_daemon(
            tmp_path / "a", service_id="A", port=port, extra_args=["--connect", b.endpoint]
        )
        with AdminClient(connect=b.endpoint) as adm:
            wait_until(lambda: adm.services() == ["A", "B"], what="A back")
            listed = {(i["name"], i["service"]): i for i in adm.list()}
            assert listed[("dup", "B")]["state"] == "ready"
            assert listed[("dup", "A")]["state"] == "failed"
            assert "another service of the fabric serves this name" in listed[("dup", "A")]["error"]
            assert adm.info("dup")["n_features"] == 3  # B's, through either daemon
        assert (tmp_path / "a" / "dup").is_dir()  # A's files are kept
        with pytest.raises(RuntimeError, match="already used by a running service"):
            start_daemon(tmp_path / "b2", service_id="B", extra_args=["--connect", a.endpoint])
    finally:
        for d in (b, a):
            if d.running:
                d.stop()


def test_a_second_move_of_an_instance_under_way_is_refused_and_the_first_completes(fabric):
    a = fabric["A"]
    with AdminClient(connect=a.endpoint, service="B") as on_b:
        on_b.create("twice", n_features=1200, n_actions=4, params={"storage": "dense"})
    with AgentClient("twice", connect=a.endpoint) as agent:
        rng = np.random.default_rng(3)
        for _ in range(3):  # every transition entry non-zero: an export of some MB
            agent.step(rng.random(1200), [1.0], [1, 0, 0, 0])
        agent.flush()
    with concurrent.futures.ThreadPoolExecutor(max_workers=1) as pool:
        first = pool.submit(lambda: AdminClient(connect=a.endpoint, timeout=60).move("twice", "C"))
        wait_until(first.running, what="first move started")
        time.sleep(0.05)
        with AdminClient(connect=a.endpoint) as adm:
            try:
                adm.move("twice", "A")
            except NotReadyError as exc:
                assert "a move to service 'C' is under way" in exc.message
                second_refused = True
            except NotFoundError:  # the first was already done: B no longer hosts it
                second_refused = False
        moved = first.result(timeout=60)
    assert moved["to"] == "C"
    with AdminClient(connect=a.endpoint) as adm:
        assert [i["service"] for i in adm.list() if i["name"] == "twice"] == ["C"]
        assert adm.info("twice")["counters"]["steps"] == 3
    assert second_refused or moved["transfer_ms"] < 300, moved


def _fake_target(session, sid: str, *, answer_activate: bool, serve: bool) -> list:
    """Service ``sid`` played by the test: its token, and ``receive``/``tail`` answered;
    ``activate`` left unanswered (a stalled target), and, with ``serve``, the instance's
    token declared as if it had activated it anyway."""
    served: list = []

    def ok(query) -> None:
        body = codec.decode(query.payload.to_bytes())
        if serve and str(query.key_expr).endswith("/activate") and not served:
            served.append(session.liveliness().declare_token(f"fnc/@live/instance/{body['name']}"))
        if answer_activate or not str(query.key_expr).endswith("/activate"):
            query.reply(query.key_expr, codec.encode({"service": sid, "name": body["name"]}))

    return [
        session.liveliness().declare_token(f"fnc/@live/service/{sid}"),
        *(
            session.declare_queryable(f"fnc/@admin/{sid}/{op}", ok)
            for op in ("receive", "tail", "activate")
        ),
        served,
    ]


@pytest.mark.parametrize("serve", [True, False])
def test_a_target_that_does_not_answer_its_activation_is_never_doubled(tmp_path, serve):
    """The activation goes unanswered: if the target's instance token appears it serves
    the instance (the move is done); if not, the outcome is unknown and the old host does
    not serve it either (listed failed, files kept): never two hosts at once."""
    cfg = tmp_path / "fnc.toml"
    cfg.write_text("[service]\nmove_timeout_ms = 1000\n")
    a = start_daemon(tmp_path / "a", service_id="A", config_file=cfg)
    try:
        with zenoh.open(a.client_config()) as s, AdminClient(connect=a.endpoint) as adm:
            adm.create("stalled", n_features=2, n_actions=1)
            handles = _fake_target(s, "T", answer_activate=False, serve=serve)
            try:
                wait_until(lambda: "other service on prefix fnc: T" in a.log(), what="A sees T")
                if serve:
                    assert adm.move("stalled", "T")["to"] == "T"
                    assert not [i for i in adm.list() if i["service"] == "A"]
                else:
                    with pytest.raises(FncError, match="outcome is unknown"):
                        adm.move("stalled", "T")
                    listed = {i["name"]: i for i in adm.list()}
                    assert listed["stalled"]["state"] == "failed"
                    assert "did not answer its activation" in listed["stalled"]["error"]
                    assert (tmp_path / "a" / "stalled" / "MOVING").exists()
            finally:
                for h in handles[:-1]:
                    h.undeclare()
                for t in handles[-1]:
                    t.undeclare()
    finally:
        a.stop()


def test_intake_is_routed_to_the_host_only_and_switching_loses_nothing(tmp_path):
    """Beside other services a daemon subscribes to its own instances' keys only (not
    every step of the fabric); alone it takes every name again (to answer for unknown
    ones). An agent streaming across both switches loses nothing and applies nothing
    twice (its outbox resends what a switch dropped)."""
    import threading

    a = start_daemon(tmp_path / "a", service_id="A")
    b = None
    try:
        with AdminClient(connect=a.endpoint) as adm:
            adm.create("solo", n_features=4, n_actions=2)
            adm.create("twin", n_features=4, n_actions=2)
        rng = np.random.default_rng(5)
        steps: list = []
        stop = threading.Event()
        done = threading.Event()

        def stream():
            with AgentClient("solo", connect=a.endpoint) as agent:
                while not stop.is_set():
                    step = (rng.random(4), [float(rng.random())], [1, 0])
                    steps.append(step)
                    agent.step(*step)
                    time.sleep(0.001)
                agent.flush(timeout=60)
            done.set()

        t = threading.Thread(target=stream)
        t.start()
        time.sleep(0.3)
        b = start_daemon(tmp_path / "b", service_id="B", extra_args=["--connect", a.endpoint])
        wait_until(lambda: "intake routed" in a.log(), what="A routes its intake")
        time.sleep(0.3)
        b.stop()
        wait_until(lambda: "intake on every name" in a.log(), what="A takes every name")
        time.sleep(0.3)
        stop.set()
        t.join(timeout=90)
        assert done.is_set() and len(steps) > 500
        with AgentClient("twin", connect=a.endpoint) as twin:
            for s, r, act in steps:
                twin.step(s, r, act)
            twin.flush(timeout=60)
        with AdminClient(connect=a.endpoint) as adm:
            solo, twin_sum = adm.checksum("solo"), adm.checksum("twin")
            assert solo["seq"] == len(steps) - 1
            assert solo["model_sha256"] == twin_sum["model_sha256"]
            assert adm.info("solo")["counters"]["steps"] == len(steps)
        # Alone again: a name nobody hosts is answered not_found (every name taken).
        with pytest.raises(NotFoundError):
            with AdminClient(connect=a.endpoint) as adm:
                adm.info("ghost")
    finally:
        if b is not None and b.running:
            b.stop()
        a.stop()
