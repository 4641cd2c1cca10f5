"""The primary side of following (SPEC 8.4): one thread per followed instance that
sends the instance to its follower and then every record it journals.

:class:`Replicator` syncs the follower (the export in parts, ``receive`` with
``follow``), then sends the records the instance keeps for it
(``Instance.replica_take``), numbered, with ``replicate``; each answer moves the
instance store's gate (``InstanceStore.gate``), so ``durable_seq`` counts what the
follower holds. An idle one sends an empty ``replicate`` every HEARTBEAT_S. A follower
that answers ``conflict`` (it serves the instance: it took it over) makes the instance
step down; one that lost its copy is synced again; one that does not answer is retried
with backoff, at once when it comes back. Its owner is
:class:`fnc_service.daemon.replicas.Replication`.
"""

from __future__ import annotations

import logging
import threading
import time
import uuid
from typing import Any

from fnc_service.daemon import export
from protocol.errors import ConflictError, FncError, InvalidError, NotFoundError

__all__ = ["Replicator", "BACKOFF_S", "HEARTBEAT_S", "REPLICATE_PART_BYTES", "REPLICATE_RECORDS"]

log = logging.getLogger("fnc_service.daemon.replicas")

#: A ``replicate`` request carries at most this many record bytes and records.
REPLICATE_PART_BYTES = 1 << 20
REPLICATE_RECORDS = 2048
#: Export parts of a sync (as a move's, SPEC 8.3).
SYNC_PART_BYTES = 1 << 20
#: Waits between attempts while the follower does not answer (doubling up to the last).
BACKOFF_S = (0.2, 0.5, 1.0, 2.0, 5.0)
#: An idle replicator asks its follower this often (an empty ``replicate``): a copy
#: whose follower took it over steps down within this long even if nothing is sent.
HEARTBEAT_S = 1.0


