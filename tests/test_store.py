"""InstanceStore on real files: roundtrip, keep-K rotation, durable_seq, fsync policies,
threads, listing, the on-disk format and the public names."""

from __future__ import annotations

import os
import struct
import threading
import time
import zlib
from pathlib import Path

import msgpack
import pytest

from fnc_service.storage import framing, journal, store
from fnc_service.storage.store import InstanceStore, list_instances
from protocol.errors import StorageError


def step(seq: int) -> dict:
    return {"kind": "step", "seq": seq, "sensors": [seq / 1000.0] * 4, "actions": [1, 0]}


def names(directory: Path) -> list[str]:
    return sorted(p.name for p in directory.iterdir())


def reopen(directory: Path, **options) -> store.Recovered:
    s = InstanceStore(directory, **options)
    try:
        return s.recover()
    finally:
        s.close()


def wait_for(predicate, timeout: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.005)
    return predicate()


# ------------------------------------------------------------------------- roundtrip
def test_snapshot_and_journal_roundtrip_through_a_new_store(tmp_path):
    s = InstanceStore(tmp_path / "a")
    assert s.recover().blob is None
    for i in range(5):
        s.append(step(i))
    info = s.save_snapshot(b"model-at-4", seq=4, meta={"n_features": 4, "names": ["r"]})
    s.append(step(5))
    s.append({"kind": "feedback", "channel": 0, "value": -1.0})
    s.close()

    assert Path(info["path"]).name == "snapshot-0000000001.fncs"
    assert info["seq"] == 4 and info["bytes"] == Path(info["path"]).stat().st_size
    assert info["generation"] == 1 and abs(info["time"] - time.time()) < 60
    rec = reopen(tmp_path / "a")
    assert rec.blob == b"model-at-4"
    assert rec.meta == {
        "n_features": 4,
        "names": ["r"],
        "seq": 4,
        "time": info["time"],
        "generation": 1,
    }
    assert rec.records == [step(5), {"kind": "feedback", "channel": 0, "value": -1.0}]
    assert rec.warnings == [] and rec.generation == 1 and not rec.lost


def test_records_made_before_any_snapshot_are_recovered_with_no_blob(tmp_path):
    s = InstanceStore(tmp_path / "a")
    records = [step(i) for i in range(20)]
    for r in records:
        s.append(r)
    s.close()
    rec = reopen(tmp_path / "a")
    assert rec.blob is None and rec.records == records and rec.warnings == []
    assert rec.generation is None


def test_append_without_recover_first_continues_the_existing_journal(tmp_path):
    s = InstanceStore(tmp_path / "a")
    s.append(step(0))
    s.close()
    s = InstanceStore(tmp_path / "a")
    s.append(step(1))  # implicit recovery picks the tail position
    s.close()
    assert reopen(tmp_path / "a").records == [step(0), step(1)]


def test_recover_twice_gives_the_same_state_and_appends_continue(tmp_path):
    s = InstanceStore(tmp_path / "a")
    s.recover()
    s.append(step(0))
    s.save_snapshot(b"x", seq=0, meta={})
    s.append(step(1))
    first = s.recover()
    second = s.recover()
    assert first == second and first.records == [step(1)]
    s.append(step(2))
    s.close()
    assert reopen(tmp_path / "a").records == [step(1), step(2)]


def test_values_of_every_msgpack_type_survive(tmp_path):
    record = {
        "seq": 3,
        "f": 0.1,
        "n": None,
        "b": True,
        "s": "é",
        "bin": b"\x00\xff",
        "nested": {"x": [1, [2, 3]]},
        "big": 2**63 - 1,
        "neg": -5,
    }
    s = InstanceStore(tmp_path / "a")
    s.append(record)
    s.close()
    assert reopen(tmp_path / "a").records == [record]


