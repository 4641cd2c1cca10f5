"""Durable per-instance state: atomic snapshots, a segmented journal, and recovery.

Usage (one :class:`InstanceStore` per instance, owned by the daemon)::

    flusher = Flusher(); flusher.start()   # the owner's; flusher.stop() after close()
    store = InstanceStore(data_dir / name, keep=3, fsync="interval", fsync_interval_ms=50,
                          flusher=flusher)
    rec = store.recover()            # at start: newest valid snapshot + journal after it
    model = Cartographer.from_bytes(rec.blob) if rec.blob else fresh_model(...)
    for r in rec.records: apply(r)  # in order; log every line of rec.warnings
    store.recovered_completion(seq)  # the last step of that state is completed (or None)
    ...
    store.append({"seq": 17, "sensors": [...], ...})   # BEFORE applying the step
    store.append({"seq": 17, "actions": [...]}, completes=True)
    with instance_lock:                                # snapshot = exactly what was appended
        blob, seq, cut = model.to_bytes(), last_seq, store.cut()
    store.save_snapshot(blob, seq=seq, meta={...}, cut=cut)   # outside the lock
    store.durability()         # (durable_seq, durable_completed) for ``info`` / events

File layout under ``<data_dir>/<name>/`` (generation ``g``: 10 digits, more once it grows)::

    snapshot-<g>.fncs    state after every record of segments < g   (the newest `keep` kept)
    journal-<g>.fncj     records appended after snapshot g was cut  (kept back to the
                         oldest kept snapshot; journal-0000000000 holds records made
                         before any snapshot; the newest may be empty, created ahead
                         so that cut() is a swap with no disk I/O)
    *.tmp                a snapshot being written; a leftover one is deleted at recovery
    *.corrupt            a damaged file set aside by recovery (kept for inspection,
                         pruned with the generations it belongs to)
    anything else        not ours: left in place, never used, numbered or pruned, and named
                         in a recovery warning (``fnc_service.storage.snapshots.classify``)

Both kinds of file are a header and CRC'd length-prefixed records, in the one format of
:mod:`fnc_service.storage.framing`: a journal segment holds one msgpack map per record
(:mod:`fnc_service.storage.journal`), a snapshot file a meta record and the model bytes
after it (:mod:`fnc_service.storage.snapshots`, which still reads the version 1 snapshot
files of earlier releases). ``meta`` is the caller's map plus ``seq`` (last step in the
blob, or None), ``time`` (unix seconds) and ``generation``. A snapshot is written to a
temp file in the same directory, fsynced, renamed into place, then the directory is
fsynced: a snapshot file is either complete or absent.

Guarantees
----------
- Recovery never raises for damage (only :class:`StorageError` when the directory itself
  cannot be read or written). A corrupt, truncated or foreign newest snapshot is set
  aside and the previous one is used with the journal segments since it; a torn journal
  tail is truncated away so new appends are clean; a damaged segment in the middle of
  the chain ends replay there. ``Recovered.warnings`` names each file, offset and reason.
- ``append`` writes the record to the OS before returning, so a daemon crash (SIGKILL,
  OOM) loses nothing that ``append`` accepted, under every policy. Power loss / kernel
  crash can lose, by policy: ``always`` nothing appended (one fsync per append, ms
  each); ``interval`` (the default, T = 50 ms) at most the records of the last T ms
  plus one fsync's duration (a background thread, a :class:`Flusher`, fsyncs dirty
  journals: the daemon shares one among its instances, so with many busy instances T
  stretches by the sum of their fsync times; a store given none runs its own);
  ``never`` whatever the OS had not written back (Linux: up to ~30 s).
- ``durable_seq`` is the highest step ``seq`` that survives power loss: the newest
  written snapshot's seq or the last fsynced journal record with a ``seq`` (with
  ``never``: the last record handed to the OS, which survives a daemon crash only).
  :meth:`~InstanceStore.durability` adds whether that step's completion is durable too
  (``durable_completed``): the caller says which record completes a step
  (``append(record, completes=True)``), and the store, which knows what has been
  fsynced, answers; a completion at the tail is fsynced by the same interval flush.
- Disk full / unwritable: ``append``, ``cut``, ``save_snapshot`` raise
  :class:`StorageError` saying which file and why. A failed append is rolled back, so
  the journal stays clean and the next append may simply be retried. A failed *fsync*
  is sticky (the kernel may have dropped the pages): appends keep raising until a
  ``save_snapshot`` of the full state succeeds. Journal before applying, so a rejected
  step is neither applied nor durable and the agent's resend fills it in.
- No pickle: snapshots and records are msgpack, and every field is checked on load.
- Thread-safe: appends from one thread, snapshots/flush from others.
"""

