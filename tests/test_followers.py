"""Followers (issue 13, SPEC 8.4): a copy of an instance on another daemon, kept in step
as its journal is written, that takes over when the primary's daemon is gone.

Three real daemons on loopback: A listens (the hub), B and C connect to A. The
instances live on C with their follower on B; agents and planners connect to A, so
killing C leaves them connected. Nothing acknowledged (``durable_seq``) may be lost when
C is killed with SIGKILL, nothing applied twice (a twin instance fed the same steps has
the same checksum), and a restarted C never serves its stale copy.
"""

from __future__ import annotations

import concurrent.futures
import json
import os
import signal
import time

import numpy as np
import pytest
from support.daemon import start_daemon
from support.wire import wait_until

from clients import AdminClient, AgentClient, PlannerClient
from clients.admin_cli import main as fnc_main
from protocol.errors import (
    ConflictError,
    FncError,
    InvalidError,
    NotFoundError,
    NotReadyError,
    UnavailableError,
)

FAILOVER_MS = 800


def _config(root, **zenoh) -> dict:
    """The trio's service config (and, given ``lease_ms``, a Zenoh file for it)."""
    config = root / "fnc.toml"
    config.write_text(
        f"[service]\ncreate_settle_ms = 100\nfailover_ms = {FAILOVER_MS}\n"
        "[journal]\nfsync_interval_ms = 20\n"
    )
    out = {"config_file": config}
    if "lease_ms" in zenoh:
        # What the daemon sets with no Zenoh file (fnc_service/daemon/zenoh_config.py,
        # front_config), plus a shorter link lease: a frozen daemon's tokens go after
        # this lease instead of Zenoh's 10 s (docs/zenoh.md, Presence).
        lease = root / "zenoh.json5"
        lease.write_text(
            json.dumps(
                {
                    "mode": "router",
                    "scouting": {"multicast": {"enabled": False}, "delay": 0},
                    "transport": {
                        "link": {
                            "tx": {
                                "lease": zenoh["lease_ms"],
                                "keep_alive": 4,
                                "queue": {
                                    "congestion_control": {
                                        "block": {"wait_before_close": 30_000_000}
                                    }
                                },
                            }
                        }
                    },
                }
            )
        )
        out["zenoh_config"] = lease
    return out


def _start_trio(root, started: list, **zenoh) -> dict:
    """A (the hub), then B and C connecting to A (started at once), each seeing the
    other two. Every daemon started is appended to ``started`` (the caller kills them,
    also when this fails)."""
    conf = _config(root, **zenoh)
    a = start_daemon(root / "a", service_id="A", **conf)
    started.append(a)

    def join(sid: str):
        d = start_daemon(
            root / sid.lower(), service_id=sid, extra_args=["--connect", a.endpoint], **conf
        )
        started.append(d)
        return d

    with concurrent.futures.ThreadPoolExecutor(2) as pool:
        for job in [pool.submit(join, sid) for sid in ("B", "C")]:
            job.result()
    started.sort(key=lambda d: d.service_id)
    with AdminClient(connect=a.endpoint) as adm:
        wait_until(lambda: adm.services() == ["A", "B", "C"], what="three services")
    for d in started:
        wait_until(lambda d=d: d.log().count("other service on prefix") >= 2, what="peers")
    return {d.service_id: d for d in started}


def _kill_all(started: list) -> None:
    for d in started:
        if d.running:
            d.kill()


@pytest.fixture
def trio(tmp_path):
    """Three daemons of this test alone (it may kill, freeze or restart them)."""
    started: list = []
    try:
        yield _start_trio(tmp_path, started)
    finally:
        _kill_all(started)


#: The link lease of ``short_lease_trio`` (Zenoh's default: 10 s).
LEASE_MS = 3000


@pytest.fixture
def short_lease_trio(tmp_path):
    """A trio of this test alone whose Zenoh links have a LEASE_MS lease: a SIGSTOPped
    daemon's tokens go that long after it froze."""
    started: list = []
    try:
        yield _start_trio(tmp_path, started, lease_ms=LEASE_MS)
    finally:
        _kill_all(started)