# -------------------------------------------------------------------------- rotation
@pytest.mark.parametrize("keep", [1, 2, 3])
def test_only_the_last_k_snapshots_and_the_journal_they_need_are_kept(tmp_path, keep):
    s = InstanceStore(tmp_path / "a", keep=keep)
    s.recover()
    seq = 0
    for _ in range(6):
        for _ in range(3):
            s.append(step(seq))
            seq += 1
        s.save_snapshot(f"state-{seq - 1}".encode(), seq=seq - 1, meta={})
    s.append(step(seq))
    s.close()
    kept = list(range(7 - keep, 7))
    # journal-7 is the next segment, created ahead so the next cut() does no disk I/O.
    assert names(tmp_path / "a") == sorted(
        [f"snapshot-{g:010d}.fncs" for g in kept] + [f"journal-{g:010d}.fncj" for g in kept + [7]]
    )
    rec = reopen(tmp_path / "a")
    assert rec.blob == b"state-17" and rec.records == [step(18)]


# ------------------------------------------------------------------------ durable_seq
def test_durable_seq_with_always_follows_every_append(tmp_path):
    s = InstanceStore(tmp_path / "a", fsync="always")
    assert s.durable_seq is None
    s.append(step(7))
    assert s.durable_seq == 7
    s.append({"kind": "feedback", "channel": 0, "value": 1.0})  # no seq: unchanged
    assert s.durable_seq == 7
    s.close()


def test_durable_seq_with_interval_waits_for_the_fsync(tmp_path):
    s = InstanceStore(tmp_path / "a", fsync="interval", fsync_interval_ms=60_000)
    s.append(step(1))
    assert s.durable_seq is None  # written to the OS, not yet fsynced
    s.flush()
    assert s.durable_seq == 1
    s.close()


def test_durable_seq_with_interval_advances_from_the_background_flusher(tmp_path):
    s = InstanceStore(tmp_path / "a", fsync="interval", fsync_interval_ms=20)
    for i in range(100):
        s.append(step(i))
    assert wait_for(lambda: s.durable_seq == 99), s.durable_seq
    s.append(step(100))
    assert wait_for(lambda: s.durable_seq == 100), s.durable_seq
    s.close()


def test_durable_seq_with_never_counts_what_the_os_holds(tmp_path):
    s = InstanceStore(tmp_path / "a", fsync="never")
    s.append(step(3))
    assert s.durable_seq == 3
    s.close()


def test_durable_seq_counts_the_snapshot_seq_and_survives_reopening(tmp_path):
    s = InstanceStore(tmp_path / "a", fsync="interval", fsync_interval_ms=60_000)
    s.recover()
    s.save_snapshot(b"blob", seq=41, meta={})
    assert s.durable_seq == 41
    s.append(step(42))
    assert s.durable_seq == 41
    s.close()  # close fsyncs
    s = InstanceStore(tmp_path / "a", fsync_interval_ms=60_000)
    s.recover()
    assert s.durable_seq == 42
    s.close()


def test_snapshot_with_no_seq_leaves_durable_seq_alone(tmp_path):
    s = InstanceStore(tmp_path / "a", fsync="always")
    s.append(step(5))
    s.save_snapshot(b"b", seq=None, meta={})
    assert s.durable_seq == 5
    s.close()
    rec = reopen(tmp_path / "a")
    assert rec.meta["seq"] is None and rec.records == []


