"""Recovery of one instance directory: pick the base snapshot, replay and repair the journal.

Used by :meth:`fnc_service.store.InstanceStore.recover`; see :mod:`fnc_service.store`
for the file layout and the guarantees. The rules, in order:

1. Leftover ``*.tmp`` files (interrupted snapshot writes) are deleted.
2. Snapshots are tried newest first; each damaged one is renamed ``*.corrupt`` and the
   next older one is tried. The first valid one is the base (none: an empty model,
   which is only sound if ``journal-0000000000`` still exists; otherwise ``lost``).
3. The journal chain starts at the segment with the base's generation; each following
   segment must name the previous one in its header. Records are replayed until the
   first damaged record. A damaged tail of the *last* segment (a torn write) is
   truncated; damage anywhere earlier, or a gap in the chain, ends replay there: the
   damaged segment is copied to ``*.corrupt`` and truncated, and every later segment
   is renamed ``*.corrupt`` so new appends continue from the recovered state.
4. The tail segment is opened for appending and fsynced, so everything recovered is
   durable before the daemon reports it.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path
from typing import TYPE_CHECKING

from protocol.errors import StorageError

from .journal import SEGMENT_HEADER_SIZE, fsync_dir, scan_segment, segment_header, write_all
from .snapfile import (
    GENERATION_RE,
    SEGMENT_RE,
    SNAPSHOT_RE,
    SnapshotDamaged,
    os_reason,
    read_snapshot,
    segment_name,
)

if TYPE_CHECKING:
    from .store import InstanceStore, Recovered

__all__ = ["recover_directory"]


def _prepare_dir(directory: Path) -> None:
    try:
        directory.mkdir(parents=True, exist_ok=True)
    except FileExistsError as exc:
        raise StorageError(f"{directory}: data path exists and is not a directory") from exc
    except OSError as exc:
        raise StorageError(f"{directory}: cannot create data directory: {os_reason(exc)}") from exc
    if not directory.is_dir():
        raise StorageError(f"{directory}: data path is not a directory")


def recover_directory(store: InstanceStore) -> Recovered:
    """Rebuild ``store``'s state from its directory and set its append position."""
    from .store import Recovered  # a cycle at import time otherwise

    directory = store.directory
    _prepare_dir(directory)
    warnings: list[str] = []
    snaps: dict[int, Path] = {}
    segs: dict[int, Path] = {}
    max_gen = 0
    try:
        names = sorted(os.listdir(directory))
    except OSError as exc:
        raise StorageError(f"{directory}: cannot list: {os_reason(exc)}") from exc
    for name in names:
        path = directory / name
        if name.endswith(".tmp"):
            try:
                size = path.stat().st_size
                path.unlink()
                warnings.append(
                    f"{name}: removed leftover temporary file ({size} bytes) of an"
                    " interrupted snapshot write"
                )
            except OSError as exc:
                warnings.append(f"{name}: leftover temporary file not removed: {os_reason(exc)}")
            continue
        if m := GENERATION_RE.match(name):
            max_gen = max(max_gen, int(m.group(1)))
        if m := SNAPSHOT_RE.match(name):
            snaps[int(m.group(1))] = path
        elif m := SEGMENT_RE.match(name):
            segs[int(m.group(1))] = path
    had_data = bool(snaps or segs)

    # 2. The base snapshot: newest that validates.
    blob: bytes | None = None
    meta: dict = {}
    base: int | None = None
    for gen in sorted(snaps, reverse=True):
        path = snaps[gen]
        try:
            blob, meta = read_snapshot(path, gen)
        except SnapshotDamaged as exc:
            aside = store._set_aside(path)
            warnings.append(
                f"{path.name}: {exc}; skipped (renamed {aside}), falling back to the"
                " previous snapshot"
            )
            continue
        except OSError as exc:
            warnings.append(f"{path.name}: unreadable ({os_reason(exc)}); skipped")
            continue
        base = gen
        break
    start = base if base is not None else 0
    lost = False
    if base is None and snaps and start not in segs:
        lost = True
        warnings.append(
            "no valid snapshot and no journal from the beginning (journal-0000000000):"
            " nothing usable is left, the instance starts empty"
        )

    # 3. Walk the journal chain from the base.
    records: list[dict] = []
    chain = sorted(g for g in segs if g >= start)
    tail: tuple[int, int] | None = None  # (generation, good end offset)
    broken_at = len(chain)
    if lost:
        broken_at = 0
    elif chain and chain[0] != start:
        broken_at = 0
        if base is not None:
            warnings.append(
                f"{segment_name(start)}: missing; the journal after snapshot {start} is lost"
            )
    elif not chain and base is not None and had_data and start > 0:
        warnings.append(f"{segment_name(start)}: missing; no journal records after the snapshot")
    previous: int | None = None
    for index, gen in enumerate(chain):
        if index >= broken_at:
            break
        path = segs[gen]
        is_last = index == len(chain) - 1
        try:
            scan = scan_segment(path, gen)
        except OSError as exc:
            warnings.append(f"{path.name}: unreadable ({os_reason(exc)}); replay stops here")
            broken_at = index
            break
        if scan.previous is None:
            if is_last and scan.size < SEGMENT_HEADER_SIZE:
                # A crash while creating the segment: nothing was ever appended to it.
                _rewrite_header(path, gen, previous if previous is not None else -1)
                warnings.append(f"{path.name}: {scan.problem}; header rewritten, no records lost")
                tail = (gen, SEGMENT_HEADER_SIZE)
                previous = gen
                continue
            warnings.append(f"{path.name}: offset 0: {scan.problem}; replay stops here")
            broken_at = index
            break
        if previous is not None and scan.previous != previous:
            warnings.append(
                f"{path.name}: follows generation {scan.previous}, but the chain is at"
                f" {previous} (a segment is missing); replay stops here"
            )
            broken_at = index
            break
        records.extend(scan.records)
        tail, previous = (gen, scan.good_end), gen
        if scan.problem:
            cut_bytes = scan.size - scan.good_end
            if is_last:
                warnings.append(
                    f"{path.name}: offset {scan.problem_offset}: {scan.problem}; torn tail of"
                    f" {cut_bytes} bytes truncated ({len(scan.records)} records kept)"
                )
            else:
                copy = path.with_name(path.name + ".corrupt")
                shutil.copyfile(path, copy)
                later = ", ".join(segs[g].name for g in chain[index + 1 :])
                warnings.append(
                    f"{path.name}: offset {scan.problem_offset}: {scan.problem}; the"
                    f" {cut_bytes} bytes after it (copied to {copy.name}) and the later"
                    f" segments ({later}) are skipped"
                )
                broken_at = index + 1
            _truncate(path, scan.good_end)
            break
    for gen in chain[broken_at:]:
        aside = store._set_aside(segs[gen])
        warnings.append(f"{segs[gen].name}: not replayed (renamed {aside})")

    # 4. Open the tail for appending (creating the base's segment if there is none).
    if tail is None:
        path = directory / segment_name(start)
        if path.exists():  # pragma: no cover - every such file was set aside above
            store._set_aside(path)
        fd = store._create_segment(path, start, previous=-1)
        tail = (start, SEGMENT_HEADER_SIZE)
    else:
        path = directory / segment_name(tail[0])
        try:
            fd = os.open(path, os.O_WRONLY | os.O_APPEND)
            os.fsync(fd)
        except OSError as exc:
            raise StorageError(f"{path}: cannot open journal: {os_reason(exc)}") from exc
    try:
        fsync_dir(directory)
    except OSError as exc:
        os.close(fd)
        raise StorageError(f"{directory}: cannot fsync: {os_reason(exc)}") from exc

    seqs = [r["seq"] for r in records if r.get("seq") is not None]
    last_seq = max(seqs) if seqs else None
    store._fd, store._gen, store._offset = fd, tail[0], tail[1]
    store._next_gen = max(max_gen, tail[0]) + 1
    store._snapshot_seq = meta.get("seq") if blob is not None else None
    store._written_seq = store._synced_seq = last_seq
    store._dirty = False
    store._error = None
    return Recovered(
        blob=blob, meta=meta, records=records, warnings=warnings, generation=base, lost=lost
    )


def _truncate(path: Path, size: int) -> None:
    try:
        os.truncate(path, size)
    except OSError as exc:
        raise StorageError(f"{path}: cannot truncate damaged tail: {exc}") from exc


def _rewrite_header(path: Path, gen: int, previous: int) -> None:
    try:
        fd = os.open(path, os.O_WRONLY | os.O_TRUNC)
        try:
            write_all(fd, segment_header(gen, previous))
            os.fsync(fd)
        finally:
            os.close(fd)
    except OSError as exc:
        raise StorageError(f"{path}: cannot rewrite segment header: {exc}") from exc
