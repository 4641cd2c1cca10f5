"""Followers: a copy of an instance on another service, kept in step as its journal is
written, that takes over when the primary's service is gone (SPEC 8.4).

Both sides live here, for one :class:`~fnc_service.daemon.service.Service`:

- **primary**: an instance with ``follower`` set has a :class:`Replicator` thread. It
  sends the instance's export (admin ``receive`` with ``follow: true``, in parts, while
  the instance keeps serving), then every record the instance journals (admin
  ``replicate``, numbered so a retry is applied once). The instance's store is gated
  (:meth:`~fnc_service.storage.store.InstanceStore.gate`): ``durable_seq`` counts a step
  only once the follower has it on its disk (fsynced) too. A follower that refuses
  because it serves the instance itself (it took it over) makes this copy step down:
  listed failed, files kept, never served again by this process.
- **follower**: the copies live in the registry (``FOLLOWING`` mark, not served); a
  ``replicate`` journals, applies and fsyncs the records before it answers. When the
  primary's service token has been gone for ``[service] failover_ms`` and no service
  declares the instance, the copy is promoted (its epoch raised by one) and served;
  a ``storage`` event with ``recovered: true`` asks every sender to resend what was not
  acknowledged.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections.abc import Iterator
from typing import Any

import zenoh

from fnc_service.daemon.replicator import BACKOFF_S, Replicator
from protocol import keys, messages, validate
from protocol.errors import (
    ConflictError,
    FieldTypeError,
    FncError,
    InvalidError,
    NotFoundError,
    NotReadyError,
    UnavailableError,
)

__all__ = ["Replication"]

log = logging.getLogger("fnc_service.daemon.replicas")

#: On a clean stop: how long the replicators get to hand their last records over.
DRAIN_S = 5.0
#: How long a restarted stale primary keeps asking to become its successor's follower.
REJOIN_S = 30.0
#: A copy whose primary is alive and has sent nothing (not even a heartbeat) for this
#: many failover periods (and at least ORPHAN_MIN_S) is dropped: the primary no longer
#: has it followed here (it was deleted there while this service was unreachable).
ORPHAN_PERIODS = 25
#: How long an admin op waits for another one on the same instance (then not_ready):
#: below a client's default timeout (5 s).
BUSY_WAIT_S = 3.0
#: A copy is promoted by itself only if its primary reached it (records or heartbeat)
#: at most this long before the primary was seen gone: longer than Zenoh's lease (10 s,
#: the time a frozen or cut-off primary's token takes to go) and a few heartbeats. A
#: copy not in touch (restored at start and never reached since, or left behind by a
#: forced change) may be older than what was acknowledged: an operator promotes it.
CONTACT_S = 15.0
#: How long stopping a replicator waits for it (it may be waiting for its follower:
#: then it ends when that answer or its timeout comes, and touches nothing after).
STOP_WAIT_S = 1.0
#: How long an ``unfollow`` waits for the follower (the op that sends it answers within
#: a client's default timeout, 5 s, either way).
UNFOLLOW_S = 2.0
ORPHAN_MIN_S = 5.0


class Replication:
    """Followers of one service (SPEC 8.4): the replicators of the instances it serves
    that have a follower, and the copies it follows for others."""

    def __init__(self, service: Any) -> None:
        self.svc = service
        self.registry = service.registry
        self._lock = threading.Lock()
        self._replicators: dict[str, Replicator] = {}
        # Follower side: name -> {"transfer", "next"} of the copy's sync (in memory: after
        # a restart the primary syncs again), and since when each copy's primary is gone.
        self._copies: dict[str, dict[str, Any]] = {}
        self._absent: dict[str, float] = {}
        self._promoting: set[str] = set()
        # When each copy's primary last sent anything (a copy whose live primary sends
        # nothing for orphan_s no longer follows anything: it was deleted there).
        self._seen: dict[str, float] = {}
        self._last_tick = time.monotonic()
        # When each copy's primary really last reached it (never reset by a stall):
        # the evidence that the copy is current, needed for a promotion by itself.
        self._touched: dict[str, float] = {}
        # Names with an admin op of this service under way (follow, delete, move,
        # promote): a second one is refused not_ready (they would undo each other).
        self._busy: dict[str, str] = {}
        self._idle = threading.Condition(threading.Lock())
        # When each copy's primary was first seen gone (kept until it is seen again), and
        # the copies already said to wait for an operator.
        self._gone: dict[str, float] = {}
        self._waiting: set[str] = set()
        self._rejoins: list[tuple[str, str]] = []
        self.failover_s = service.config.service.failover_ms / 1000
        self.orphan_s = max(ORPHAN_MIN_S, ORPHAN_PERIODS * self.failover_s)

    # ------------------------------------------------------------------ primary side
    def start_all(self) -> None:
        """Start the replicators of every served instance with a follower (at start)."""
        for inst in self.registry.instances():
            if inst.follower is not None:
                if inst.store is not None:
                    inst.store.gate(0, None)  # nothing here is known to be on the follower
                self.start(inst)
        self.start_rejoins()

    def start(self, inst: Any, *, retire: str | None = None) -> None:
        """Replicate ``inst`` to ``inst.follower`` (a sync first); ``retire``: an old
        follower whose copy must go first before the new one's answers count."""
        with self._lock:
            old = self._replicators.pop(inst.name, None)
        if old is not None:  # it must not take the new one's records (it checks)
            old.stop()
            old.join(timeout=STOP_WAIT_S)
        with self._lock:
            inst.replica_state = {"state": "syncing", "acked_seq": None, "error": None}
            if inst.follower is None or inst.follower == self.svc.id:
                inst.follower = None  # moved to its own follower: it has none now
                if inst.store is not None:
                    inst.store.ungate()
                return
            rep = Replicator(self, inst, inst.follower, held=retire is not None)
            self._replicators[inst.name] = rep
        rep.start()
        if retire is not None:
            threading.Thread(
                target=self._retire,
                args=(rep, retire),
                name=f"fnc-retire-{inst.name}",
                daemon=True,
            ).start()

    def forget(self, name: str, *, tell: bool, wait: bool = False) -> str | None:
        """Stop replicating ``name`` (deleted, moved, or its follower changed); ``tell``:
        ask the follower to drop its copy (best effort; ``wait``: for up to UNFOLLOW_S,
        else on a thread). Returns the follower's id."""
        with self._lock:
            rep = self._replicators.pop(name, None)
        if rep is None:
            return None
        rep.stop()  # it may be waiting for its follower: it ends when that returns
        rep.join(timeout=STOP_WAIT_S)
        rep.inst.replica_untap()
        if tell and wait:
            self._tell_unfollow(rep.to, name)
        elif tell:  # on a thread: a follower that does not answer holds up nothing
            threading.Thread(target=self._tell_unfollow, args=(rep.to, name), daemon=True).start()
        return rep.to

    def _tell_unfollow(self, to: str, name: str) -> None:
        try:
            self.svc._ask(to, "unfollow", {"name": name, "from": self.svc.id}, UNFOLLOW_S)
        except FncError as exc:  # it drops the copy itself later (orphan_s)
            log.warning("follower %s of %s not told to drop its copy: %s", to, name, exc)

    def follow(self, obj: dict) -> dict:
        """Admin ``follow {name, by, force?}``: make service ``by`` the follower of
        ``name`` (nil: no follower). The instance's meta keeps it (a restart goes on
        replicating). An earlier follower must confirm it dropped its copy (else
        UnavailableError and nothing changes) unless ``force``."""
        _only(obj, {"name", "by", "force"}, "follow")
        name = messages.instance_name(obj)
        if "by" not in obj:
            raise InvalidError(
                "follow: missing field 'by' (the follower's service id, or nil to end following)"
            )
        by = obj.get("by")
        force = flag(obj, "force")
        with self.busy(name, "follow"):
            return self._follow(name, by, force)

    def _follow(self, name: str, by: Any, force: bool) -> dict:
        inst = self.registry.get(name)
        if inst.moving is not None or inst._tap is not None:
            raise NotReadyError(
                f"follow: instance {name!r} is being moved; retry once the move is done"
            )
        if by is not None:
            by = keys.validate_name(by, "by")
            if by == self.svc.id:
                raise InvalidError(f"follow: by: {by!r} is this service; name another one")
            if by not in self.svc._others:
                raise NotFoundError(
                    f"follow: by: no service {by!r} is alive on prefix {self.svc.prefix!r}"
                )
        old = inst.follower if inst.follower != by else None
        if old is not None and (by is None or force):
            self.release(inst, force=force, what="follow")
        elif old is not None:
            # Another follower: the old copy stays (and stays the second copy of what
            # was acknowledged) until the new one is synced, then it is dropped,
            # confirmed; acknowledgements wait for that (SPEC 8.4).
            self.forget(name, tell=False)
        with inst.lock:
            inst.follower = by
            inst.replica_state = (
                {} if by is None else {"state": "syncing", "acked_seq": None, "error": None}
            )
        inst.snapshot()  # the follower is in the meta: a restart keeps it
        if by is None:
            if inst.store is not None:
                inst.store.ungate()
            log.info("instance %s: no follower", name)
        else:
            if inst.store is not None:
                inst.store.gate_current()
            self.start(inst, retire=old if old is not None and not force else None)
            log.info("instance %s: followed by %s", name, by)
        return self.svc._info_map(inst)

    def _retire(self, rep: Replicator, old: str) -> None:
        """Once ``rep``'s follower is synced, have the old follower ``old`` drop its
        copy (retried until it confirms), then let ``rep``'s acknowledgements count."""
        name = rep.inst.name
        attempt = 0
        rep.set_state(retiring=old)
        while not rep.stopped and not rep.inst.deleted:
            if rep.inst.replica_state.get("state") != "following":
                time.sleep(0.1)
                continue
            try:
                self.svc._ask(old, "unfollow", {"name": name, "from": self.svc.id}, UNFOLLOW_S)
            except ConflictError as exc:  # the old follower serves it: this copy is stale
                self.forget(name, tell=False)
                self.step_down(rep.inst, f"service {old!r} serves it now ({exc.message})")
                return
            except FncError as exc:
                rep.set_state(
                    error=f"waiting for the old follower {old!r} to drop its copy: {exc.message}"
                )
                time.sleep(BACKOFF_S[min(attempt, len(BACKOFF_S) - 1)])
                attempt += 1
                continue
            log.info("instance %s: old follower %s dropped its copy", name, old)
            rep.release()
            return

    def release(self, inst: Any, *, force: bool, what: str) -> None:
        """Stop replicating ``inst`` and have its follower drop its copy, confirmed: a
        copy left behind could be promoted one day, serving a state older than what was
        acknowledged since (or a deleted instance). If the follower does not confirm,
        replication goes on and UnavailableError says so, unless ``force``."""
        follower = inst.follower
        if follower is None:
            return
        self.forget(inst.name, tell=False)
        try:
            self.svc._ask(
                follower, "unfollow", {"name": inst.name, "from": self.svc.id}, UNFOLLOW_S
            )
        except ConflictError as exc:  # it serves the instance itself: this copy is stale
            self.step_down(inst, f"service {follower!r} serves it now ({exc.message})")
            raise
        except FncError as exc:
            if force:
                log.warning(
                    "%s of %s forced: its follower %s did not confirm dropping its copy "
                    "(%s); that copy is stale",
                    what,
                    inst.name,
                    follower,
                    exc.message,
                )
                return
            if self.registry.serves(inst.name):
                self.start(inst)  # nothing changed
            raise UnavailableError(
                f"{what}: the follower {follower!r} of {inst.name!r} did not confirm that it "
                f"dropped its copy ({exc.message}); nothing was changed. Retry once it "
                "answers, or send force: true (then its copy stays there, stale: it is not "
                "promoted by itself, and is dropped once it hears nothing from this "
                "service for a while)"
            ) from None

    def repoint(self, name: str, follower: str, to: str) -> None:
        """After a move to service ``to`` (SPEC 8.4): the follower keeps its copy for
        ``to``, which syncs it afresh; until then the copy can still take over."""
        try:
            self.svc._ask(
                follower, "unfollow", {"name": name, "from": self.svc.id, "to": to}, UNFOLLOW_S
            )
        except FncError as exc:  # its copy stays for this service: `to`'s sync replaces it
            log.warning(
                "follower %s of %s not told of its move to %s: %s", follower, name, to, exc.message
            )

    def resolve_duplicate(self, name: str, other: str) -> None:
        """Service ``other`` serves ``name`` too (its host token, SPEC 10): of the two,
        the copy of the older epoch steps down (of equal epochs, the higher service id's);
        the one that stays asks every sender to resend (what went to the other may be
        lost). Runs on an admin thread; ``other`` applies the same rule."""
        inst = self.registry.peek(name)
        front = self.svc._front
        if inst is None or front is None:
            return
        theirs = None
        for attempt in range(3):  # its info may come late (a link just back)
            got = self.svc.infos_elsewhere(name, timeout=2.0).get(other)
            if got is not None:
                epoch = got.get("epoch")
                theirs = epoch if type(epoch) is int else 0
            if theirs is not None or not self.registry.serves(name):
                break
            if not live_host(front, name, other, self.svc.prefix):
                return  # it no longer serves it: nothing to settle
            time.sleep(0.5 * (attempt + 1))
        if theirs is None or self.registry.peek(name) is not inst:
            return
        mine = inst.epoch
        if theirs > mine or (theirs == mine and other < self.svc.id):
            reason = (
                f"service {other!r} serves it too, at epoch {theirs} (here {mine}): this "
                "copy is stale; not served here, files kept (delete it, or make this "
                "service a follower of the one serving it)"
            )
            log.error("instance %s steps down: %s", name, reason)
            self.forget(name, tell=False)
            self.step_down(inst, reason)
            return
        log.warning(
            "instance %s: service %s serves it too, at epoch %s (here %s): it steps down",
            name,
            other,
            theirs,
            mine,
        )
        self.svc._event(
            name,
            "storage",
            f"instance {name!r} is served by service {self.svc.id!r} (epoch {mine}); "
            f"service {other!r} served a stale copy: resend what was not acknowledged",
            recovered=True,
        )

    def step_down(self, inst: Any, reason: str) -> None:
        """Another service serves this instance at a newer epoch: stop serving it."""
        with self._lock:
            self._replicators.pop(inst.name, None)
        self.registry.fence(inst.name, reason)

    def drain(self) -> None:
        """On a clean stop (intake already closed): each replicator hands over what it
        has, for up to DRAIN_S, then stops."""
        with self._lock:
            reps = list(self._replicators.values())
            self._replicators.clear()
        deadline = time.monotonic() + DRAIN_S
        for rep in reps:
            rep.finish(deadline)
        for rep in reps:
            rep.join(timeout=max(0.1, deadline - time.monotonic()))

    def rejoin(self, name: str, host: str) -> None:
        """At start (SPEC 8.4): this service's copy of ``name`` is stale, ``host`` (its
        follower, which took it over) serves a newer epoch. Once this service is
        declared, drop the stale copy and ask ``host`` to make this service its
        follower: the two have swapped roles."""
        self._rejoins.append((name, host))

    def start_rejoins(self) -> None:
        """Run the rejoins :meth:`rejoin` queued (after the service token is declared)."""
        todo, self._rejoins = self._rejoins, []
        for name, host in todo:
            threading.Thread(
                target=self._rejoin, args=(name, host), name=f"fnc-rejoin-{name}", daemon=True
            ).start()

    def _rejoin(self, name: str, host: str) -> None:
        try:
            self.registry.delete(name)  # the stale copy (listed failed) and its files
        except FncError as exc:
            log.error("stale copy of %s not removed, not rejoined: %s", name, exc.message)
            return
        deadline = time.monotonic() + REJOIN_S
        while not self.svc._stop.is_set():
            try:
                self.svc._ask(host, "follow", {"name": name, "by": self.svc.id})
                log.info("instance %s: this service follows it again, for %s", name, host)
                return
            except FncError as exc:
                if time.monotonic() > deadline:
                    log.error(
                        "instance %s: %s did not make this service its follower: %s",
                        name,
                        host,
                        exc.message,
                    )
                    return
                time.sleep(0.5)  # e.g. not_found: the host has not seen this service yet

    # ------------------------------------------------------------------ follower side
    def received(self, name: str, source: str, transfer: str, first: int, inst: Any) -> None:
        """A sync from ``source`` is complete: records from number ``first`` follow."""
        with self._lock:
            self._copies[name] = {
                "transfer": transfer,
                "next": first,
                "from": source,
                "lock": threading.Lock(),
            }
            self._absent.pop(name, None)

    def check_sync(self, name: str, source: str, epoch: int) -> None:
        """Before a sync's parts are taken: ConflictError if this service serves
        ``name`` or follows a newer epoch of it for another service."""
        self._contact(name)
        try:
            copy = self.registry.following(name)
        except NotFoundError:
            return
        primary = self._copies.get(name, {}).get("from")
        if copy.epoch > epoch and primary != source:
            raise ConflictError(
                f"receive: instance {name!r}: this service follows epoch "
                f"{copy.epoch} of it; epoch {epoch} from {source!r} is older"
            )

    def _contact(self, name: str) -> None:
        now = time.monotonic()
        self._seen[name] = now
        self._touched[name] = now

    def replicate(self, obj: dict) -> dict:
        """Admin ``replicate {name, from, transfer, first, records}``: records the primary
        journalled, numbered from ``first``; journalled, applied and fsynced here before
        the reply (records already applied are skipped)."""
        _only(obj, {"name", "from", "transfer", "first", "records"}, "replicate")
        name = messages.instance_name(obj)
        source = keys.validate_name(obj.get("from"), "from")
        transfer = obj.get("transfer")
        if type(transfer) is not str or not 1 <= len(transfer) <= 64:
            raise FieldTypeError("transfer", "a transfer id (1 to 64 characters)", transfer)
        first = validate.whole_number(obj.get("first"), "first", 1, 2**63 - 1)
        records = obj.get("records")
        if type(records) is not list or not all(isinstance(r, bytes) for r in records):
            raise FieldTypeError("records", "a list of msgpack bin (journal records)", records)
        copy = self.registry.following(name, source)  # ConflictError: we serve it
        self._contact(name)
        with self._lock:
            state = self._copies.get(name)
        if state is None or state["transfer"] != transfer:
            raise NotFoundError(
                f"replicate: instance {name!r}: no copy in sync for transfer {transfer!r} "
                "here (send the instance again)"
            )
        with state["lock"]:  # one replicate of a copy at a time (a retry may overlap)
            nxt = state["next"]
            if first > nxt:
                raise InvalidError(
                    f"replicate: instance {name!r}: records from {first}, expected {nxt} "
                    "(some are missing: send the instance again)"
                )
            try:
                copy.catch_up(records[nxt - first :])
                if copy.store is not None:
                    copy.store.flush()
            except InvalidError:
                with self._lock:
                    self._copies.pop(name, None)  # the next replicate asks for a new sync
                raise
            # A storage error (this disk full) keeps the copy as it was: none of the
            # records was applied, and the primary sends them again.
            state["next"] = max(nxt, first + len(records))
        return {
            "service": self.svc.id,
            "name": name,
            "seq": copy.last_seq,
            "next": state["next"],
        }

    def unfollow(self, obj: dict) -> dict:
        """Admin ``unfollow {name, from, to?}``: drop the copy of ``name`` followed for
        ``from`` (its primary no longer wants it, or deleted it); with ``to``: ``from``
        moved it to service ``to``, for which the copy is kept until ``to`` syncs it."""
        _only(obj, {"name", "from", "to"}, "unfollow")
        name = messages.instance_name(obj)
        source = keys.validate_name(obj.get("from"), "from")
        if self.registry.serves(name):
            inst = self.registry.peek(name)
            raise ConflictError(
                f"unfollow: instance {name!r} is served by service {self.svc.id!r} "
                f"(epoch {inst.epoch if inst is not None else '?'}): {source!r} holds a "
                "stale copy"
            )
        if obj.get("to") is not None:
            to = keys.validate_name(obj.get("to"), "to")
            if to == self.svc.id:
                raise InvalidError(
                    f"unfollow: to: {to!r} is this service (a copy is not kept for itself)"
                )
            kept = self.registry.repoint_following(name, source, to)
            if kept:
                with self._lock:
                    self._copies.pop(name, None)
                    self._absent.pop(name, None)
            return {"service": self.svc.id, "name": name, "dropped": False, "primary": to}
        dropped = self.registry.drop_following(name, source)
        if dropped:
            with self._lock:
                self._copies.pop(name, None)
        return {"service": self.svc.id, "name": name, "dropped": dropped}

    def promote(self, obj: dict) -> dict:
        """Admin ``promote {name}``: serve the copy followed here now (an operator's
        failover); refused while a service serves ``name``."""
        _only(obj, {"name"}, "promote")
        name = messages.instance_name(obj)
        with self.busy(name, "promote"):
            return self.svc._info_map(self._promote(name, "by an admin request"))

    @contextlib.contextmanager
    def busy(self, name: str, op: str, what: str | None = None) -> Iterator[None]:
        """Held around an admin op that changes who holds ``name`` (follow, delete,
        move, promote; ``what`` describes it): another one waits for it up to BUSY_WAIT_S
        (a quick one simply runs after it), then is refused not_ready; during a move it
        is refused at once (SPEC 8.3)."""
        deadline = time.monotonic() + BUSY_WAIT_S
        with self._idle:
            while (running := self._busy.get(name)) is not None:
                left = deadline - time.monotonic()
                if left <= 0 or running.startswith("a move"):  # a move is long: at once
                    raise NotReadyError(
                        f"{op}: instance {name!r}: {running} is under way on this "
                        "service; retry once it is done"
                    )
                self._idle.wait(left)
            self._busy[name] = what or f"a {op}"
        try:
            yield
        finally:
            with self._idle:
                self._busy.pop(name, None)
                self._idle.notify_all()

    def _promote(self, name: str, why: str) -> Any:
        self.registry.following(name)  # NotFoundError: no copy here; ConflictError: served
        front = self.svc._front
        if front is not None and self.svc._live_instance(name):
            raise ConflictError(
                f"promote: instance {name!r} is served by another service of the fabric; "
                "a copy is promoted only when nobody serves it"
            )
        claim = self.registry.claim
        # Claimed like a create (SPEC 8.2): of two copies promoted at once (a follower
        # being replaced and its successor), exactly one is served.
        with claim(name) if claim is not None else contextlib.nullcontext():
            inst = self.registry.promote(name)
        with self._lock:
            self._copies.pop(name, None)
            self._absent.pop(name, None)
        self.svc._event(
            name,
            "storage",
            f"instance {name!r} is served by service {self.svc.id!r} at epoch "
            f"{inst.epoch} ({why}): resend what was not acknowledged",
            recovered=True,
        )
        return inst

    def tick(self, now: float) -> None:
        """Housekeeping (the service's loop): promote the copies whose primary has been
        gone for ``failover_ms``."""
        others = self.svc._others
        if now - self._last_tick > 1.0:  # this service stalled (or was frozen): silence
            self._seen.clear()  # is counted from now, not from before the stall
        self._last_tick = now
        for name, _copy, primary in self.registry.followings():
            if primary in others:
                self._absent.pop(name, None)
                self._gone.pop(name, None)
                self._waiting.discard(name)
                seen = self._seen.setdefault(name, now)
                if now - seen > self.orphan_s and name not in self._promoting:
                    log.warning(
                        "copy of %s: its primary %s is alive but sent nothing for %g s "
                        "(deleted there, or no longer followed here): dropped",
                        name,
                        primary,
                        self.orphan_s,
                    )
                    self._seen.pop(name, None)
                    self._promoting.add(name)  # one drop at a time
                    try:
                        self.svc._admin_pool.submit(self._orphaned, name, primary)
                    except RuntimeError:
                        self._promoting.discard(name)
                continue
            since = self._absent.setdefault(name, now)
            if now - since < self.failover_s or name in self._promoting:
                continue
            gone = self._gone.setdefault(name, since)  # when the primary was seen gone
            touched = self._touched.get(name)
            current = touched is not None and gone - touched <= CONTACT_S
            self._promoting.add(name)
            try:
                self.svc._admin_pool.submit(self._failover, name, primary, current, touched, gone)
            except RuntimeError:  # stopping
                self._promoting.discard(name)

    def _orphaned(self, name: str, primary: str) -> None:
        try:
            if self.registry.drop_following(name, primary):
                with self._lock:
                    self._copies.pop(name, None)
        except FncError as exc:
            log.warning("copy of %s not dropped: %s", name, exc.message)
        finally:
            self._promoting.discard(name)

    def _failover(
        self, name: str, primary: str, current: bool, touched: float | None, gone: float
    ) -> None:
        try:
            if primary in self.svc._others:
                return  # it came back meanwhile
            with self.busy(name, "failover"):
                if self.svc._live_instance(name):
                    # Its primary is gone and another service serves it (another copy
                    # was promoted, or it was moved there): this copy is not needed.
                    log.warning(
                        "copy of %s dropped: its primary %s is gone and another service serves it",
                        name,
                        primary,
                    )
                    if self.registry.drop_following(name, primary):
                        with self._lock:
                            self._copies.pop(name, None)
                    return
                if not current:
                    if name not in self._waiting:
                        self._waiting.add(name)
                        log.warning(
                            "copy of %s not promoted by itself: its primary %s is gone, "
                            "but it had not reached this copy for %s before (the copy may "
                            "be older than what was acknowledged); promote it by hand if "
                            "it is the one to serve (fnc promote)",
                            name,
                            primary,
                            "ever since this service started"
                            if touched is None
                            else f"{gone - touched:.0f} s",
                        )
                    self._absent[name] = time.monotonic()  # look again in failover_ms
                    return
                self._promote(name, f"its primary, service {primary!r}, is gone")
        except FncError as exc:
            log.warning("failover of %s not done: %s", name, exc.message)
            self._absent[name] = time.monotonic()  # look again in failover_ms
        except Exception:
            log.exception("failover of %s failed", name)
            self._absent[name] = time.monotonic()
        finally:
            self._promoting.discard(name)

    def listing(self) -> list[dict]:
        """``list.following``: the copies followed here."""
        return [
            {
                "name": name,
                "primary": primary,
                "seq": copy.last_seq,
                "epoch": copy.epoch,
                "model_bytes": copy.nbytes,
            }
            for name, copy, primary in self.registry.followings()
        ]


def live_host(front: Any, name: str, sid: str, prefix: str) -> bool:
    """Whether service ``sid`` declares that it serves ``name`` (its host token)."""
    key = keys.live_host(name, sid, prefix)
    try:
        return any(r.ok is not None for r in front.liveliness().get(key, timeout=1.0))
    except zenoh.ZError:
        return False


def flag(obj: dict, field: str) -> bool:
    """An optional boolean field of an admin request (nil: false)."""
    value = obj.get(field, False)
    if value is None:
        return False
    if type(value) is not bool:
        raise FieldTypeError(field, "true, false or nil", value)
    return value


def _only(obj: dict, allowed: set[str], what: str) -> None:
    messages.reject_unknown(obj, frozenset(allowed), what)