# --------------------------------------------------------------------------- threads
def test_concurrent_appends_and_snapshots_lose_and_repeat_nothing(tmp_path):
    """The daemon's protocol: cut() with to_bytes() under the instance lock, save outside."""
    s = InstanceStore(tmp_path / "a", keep=2, fsync="interval", fsync_interval_ms=5)
    s.recover()
    lock = threading.Lock()
    applied = [0]  # the "model": how many steps it has seen
    total = 3000
    stop = threading.Event()
    errors: list[BaseException] = []

    saved = [0]  # snapshots written so far
    saved_cond = threading.Condition()

    def ingest():
        try:
            for i in range(total):
                if i and i % 600 == 0:
                    # Let a snapshot land mid-stream however the threads are scheduled
                    # (on a busy machine ingest could otherwise finish first).
                    with saved_cond:
                        target = saved[0] + 1
                        saved_cond.wait_for(lambda t=target: saved[0] >= t, timeout=10)
                with lock:
                    s.append(step(i))
                    applied[0] += 1
        except BaseException as exc:  # noqa: BLE001 - reported by the main thread
            errors.append(exc)
        finally:
            stop.set()

    def snapshots():
        try:
            while not stop.is_set():
                with lock:
                    blob, seq, cut = str(applied[0]).encode(), applied[0] - 1, s.cut()
                s.save_snapshot(blob, seq=seq if seq >= 0 else None, meta={}, cut=cut)
                with saved_cond:
                    saved[0] += 1
                    saved_cond.notify_all()
        except BaseException as exc:  # noqa: BLE001
            errors.append(exc)

    threads = [threading.Thread(target=ingest), threading.Thread(target=snapshots)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    assert not errors, errors
    s.close()
    rec = reopen(tmp_path / "a")
    in_blob = int(rec.blob) if rec.blob is not None else 0
    assert rec.generation is not None and rec.generation > 2, "snapshots did run"
    assert [r["seq"] for r in rec.records] == list(range(in_blob, total))


# --------------------------------------------------------------------- bad arguments
@pytest.mark.parametrize(
    "options",
    [
        {"keep": 0},
        {"keep": 1.5},
        {"fsync": "sometimes"},
        {"fsync_interval_ms": 0},
        {"fsync_interval_ms": float("nan")},
        {"fsync_interval_ms": "50"},
    ],
)
def test_bad_options_are_rejected_with_their_name(tmp_path, options):
    with pytest.raises(ValueError, match=next(iter(options))):
        InstanceStore(tmp_path / "a", **options)


def test_bad_records_are_rejected_and_the_journal_stays_clean(tmp_path):
    s = InstanceStore(tmp_path / "a")
    s.append(step(0))
    with pytest.raises(TypeError, match="dict"):
        s.append([1, 2])  # type: ignore[arg-type]
    with pytest.raises(TypeError, match="msgpack"):
        s.append({"seq": 1, "x": object()})
    with pytest.raises(ValueError, match="seq"):
        s.append({"seq": -1})
    with pytest.raises(ValueError, match="seq"):
        s.append({"seq": True})
    s.append(step(1))
    with pytest.raises(TypeError, match="blob"):
        s.save_snapshot("text", seq=None, meta={})  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="seq"):
        s.save_snapshot(b"", seq=-2, meta={})
    with pytest.raises(TypeError, match="meta"):
        s.save_snapshot(b"", seq=None, meta={1: 2})  # type: ignore[dict-item]
    with pytest.raises(ValueError, match="cut"):
        s.save_snapshot(b"", seq=None, meta={}, cut=99)
    s.close()
    rec = reopen(tmp_path / "a")
    assert rec.records == [step(0), step(1)] and rec.warnings == []


def test_a_closed_store_refuses_appends(tmp_path):
    s = InstanceStore(tmp_path / "a")
    s.append(step(0))
    s.close()
    s.close()  # idempotent
    with pytest.raises(RuntimeError, match="closed"):
        s.append(step(1))


def test_a_data_path_that_is_a_file_is_a_storage_error(tmp_path):
    (tmp_path / "a").write_text("not a directory")
    s = InstanceStore(tmp_path / "a")
    with pytest.raises(StorageError, match="not a directory"):
        s.recover()
    with pytest.raises(StorageError, match="not a directory"):
        s.append(step(0))
    blocked = InstanceStore(tmp_path / "a" / "deeper")
    with pytest.raises(StorageError, match="(?i)not a directory"):
        blocked.append(step(0))