class _SharedTrio:
    """Three daemons shared by the tests that leave every one of them running: each test
    uses names of its own and gets the fabric with no instance and no copy on it, every
    daemon up and seeing the other two. What a test leaves (its instances, their copies)
    is deleted after it; a fabric that cannot be brought back to that state (a daemon
    gone, a copy left, an unanswered delete) is replaced by a fresh one before the next
    test, so one test's failure never becomes another's starting point."""

    def __init__(self, root) -> None:
        self.root, self.started, self.rounds = root, [], 0
        self.trio: dict | None = None

    def _healthy(self) -> bool:
        if self.trio is None or not all(d.running for d in self.started):
            return False
        try:
            with AdminClient(connect=self.trio["A"].endpoint) as adm:
                return adm.services() == ["A", "B", "C"] and not adm.list() and not adm.following()
        except (FncError, TimeoutError):
            return False

    def get(self) -> dict:
        if not self._healthy():
            _kill_all(self.started)
            self.started, self.trio = [], None
            self.rounds += 1
            root = self.root / f"round{self.rounds}"
            root.mkdir()
            self.trio = _start_trio(root, self.started)
            assert self._healthy(), "a fresh trio has instances or copies"
        return self.trio

    def clean(self) -> None:
        """Delete every instance the test left (their copies go with them)."""
        assert self.trio is not None
        try:
            with AdminClient(connect=self.trio["A"].endpoint, timeout=10) as adm:
                for name in sorted({i["name"] for i in adm.list()}):
                    try:
                        adm.delete(name)
                    except FncError:
                        pass  # left as it is: the next get() replaces this fabric
                wait_until(lambda: not adm.list() and not adm.following(), what="fabric clean")
        except (FncError, TimeoutError):
            pass  # the next get() sees it and starts a fresh trio

    def close(self) -> None:
        _kill_all(self.started)


@pytest.fixture(scope="module")
def _shared_trio_holder(tmp_path_factory):
    holder = _SharedTrio(tmp_path_factory.mktemp("shared-trio"))
    try:
        yield holder
    finally:
        holder.close()


@pytest.fixture
def shared_trio(_shared_trio_holder):
    """The shared three daemons (see _SharedTrio), clean, for a test that neither kills,
    freezes nor restarts any of them."""
    trio = _shared_trio_holder.get()
    try:
        yield trio
    finally:
        _shared_trio_holder.clean()


def _steps(n: int, seed: int):
    rng = np.random.default_rng(seed)
    for _ in range(n):
        yield rng.random(4), [float(rng.random())], rng.integers(0, 2, 2)


def _host(adm: AdminClient, name: str) -> str | None:
    try:
        return adm.host_of(name)
    except FncError:  # nobody serves it at this moment
        return None


def _feed(agent: AgentClient, steps) -> None:
    for sensors, reward, actions in steps:
        agent.step(sensors, reward, actions)


def _create(endpoint: str, name: str, on: str) -> None:
    with AdminClient(connect=endpoint, service=on) as there:
        there.create(name, n_features=4, n_actions=2)


def _followed(adm: AdminClient, endpoint: str, name: str, *, on="C", by="B") -> dict:
    _create(endpoint, name, on)
    info = adm.follow(name, by)
    assert info["follower"]["service"] == by
    wait_until(
        lambda: adm.info(name)["follower"].get("state") == "following", what="follower synced"
    )
    return info