from __future__ import annotations

import math
import os
import shutil
import threading
import time
import uuid
import weakref
from collections.abc import Callable
from pathlib import Path
from typing import Any

import msgpack

from fnc_service.storage.flusher import Flusher
from fnc_service.storage.framing import (
    FILE_VERSION,
    MAX_RECORD_BYTES,
    encode_frame,
    fsync_dir,
    os_reason,
    write_all,
)
from fnc_service.storage.journal import SEGMENT_HEADER_SIZE, create_segment, fsync_segment
from fnc_service.storage.recovery import Recovered, recover_directory
from fnc_service.storage.snapshots import (
    classify,
    read_snapshot,
    segment_name,
    snapshot_name,
    write_snapshot_file,
)
from protocol.errors import StorageError
from protocol.keys import NAME_PATTERN

__all__ = [
    "FSYNC_POLICIES",
    "FILE_VERSION",
    "Flusher",
    "InstanceStore",
    "Recovered",
    "list_instances",
    "read_snapshot",
]

FSYNC_POLICIES = ("always", "interval", "never")
#: Under ``interval``, a completion at the journal's tail is fsynced once no record has
#: been appended for this long (SPEC section 12: "within ~0.2 s once the instance is
#: quiet"), even when the interval is longer.
TAIL_QUIET_S = 0.1


def _max_seq(a: int | None, b: int | None) -> int | None:
    if a is None:
        return b
    if b is None:
        return a
    return a if a >= b else b


