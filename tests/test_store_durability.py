"""The store as the one owner of durability: ``durability()`` (durable_seq and
durable_completed, SPEC section 12), the flush of a completion at the journal's tail, and
the flusher's thread started and stopped by its owner."""

from __future__ import annotations

import subprocess
import sys
import threading
import time

import pytest

from fnc_service.storage.flusher import Flusher
from fnc_service.storage.store import TAIL_QUIET_S, InstanceStore


def observe(seq: int, *, act: bool = False) -> dict:
    record = {"t": "step", "seq": seq, "sensors": [0.5, 0.25]}
    if act:
        record["actions"] = [1, 0]
    return record


def act(seq: int) -> dict:
    return {"t": "step", "seq": seq, "actions": [0, 1]}


def wait_for(predicate, timeout: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.005)
    return predicate()


def flusher_threads() -> list[threading.Thread]:
    return [t for t in threading.enumerate() if t.name.startswith("fnc-") and "flusher" in t.name]


def test_a_step_observed_and_completed_in_one_record_is_completed_once_fsynced(tmp_path):
    s = InstanceStore(tmp_path / "a", fsync="interval", fsync_interval_ms=60_000)
    assert s.durability() == (None, False)
    s.append(observe(0, act=True), completes=True)
    assert s.durability() == (None, False)  # in the OS, not fsynced
    s.flush()
    assert s.durability() == (0, True)
    s.append(observe(1))  # observed, not completed
    s.flush()
    assert s.durability() == (1, False)
    s.close()


def test_an_act_only_completion_at_the_tail_is_fsynced_without_waiting_for_the_interval(tmp_path):
    s = InstanceStore(tmp_path / "a", fsync="interval", fsync_interval_ms=60_000)
    s.append(observe(3))
    s.flush()
    assert s.durability() == (3, False)
    t0 = time.monotonic()
    s.append(act(3), completes=True)
    assert s.durability() == (3, False)  # written, not yet fsynced
    assert wait_for(lambda: s.durability() == (3, True), timeout=3.0), s.durability()
    took = time.monotonic() - t0
    # SPEC section 12: "within ~0.2 s once the instance is quiet" (slack for a busy host).
    assert TAIL_QUIET_S <= took < 1.0, took
    s.close()


def test_the_tail_completion_waits_while_records_keep_coming_then_is_fsynced(tmp_path):
    s = InstanceStore(tmp_path / "a", fsync="interval", fsync_interval_ms=60_000)
    s.append(observe(0))
    s.flush()
    s.append(act(0), completes=True)
    for seq in range(1, 40):  # a stream: each step observed, then completed apart
        s.append(observe(seq))
        s.append(act(seq), completes=True)
        time.sleep(0.005)
    assert wait_for(lambda: s.durability() == (39, True), timeout=3.0), s.durability()
    s.close()


def test_a_later_completion_does_not_count_for_an_older_durable_step(tmp_path):
    s = InstanceStore(tmp_path / "a", fsync="interval", fsync_interval_ms=60_000)
    s.append(observe(0, act=True), completes=True)
    s.flush()
    s.append(observe(1))
    s.append(act(1), completes=True)  # not fsynced: durable_seq is still 0 ...
    assert s.durability() == (0, False)  # ... and its completion is no longer the latest
    s.close()


@pytest.mark.parametrize("policy", ["always", "never"])
def test_always_and_never_report_a_completion_at_once(tmp_path, policy):
    s = InstanceStore(tmp_path / "a", fsync=policy)
    s.append(observe(0))
    assert s.durability() == (0, False)
    s.append(act(0), completes=True)
    assert s.durability() == (0, True)
    s.close()


def test_a_snapshot_makes_the_completion_it_holds_durable(tmp_path):
    s = InstanceStore(tmp_path / "a", fsync="interval", fsync_interval_ms=60_000)
    s.append(observe(0))
    s.append(act(0), completes=True)
    cut = s.cut()
    s.save_snapshot(b"state", seq=0, meta={}, cut=cut)
    assert s.durability() == (0, True)
    s.close()


def test_after_recovery_the_caller_says_whether_the_last_step_is_completed(tmp_path):
    s = InstanceStore(tmp_path / "a", fsync="interval", fsync_interval_ms=60_000)
    s.append(observe(0, act=True), completes=True)
    s.close()
    s = InstanceStore(tmp_path / "a")
    s.recover()
    assert s.durability() == (0, False)  # the store cannot know what a record means
    s.recovered_completion(0)
    assert s.durability() == (0, True)
    s.recovered_completion(None)  # e.g. the recovered state has step 0 pending
    assert s.durability() == (0, False)
    with pytest.raises(ValueError, match="seq"):
        s.recovered_completion(-1)
    s.close()