def test_a_follower_takes_over_a_killed_host_with_nothing_acknowledged_lost(trio):
    a, b, c = trio["A"], trio["B"], trio["C"]
    steps = list(_steps(3000, seed=1))
    with AdminClient(connect=a.endpoint) as adm:
        _create(a.endpoint, "twin", "A")
        _followed(adm, a.endpoint, "robot")
        with AgentClient("twin", connect=a.endpoint) as twin:
            _feed(twin, steps)
            twin.flush(timeout=30)
        with AgentClient("robot", connect=a.endpoint) as agent:
            _feed(agent, steps[:1500])
            agent.flush(timeout=30)  # acknowledged: on C's disk and on B's
            acked = agent.info()["durable_seq"]
            assert acked == 1499
            _feed(agent, steps[1500:2000])  # some of these acknowledged, some not
            c.kill()
            t_kill = time.monotonic()
            # Its tokens go as its links close (README: under 1 s on loopback).
            wait_until(lambda: "C" not in adm.services(), timeout=2, what="C's token gone")
            wait_until(lambda: _host(adm, "robot") == "B", timeout=15, what="B serves it")
            took = time.monotonic() - t_kill
            # An idle agent resends what B has not acknowledged (B's storage event says
            # so): the steps sent to C as it died were lost without a refusal.
            assert agent.flush(timeout=60)["seq"] == 1999
            _feed(agent, steps[2000:])
            info = agent.flush(timeout=60)
        assert info["seq"] == 2999 and info["service"] == "B"
        assert info["epoch"] == 1 and info["follower"] is None
        assert adm.checksum("robot")["model_sha256"] == adm.checksum("twin")["model_sha256"]
        assert info["counters"]["steps"] == 3000
        # The bound SPEC 8.4 documents: failover_ms after the host's token went.
        assert took < FAILOVER_MS / 1000 + 5
        assert "promoted" in b.log()

        # C comes back: it must not serve its stale copy; it becomes B's follower.
        c.restart()
        wait_until(lambda: "C" in adm.services(), what="C back")
        wait_until(
            lambda: [(f["service"], f["primary"]) for f in adm.following()] == [("C", "B")],
            timeout=20,
            what="C follows robot for B",
        )
        assert [i["service"] for i in adm.list() if i["name"] == "robot"] == ["B"]
        assert "this copy is stale" in c.log()
        with PlannerClient("robot", connect=a.endpoint) as planner:
            assert planner.predict(min_seq=2999).seq == 2999


def test_durable_seq_waits_for_the_follower_and_a_stalled_follower_holds_it(trio):
    a, b = trio["A"], trio["B"]
    with AdminClient(connect=a.endpoint) as adm:
        _followed(adm, a.endpoint, "held")
        with AgentClient("held", connect=a.endpoint) as agent:
            _feed(agent, _steps(200, seed=2))
            info = agent.flush(timeout=30)
            assert info["durable_seq"] == 199
            assert info["follower"]["acked_seq"] == 199
            os.kill(b.proc.pid, signal.SIGSTOP)
            try:
                _feed(agent, _steps(50, seed=3))
                time.sleep(1.0)
                # On C's disk, not on B's: not acknowledged.
                got = agent.info()
                assert got["seq"] == 249 and got["durable_seq"] == 199
            finally:
                os.kill(b.proc.pid, signal.SIGCONT)
            info = agent.flush(timeout=30)
            assert info["durable_seq"] == 249


def test_a_primary_that_resumes_after_its_follower_took_over_steps_down(short_lease_trio):
    trio = short_lease_trio
    a, b, c = trio["A"], trio["B"], trio["C"]
    with AdminClient(connect=a.endpoint) as adm:
        _followed(adm, a.endpoint, "split")
        with AgentClient("split", connect=a.endpoint) as agent:
            _feed(agent, _steps(100, seed=4))
            agent.flush(timeout=30)
        os.kill(c.proc.pid, signal.SIGSTOP)  # frozen: its token goes after Zenoh's lease
        try:
            wait_until(lambda: "promoted" in b.log(), timeout=30, what="B promoted")
            assert "C" not in adm.services()
        finally:
            os.kill(c.proc.pid, signal.SIGCONT)
        # C resumes believing it is the primary; its next reach to B tells it otherwise.
        with AgentClient("split", connect=a.endpoint) as agent:
            _feed(agent, _steps(20, seed=5))
            wait_until(lambda: "steps down" in c.log(), timeout=20, what="C steps down")
            info = agent.flush(timeout=30)
        assert info["service"] == "B" and info["seq"] == 119
        listing = {(i["name"], i["service"]): i for i in adm.list()}
        assert listing[("split", "C")]["state"] == "failed"
        assert "stale" in listing[("split", "C")]["error"]


