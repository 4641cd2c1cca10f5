"""Recovery of one instance directory: pick the base snapshot, replay and repair the journal.

:func:`recover_directory` returns what it rebuilt as a :class:`Recovered` value, with the
journal tail it opened for appending (:class:`JournalTail`), which
:meth:`fnc_service.storage.store.InstanceStore.recover` takes over; see
:mod:`fnc_service.storage.store` for the file layout and the guarantees. The rules, in order:

1. Every entry of the directory is classified (:func:`fnc_service.storage.snapshots.classify`):
   snapshots, segments, set-aside ``*.corrupt`` files, and leftover snapshot ``*.tmp``
   files (interrupted writes), which are deleted. Anything else was not written by
   fnc-service: it is left in place, takes no part in recovery or in numbering new
   files, and is named in a warning at every start (never silently ignored).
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
from dataclasses import dataclass, field
from pathlib import Path

from fnc_service.storage.framing import fsync_dir, os_reason, write_all
from fnc_service.storage.journal import (
    SEGMENT_HEADER_SIZE,
    create_segment,
    scan_segment,
    segment_header,
)
from fnc_service.storage.snapshots import (
    SnapshotDamaged,
    classify,
    read_snapshot,
    segment_name,
)
from protocol.errors import StorageError

#: Mark files the service keeps in an instance directory (``ARRIVING`` and ``MOVING``
#: during a move, ``FOLLOWING`` on a follower's copy; SPEC 8.3, 8.4): not the store's.
MARKS = frozenset({"ARRIVING", "MOVING", "FOLLOWING"})

__all__ = ["JournalTail", "Recovered", "recover_directory"]


@dataclass(frozen=True)
class JournalTail:
    """Where appends continue after a recovery: the store takes ``fd`` over."""

    fd: int  # the tail segment, open for appending, everything in it fsynced
    generation: int
    offset: int  # end of its last good record
    next_generation: int  # the first generation no file of the directory uses
    dir_id: tuple[int, int]  # (st_dev, st_ino) of the directory recovered
    snapshot_seq: int | None  # seq of the base snapshot
    last_seq: int | None  # highest seq of the records replayed


@dataclass
class Recovered:
    """What :func:`recover_directory` (and :meth:`InstanceStore.recover`) rebuilt from disk.

    ``blob`` is the newest valid snapshot's model bytes (None: start from a fresh model),
    ``meta`` its meta map (``seq``, ``time``, ``generation`` and the caller's keys),
    ``records`` every journal record after it in append order, ``warnings`` one line per
    thing skipped or repaired. ``lost`` is True when data existed but nothing usable was
    left (every snapshot damaged and the journal from the start gone). ``tail`` is for the
    store (see :class:`JournalTail`).
    """

    blob: bytes | None
    meta: dict
    records: list[dict]
    warnings: list[str] = field(default_factory=list)
    generation: int | None = None
    lost: bool = False
    tail: JournalTail | None = field(default=None, repr=False, compare=False)


def _prepare_dir(directory: Path) -> None:
    try:
        directory.mkdir(parents=True, exist_ok=True)
    except FileExistsError as exc:
        raise StorageError(f"{directory}: data path exists and is not a directory") from exc
    except OSError as exc:
        raise StorageError(f"{directory}: cannot create data directory: {os_reason(exc)}") from exc
    if not directory.is_dir():
        raise StorageError(f"{directory}: data path is not a directory")


def recover_directory(directory: Path) -> Recovered:
    """Rebuild an instance's state from ``directory`` and open its journal tail.

    Raises :class:`StorageError` (or OSError) when the directory cannot be read or written;
    damage in it only adds warnings."""
    directory = Path(directory)
    _prepare_dir(directory)
    st = os.stat(directory)
    warnings: list[str] = []
    snaps: dict[int, Path] = {}
    segs: dict[int, Path] = {}
    max_gen = 0
    try:
        names = sorted(os.listdir(directory))
    except OSError as exc:
        raise StorageError(f"{directory}: cannot list: {os_reason(exc)}") from exc
    unknown: list[str] = []
    for name in names:
        path = directory / name
        if name in MARKS:
            continue  # written by the service beside the store (moves, followers)
        kind_gen = classify(name)
        if kind_gen is None or not path.is_file() or path.is_symlink():
            unknown.append(name)
            continue
        kind, gen = kind_gen
        max_gen = max(max_gen, gen)
        if kind == "tmp":
            try:
                size = path.stat().st_size
                path.unlink()
                warnings.append(
                    f"{name}: removed leftover temporary file ({size} bytes) of an"
                    " interrupted snapshot write"
                )
            except OSError as exc:
                warnings.append(f"{name}: leftover temporary file not removed: {os_reason(exc)}")
        elif kind == "snapshot":
            snaps[gen] = path
        elif kind == "segment":
            segs[gen] = path
    if unknown:
        warnings.append(
            f"{', '.join(unknown)}: not written by fnc-service (or not in a form it writes);"
            " left in place and ignored: recovery uses only snapshot-<generation>.fncs and"
            " journal-<generation>.fncj files (move the others out to silence this)"
        )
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
            aside = _set_aside(path)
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
                _copy_aside(path, copy)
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
        aside = _set_aside(segs[gen])
        warnings.append(f"{segs[gen].name}: not replayed (renamed {aside})")

    # 4. Open the tail for appending (creating the base's segment if there is none).
    if tail is None:
        path = directory / segment_name(start)
        if path.exists():  # pragma: no cover - every such file was set aside above
            _set_aside(path)
        fd = create_segment(path, start, previous=-1)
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
    return Recovered(
        blob=blob,
        meta=meta,
        records=records,
        warnings=warnings,
        generation=base,
        lost=lost,
        tail=JournalTail(
            fd=fd,
            generation=tail[0],
            offset=tail[1],
            next_generation=max(max_gen, tail[0]) + 1,
            dir_id=(st.st_dev, st.st_ino),
            snapshot_seq=meta.get("seq") if blob is not None else None,
            last_seq=last_seq,
        ),
    )


def _set_aside(path: Path) -> str:
    """Rename a damaged file to ``<name>.corrupt`` (``<name>.<n>.corrupt`` if taken)."""
    target = path.with_name(path.name + ".corrupt")
    n = 1
    while target.exists():
        target = path.with_name(f"{path.name}.{n}.corrupt")
        n += 1
    try:
        os.replace(path, target)
    except OSError as exc:
        raise StorageError(f"{path}: cannot set damaged file aside: {os_reason(exc)}") from exc
    return target.name


def _copy_aside(path: Path, copy: Path) -> None:
    """Keep a damaged segment's bytes before it is truncated; nothing is truncated (the
    instance's recovery fails instead) if the copy cannot be made, e.g. on a full disk."""
    try:
        shutil.copyfile(path, copy)
        fd = os.open(copy, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
    except OSError as exc:
        try:
            copy.unlink()
        except OSError:
            pass
        raise StorageError(
            f"{path}: damaged in the middle of the journal, and it cannot be copied aside"
            f" before the damage is cut off: {os_reason(exc)}"
        ) from exc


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