# ----------------------------------------------------------------- listing, deleting
def test_list_instances_lists_only_instance_directories_with_state(tmp_path):
    assert list_instances(tmp_path / "missing") == []
    for name in ("beta", "alpha"):
        s = InstanceStore(tmp_path / name)
        s.append(step(0))
        s.close()
    (tmp_path / "empty").mkdir()
    (tmp_path / ".hidden").mkdir()
    (tmp_path / ".hidden" / "journal-0000000000.fncj").write_bytes(b"")
    (tmp_path / "a file").write_text("x")
    (tmp_path / "bad name!").mkdir()
    (tmp_path / "bad name!" / "journal-0000000000.fncj").write_bytes(b"")
    assert list_instances(tmp_path) == ["alpha", "beta"]


def test_delete_removes_the_instance(tmp_path):
    s = InstanceStore(tmp_path / "a")
    s.append(step(0))
    s.save_snapshot(b"x", seq=0, meta={})
    s.delete()
    assert not (tmp_path / "a").exists()
    assert list_instances(tmp_path) == [] and list(tmp_path.iterdir()) == []
    with pytest.raises(RuntimeError):
        s.append(step(1))
    InstanceStore(tmp_path / "never-created").delete()  # nothing to delete: no error


def test_a_late_delete_leaves_a_newer_instance_of_the_same_name_alone(tmp_path):
    old = InstanceStore(tmp_path / "a")
    old.append(step(0))
    old.save_snapshot(b"old", seq=0, meta={})
    os.rename(tmp_path / "a", tmp_path / "gone")  # the old directory, moved away
    new = InstanceStore(tmp_path / "a")  # a newer instance of that name
    new.append(step(5))
    new.save_snapshot(b"new", seq=5, meta={})
    before = names(tmp_path / "a")
    old.delete()  # must not remove the directory it did not open
    assert names(tmp_path / "a") == before
    new.close()
    assert reopen(tmp_path / "a").blob == b"new"


def test_files_of_any_generation_width_are_ours_and_others_are_left_alone(tmp_path):
    s = InstanceStore(tmp_path / "a", keep=1)
    s.recover()
    s.close()
    d = tmp_path / "a"
    strays = [
        "snapshot-9999999999.fncs.orig",
        "journal-0000000001.fncj.bak",
        "notes.tmp",
        "snapshot-00000000002.fncs",
        "journal-99999999999999999999999.fncj",
    ]
    for name in strays:
        (d / name).write_bytes(b"not ours")
    s = InstanceStore(d, keep=1)
    rec = s.recover()
    assert all(n in rec.warnings[-1] for n in strays), rec.warnings
    s._next_gen = 10**10  # as after ten billion snapshots: names grow to 11 digits
    s.append(step(1))
    s.save_snapshot(b"wide", seq=1, meta={})
    s.append(step(2))
    s.save_snapshot(b"wider", seq=2, meta={})  # prunes the older generations, not strays
    s.close()
    assert {"snapshot-10000000001.fncs", "journal-10000000001.fncj"} <= set(names(d))
    assert set(strays) <= set(names(d))
    rec = reopen(d)
    assert rec.blob == b"wider" and rec.meta["seq"] == 2


# ------------------------------------------------------------ the format, byte by byte
def test_journal_file_format_is_the_documented_one(tmp_path):
    s = InstanceStore(tmp_path / "a")
    s.append({"seq": 1})
    s.append({"kind": "feedback"})
    s.close()
    data = (tmp_path / "a" / "journal-0000000000.fncj").read_bytes()
    magic, version, reserved, gen, previous = struct.unpack_from("<4sHHQq", data, 0)
    assert (magic, version, reserved, gen, previous) == (b"FNCJ", 1, 0, 0, -1)
    pos, payloads = 24, []
    while pos < len(data):
        length, crc = struct.unpack_from("<II", data, pos)
        payload = data[pos + 8 : pos + 8 + length]
        assert zlib.crc32(payload, zlib.crc32(data[pos : pos + 4])) == crc
        payloads.append(msgpack.unpackb(payload))
        pos += 8 + length
    assert payloads == [{"seq": 1}, {"kind": "feedback"}] and pos == len(data)