def test_follow_survives_restarts_and_a_restarted_primary_becomes_the_follower(trio):
    a, b, c = trio["A"], trio["B"], trio["C"]
    with AdminClient(connect=a.endpoint) as adm:
        _followed(adm, a.endpoint, "kept")
        with AgentClient("kept", connect=a.endpoint) as agent:
            _feed(agent, _steps(100, seed=6))
            agent.flush(timeout=30)
        b.restart()  # the follower restarts: its copy is kept, the primary syncs again
        wait_until(lambda: "B" in adm.services(), what="B back")
        wait_until(
            lambda: (
                adm.info("kept")["follower"].get("state") == "following"
                and "syncing again" in c.log()
            ),
            what="synced again",
        )
        assert _host(adm, "kept") == "C"
        # The primary stops (cleanly): its follower takes over; back, it follows.
        c.restart()
        wait_until(lambda: _host(adm, "kept") == "B", what="B serves it")
        wait_until(
            lambda: [(f["service"], f["primary"]) for f in adm.following()] == [("C", "B")],
            timeout=20,
            what="C follows it for B",
        )
        info = adm.info("kept")
        assert info["epoch"] == 1 and info["seq"] == 99
        wait_until(lambda: adm.info("kept")["follower"].get("state") == "following", what="synced")
        with AgentClient("kept", connect=a.endpoint) as agent:
            _feed(agent, _steps(10, seed=7))
            assert agent.flush(timeout=30)["durable_seq"] == 109
        info = adm.follow("kept", None)
        assert info["follower"] is None
        wait_until(lambda: not adm.following(), what="C's copy dropped")


def test_bad_follow_requests_are_refused_and_change_nothing(shared_trio):
    a = shared_trio["A"]
    with AdminClient(connect=a.endpoint) as adm:
        _create(a.endpoint, "lonely", "C")
        with pytest.raises(NotFoundError, match="no service 'Z'"):
            adm.follow("lonely", "Z")
        with pytest.raises(InvalidError, match="is this service"):
            adm.follow("lonely", "C")
        with pytest.raises(FncError, match="by"):
            adm.follow("lonely", "bad/id")
        assert adm.info("lonely")["follower"] is None
        with pytest.raises(InvalidError, match="0 services follow"):
            adm.promote("lonely")
        # A promote refused while the primary serves it.
        _followed(adm, a.endpoint, "busy")
        with pytest.raises(ConflictError, match="served by another service"):
            adm.promote("busy", "B")
        assert adm.host_of("busy") == "C"


def test_fnc_follow_and_promote_on_the_command_line(trio, capsys):
    a, c = trio["A"], trio["C"]
    _create(a.endpoint, "cli", "C")
    base = ["--connect", a.endpoint]
    assert fnc_main([*base, "follow", "cli", "--by", "B"]) == 0
    assert "followed by B" in capsys.readouterr().out
    with AdminClient(connect=a.endpoint) as adm:
        wait_until(lambda: adm.info("cli")["follower"].get("state") == "following", what="sync")
        assert fnc_main([*base, "list"]) == 0
        out = capsys.readouterr().out
        assert "following C" in out
        c.kill()
        # An operator does not wait for failover_ms... but C's token must be gone first.
        wait_until(lambda: "C" not in adm.services(), what="C gone")
        code = fnc_main([*base, "promote", "cli"])
        out = capsys.readouterr().out
        if code != 0:  # the automatic failover came first
            assert "no copy" in out or "served" in out
        wait_until(lambda: _host(adm, "cli") == "B", what="B serves it")


