"""Disk full and read-only data directories, on a real small tmpfs mounted by the test.

Mounting needs root with CAP_SYS_ADMIN; where that is refused the tests are skipped with
the mount error as the reason (root bypasses chmod, so "unwritable" is a read-only
remount here, and a data path that is a file is covered in test_store.py).
"""

from __future__ import annotations

import subprocess
from pathlib import Path

import pytest
from support.tmpfs import small_tmpfs

from fnc_service.storage.store import InstanceStore, list_instances
from protocol.errors import StorageError


def _run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(args, capture_output=True, text=True, timeout=30)


@pytest.fixture
def small_fs(tmp_path):
    """A 256 KiB tmpfs; yields its mount point, always unmounted afterwards."""
    with small_tmpfs(tmp_path / "mnt", "256k") as mnt:
        yield mnt


def big_step(seq: int) -> dict:
    return {"kind": "step", "seq": seq, "sensors": [seq / 7.0] * 300}  # ~2.7 kB


def fill_until_full(s: InstanceStore, start: int = 0) -> tuple[int, StorageError]:
    """Append until the disk is full; returns the next unacknowledged seq and the error."""
    seq = start
    for _ in range(10_000):
        try:
            s.append(big_step(seq))
        except StorageError as exc:
            return seq, exc
        seq += 1
    raise AssertionError("the small file system never filled up")


def test_disk_full_append_raises_a_clear_error_and_rolls_back(small_fs):
    filler = small_fs / "filler"
    filler.write_bytes(b"x" * 64 * 1024)
    s = InstanceStore(small_fs / "a", fsync="always")
    s.recover()
    failed, exc = fill_until_full(s)
    assert failed > 10
    text = str(exc)
    assert "No space left on device (ENOSPC)" in text and "journal-0000000000.fncj" in text
    assert "not stored" in text
    assert s.durable_seq == failed - 1
    with pytest.raises(StorageError):  # still full: still refused, nothing half-written
        s.append(big_step(failed))
    filler.unlink()  # the operator frees space: the very next append works
    s.append(big_step(failed))
    s.append(big_step(failed + 1))
    s.close()
    check = InstanceStore(small_fs / "a")
    rec = check.recover()
    check.close()
    assert [r["seq"] for r in rec.records] == list(range(failed + 2))
    assert rec.warnings == [], "the failed appends left no partial record behind"


def test_disk_full_snapshot_raises_and_keeps_the_previous_state(small_fs):
    s = InstanceStore(small_fs / "a", keep=2)
    s.recover()
    s.append(big_step(0))
    s.save_snapshot(b"small", seq=0, meta={})
    s.append(big_step(1))
    with pytest.raises(StorageError, match=r"snapshot-\d+\.fncs: cannot write snapshot: No space"):
        s.save_snapshot(b"B" * 400 * 1024, seq=1, meta={})
    assert not list(small_fs.glob("a/*.tmp")), "the partial temp file was removed"
    assert s.durable_seq == 1 or s.durable_seq == 0
    s.append(big_step(2))  # the journal carries on
    s.close()
    check = InstanceStore(small_fs / "a")
    rec = check.recover()
    check.close()
    assert rec.blob == b"small" and [r["seq"] for r in rec.records] == [1, 2]
    assert rec.warnings == []


def test_a_full_disk_after_the_cut_loses_nothing_once_space_returns(small_fs):
    filler = small_fs / "filler"
    filler.write_bytes(b"x" * 32 * 1024)
    s = InstanceStore(small_fs / "a", keep=3)
    s.recover()
    s.save_snapshot(b"s1", seq=None, meta={})
    failed, _ = fill_until_full(s)
    with pytest.raises(StorageError):
        s.save_snapshot(b"s" * 100_000, seq=failed - 1, meta={})
    filler.unlink()
    info = s.save_snapshot(b"s2", seq=failed - 1, meta={})
    s.append(big_step(failed))
    s.close()
    check = InstanceStore(small_fs / "a", keep=3)
    rec = check.recover()
    check.close()
    assert rec.blob == b"s2" and rec.meta["generation"] == info["generation"]
    assert [r["seq"] for r in rec.records] == [failed] and rec.warnings == []


def test_a_read_only_data_dir_is_a_storage_error_and_the_data_survives(small_fs):
    s = InstanceStore(small_fs / "a")
    s.append(big_step(0))
    s.save_snapshot(b"state", seq=0, meta={})
    s.append(big_step(1))
    s.close()
    remount = _run("mount", "-o", "remount,ro", str(small_fs))
    if remount.returncode != 0:
        pytest.skip(f"cannot remount read-only here: {remount.stderr.strip()}")
    try:
        assert list_instances(small_fs) == ["a"]
        ro = InstanceStore(small_fs / "a")
        with pytest.raises(StorageError, match=r"Read-only file system \(EROFS\)"):
            ro.recover()
        with pytest.raises(StorageError, match="Read-only"):
            ro.append(big_step(2))
        fresh = InstanceStore(small_fs / "b")
        with pytest.raises(StorageError, match="Read-only"):
            fresh.append(big_step(0))
    finally:
        assert _run("mount", "-o", "remount,rw", str(small_fs)).returncode == 0
    check = InstanceStore(small_fs / "a")
    rec = check.recover()
    check.close()
    assert rec.blob == b"state" and rec.records == [big_step(1)] and rec.warnings == []


def test_mounting_is_really_small(small_fs: Path):
    """Guards the fixture itself: the disk-full tests mean nothing on a large disk."""
    with pytest.raises(OSError, match="No space left"):
        (small_fs / "big").write_bytes(b"x" * 512 * 1024)