def _records(data: bytes, pos: int) -> list[bytes]:
    """The payloads of the records from ``pos``, each checked against its crc32."""
    payloads = []
    while pos < len(data):
        length, crc = struct.unpack_from("<II", data, pos)
        payload = data[pos + 8 : pos + 8 + length]
        assert len(payload) == length
        assert zlib.crc32(payload, zlib.crc32(data[pos : pos + 4])) == crc
        payloads.append(payload)
        pos += 8 + length
    return payloads


def test_snapshot_file_format_is_the_documented_one(tmp_path):
    """Version 2: the journal's header and records, a meta record, then the model bytes."""
    s = InstanceStore(tmp_path / "a")
    info = s.save_snapshot(b"BLOB", seq=2, meta={"k": "v"})
    s.close()
    data = Path(info["path"]).read_bytes()
    magic, version, flags, gen, previous = struct.unpack_from("<4sHHQq", data, 0)
    assert (magic, version, flags, gen, previous) == (b"FNCS", framing.FILE_VERSION, 0, 1, -1)
    meta, *pieces = _records(data, 24)
    assert msgpack.unpackb(meta) == {
        "k": "v",
        "seq": 2,
        "time": info["time"],
        "generation": 1,
        "blob_bytes": 4,
    }
    assert pieces == [b"BLOB"] and len(data) == info["bytes"]


def test_a_model_bigger_than_one_record_is_split_and_read_back(tmp_path, monkeypatch):
    from fnc_service.storage import snapshots

    monkeypatch.setattr(snapshots, "MAX_RECORD_BYTES", 1000)
    blob = os.urandom(2500)
    s = InstanceStore(tmp_path / "a")
    info = s.save_snapshot(blob, seq=0, meta={})
    s.close()
    _meta, *pieces = _records(Path(info["path"]).read_bytes(), 24)
    assert [len(p) for p in pieces] == [1000, 1000, 500]
    assert reopen(tmp_path / "a").blob == blob


def _write_v1_snapshot(path: Path, gen: int, meta: dict, blob: bytes) -> None:
    """A snapshot file as version 1 wrote it (header with both lengths, crc32 at the end),
    byte for byte as documented in fnc_service.storage.snapshots."""
    meta_bytes = msgpack.packb(meta, use_bin_type=True)
    head = struct.pack("<4sHHQIQ", b"FNCS", 1, 0, gen, len(meta_bytes), len(blob))
    body = head + meta_bytes + blob
    path.write_bytes(body + struct.pack("<I", zlib.crc32(body)))


def test_version_1_snapshots_are_still_read_and_checked(tmp_path):
    d = tmp_path / "a"
    d.mkdir()
    _write_v1_snapshot(
        d / "snapshot-0000000001.fncs",
        1,
        {"k": "v", "seq": 4, "time": 1.5, "generation": 1},
        b"OLD ONE",
    )
    _write_v1_snapshot(
        d / "snapshot-0000000002.fncs", 2, {"seq": 9, "time": 2.5, "generation": 2}, b"OLD TWO"
    )
    bad = bytearray((d / "snapshot-0000000002.fncs").read_bytes())
    bad[30] ^= 0x40
    (d / "snapshot-0000000002.fncs").write_bytes(bytes(bad))
    s = InstanceStore(d)
    rec = s.recover()
    assert rec.blob == b"OLD ONE" and rec.meta == {"k": "v", "seq": 4, "time": 1.5, "generation": 1}
    assert any("snapshot-0000000002.fncs: checksum mismatch" in w for w in rec.warnings)
    assert s.durable_seq == 4
    info = s.save_snapshot(b"NEW", seq=5, meta={})  # written in the current version
    s.close()
    assert Path(info["path"]).read_bytes()[4:6] == framing.FILE_VERSION.to_bytes(2, "little")
    assert reopen(d).blob == b"NEW"