def test_rewards_are_acknowledged_only_once_the_follower_has_them(trio):
    a, b = trio["A"], trio["B"]
    from clients import FeedbackClient

    with AdminClient(connect=a.endpoint) as adm:
        _followed(adm, a.endpoint, "rated")
        with AgentClient("rated", connect=a.endpoint) as agent:
            _feed(agent, _steps(20, seed=8))
            agent.flush(timeout=30)
        with FeedbackClient("rated", connect=a.endpoint) as fb:
            fb.send(1.0)
            assert fb.confirm(timeout=30) == 1
            os.kill(b.proc.pid, signal.SIGSTOP)
            try:
                fb.send(0.5)
                fb.send(0.25)
                time.sleep(1.0)
                stream = fb.info()["feedback_stream"]
                assert stream["next"] == 3 and stream["durable"] == 1
            finally:
                os.kill(b.proc.pid, signal.SIGCONT)
            assert fb.confirm(timeout=30) == 3
            assert fb.info()["feedback_stream"]["durable"] == 3


def test_moving_or_deleting_a_followed_instance_takes_its_copy_along(shared_trio):
    a = shared_trio["A"]
    with AdminClient(connect=a.endpoint) as adm:
        _followed(adm, a.endpoint, "roamer")
        with AgentClient("roamer", connect=a.endpoint) as agent:
            _feed(agent, _steps(50, seed=9))
            agent.flush(timeout=30)
        adm.move("roamer", "A")
        # A syncs the follower afresh; B holds one copy, for A.
        wait_until(
            lambda: (
                [(f["service"], f["primary"]) for f in adm.following()] == [("B", "A")]
                and adm.info("roamer")["follower"].get("state") == "following"
            ),
            what="B follows roamer for A",
        )
        with AgentClient("roamer", connect=a.endpoint) as agent:
            _feed(agent, _steps(5, seed=10))
            assert agent.flush(timeout=30)["durable_seq"] == 54
        assert [f["seq"] for f in adm.following()] == [54]
        # Moved to its own follower: no follower any more, no copy left.
        adm.move("roamer", "B")
        info = adm.info("roamer")
        assert info["service"] == "B" and info["follower"] is None
        assert adm.following() == []
        _followed(adm, a.endpoint, "doomed")
        adm.delete("doomed")
        wait_until(lambda: adm.following() == [], what="the deleted one's copy gone")


def test_a_follower_restarted_while_its_primary_is_down_waits_for_an_operator(trio):
    a, b, c = trio["A"], trio["B"], trio["C"]
    with AdminClient(connect=a.endpoint) as adm:
        _followed(adm, a.endpoint, "orphan")
        steps = list(_steps(300, seed=11))
        with AgentClient("orphan", connect=a.endpoint) as agent:
            _feed(agent, steps)
            agent.flush(timeout=30)
        b.kill()
        c.kill()
        b.restart()  # its copy comes back from its disk; its primary is not there
        # B cannot know whether C went on without it (a forced change): it does not
        # promote by itself; an operator who knows does.
        wait_until(lambda: "not promoted by itself" in b.log(), timeout=20, what="B waits")
        assert _host(adm, "orphan") is None
        info = adm.promote("orphan", "B")
        assert info["service"] == "B" and info["seq"] == 299 and info["epoch"] == 1
        assert info["counters"]["steps"] == 300