class InstanceStore:
    """Snapshots and journal of one instance in ``directory`` (see the module docstring)."""

    def __init__(
        self,
        directory: Path,
        *,
        keep: int = 3,
        fsync: str = "interval",
        fsync_interval_ms: int = 50,
        flusher: Flusher | None = None,
    ) -> None:
        if type(keep) is not int or keep < 1:
            raise ValueError(f"keep: expected an int >= 1 (snapshots kept), got {keep!r}")
        if fsync not in FSYNC_POLICIES:
            raise ValueError(f"fsync: expected one of {FSYNC_POLICIES}, got {fsync!r}")
        if (
            type(fsync_interval_ms) not in (int, float)
            or not math.isfinite(fsync_interval_ms)
            or fsync_interval_ms <= 0
        ):
            raise ValueError(f"fsync_interval_ms: expected a number > 0, got {fsync_interval_ms!r}")
        self.directory = Path(directory)
        self.keep = keep
        self.fsync = fsync
        self.fsync_interval_ms = fsync_interval_ms
        self._interval = fsync_interval_ms / 1000.0
        # Runs the interval fsyncs: the owner's (started and stopped by it), or this
        # store's own, made at its first need and stopped by close().
        self._flusher = flusher
        self._own_flusher: Flusher | None = None
        # Lock order: _snap_lock -> _cut_lock -> _io_lock -> _lock. _lock guards the
        # append path and the counters and is never held across an fsync; _io_lock
        # serialises fsync and close of segment fds (a closed fd number could be reused
        # under a concurrent fsync); _cut_lock serialises segment switches and the
        # pre-creation of the next segment; _snap_lock: one snapshot write at a time.
        self._lock = threading.Lock()
        self._io_lock = threading.Lock()
        self._cut_lock = threading.Lock()
        self._snap_lock = threading.Lock()
        # Segments switched away from by cut(), still to fsync+close: (fd, seq, gen).
        self._retired: list[tuple[int, int | None, int]] = []
        # The next segment, created ahead of time so cut() is a pointer swap: (fd, gen).
        self._spare: tuple[int, int] | None = None
        self._packer = msgpack.Packer(use_bin_type=True)
        self._fd: int | None = None
        self._gen = 0  # generation of the segment being appended to
        self._offset = 0  # end of the last good record in that segment
        self._next_gen = 1
        self._written_seq: int | None = None
        self._synced_seq: int | None = None
        # Records appended since open, and how many of them an fsync covers (for streams
        # whose messages carry no seq: a feedback writer's acknowledgement, SPEC 4).
        self._appended = 0
        self._synced_records = 0
        # Of those records, how many a written snapshot holds, and how many had been
        # appended when each pending cut was taken (generation -> count).
        self._snapshot_records = 0
        self._cut_records: dict[int, int] = {}
        # The latest completion appended: (the step seq it completes, its record number;
        # 0: a completion in the recovered state, durable). See durability().
        self._completion: tuple[int | None, int] = (None, 0)
        # A tail check is scheduled (see _check_tail), and the record count it last saw.
        self._tail_check = False
        self._tail_seen = 0
        self._snapshot_seq: int | None = None
        self._dirty = False
        self._error: str | None = None  # sticky failure (fsync, or unrepairable tail)
        self._error_gen = 0
        self._opened = False
        self._closed = False
        # A follower's acknowledgement (SPEC 8.4): (records it holds, the step seq they
        # reach). While set, nothing counts as durable past it.
        self._gate: tuple[int, int | None] | None = None
        # (st_dev, st_ino) of the directory when recovery opened it: delete() removes only
        # that directory, never a newer one made under the same name since.
        self._dir_id: tuple[int, int] | None = None

    # ----------------------------------------------------------------- properties
    @property
    def durable_seq(self) -> int | None:
        """Highest step seq that is durable on disk (see the module docstring), and
        acknowledged by the follower while :meth:`gate` holds it back."""
        with self._lock:
            return self._durable_seq_locked()

    def _durable_seq_locked(self) -> int | None:
        journal = self._written_seq if self.fsync == "never" else self._synced_seq
        d = _max_seq(journal, self._snapshot_seq)
        gate = self._gate
        if gate is None or d is None:
            return d
        return None if gate[1] is None else min(d, gate[1])

    @property
    def records_appended(self) -> int:
        """Records appended since open (the number the last one got)."""
        with self._lock:
            return self._appended

    def gate(self, records: int, seq: int | None) -> None:
        """A follower holds the first ``records`` records appended since open and the
        steps up to ``seq`` (SPEC 8.4): from now on nothing counts as durable past that
        (:attr:`durable_seq`, :attr:`durable_records`, :meth:`durability`). Called again
        as the follower acknowledges more; never moves back."""
        with self._lock:
            old = self._gate
            if old is not None:
                records = max(records, old[0])
                seq = _max_seq(seq, old[1])
            self._gate = (records, seq)

    def ungate(self) -> None:
        """No follower any more: durability is this disk's alone again."""
        with self._lock:
            self._gate = None

    def gate_current(self) -> None:
        """Gate at what is durable now (a follower added: nothing acknowledged before
        is taken back; what comes next waits for the follower)."""
        with self._lock:
            if self._gate is None:
                self._gate = (self._durable_records_locked(), self._durable_seq_locked())

    @property
    def durable_records(self) -> int:
        """How many of the records appended since open are durable (as ``durable_seq``)."""
        with self._lock:
            return self._durable_records_locked()

    def _durable_records_locked(self) -> int:
        own = (
            self._appended
            if self.fsync == "never"
            else max(self._synced_records, self._snapshot_records)
        )
        return own if self._gate is None else min(own, self._gate[0])

    def durability(self) -> tuple[int | None, bool]:
        """``(durable_seq, durable_completed)`` (SPEC section 12): is the completion of step
        ``durable_seq`` durable too? Known from the records appended with ``completes``
        (and :meth:`recovered_completion`); False when step ``durable_seq`` was not
        completed, or was completed by a record not yet durable, or is not known to be."""
        with self._lock:
            d = self._durable_seq_locked()
            if d is None:
                return None, False
            seq, number = self._completion
            return d, seq == d and number <= self._durable_records_locked()

    def recovered_completion(self, seq: int | None) -> None:
        """Declare that the state :meth:`recover` returned holds the completion of step
        ``seq`` (None: its last step is not completed). Call it once after replaying."""
        if seq is not None and (type(seq) is not int or seq < 0):
            raise ValueError(f"seq: expected an int >= 0 or None, got {seq!r}")
        with self._lock:
            self._completion = (seq, 0)

    @property
    def open_descriptors(self) -> int:
        """Journal descriptors this store holds now (a racy count, for budgeting)."""
        return (self._fd is not None) + (self._spare is not None) + len(self._retired)

    @property
    def error(self) -> str | None:
        """The sticky storage failure blocking appends, or None when healthy."""
        return self._error

    # ------------------------------------------------------------------- journal
    def append(self, record: dict, *, completes: bool = False) -> int:
        """Journal one accepted step/feedback; raises :class:`StorageError` on disk failure.

        ``record["seq"]``, if any, is the step the record observes or completes (it counts
        towards :attr:`durable_seq`); ``completes``: the record completes that step (its
        actions), which :meth:`durability` reports once the record is durable. Returns
        the record's number since the store was opened (1, 2, ...): it is durable once
        :attr:`durable_records` reaches it."""
        if type(record) is not dict:
            raise TypeError(f"record: expected a dict, got {type(record).__name__}")
        seq = record.get("seq")
        if seq is not None and (type(seq) is not int or seq < 0):
            raise ValueError(f"record seq: expected an int >= 0, got {seq!r}")
        if completes and seq is None:
            raise ValueError("completes: the record has no seq (no step to complete)")
        if not self._opened:
            self._ensure_open()
        with self._lock:
            try:
                payload = self._packer.pack(record)
            except Exception as exc:
                self._packer.reset()
                raise TypeError(f"record is not msgpack-encodable: {exc}") from exc
        return self._append(payload, seq, completes)

    def append_packed(self, payload: bytes, *, seq: int, completes: bool = False) -> int:
        """:meth:`append` for a record already msgpack-encoded by the caller (a map with
        ``"t"`` and ``"seq"`` equal to ``seq``, as :meth:`append` would write it): the
        step intake journals the message bytes it received instead of encoding them
        again. The caller vouches that ``payload`` decodes to such a map."""
        if type(seq) is not int or seq < 0:
            raise ValueError(f"record seq: expected an int >= 0, got {seq!r}")
        if not self._opened:
            self._ensure_open()
        return self._append(payload, seq, completes)

    def append_many(self, records: list[tuple[bytes, int | None, bool]]) -> int:
        """Journal several records already msgpack-encoded, in order, with one write:
        ``(payload, seq or None, completes)`` each, as :meth:`append_packed` takes them
        (the caller vouches for each payload). All or none of them are stored: on a disk
        failure the partial write is cut off and :class:`StorageError` raised. Returns the
        number of the last record (the current count for none)."""
        for _payload, seq, completes in records:
            if seq is not None and (type(seq) is not int or seq < 0):
                raise ValueError(f"record seq: expected an int >= 0, got {seq!r}")
            if completes and seq is None:
                raise ValueError("completes: the record has no seq (no step to complete)")
        if not records:
            return self._appended
        if not self._opened:
            self._ensure_open()
        return self._append(records)

    def append_steps_framed(self, frames: bytes, count: int, last_seq: int) -> int:
        """Journal ``count`` records already framed as :func:`encode_frame` frames them,
        one after the other in ``frames``, with one write: each the record of a step
        message that completes its step, their seqs ascending up to ``last_seq`` (the
        caller vouches for all of it: the daemon's batch scanner builds them,
        :mod:`fnc_service.daemon.fastlane`). All or none are stored, as
        :meth:`append_many`. Returns the number of the last record."""
        if type(count) is not int or count < 1:
            raise ValueError(f"count: expected an int >= 1, got {count!r}")
        if type(last_seq) is not int or last_seq < 0:
            raise ValueError(f"last_seq: expected an int >= 0, got {last_seq!r}")
        if not self._opened:
            self._ensure_open()
        return self._append(None, last_seq, True, framed=(frames, count))

    def _append(
        self,
        records: Any,
        seq: int | None = None,
        completes: bool = False,
        framed: tuple[bytes, int] | None = None,
    ) -> int:
        """Write one record (``records``: its payload, with ``seq`` and ``completes``) or
        several (a list of ``(payload, seq, completes)``) in one write; or ``framed``:
        ``(frames, count)`` records framed already, completing steps up to ``seq``."""
        schedule = False
        with self._lock:
            if self._closed:
                raise RuntimeError(f"{self.directory}: store is closed")
            if framed is not None:
                frame, count = framed
                # bookkept as one record: the numbers of the others are counted below
                items: Any = ((None, seq, completes),)
            elif type(records) is bytes:
                if len(records) > MAX_RECORD_BYTES:
                    raise ValueError(f"record: {len(records)} bytes, limit {MAX_RECORD_BYTES}")
                frame = encode_frame(records)
                items = ((records, seq, completes),)
            else:
                items = records
                for payload, _, _ in items:
                    if len(payload) > MAX_RECORD_BYTES:
                        raise ValueError(f"record: {len(payload)} bytes, limit {MAX_RECORD_BYTES}")
                frame = b"".join([encode_frame(payload) for payload, _, _ in items])
            if self._error is not None:
                raise StorageError(self._error)
            fd = self._fd
            assert fd is not None  # _ensure_open guarantees a segment
            try:
                written = os.write(fd, frame)
                if written != len(frame):  # a short write: only near ENOSPC
                    write_all(fd, memoryview(frame)[written:])
                if self.fsync == "always":
                    fsync_segment(fd)
            except OSError as exc:
                self._rollback_locked()
                many = framed[1] if framed is not None else len(items)
                what = "record" if many == 1 else f"{many} records"
                raise StorageError(
                    f"{self._seg_path(self._gen)}: cannot journal {what}: {os_reason(exc)};"
                    f" {what} not stored"
                ) from exc
            self._offset += len(frame)
            tail_check = False
            if framed is not None:
                self._appended += framed[1] - 1  # the last one is counted below
            for _, seq, completes in items:
                self._appended += 1
                if seq is None:
                    continue
                self._written_seq = _max_seq(self._written_seq, seq)
                if completes:
                    self._completion = (seq, self._appended)
                    if (
                        self._interval > TAIL_QUIET_S
                        and self.fsync == "interval"
                        and not self._tail_check
                    ):
                        self._tail_check = tail_check = True
                        self._tail_seen = self._appended
            number = self._appended
            if self.fsync == "always":
                self._synced_seq = self._written_seq
                self._synced_records = number
            elif self.fsync == "interval" and not self._dirty:
                self._dirty = schedule = True
        if schedule:
            self._schedule(self._background_flush, self._interval)
        if tail_check:
            self._schedule(self._check_tail, TAIL_QUIET_S)
        return number

    def _check_tail(self) -> None:
        """fsync a completion not yet durable once appends have paused for TAIL_QUIET_S
        (the interval flush would come later); else look again after as long."""
        with self._lock:
            if self._closed or self._completion[1] <= self._synced_records:
                self._tail_check = False
                return
            quiet = self._appended == self._tail_seen
            self._tail_seen = self._appended
            if quiet:
                self._tail_check = False
        if quiet:
            self._background_flush()
        else:
            self._schedule(self._check_tail, TAIL_QUIET_S)

    def _schedule(self, method: Callable[[], None], delay: float) -> None:
        """Have the flusher call ``method`` in ``delay`` seconds (now, if none runs)."""
        flusher = self._flusher
        if flusher is None:
            with self._lock:
                if self._own_flusher is None and not self._closed:
                    own = self._own_flusher = Flusher(f"fnc-flusher-{self.directory.name}")
                    own.start()
                    weakref.finalize(self, own.stop, 1.0)  # a store dropped unclosed
                flusher = self._own_flusher
        if flusher is None or not flusher.schedule(method, time.monotonic() + delay):
            method()  # no flusher running (not started yet, or stopping): do it now

    def flush(self) -> None:
        """fsync the journal now; raises :class:`StorageError` if the disk fails."""
        if not self._opened or self._closed:
            return
        with self._io_lock:
            self._sync_io_locked()

    def _background_flush(self) -> None:
        try:
            self.flush()
        except StorageError:
            pass  # already sticky in self._error; the next append reports it

    def _sync_io_locked(self) -> None:
        """fsync retired segments, then the current one (in that order, so the synced
        seq never runs ahead of an older segment still in the page cache)."""
        with self._lock:
            retired, self._retired = self._retired, []
            fd, seq, gen = self._fd, self._written_seq, self._gen
            records = self._appended
            self._dirty = False
        failure: tuple[int, OSError] | None = None
        for old_fd, old_seq, old_gen in retired:
            try:
                if failure is None:
                    fsync_segment(old_fd)
                    with self._lock:
                        self._synced_seq = _max_seq(self._synced_seq, old_seq)
            except OSError as exc:
                failure = (old_gen, exc)
            finally:
                os.close(old_fd)
        if failure is None and fd is not None:
            try:
                fsync_segment(fd)
            except OSError as exc:
                failure = (gen, exc)
        if failure is not None:
            with self._lock:
                self._set_error_locked(f"fsync failed: {os_reason(failure[1])}", failure[0])
            raise StorageError(self._error or "fsync failed") from failure[1]
        with self._lock:
            self._synced_seq = _max_seq(self._synced_seq, seq)
            self._synced_records = max(self._synced_records, records)

    def _set_error_locked(self, what: str, gen: int | None = None) -> None:
        gen = self._gen if gen is None else gen
        if self._error is None:
            self._error = (
                f"{self._seg_path(gen)}: {what}; journal writes paused until a snapshot succeeds"
            )
            self._error_gen = gen

    def _rollback_locked(self) -> None:
        # Cut the partial frame off so later appends do not follow garbage.
        try:
            if self._fd is not None:
                os.ftruncate(self._fd, self._offset)
        except OSError as exc:
            self._set_error_locked(f"cannot remove a partial record: {os_reason(exc)}")

    def cut(self) -> int:
        """Start a new journal segment now; returns its generation for :meth:`save_snapshot`.

        Call it in the same critical section as ``model.to_bytes()`` so the snapshot
        holds exactly the records appended before the cut. Usually just a swap to a
        segment created in advance (no disk I/O); the old segment is fsynced later, by
        ``save_snapshot`` or the flusher.
        """
        self._ensure_open()
        with self._cut_lock:
            if self._closed:
                raise RuntimeError(f"{self.directory}: store is closed")
            return self._cut_cut_locked()

    def _cut_cut_locked(self) -> int:
        with self._lock:
            spare, current = self._spare, self._gen
            self._spare = None
        if spare is None:
            gen = self._next_gen
            spare = (self._create_segment(self._seg_path(gen), gen, previous=current), gen)
            self._next_gen = gen + 1
        fd, gen = spare
        with self._lock:
            if self._fd is not None:
                self._retired.append((self._fd, self._written_seq, self._gen))
            self._fd, self._gen, self._offset = fd, gen, SEGMENT_HEADER_SIZE
            self._cut_records[gen] = self._appended
            self._dirty = False
        if self.fsync == "interval":
            self._schedule(self._background_flush, self._interval)
        return gen

    def _prepare_spare(self) -> None:
        """Create the next segment ahead of the next cut (best effort: cut retries)."""
        with self._cut_lock:
            if self._spare is not None or self._closed:
                return
            gen = self._next_gen
            try:
                fd = self._create_segment(self._seg_path(gen), gen, previous=self._gen)
            except StorageError:
                return
            self._next_gen = gen + 1
            with self._lock:
                self._spare = (fd, gen)

    def _create_segment(self, path: Path, gen: int, *, previous: int) -> int:
        return create_segment(path, gen, previous=previous)

    # ----------------------------------------------------------------- snapshots
    def save_snapshot(
        self, blob: bytes, *, seq: int | None, meta: dict, cut: int | None = None
    ) -> dict:
        """Write a snapshot atomically and start a new journal segment.

        ``blob`` must hold exactly the records appended before the segment switch: pass
        ``cut=store.cut()`` taken with the blob, or hold your instance lock (no appends)
        across ``to_bytes()`` and this call. Returns ``{path, seq, time, bytes,
        generation}``; raises :class:`StorageError` if the disk fails (the journal is
        still intact, so nothing is lost).
        """
        if not isinstance(blob, (bytes, bytearray, memoryview)):
            raise TypeError(f"blob: expected bytes, got {type(blob).__name__}")
        blob = bytes(blob) if not isinstance(blob, bytes) else blob
        if seq is not None and (type(seq) is not int or seq < 0):
            raise ValueError(f"seq: expected an int >= 0 or None, got {seq!r}")
        if type(meta) is not dict or not all(isinstance(k, str) for k in meta):
            raise TypeError("meta: expected a dict with string keys")
        if cut is not None and type(cut) is not int:
            raise ValueError(f"cut: expected a generation returned by cut(), got {cut!r}")
        self._ensure_open()
        if cut is not None and not 0 < cut <= self._gen:
            raise ValueError(f"cut: expected a generation returned by cut(), got {cut!r}")
        with self._snap_lock:
            if self._closed:
                raise RuntimeError(f"{self.directory}: store is closed")
            if cut is None:
                with self._cut_lock:
                    cut = self._cut_cut_locked()
            # Older segments first: they are the fallback if this snapshot is ever lost.
            with self._io_lock:
                try:
                    self._sync_io_locked()
                except StorageError:
                    pass  # sticky; this snapshot is what clears it
            stamp = time.time()
            full_meta = {**meta, "seq": seq, "time": stamp, "generation": cut}
            path = self.directory / snapshot_name(cut)
            tmp = path.with_name(path.name + ".tmp")
            try:
                size = write_snapshot_file(tmp, cut, full_meta, blob)
                os.replace(tmp, path)
                fsync_dir(self.directory)
            except OSError as exc:
                try:
                    tmp.unlink()
                except OSError:
                    pass
                raise StorageError(f"{path}: cannot write snapshot: {os_reason(exc)}") from exc
            with self._lock:
                self._snapshot_seq = _max_seq(self._snapshot_seq, seq)
                held = self._cut_records.get(cut, 0)
                self._snapshot_records = max(self._snapshot_records, held)
                for gen in [g for g in self._cut_records if g <= cut]:
                    del self._cut_records[gen]
                if self._error is not None and self._error_gen < cut:
                    self._error = None  # the snapshot holds everything the failure risked
            self._prune()
        self._prepare_spare()
        return {"path": str(path), "seq": seq, "time": stamp, "bytes": size, "generation": cut}

    def _prune(self) -> None:
        """Keep the newest ``keep`` snapshots and the journal needed to replay from them."""
        try:
            # Only our own files (classify): whatever else lies here is never deleted.
            found = [(n, c) for n in os.listdir(self.directory) if (c := classify(n))]
            snaps = sorted(gen for _n, (kind, gen) in found if kind == "snapshot")
            # Until K snapshots exist, the journal from the very start (journal-0) is the
            # fallback state of last resort, so nothing is pruned.
            oldest = snaps[-self.keep] if len(snaps) >= self.keep else 0
            for name, (kind, gen) in found:
                if gen < oldest and kind != "tmp":
                    os.unlink(self.directory / name)
            fsync_dir(self.directory)
        except OSError:
            pass  # pruning is housekeeping: a failure costs disk space, never state

    # ------------------------------------------------------------------ recovery
    def recover(self) -> Recovered:
        """Load the newest valid snapshot and the journal after it; repairs the tail."""
        with self._cut_lock, self._io_lock, self._lock:
            if self._closed:
                raise RuntimeError(f"{self.directory}: store is closed")
            self._close_fds_locked()
            self._opened = False  # stays so if recovery fails: the next call retries
            result = self._recover_locked()
            self._opened = True
            return result

    def _ensure_open(self) -> None:
        if self._opened:
            return
        with self._cut_lock, self._io_lock, self._lock:
            if not self._opened and not self._closed:
                self._recover_locked()
                self._opened = True

    def _seg_path(self, gen: int) -> Path:
        return self.directory / segment_name(gen)

    def _recover_locked(self) -> Recovered:
        try:
            rec = recover_directory(self.directory)
        except OSError as exc:  # every failure of a recovery is a StorageError with a reason
            where = exc.filename or self.directory
            raise StorageError(f"{where}: recovery failed: {os_reason(exc)}") from exc
        tail = rec.tail
        assert tail is not None  # recover_directory always opens one
        self._fd, self._gen, self._offset = tail.fd, tail.generation, tail.offset
        self._next_gen = tail.next_generation
        self._dir_id = tail.dir_id
        self._snapshot_seq = tail.snapshot_seq
        self._written_seq = self._synced_seq = tail.last_seq
        # Everything recovered is fsynced; whether its last step is completed only the
        # caller knows (recovered_completion).
        self._synced_records = self._snapshot_records = self._appended
        self._cut_records.clear()
        self._completion = (None, 0)
        self._dirty = False
        self._error = None
        return rec

    def _close_fds_locked(self, *, sync: bool = True) -> None:
        """fsync (best effort) and close every segment fd; all locks held."""
        ok = True
        fds = [fd for fd, _seq, _gen in self._retired]
        fds += [self._fd] if self._fd is not None else []
        for fd in fds:
            try:
                if sync and ok:
                    os.fsync(fd)
            except OSError:
                ok = False
            os.close(fd)
        if sync and ok:
            self._synced_seq = _max_seq(self._synced_seq, self._written_seq)
            self._synced_records = self._appended
        if self._spare is not None:
            os.close(self._spare[0])  # its file stays: an empty segment is a valid tail
        self._fd, self._retired, self._spare = None, [], None

    # ------------------------------------------------------------------ lifecycle
    def close(self) -> None:
        """fsync and close the journal; the store cannot be used afterwards."""
        with self._snap_lock, self._cut_lock, self._io_lock, self._lock:
            if self._closed:
                return
            self._close_fds_locked()
            self._closed = True
            flusher, self._own_flusher = self._own_flusher, None
        if flusher is not None:
            flusher.stop()  # outside the locks: its thread may be waiting for them

    def delete(self) -> None:
        """Remove the instance's directory and everything in it."""
        with self._snap_lock, self._cut_lock, self._io_lock, self._lock:
            self._close_fds_locked(sync=False)
            self._closed = True
            flusher, self._own_flusher = self._own_flusher, None
        if flusher is not None:
            flusher.stop()
        with self._snap_lock, self._cut_lock, self._io_lock, self._lock:
            try:
                st = os.stat(self.directory)
            except FileNotFoundError:
                return
            except OSError as exc:
                raise StorageError(f"{self.directory}: cannot delete: {os_reason(exc)}") from exc
            if self._dir_id is not None and (st.st_dev, st.st_ino) != self._dir_id:
                # Not the directory this store opened: it belongs to a newer instance.
                return
            grave = self.directory.with_name(f".deleted-{self.directory.name}-{uuid.uuid4().hex}")
            try:
                # Rename first so a crash mid-delete never leaves a half instance listed.
                os.replace(self.directory, grave)
                fsync_dir(grave.parent)
                shutil.rmtree(grave)
            except OSError as exc:
                raise StorageError(f"{self.directory}: cannot delete: {os_reason(exc)}") from exc


def list_instances(data_dir: Path) -> list[str]:
    """Names of the instances with stored state under ``data_dir`` (sorted)."""
    data_dir = Path(data_dir)
    try:
        entries = list(os.scandir(data_dir))
    except FileNotFoundError:
        return []
    except OSError as exc:
        raise StorageError(f"{data_dir}: cannot list instances: {os_reason(exc)}") from exc
    names = []
    for entry in entries:
        if not entry.is_dir(follow_symlinks=False) or not NAME_PATTERN.fullmatch(entry.name):
            continue
        try:
            if any(classify(n) is not None for n in os.listdir(entry.path)):
                names.append(entry.name)
        except OSError:
            continue
    return sorted(names)
