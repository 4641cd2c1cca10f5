"""Damaged files on disk, seen from the real daemon: fall back, say what was skipped, serve.

Issue 4: "A corrupted or truncated newest snapshot or journal tail: fall back to the
previous good state, log exactly what was skipped, keep serving. Never a crash loop."
Each test SIGKILLs a real daemon (no final snapshot), damages its files like a crash or a
bad disk would, restarts it on the same port and data directory, and compares what it
predicts with an in-process model fed the steps that should have survived.
"""

from __future__ import annotations

import pytest
import zenoh
from support import steps
from support.wire import admin, info, query, wait_for_seq, wait_until

from fnc_service.model import Cartographer
from protocol import keys
from protocol.errors import UnavailableError

M, N, K = 6, 3, 1


def _stream(session, name: str, start: int, n: int, seed: int) -> list:
    return steps.stream(session, name, start, n, seed, m=M, n_actions=N)


def _reference(trace) -> Cartographer:
    return steps.reference(trace, m=M, n_actions=N, n_rewards=K)


_assert_predicts_like = steps.assert_predicts_like


def _durable(s, name: str, seq: int) -> None:
    wait_for_seq(s, name, seq)
    wait_until(lambda: info(s, name)["durable_seq"] == seq, what=f"durable_seq {seq}")


def test_a_corrupt_newest_snapshot_falls_back_to_the_previous_one_and_its_journal(daemon):
    with zenoh.open(daemon.client_config()) as s:
        admin(s, "test", "create", name="a", n_features=M, n_actions=N)
        trace = _stream(s, "a", 0, 80, seed=1)
        _durable(s, "a", 79)
        admin(s, "test", "snapshot", name="a")
        trace += _stream(s, "a", 80, 80, seed=2)
        _durable(s, "a", 159)
        newest = admin(s, "test", "snapshot", name="a")["snapshots"][0]
        trace += _stream(s, "a", 160, 40, seed=3)
        _durable(s, "a", 199)
    daemon.kill()  # SIGKILL: the snapshot just taken stays the newest
    path = daemon.data_dir / "a" / newest["path"].rsplit("/", 1)[-1]
    blob = bytearray(path.read_bytes())
    blob[len(blob) // 2] ^= 0xFF  # one flipped bit pattern in the middle: a bad sector
    path.write_bytes(bytes(blob))

    daemon.restart()
    with zenoh.open(daemon.client_config()) as s:
        # Nothing is lost: the previous snapshot plus the journal since it hold every step.
        _assert_predicts_like(query(s, keys.predict("a")), _reference(trace))
        assert info(s, "a")["seq"] == 199
        # ... and it goes on learning.
        trace += _stream(s, "a", 200, 10, seed=4)
        wait_for_seq(s, "a", 209)
        _assert_predicts_like(query(s, keys.predict("a")), _reference(trace))
    log = daemon.log()
    assert path.name in log, "the log names the snapshot it skipped"
    assert not path.exists() and any(
        p.name.startswith(path.name) and p.name.endswith(".corrupt") for p in path.parent.iterdir()
    )


def test_a_torn_journal_tail_is_cut_off_and_appends_continue_cleanly(daemon):
    with zenoh.open(daemon.client_config()) as s:
        admin(s, "test", "create", name="a", n_features=M, n_actions=N)
        trace = _stream(s, "a", 0, 60, seed=5)
        _durable(s, "a", 59)
    daemon.kill()
    segments = sorted((daemon.data_dir / "a").glob("journal-*.fncj"))
    newest = segments[-1]
    size = newest.stat().st_size
    with newest.open("ab") as fh:  # a record whose write was cut short by the crash
        fh.write(b"\x40\x00\x00\x00\x12\x34")

    daemon.restart()
    with zenoh.open(daemon.client_config()) as s:
        _assert_predicts_like(query(s, keys.predict("a")), _reference(trace))
        assert info(s, "a")["seq"] == 59
        trace += _stream(s, "a", 60, 20, seed=6)
        _durable(s, "a", 79)
    assert newest.name in daemon.log(), "the log names the journal it repaired"
    assert newest.stat().st_size >= size  # torn bytes gone, new records appended

    daemon.kill()  # the repaired journal replays cleanly, new records included
    daemon.restart()
    with zenoh.open(daemon.client_config()) as s:
        _assert_predicts_like(query(s, keys.predict("a")), _reference(trace))
        assert info(s, "a")["seq"] == 79


def test_an_instance_with_nothing_usable_is_listed_failed_and_the_others_are_served(daemon):
    with zenoh.open(daemon.client_config()) as s:
        admin(s, "test", "create", name="good", n_features=M, n_actions=N)
        admin(s, "test", "create", name="bad", n_features=M, n_actions=N)
        trace = _stream(s, "good", 0, 30, seed=7)
        _stream(s, "bad", 0, 30, seed=8)
        _durable(s, "good", 29)
        _durable(s, "bad", 29)
    daemon.kill()
    for f in (daemon.data_dir / "bad").iterdir():
        if f.is_file():
            f.write_bytes(b"\x00" * 64)  # every snapshot and journal of "bad" destroyed

    daemon.restart()  # starts (no crash loop) and is ready
    with zenoh.open(daemon.client_config()) as s:
        _assert_predicts_like(query(s, keys.predict("good")), _reference(trace))
        listed = {i["name"]: i for i in admin(s, "test", "list")["instances"]}
        assert listed["good"]["state"] == "ready"
        # Never silently absent: listed as failed with the reason, info says why.
        assert listed["bad"]["state"] == "failed"
        assert "no usable snapshot" in listed["bad"]["error"]
        with pytest.raises(UnavailableError, match="no usable snapshot"):
            info(s, "bad")
    assert "bad" in daemon.log()
    assert daemon.running


def test_a_stray_file_with_a_wide_generation_loses_nothing_and_is_named_in_the_log(daemon):
    # Issue 8, item 3: an operator's copy "snapshot-9999999999.fncs.orig" made the daemon
    # number its next files 10000000000, which the next recovery did not recognise: the
    # steps in them were gone after a restart, with no warning.
    with zenoh.open(daemon.client_config()) as s:
        admin(s, "test", "create", name="a", n_features=M, n_actions=N)
        trace = _stream(s, "a", 0, 50, seed=11)
        _durable(s, "a", 49)
    assert daemon.stop() == 0
    inst = daemon.data_dir / "a"
    strays = ["snapshot-9999999999.fncs.orig", "journal-99999999999999999999999.fncj", "notes.txt"]
    for name in strays:
        (inst / name).write_bytes(b"not ours")
    daemon.restart()
    with zenoh.open(daemon.client_config()) as s:
        assert info(s, "a")["seq"] == 49
        trace += _stream(s, "a", 50, 50, seed=12)
        _durable(s, "a", 99)
        admin(s, "test", "snapshot", name="a")
        trace += _stream(s, "a", 100, 10, seed=13)
        _durable(s, "a", 109)
    daemon.kill()
    daemon.restart()
    with zenoh.open(daemon.client_config()) as s:
        got = info(s, "a")
        assert got["seq"] == 109, "every durable step survives the restarts"
        _assert_predicts_like(query(s, keys.predict("a")), _reference(trace))
    log = daemon.log()
    for name in strays:
        assert name in log, f"the log names the file it does not understand: {name}"