def test_hostile_replica_requests_change_nothing(shared_trio):
    import zenoh
    from support.daemon import client_config
    from support.wire import admin

    a, b = shared_trio["A"], shared_trio["B"]
    with AdminClient(connect=a.endpoint) as adm:
        _followed(adm, a.endpoint, "target")
        with AgentClient("target", connect=a.endpoint) as agent:
            _feed(agent, _steps(10, seed=12))
            agent.flush(timeout=30)
        before = [dict(f) for f in adm.following()]
        session = zenoh.open(client_config(a.endpoint))
        try:
            record = b"\x82\xa1t\xa4step\xa3seq\x0a"
            cases = [
                (
                    {
                        "name": "target",
                        "from": "C",
                        "transfer": "forged",
                        "first": 1,
                        "records": [record],
                    },
                    NotFoundError,
                    "no copy in sync",
                ),
                (
                    {"name": "target", "from": "Z", "transfer": "x", "first": 1, "records": []},
                    NotFoundError,
                    "for service 'Z'",
                ),
                (
                    {"name": "target", "from": "C", "transfer": "x", "first": 0, "records": []},
                    FncError,
                    "first",
                ),
                (
                    {
                        "name": "target",
                        "from": "C",
                        "transfer": "x",
                        "first": 1,
                        "records": ["text"],
                    },
                    FncError,
                    "records",
                ),
                (
                    {
                        "name": "target",
                        "from": "C",
                        "transfer": "x",
                        "first": 1,
                        "records": [],
                        "extra": 1,
                    },
                    InvalidError,
                    "extra",
                ),
                (
                    {"name": "*", "from": "C", "transfer": "x", "first": 1, "records": []},
                    FncError,
                    "name",
                ),
            ]
            for body, error, words in cases:
                with pytest.raises(error, match=words):
                    admin(session, "B", "replicate", **body)
            for body in [
                {"name": "target", "from": "A"},  # not its primary: nothing dropped
                {"name": "nosuch", "from": "C"},
            ]:
                assert admin(session, "B", "unfollow", **body)["dropped"] is False
            # A sync of a name B itself serves is refused, and a promote of a name B
            # does not follow.
            _create(a.endpoint, "own", "B")
            with pytest.raises(ConflictError):
                admin(
                    session,
                    "B",
                    "receive",
                    transfer="t",
                    name="own",
                    **{"from": "C"},
                    part=0,
                    parts=1,
                    data=b"x",
                    follow={"epoch": 0, "first": 1},
                )
            with pytest.raises(NotFoundError, match="no copy"):
                admin(session, "B", "promote", name="nosuch")
            with pytest.raises(InvalidError, match="missing field 'by'"):
                admin(session, "C", "follow", name="target")
            for follow in ({"epoch": 2**63, "first": 1}, {"epoch": 0, "first": 2**64 - 1}):
                with pytest.raises(FncError, match="follow"):
                    admin(
                        session,
                        "B",
                        "receive",
                        transfer="t",
                        name="fresh2",
                        **{"from": "C"},
                        part=0,
                        parts=1,
                        data=b"x",
                        follow=follow,
                    )
            with pytest.raises(FncError, match="follow"):
                admin(
                    session,
                    "B",
                    "receive",
                    transfer="t",
                    name="fresh",
                    **{"from": "C"},
                    part=0,
                    parts=1,
                    data=b"x",
                    follow=[1],
                )
        finally:
            session.close()
        assert [dict(f) for f in adm.following()] == before
        assert b.running
        with AgentClient("target", connect=a.endpoint) as agent:
            _feed(agent, _steps(5, seed=13))
            assert agent.flush(timeout=30)["durable_seq"] == 14


def test_a_copy_its_live_primary_no_longer_sends_is_dropped(tmp_path):
    # failover_ms 200: a copy silent for 25 periods (5 s) while its primary is up goes.
    config = tmp_path / "fnc.toml"
    config.write_text("[service]\ncreate_settle_ms = 50\nfailover_ms = 200\n")
    p = start_daemon(tmp_path / "p", service_id="P", config_file=config)
    f = None
    try:
        f = start_daemon(
            tmp_path / "f", service_id="F", config_file=config, extra_args=["--connect", p.endpoint]
        )
        with (
            AdminClient(connect=p.endpoint, service="P") as adm,
            AdminClient(connect=p.endpoint) as every,
        ):
            wait_until(lambda: adm.services() == ["F", "P"], what="two services")
            wait_until(lambda: "other service" in p.log(), what="P sees F")
            adm.create("gone", n_features=4, n_actions=2)
            adm.follow("gone", "F")
            wait_until(lambda: every.following() != [], what="F's copy")
            f.kill()  # F misses the unfollow of the delete (forced: F does not answer)
            adm.delete("gone", force=True)
            f.restart()  # its copy comes back from its disk; P is alive and sends nothing
            wait_until(lambda: "F" in adm.services(), what="F back")
            assert [c["name"] for c in every.following()] == ["gone"]
            wait_until(lambda: every.following() == [], timeout=20, what="the orphan dropped")
            assert "sent nothing" in f.log()
            assert "promoted" not in f.log()
    finally:
        if f is not None:
            f.kill()
        p.kill()