class Replicator(threading.Thread):
    """Sends one instance's state, then its journal records, to its follower."""

    def __init__(self, owner: Any, inst: Any, to: str, *, held: bool = False) -> None:
        super().__init__(name=f"fnc-replica-{inst.name}", daemon=True)
        self.owner = owner
        self.inst = inst
        self.to = to
        self._stopped = threading.Event()
        self._finish_by: float | None = None
        # While held (an old follower's copy is still to go), the follower's answers
        # are kept here instead of moving the gate; release() applies the last one.
        self._held = held
        self._held_gate: tuple[int, int | None] | None = None
        self._gate_lock = threading.Lock()

    @property
    def stopped(self) -> bool:
        return self._stopped.is_set()

    def set_state(self, **kw: Any) -> None:
        self._state(**kw)

    def _gate(self, records: int, seq: int | None) -> None:
        with self._gate_lock:
            if self._held:
                self._held_gate = (records, seq)
                return
        if self.inst.store is not None:
            self.inst.store.gate(records, seq)

    def release(self) -> None:
        """The old follower's copy is gone: the follower's answers count from now."""
        with self._gate_lock:
            self._held, gate = False, self._held_gate
        if gate is not None and self.inst.store is not None and not self.stopped:
            self.inst.store.gate(*gate)
        self._state(error=None, retiring=None)

    def stop(self) -> None:
        self._stopped.set()
        self.inst.replica_wake.set()

    def finish(self, deadline: float) -> None:
        """Send what is journalled, then stop (by ``deadline`` at the latest)."""
        self._finish_by = deadline
        self.inst.replica_wake.set()

    def _state(self, **kw: Any) -> None:
        with self.inst.lock:
            self.inst.replica_state = {**self.inst.replica_state, **kw}

    def run(self) -> None:
        inst = self.inst
        synced: tuple[str, int] | None = None  # (transfer, first record) once synced
        pending: list[bytes] = []  # records taken, not yet acknowledged
        first = 0
        gate: tuple[int, int | None] = (0, None)
        attempt = 0
        last_sent = time.monotonic()
        while not self._stopped.is_set() and not inst.deleted:
            finishing = self._finish_by is not None
            if finishing and time.monotonic() > self._finish_by:  # type: ignore[operator]
                return
            try:
                if synced is None:
                    if finishing:
                        return  # no new sync on the way out
                    synced = self._sync()
                    attempt = 0
                    continue
                if not pending:
                    woke = inst.replica_wake.wait(HEARTBEAT_S / 4)
                    if self._stopped.is_set():
                        return
                    got = inst.replica_take()
                    if got is None:  # dropped: the follower fell too far behind
                        synced = None
                        continue
                    records, appended, seq = got
                    if not records:
                        if finishing:
                            return
                        if woke or time.monotonic() - last_sent < HEARTBEAT_S:
                            continue
                        synced = (synced[0], appended + 1)  # a heartbeat: nothing to apply
                        self._send(synced[0], synced[1], [])
                        last_sent = time.monotonic()
                        continue
                    pending, first, gate = records, appended - len(records) + 1, (appended, seq)
                self._send(synced[0], first, pending)
                last_sent = time.monotonic()
                pending = []
                if self._stopped.is_set():
                    return  # replaced or forgotten meanwhile: the gate is not ours now
                self._gate(*gate)
                self._state(state="following", acked_seq=gate[1], error=None)
                attempt = 0
            except ConflictError as exc:
                reason = (
                    f"service {self.to!r}, its follower, serves it now ({exc.message}); "
                    "this copy is stale: not served here, files kept (delete it, or make "
                    "this service a follower of the one serving it)"
                )
                log.error("instance %s steps down: %s", inst.name, exc.message)
                self.owner.step_down(inst, reason)
                return
            except (NotFoundError, InvalidError) as exc:  # the follower lost its copy
                log.warning("follower %s of %s: %s; syncing again", self.to, inst.name, exc)
                self._state(state="syncing", error=exc.message)
                synced, pending = None, []
                attempt = self._pause(attempt)
            except FncError as exc:  # unavailable, too large, storage there: retried
                log.warning("follower %s of %s: %s", self.to, inst.name, exc.message)
                self._state(error=exc.message)
                attempt = self._pause(attempt)
            except Exception as exc:  # noqa: BLE001 - keep trying; the state says why
                log.exception("replication of %s to %s failed", inst.name, self.to)
                self._state(error=f"{type(exc).__name__}: {exc}")
                attempt = self._pause(attempt)

    def _pause(self, attempt: int) -> int:
        """Wait before the next attempt; at once when the follower comes back (a
        partition healed: a stale primary must hear it was replaced without delay)."""
        if self._finish_by is not None:
            self._stopped.set()
            return attempt
        others = self.owner.svc._others
        absent = self.to not in others
        deadline = time.monotonic() + BACKOFF_S[min(attempt, len(BACKOFF_S) - 1)]
        while not self._stopped.wait(0.1) and time.monotonic() < deadline:
            if absent and self.to in others:
                break
        return attempt + 1

    def _sync(self) -> tuple[str, int]:
        """Send the whole instance (while it serves); afterwards the follower holds it
        at the export's boundary."""
        inst, svc = self.inst, self.owner.svc
        blob, meta, appended, seq = inst.replica_export()
        data = export.encode(blob, meta, name=inst.name)
        transfer = uuid.uuid4().hex
        parts = [data[i : i + SYNC_PART_BYTES] for i in range(0, len(data), SYNC_PART_BYTES)]
        for i, part in enumerate(parts):
            svc._ask(
                self.to,
                "receive",
                {
                    "transfer": transfer,
                    "name": inst.name,
                    "from": svc.id,
                    "part": i,
                    "parts": len(parts),
                    "data": part,
                    "follow": {"epoch": inst.epoch, "first": appended + 1},
                },
            )
        if self._stopped.is_set():
            return transfer, appended + 1  # replaced meanwhile: the gate is not ours
        self._gate(appended, seq)
        self._state(state="following", acked_seq=seq, error=None)
        log.info(
            "instance %s synced to its follower %s: %d bytes, seq %s",
            inst.name,
            self.to,
            len(data),
            seq,
        )
        return transfer, appended + 1

    def _send(self, transfer: str, first: int, records: list[bytes]) -> None:
        svc = self.owner.svc
        start = 0
        while start < len(records) or not records:
            size, end = 0, start
            while end < len(records) and end - start < REPLICATE_RECORDS:
                if end > start and size + len(records[end]) > REPLICATE_PART_BYTES:
                    break
                size += len(records[end])
                end += 1
            svc._ask(
                self.to,
                "replicate",
                {
                    "name": self.inst.name,
                    "from": svc.id,
                    "transfer": transfer,
                    "first": first + start,
                    "records": records[start:end],
                },
            )
            if not records:
                return
            start = end
