"""Crash simulations on real files: torn and flipped journal tails, damaged snapshots,
leftover temp files, broken chains, and a real SIGKILL of a writing process."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import tempfile
import textwrap
from pathlib import Path

import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from fnc_service.storage.journal import SEGMENT_HEADER_SIZE, scan_segment
from fnc_service.storage.store import InstanceStore

REPO = Path(__file__).resolve().parents[1]


def step(seq: int) -> dict:
    return {"kind": "step", "seq": seq, "sensors": [0.25] * 8, "actions": [0, 1]}


def seg(directory: Path, gen: int) -> Path:
    return directory / f"journal-{gen:010d}.fncj"


def snap(directory: Path, gen: int) -> Path:
    return directory / f"snapshot-{gen:010d}.fncs"


def reopen(directory: Path):
    s = InstanceStore(directory, keep=3)
    try:
        return s.recover()
    finally:
        s.close()


def build_history(directory: Path, *, keep: int = 3) -> list[list[dict]]:
    """Snapshots 1..3 with 4 steps journalled after each; returns each segment's records."""
    s = InstanceStore(directory, keep=keep)
    s.recover()
    seq, segments = 0, []
    for _ in range(3):
        s.save_snapshot(f"state-{seq}".encode(), seq=seq - 1 if seq else None, meta={})
        records = []
        for _ in range(4):
            records.append(step(seq))
            s.append(step(seq))
            seq += 1
        segments.append(records)
    s.close()
    return segments


def flip(path: Path, offset: int) -> None:
    data = bytearray(path.read_bytes())
    data[offset] ^= 0x5A
    path.write_bytes(bytes(data))


# ------------------------------------------------------------------- journal tails
def test_a_journal_torn_mid_record_is_truncated_and_appends_continue_cleanly(tmp_path):
    d = tmp_path / "a"
    s = InstanceStore(d)
    for i in range(10):
        s.append(step(i))
    s.close()
    path = seg(d, 0)
    full = path.stat().st_size
    os.truncate(path, full - 7)  # the last record loses its last 7 bytes
    rec = reopen(d)
    assert rec.records == [step(i) for i in range(9)]
    (warning,) = rec.warnings
    record_size = (full - SEGMENT_HEADER_SIZE) // 10
    assert path.name in warning and f"offset {full - record_size}" in warning
    assert "torn" in warning and "truncated" in warning
    assert path.stat().st_size == full - record_size

    s = InstanceStore(d)
    s.append(step(9))
    s.close()
    rec = reopen(d)
    assert rec.records == [step(i) for i in range(10)] and rec.warnings == []


@pytest.mark.parametrize("cut_at", [1, 4, 8, 9])
def test_every_torn_frame_position_keeps_exactly_the_complete_records(tmp_path, cut_at):
    d = tmp_path / "a"
    s = InstanceStore(d)
    s.append(step(0))
    s.close()
    good = seg(d, 0).stat().st_size
    s = InstanceStore(d)
    s.append(step(1))
    s.close()
    os.truncate(seg(d, 0), good + cut_at)
    rec = reopen(d)
    assert rec.records == [step(0)] and len(rec.warnings) == 1
    assert f"offset {good}" in rec.warnings[0]


def test_a_flipped_byte_in_the_last_record_fails_its_checksum(tmp_path):
    d = tmp_path / "a"
    s = InstanceStore(d)
    for i in range(3):
        s.append(step(i))
    s.close()
    flip(seg(d, 0), seg(d, 0).stat().st_size - 3)
    rec = reopen(d)
    assert rec.records == [step(0), step(1)]
    assert "checksum mismatch" in rec.warnings[0]


def test_a_zero_filled_tail_from_a_power_loss_is_cut_off(tmp_path):
    d = tmp_path / "a"
    s = InstanceStore(d)
    s.append(step(0))
    s.close()
    with open(seg(d, 0), "ab") as f:
        f.write(b"\0" * 4096)
    rec = reopen(d)
    assert rec.records == [step(0)] and "4096 bytes truncated" in rec.warnings[0]


def test_a_huge_length_field_is_damage_not_an_allocation(tmp_path):
    d = tmp_path / "a"
    s = InstanceStore(d)
    s.append(step(0))
    s.close()
    with open(seg(d, 0), "ab") as f:
        f.write(b"\xff\xff\xff\xff" + b"\0" * 12)
    rec = reopen(d)
    assert rec.records == [step(0)] and "over the" in rec.warnings[0]


