"""A full disk pauses an instance's intake visibly (events, ``info``) and it resumes after.

The data directory is a real small tmpfs mounted by the test (root with CAP_SYS_ADMIN);
where mounting is refused the test is skipped with the mount error as the reason.
"""

from __future__ import annotations

import pytest
import zenoh
from support.daemon import start_daemon
from support.tmpfs import small_tmpfs
from support.wire import Events, admin, info, step_publisher, wait_for_seq

from protocol import codec, keys
from protocol.errors import UnavailableError
from protocol.messages import step_to_wire


@pytest.fixture
def small_fs(tmp_path):
    with small_tmpfs(tmp_path / "mnt", "512k") as mnt:
        yield mnt


def _fill(path) -> None:
    with open(path, "wb", buffering=0) as f:
        try:
            while True:
                f.write(b"x" * 4096)
        except OSError:
            pass


def test_a_full_disk_pauses_intake_with_events_and_resumes_when_space_returns(tmp_path, small_fs):
    # The log stays on the normal disk (a later --data-dir wins over the helper's).
    d = start_daemon(tmp_path / "data", extra_args=["--data-dir", str(small_fs / "data")])
    try:
        with zenoh.open(d.client_config()) as s:
            admin(s, "test", "create", name="a", n_features=4, n_actions=2)
            pub = step_publisher(s, "a")
            n = 400  # ~60 B each: several pages of journal, the first ones may fit
            msgs = [codec.encode(step_to_wire(i, [0.25] * 4, [1.0], [1, 0])) for i in range(n)]
            filler = small_fs / "filler"
            _fill(filler)
            with Events(s, keys.events("a")) as ev:
                for m in msgs:
                    pub.put(m)
                ev.wait_for(
                    lambda e: e["kind"] in ("storage", "gap") and e.get("seq") == n - 1, timeout=10
                )
                refused = ev.of_kind("storage")
                gaps = ev.of_kind("gap")
                got = info(s, "a")
                taken = got["counters"]["steps"]
                assert taken < n
                # The first step that could not be journalled is refused for storage; every
                # newer one is refused as a gap naming it, so none can overtake it.
                assert [e["seq"] for e in refused] == [taken]
                assert refused[0]["code"] == "storage" and "No space left" in refused[0]["reason"]
                assert str(small_fs) not in refused[0]["reason"]
                assert [e["seq"] for e in gaps] == list(range(taken + 1, n))
                assert {e["resend_from"] for e in gaps} == {taken}
                assert got["seq"] == (taken - 1 if taken else None)
                assert got["hole"] == {"seq": taken, "sensors": True, "actions": True, "end": False}
                assert "No space left" in got["storage_error"]
                # Any planner reads info: the server's paths are not shown (SPEC 6).
                assert "<data-dir>" in got["storage_error"], got["storage_error"]
                assert str(small_fs) not in got["storage_error"]
                filler.unlink()
                # The daemon notices by itself that the disk works again (no step needed).
                ev.wait_for(
                    lambda e: e["kind"] == "storage" and e.get("recovered") is True, timeout=5
                )
                assert info(s, "a")["storage_error"] is None
            for m in msgs:  # the agent resends what was refused; the rest are duplicates
                pub.put(m)
            got = wait_for_seq(s, "a", n - 1)
            assert got["counters"]["steps"] == n and got["storage_error"] is None
            assert got["counters"]["duplicates"] == taken
        assert d.stop() == 0
        d.restart()
        with zenoh.open(d.client_config()) as s:
            assert info(s, "a")["seq"] == n - 1
    finally:
        if d.running:
            d.stop()


def test_a_recovery_that_fails_on_a_full_disk_stays_inside_its_instance(tmp_path):
    # Issue 8, item 4: a torn journal tail on a full disk made start-up recovery raise a
    # raw OSError (traceback, exit 1) on every start. The instance must be reported
    # failed with the reason, the others served, its files left for the operator.
    with small_tmpfs(tmp_path / "mnt", "4m") as mnt:
        data = mnt / "data"
        d = start_daemon(tmp_path / "data", extra_args=["--data-dir", str(data)])
        try:
            with zenoh.open(d.client_config()) as s:
                for name in ("a", "b"):
                    admin(s, "test", "create", name=name, n_features=4, n_actions=2)
                pub = step_publisher(s, "a")
                for i in range(30):
                    pub.put(codec.encode(step_to_wire(i, [0.25] * 4, [1.0], [1, 0])))
                pub2 = step_publisher(s, "b")
                for i in range(20):
                    pub2.put(codec.encode(step_to_wire(i, [0.5] * 4, [1.0], [0, 1])))
                wait_for_seq(s, "a", 29)
                wait_for_seq(s, "b", 19)
        finally:
            d.kill()  # a crash: the journal of "a" is torn mid-record
        segments = sorted((data / "a").glob("journal-*.fncj"))
        assert len(segments) >= 2  # the current segment and the spare made ahead
        torn = segments[-2]
        with torn.open("ab") as fh:
            fh.write(b"\x40\x00\x00\x00\x12\x34")
        before = {p.name: p.read_bytes() for p in (data / "a").iterdir()}
        filler = mnt / "filler"
        _fill(filler)

        d.restart()  # must come up, not crash-loop
        try:
            with zenoh.open(d.client_config()) as s:
                listed = {i["name"]: i for i in admin(s, "test", "list")["instances"]}
                assert listed["b"]["state"] == "ready" and listed["b"]["error"] is None
                assert listed["b"]["seq"] == 19
                assert listed["a"]["state"] == "failed"
                assert "No space left on device" in listed["a"]["error"]
                with pytest.raises(UnavailableError) as err:
                    info(s, "a")
                assert "No space left on device" in err.value.message
                with Events(s, keys.events("a")) as ev:
                    pub = step_publisher(s, "a")
                    pub.put(codec.encode(step_to_wire(30, [0.25] * 4, [1.0], [1, 0])))
                    got = ev.wait_for(lambda e: e.get("code") == "unavailable")
                assert got["kind"] == "storage" and got["code"] == "unavailable"
                assert info(s, "b")["seq"] == 19
            assert "Traceback" not in d.log()
            after = {p.name: p.read_bytes() for p in (data / "a").iterdir()}
            assert after == before, "the failed instance's files are left untouched"
        finally:
            assert d.stop() == 0
        filler.unlink()  # the operator frees space and restarts
        d.restart()
        try:
            with zenoh.open(d.client_config()) as s:
                got = info(s, "a")
                assert got["seq"] == 29 and got["counters"]["steps"] == 30
        finally:
            d.stop()