def test_ending_following_or_deleting_needs_the_followers_word_unless_forced(trio):
    a, b = trio["A"], trio["B"]
    with AdminClient(connect=a.endpoint) as adm:
        _followed(adm, a.endpoint, "sure")
        _followed(adm, a.endpoint, "gone2")
        os.kill(b.proc.pid, signal.SIGSTOP)
        try:
            # A copy left behind could be promoted one day: refused, nothing changed.
            with pytest.raises(UnavailableError, match="did not confirm"):
                adm.follow("sure", None)
            assert adm.info("sure")["follower"]["service"] == "B"
            with pytest.raises(UnavailableError, match="did not confirm"):
                adm.delete("gone2")
            assert adm.info("gone2")["seq"] is None
        finally:
            os.kill(b.proc.pid, signal.SIGCONT)
        with AgentClient("sure", connect=a.endpoint) as agent:  # replication goes on
            _feed(agent, _steps(10, seed=14))
            assert agent.flush(timeout=30)["durable_seq"] == 9
        adm.delete("gone2")
        wait_until(lambda: [f["name"] for f in adm.following()] == ["sure"], what="copy gone")
        os.kill(b.proc.pid, signal.SIGSTOP)
        try:
            info = adm.follow("sure", None, force=True)  # the operator takes the risk
            assert info["follower"] is None
        finally:
            os.kill(b.proc.pid, signal.SIGCONT)


def test_a_moved_instance_keeps_two_copies_if_its_new_host_dies_at_once(trio):
    a, b = trio["A"], trio["B"]
    with AdminClient(connect=a.endpoint) as adm:
        _followed(adm, a.endpoint, "hop")
        steps = list(_steps(300, seed=15))
        with AgentClient("hop", connect=b.endpoint) as agent:
            _feed(agent, steps)
            agent.flush(timeout=30)
        adm.move("hop", "A")
        a.kill()  # the new host dies before (or while) it syncs the follower
    with AdminClient(connect=b.endpoint) as adm:  # (A was the hub: B and C are apart)
        wait_until(lambda: _host(adm, "hop") == "B", timeout=20, what="B serves it")
        info = adm.info("hop")
        assert info["seq"] == 299 and info["counters"]["steps"] == 300


def test_changing_the_follower_keeps_the_old_copy_until_the_new_one_is_synced(trio):
    a, b, c = trio["A"], trio["B"], trio["C"]
    with AdminClient(connect=a.endpoint) as adm:
        _followed(adm, a.endpoint, "swap")
        steps = list(_steps(200, seed=16))
        with AgentClient("swap", connect=a.endpoint) as agent:
            _feed(agent, steps)
            agent.flush(timeout=30)
        info = adm.follow("swap", "A")  # B's copy stays until A's is synced
        assert info["follower"]["service"] == "A"
        c.kill()  # at once: whichever copy is promoted has every acknowledged step
        wait_until(lambda: _host(adm, "swap") in ("A", "B"), timeout=20, what="served")
        time.sleep(FAILOVER_MS / 1000 * 3)
        hosts = [i["service"] for i in adm.list() if i["name"] == "swap"]
        assert len(hosts) == 1, hosts  # exactly one copy promoted
        got = adm.info("swap")
        assert got["seq"] == 199 and got["counters"]["steps"] == 200
    del b