def test_a_completion_needs_a_seq(tmp_path):
    s = InstanceStore(tmp_path / "a")
    with pytest.raises(ValueError, match="no seq"):
        s.append({"t": "feedback", "value": 1.0}, completes=True)
    assert s.durable_records == 0
    s.close()


# ---------------------------------------------------------------------- the flusher
def test_a_store_without_a_flusher_runs_its_own_and_stops_it_on_close(tmp_path):
    before = set(flusher_threads())
    s = InstanceStore(tmp_path / "a", fsync="interval", fsync_interval_ms=10)
    s.append(observe(0))
    assert wait_for(lambda: s.durable_seq == 0)
    assert len(set(flusher_threads()) - before) == 1
    s.close()
    assert set(flusher_threads()) - before == set()


def test_a_shared_flusher_serves_many_stores_with_one_thread(tmp_path):
    before = set(flusher_threads())
    flusher = Flusher()
    flusher.start()
    stores = [
        InstanceStore(tmp_path / f"s{i}", fsync="interval", fsync_interval_ms=10, flusher=flusher)
        for i in range(5)
    ]
    for i, s in enumerate(stores):
        s.append(observe(i))
    assert wait_for(lambda: [s.durable_seq for s in stores] == [0, 1, 2, 3, 4])
    assert len(set(flusher_threads()) - before) == 1
    for s in stores:
        s.close()
    flusher.stop()
    assert set(flusher_threads()) - before == set()
    with pytest.raises(RuntimeError, match="stopped"):
        flusher.start()


def test_stopping_a_flusher_runs_what_was_still_scheduled(tmp_path):
    flusher = Flusher()
    flusher.start()
    s = InstanceStore(tmp_path / "a", fsync="interval", fsync_interval_ms=60_000, flusher=flusher)
    s.append(observe(7))
    assert s.durable_seq is None
    flusher.stop()
    assert s.durable_seq == 7
    s.append(observe(8))  # no flusher running any more: the store fsyncs by itself
    assert s.durable_seq == 8
    s.close()


def test_the_registry_starts_its_flusher_and_close_stops_it(tmp_path):
    from fnc_service.daemon.config import Config
    from fnc_service.daemon.registry import Registry

    before = set(flusher_threads())
    reg = Registry(Config.model_validate({"service": {"data_dir": str(tmp_path / "d")}}))
    reg.restore_all()
    assert reg.flusher.running and len(set(flusher_threads()) - before) == 1
    reg.close()
    assert not reg.flusher.running and set(flusher_threads()) - before == set()


def test_recovery_does_not_import_the_store():
    """No import cycle: recovery returns a value that the store applies."""
    code = (
        "import sys, fnc_service.storage.recovery as r; "
        "assert 'fnc_service.storage.store' not in sys.modules; "
        "assert r.Recovered.__module__ == 'fnc_service.storage.recovery'"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_the_daemon_reports_an_act_only_completion_durable_under_a_long_interval(tmp_path):
    """SPEC section 12: with fsync_interval_ms far above 0.2 s, the completion sent apart
    still becomes durable (``durable_completed``) soon after the instance goes quiet."""
    import zenoh
    from support.daemon import start_daemon
    from support.wire import Events, admin, info, step_publisher

    from protocol import codec, keys
    from protocol.messages import step_to_wire

    cfg = tmp_path / "slow-fsync.toml"
    cfg.write_text('[journal]\nfsync = "interval"\nfsync_interval_ms = 60000\n')
    d = start_daemon(tmp_path / "data", config_file=cfg)
    try:
        with zenoh.open(d.client_config()) as s:
            admin(s, "test", "create", name="a", n_features=2, n_actions=2)
            with Events(s, keys.events("a")) as ev:
                pub = step_publisher(s, "a")
                pub.put(codec.encode(step_to_wire(0, [0.5, 0.5], [1.0])))
                # The observation waits for the 60 s interval; the snapshot written at
                # create does not hold it, so nothing is durable yet.
                time.sleep(0.5)
                assert info(s, "a")["durable_seq"] is None
                pub.put(codec.encode(step_to_wire(0, actions=[1, 0])))
                t0 = time.monotonic()
                ev.wait_for(
                    lambda e: (
                        e["kind"] == "durable"
                        and e["durable_seq"] == 0
                        and e["durable_completed"] is True
                    ),
                    timeout=5,
                )
                assert time.monotonic() - t0 < 2.0
    finally:
        d.stop()
