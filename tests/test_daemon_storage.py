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


def test_a_full_disk_pauses_intake_with_events_and_resumes_when_space_returns(
        tmp_path, small_fs):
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
                ev.wait_for(lambda e: e["kind"] in ("storage", "gap") and e.get("seq") == n - 1,
                            timeout=10)
                refused = ev.of_kind("storage")
                gaps = ev.of_kind("gap")
                got = info(s, "a")
                taken = got["counters"]["steps"]
                assert taken < n
                # The first step that could not be journalled is refused for storage; every
                # newer one is refused as a gap naming it, so none can overtake it.
                assert [e["seq"] for e in refused] == [taken]
                assert refused[0]["code"] == "storage" and "No space left" in refused[0]["reason"]
                assert [e["seq"] for e in gaps] == list(range(taken + 1, n))
                assert {e["resend_from"] for e in gaps} == {taken}
                assert got["seq"] == (taken - 1 if taken else None)
                assert got["hole"] == {"seq": taken, "sensors": True, "actions": True}
                assert "No space left" in got["storage_error"]
                filler.unlink()
                # The daemon notices by itself that the disk works again (no step needed).
                ev.wait_for(lambda e: e["kind"] == "storage" and e.get("recovered") is True,
                            timeout=5)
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