def test_a_checksummed_record_that_is_not_a_map_is_rejected(tmp_path):
    from fnc_service.storage.journal import encode_frame

    d = tmp_path / "a"
    s = InstanceStore(d)
    s.append(step(0))
    s.close()
    with open(seg(d, 0), "ab") as f:
        f.write(encode_frame(b"\x93\x01\x02\x03"))  # msgpack [1, 2, 3]
        f.write(encode_frame(b"\x81\xa3seq\xa1x"))  # {"seq": "x"}
    rec = reopen(d)
    assert rec.records == [step(0)] and "not a map" in rec.warnings[0]


def test_a_torn_segment_header_from_a_crash_during_cut_is_rewritten(tmp_path):
    d = tmp_path / "a"
    build_history(d)
    with open(seg(d, 4), "wb") as f:  # crash after create, before the header was written
        f.write(b"FNC")
    rec = reopen(d)
    assert rec.blob == b"state-8" and [r["seq"] for r in rec.records] == [8, 9, 10, 11]
    assert "header truncated" in rec.warnings[0]
    s = InstanceStore(d)
    s.append(step(12))
    s.close()
    rec = reopen(d)
    assert [r["seq"] for r in rec.records] == [8, 9, 10, 11, 12] and rec.warnings == []


# ---------------------------------------------------------------------- snapshots
@pytest.mark.parametrize(
    "damage, reason",
    [
        (lambda p: flip(p, p.stat().st_size // 2), "checksum mismatch"),
        (lambda p: flip(p, 0), "bad magic"),
        (lambda p: os.truncate(p, p.stat().st_size - 5), "truncated"),
        (lambda p: os.truncate(p, 10), "shorter than the header"),
        (lambda p: p.write_bytes(b""), "shorter than the header"),
        (lambda p: p.write_bytes(p.read_bytes() + b"x"), "trailing bytes"),
        (
            lambda p: p.write_bytes(p.read_bytes()[:4] + b"\x03\x00" + p.read_bytes()[6:]),
            "format version 3",
        ),
    ],
    ids=["flip", "magic", "tail", "head", "empty", "trailing", "future"],
)
def test_a_damaged_newest_snapshot_falls_back_to_the_previous_plus_its_journal(
    tmp_path, damage, reason
):
    d = tmp_path / "a"
    segments = build_history(d)
    newest = snap(d, 3)
    damage(newest)
    rec = reopen(d)
    assert rec.blob == b"state-4" and rec.generation == 2
    assert rec.records == segments[1] + segments[2]
    assert newest.name in rec.warnings[0] and reason in rec.warnings[0]
    assert not newest.exists() and (d / (newest.name + ".corrupt")).exists()
    again = reopen(d)  # the repair is stable: same state, nothing more to say
    assert (again.blob, again.records, again.warnings) == (rec.blob, rec.records, [])


def test_two_damaged_snapshots_fall_back_two_generations(tmp_path):
    d = tmp_path / "a"
    segments = build_history(d)
    flip(snap(d, 3), 40)
    os.truncate(snap(d, 2), 30)
    rec = reopen(d)
    assert rec.blob == b"state-0" and rec.records == segments[0] + segments[1] + segments[2]
    assert len(rec.warnings) == 2


def test_snapshots_all_damaged_but_the_journal_from_the_start_rebuilds_everything(tmp_path):
    d = tmp_path / "a"
    s = InstanceStore(d, keep=3)
    s.append(step(0))  # journal-0: before any snapshot
    s.save_snapshot(b"s1", seq=0, meta={})
    s.append(step(1))
    s.close()
    flip(snap(d, 1), 30)
    rec = reopen(d)
    assert rec.blob is None and rec.records == [step(0), step(1)] and not rec.lost


def test_snapshots_all_damaged_with_the_early_journal_pruned_reports_lost(tmp_path):
    d = tmp_path / "a"
    build_history(d, keep=1)
    flip(snap(d, 3), 30)
    rec = reopen(d)
    assert rec.lost and rec.blob is None and rec.records == []
    assert any("nothing usable" in w for w in rec.warnings)
    s = InstanceStore(d)  # the instance is usable again from an empty state
    s.append(step(100))
    s.save_snapshot(b"fresh", seq=100, meta={})
    s.close()
    rec = reopen(d)
    assert rec.blob == b"fresh" and rec.warnings == []


def test_a_leftover_temp_file_is_removed_and_never_loaded(tmp_path):
    d = tmp_path / "a"
    segments = build_history(d)
    leftover = d / "snapshot-0000000004.fncs.tmp"
    leftover.write_bytes(snap(d, 3).read_bytes()[:50])
    rec = reopen(d)
    assert rec.blob == b"state-8" and rec.records == segments[2]
    assert "leftover temporary file (50 bytes)" in rec.warnings[0]
    assert not leftover.exists()


def test_the_newest_valid_snapshot_wins_over_older_ones(tmp_path):
    d = tmp_path / "a"
    segments = build_history(d)
    rec = reopen(d)
    assert rec.blob == b"state-8" and rec.records == segments[2] and rec.warnings == []


# ----------------------------------------------------------------- broken chains
def test_damage_in_a_middle_segment_ends_replay_there(tmp_path):
    d = tmp_path / "a"
    segments = build_history(d)
    flip(snap(d, 3), 30)  # force replay through segment 2 into segment 3
    middle = seg(d, 2)
    size = middle.stat().st_size
    os.truncate(middle, size - 3)
    rec = reopen(d)
    assert rec.blob == b"state-4" and rec.records == segments[1][:3]
    text = "\n".join(rec.warnings)
    assert middle.name in text and seg(d, 3).name in text and "skipped" in text
    assert (d / (middle.name + ".corrupt")).stat().st_size == size - 3
    assert not seg(d, 3).exists()
    s = InstanceStore(d)  # appends continue after the last good record
    s.append(step(99))
    s.close()
    assert reopen(d).records == segments[1][:3] + [step(99)]


def test_a_missing_middle_segment_is_detected_as_a_gap(tmp_path):
    d = tmp_path / "a"
    segments = build_history(d)
    flip(snap(d, 3), 30)
    flip(snap(d, 2), 30)
    seg(d, 2).unlink()
    rec = reopen(d)
    assert rec.blob == b"state-0" and rec.records == segments[0]
    assert any("a segment is missing" in w for w in rec.warnings)


def test_a_missing_segment_after_the_base_snapshot_is_reported(tmp_path):
    d = tmp_path / "a"
    build_history(d)
    seg(d, 3).unlink()
    rec = reopen(d)
    assert rec.blob == b"state-8" and rec.records == []
    assert any("missing" in w for w in rec.warnings)


# ------------------------------------------------------------------ random damage
@settings(max_examples=60, deadline=None)
@given(
    n=st.integers(1, 12),
    where=st.floats(0, 1, exclude_max=True),
    mode=st.sampled_from(["truncate", "flip", "garbage"]),
    garbage=st.binary(min_size=1, max_size=64),
)
def test_random_tail_damage_never_raises_and_keeps_a_prefix(n, where, mode, garbage):
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp) / "a"
        s = InstanceStore(d)
        records = [step(i) for i in range(n)]
        for r in records:
            s.append(r)
        s.close()
        path = seg(d, 0)
        size = path.stat().st_size
        offset = SEGMENT_HEADER_SIZE + int(where * (size - SEGMENT_HEADER_SIZE))
        if mode == "truncate":
            os.truncate(path, offset)
        elif mode == "flip":
            flip(path, offset)
        else:
            with open(path, "ab") as f:
                f.write(garbage)
        rec = reopen(d)
        assert rec.records == records[: len(rec.records)]
        if mode == "garbage":
            assert rec.records == records and rec.warnings
        elif mode == "flip":
            assert len(rec.records) < n and rec.warnings
        else:  # a cut exactly at a record boundary looks like a shorter clean journal
            assert len(rec.records) < n
        s = InstanceStore(d)
        s.append(step(1000))
        s.close()
        again = reopen(d)
        assert again.records == rec.records + [step(1000)] and again.warnings == []


# ------------------------------------------------------------------------ SIGKILL
_WRITER = textwrap.dedent(
    """
    import sys
    from fnc_service.storage.store import InstanceStore
    s = InstanceStore(sys.argv[1], keep=2, fsync=sys.argv[2])
    s.recover()
    seq = 0
    while True:
        s.append({"kind": "step", "seq": seq, "sensors": [0.5] * 16})
        print(seq, flush=True)  # acknowledged: append returned
        seq += 1
        if seq % 97 == 0:
            s.save_snapshot(str(seq).encode() * 5000, seq=seq - 1, meta={})
    """
)


@pytest.mark.parametrize(
    "policy, kill_after", [("interval", 150), ("never", 400), ("interval", 777), ("always", 60)]
)
def test_sigkill_mid_stream_loses_no_acknowledged_record(tmp_path, policy, kill_after):
    d = tmp_path / "a"
    proc = subprocess.Popen(
        [sys.executable, "-c", _WRITER, str(d), policy],
        stdout=subprocess.PIPE,
        cwd=REPO,
        text=True,
    )
    try:
        acked = -1
        assert proc.stdout is not None
        for line in proc.stdout:
            acked = int(line)
            if acked >= kill_after:
                break
        proc.send_signal(signal.SIGKILL)
        proc.wait(30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(30)
        if proc.stdout is not None:
            proc.stdout.close()
    assert acked >= kill_after, "writer died before it was killed"
    rec = reopen(d)
    in_blob = int(rec.blob[: len(rec.blob) // 5000]) if rec.blob else 0
    seqs = [r["seq"] for r in rec.records]
    assert seqs == list(range(in_blob, in_blob + len(seqs))), "no gap, no duplicate"
    assert in_blob + len(seqs) - 1 >= acked, f"acknowledged {acked}, recovered {seqs[-1:]}"
    # A SIGKILL can tear a write at a page boundary (Linux stops copying pages once a
    # fatal signal is pending), so a torn tail is expected; the segment made in advance
    # for the next snapshot then lies after the damage and is set aside ("not replayed").
    # Neither may cost an acknowledged record, which the two assertions above check.
    assert all("torn" in w or "temporary" in w or "not replayed" in w for w in rec.warnings), (
        rec.warnings
    )


def _cut_at_a_boundary(d: Path, damages: list) -> bool:
    """Whether a journal segment other than the newest was truncated (and not deleted
    or flipped after) to a length that ends exactly at a record: it then reads clean."""
    newest = max(int(p.stem.split("-")[1]) for p in d.glob("journal-*.fncj"))
    for kind, gen, how, _ in damages:
        path = seg(d, gen)
        if kind == "journal" and how == "truncate" and gen < newest and path.exists():
            scan = scan_segment(path, gen)
            if scan.previous is not None and not scan.problem:
                return True
    return False


@pytest.mark.xfail(
    strict=True,
    reason="known limitation (README, Durability): an older segment cut at a record "
    "boundary reads as complete; the journal header would need its predecessor's length",
)
def test_an_older_segment_cut_at_a_record_boundary_loses_records_silently(tmp_path):
    d = tmp_path / "a"
    build_history(d)
    for gen in (2, 3):
        flip(snap(d, gen), 0)  # the base is snapshot 1: replay starts with segment 1
    os.truncate(seg(d, 1), SEGMENT_HEADER_SIZE)  # its 4 records cut, its header whole
    rec = reopen(d)
    assert rec.warnings and any("journal-0000000001" in w for w in rec.warnings), rec.warnings
    seqs = [r["seq"] for r in rec.records]
    assert seqs == list(range(len(seqs)))  # recovered 4..11: steps 0-3 silently gone


@settings(max_examples=80, deadline=None)
@given(
    damages=st.lists(
        st.tuples(
            st.sampled_from(["snapshot", "journal"]),
            st.integers(1, 4),  # generation
            st.sampled_from(["flip", "truncate", "delete"]),
            st.floats(0, 1, exclude_max=True),
        ),
        min_size=1,
        max_size=3,
    )
)
def test_any_damage_recovers_a_gapless_history_and_heals(damages):
    """Blob `state-N` holds steps 0..N-1; whatever is damaged, what is recovered is a
    gapless run of steps starting at N, and the repaired directory recovers cleanly."""
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp) / "a"
        build_history(d)
        for kind, gen, how, where in damages:
            path = snap(d, gen) if kind == "snapshot" else seg(d, gen)
            if not path.exists():
                continue
            size = path.stat().st_size
            if how == "delete":
                path.unlink()
            elif size and how == "flip":
                flip(path, int(where * size))
            elif how == "truncate":
                os.truncate(path, int(where * size))
        # Not this test's: an older segment cut exactly at a record boundary (a known
        # limitation, README "Durability"; test_an_older_segment_cut_at_a_record_boundary
        # _loses_records_silently shows it).
        assume(not _cut_at_a_boundary(d, damages))
        rec = reopen(d)
        start = int(rec.blob.decode().split("-")[1]) if rec.blob is not None else 0
        if rec.blob is None and rec.generation is None and not rec.lost:
            assert rec.records == [] or rec.records[0]["seq"] == 0
        seqs = [r["seq"] for r in rec.records]
        assert seqs == list(range(start, start + len(seqs)))
        s = InstanceStore(d, keep=3)
        s.append(step(500))
        s.close()
        again = reopen(d)
        assert again.warnings == [] and again.blob == rec.blob
        assert again.records == rec.records + [step(500)]