def test_admin_ops_on_one_instance_do_not_interleave(shared_trio):
    a = shared_trio["A"]
    with AdminClient(connect=a.endpoint, timeout=30) as adm:
        _followed(adm, a.endpoint, "busy2")
        with concurrent.futures.ThreadPoolExecutor(2) as pool:
            move = pool.submit(adm.move, "busy2", "A")
            time.sleep(0.05)
            follow = pool.submit(adm.follow, "busy2", None)
            outcomes = []
            for fut in (move, follow):
                try:
                    fut.result()
                    outcomes.append("ok")
                except NotReadyError as exc:
                    outcomes.append(exc.message)
        # The move ran; the follow either came after it or was refused, never between.
        assert outcomes[0] == "ok"
        if outcomes[1] != "ok":
            assert "under way" in outcomes[1]
            assert adm.info("busy2")["follower"]["service"] == "B"
        else:
            assert adm.info("busy2")["follower"] is None


def test_a_forced_change_never_lets_the_left_copy_promote_by_itself(trio):
    a, b, c = trio["A"], trio["B"], trio["C"]
    with AdminClient(connect=a.endpoint) as adm:
        _followed(adm, a.endpoint, "left")
        with AgentClient("left", connect=a.endpoint) as agent:
            _feed(agent, _steps(50, seed=17))
            agent.flush(timeout=30)
        b.kill()
        wait_until(lambda: "B" not in adm.services(), what="B gone")
        assert adm.follow("left", None, force=True)["follower"] is None
        b.restart()  # its stale copy (seq 49) is back
        wait_until(lambda: "B" in adm.services(), what="B back")
        with AgentClient("left", connect=a.endpoint) as agent:
            _feed(agent, _steps(50, seed=18))
            assert agent.flush(timeout=30)["durable_seq"] == 99  # on C's disk alone
        c.kill()
        wait_until(lambda: "not promoted by itself" in b.log(), timeout=20, what="B waits")
        assert _host(adm, "left") is None
        c.restart()  # C serves its own (newer) copy again
        wait_until(lambda: _host(adm, "left") == "C", timeout=20, what="C serves it")
        assert adm.info("left")["seq"] == 99


def test_two_hosts_serving_one_name_settle_on_the_newer_epoch(trio):
    """C (the primary) dies, B takes over and goes on; B dies; C comes back with its old
    copy (nobody serves the name: it serves it) and takes a new follower, A; then B
    comes back with the newer epoch. They see each other's host tokens: the older epoch
    steps down, and an idle agent resends what the stale one took."""
    a, b, c = trio["A"], trio["B"], trio["C"]
    with AdminClient(connect=a.endpoint) as adm:
        _followed(adm, a.endpoint, "fork2")
        with AgentClient("fork2", connect=a.endpoint) as agent:
            _feed(agent, _steps(100, seed=19))
            agent.flush(timeout=30)
        c.kill()
        wait_until(lambda: _host(adm, "fork2") == "B", timeout=20, what="B serves it")
        with AgentClient("fork2", connect=a.endpoint) as agent:
            _feed(agent, _steps(50, seed=20))
            assert agent.flush(timeout=30)["durable_seq"] == 149
        b.kill()
        c.restart()  # its epoch-0 copy: nobody serves the name now
        wait_until(lambda: _host(adm, "fork2") == "C", timeout=20, what="C serves it")
        assert adm.info("fork2")["epoch"] == 0
        b.restart()  # epoch 1 is back
        wait_until(lambda: "steps down" in c.log(), timeout=20, what="C steps down")
        wait_until(lambda: _host(adm, "fork2") == "B", timeout=20, what="B alone serves it")

        def ready_hosts() -> list[str]:
            listed = adm.list()
            return [i["service"] for i in listed if i["name"] == "fork2" and i["state"] == "ready"]

        # C's listing follows its step-down a moment later (under load: seconds)
        wait_until(lambda: ready_hosts() == ["B"], timeout=20, what="only B lists it ready")
        assert adm.info("fork2")["seq"] == 149