@pytest.mark.parametrize(
    "damage", ["cut_in_piece", "cut_at_record", "extra_record", "previous", "flags"]
)
def test_a_damaged_version_2_snapshot_is_refused_with_its_reason(tmp_path, damage):
    from fnc_service.storage.snapshots import SnapshotDamaged, read_snapshot

    s = InstanceStore(tmp_path / "a")
    info = s.save_snapshot(b"0123456789", seq=1, meta={})
    s.close()
    path = Path(info["path"])
    data = path.read_bytes()
    if damage == "cut_in_piece":
        data, reason = data[:-3], "torn record"
    elif damage == "cut_at_record":
        data, reason = data[: -(8 + 10)], "truncated: meta promises 10 bytes"
    elif damage == "extra_record":
        data, reason = data + framing.encode_frame(b"x"), "trailing bytes"
    elif damage == "previous":
        data, reason = data[:16] + struct.pack("<q", 3) + data[24:], "previous generation 3"
    else:
        data, reason = data[:6] + b"\x01\x00" + data[8:], "unknown flags"
    path.write_bytes(data)
    with pytest.raises(SnapshotDamaged, match=reason):
        read_snapshot(path, 1)


# ------------------------------------------------------------------------ public API
def test_store_public_names_are_pinned():
    assert set(store.__all__) == {
        "FSYNC_POLICIES",
        "FILE_VERSION",
        "Flusher",
        "InstanceStore",
        "Recovered",
        "list_instances",
        "read_snapshot",
    }
    assert set(journal.__all__) >= {"encode_frame", "scan_segment", "MAX_RECORD_BYTES"}
    for module in (store, journal):
        for name in module.__all__:
            assert hasattr(module, name), name
    members = {
        "append",
        "flush",
        "durable_seq",
        "durability",
        "recovered_completion",
        "recover",
        "save_snapshot",
        "cut",
        "delete",
        "close",
        "error",
    }
    assert members <= set(dir(InstanceStore))


# ------------------------------------------------------------------ cut and retiring
def test_cut_after_a_snapshot_switches_to_the_segment_made_in_advance(tmp_path):
    s = InstanceStore(tmp_path / "a")
    s.append(step(0))
    s.save_snapshot(b"one", seq=0, meta={})
    s.append(step(1))
    before = names(tmp_path / "a")
    gen = s.cut()  # taken with the blob below: it holds step 1, not step 2
    assert names(tmp_path / "a") == before and f"journal-{gen:010d}.fncj" in before
    s.append(step(2))
    s.save_snapshot(b"two", seq=1, meta={}, cut=gen)
    s.close()
    rec = reopen(tmp_path / "a")
    assert rec.blob == b"two" and rec.records == [step(2)] and rec.generation == gen


def test_records_in_a_segment_switched_away_from_become_durable(tmp_path):
    s = InstanceStore(tmp_path / "a", fsync="interval", fsync_interval_ms=20)
    s.append(step(1))
    s.cut()  # step 1 now sits in a retired segment, not yet fsynced
    assert wait_for(lambda: s.durable_seq == 1), s.durable_seq
    s.close()


def test_an_fsync_failure_pauses_appends_until_a_snapshot_succeeds(tmp_path):
    """A real kernel fsync error: EINVAL from a pipe standing in for a failing disk."""
    s = InstanceStore(tmp_path / "a", fsync="interval", fsync_interval_ms=60_000)
    s.append(step(0))
    s.flush()
    read_end, write_end = os.pipe()
    real_fd, s._fd = s._fd, write_end  # the segment's fd now fails every fsync
    try:
        s.append(step(1))
        with pytest.raises(StorageError, match="fsync failed"):
            s.flush()
        assert s.error is not None and "paused until a snapshot" in s.error
        with pytest.raises(StorageError, match="fsync failed"):
            s.append(step(2))  # sticky: the kernel may have dropped the pages
        assert s.durable_seq == 0
        info = s.save_snapshot(b"full state", seq=1, meta={})
        assert s.error is None and s.durable_seq == 1
        s.append(step(2))
        s.close()
    finally:
        os.close(read_end)
        os.close(real_fd)
    rec = reopen(tmp_path / "a")
    assert rec.blob == b"full state" and rec.records == [step(2)]
    assert rec.generation == info["generation"]
