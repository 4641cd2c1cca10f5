"""The instance registry: which instances this service hosts, their limits and snapshots.

Knows nothing about Zenoh. The service calls ``create`` / ``delete`` / ``get`` /
``snapshot`` from its callbacks; a background thread takes the periodic
snapshots (every N steps or T seconds, from ``[snapshot]``).

Create and delete of one name are serialized (one lock per name, held for the whole
operation, files included), so a create of a name whose delete still runs waits for it
(up to NAME_WAIT_S, then it is refused saying why);
other names are not held up (the first snapshot of a create is written outside the
registry-wide lock). An instance whose recovery fails at start stays listed as failed
(``failed()``) with the reason; ``get`` on it raises :class:`UnavailableError`::

    reg = Registry(config, on_advance=waiters.notify)
    reg.claim_data_dir()              # exclusive lock on the data dir (restore_all takes it too)
    reg.restore_all()                 # load <data_dir>/<name>/ for every stored instance
    reg.start_snapshotter()
    reg.create(InstanceSpec(name="a", n_features=16, n_actions=4))
    reg.snapshot_all(); reg.close()
"""

from __future__ import annotations

import contextlib
import logging
import os
import resource
import shutil
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from fnc_service.daemon.config import Config, ConfigError, InstanceSpec
from fnc_service.daemon.instance import Instance
from fnc_service.storage.datadir import LOCK_NAME, DataDirError, DataDirLock
from fnc_service.storage.flusher import Flusher
from fnc_service.storage.framing import fsync_dir
from protocol.errors import (
    ConflictError,
    ExistsError,
    FncError,
    InvalidError,
    NotFoundError,
    NotReadyError,
    StorageError,
    TooLargeError,
    UnavailableError,
)

__all__ = ["Registry", "FDS_PER_INSTANCE", "FD_RESERVE", "NAME_WAIT_S"]

log = logging.getLogger("fnc_service.daemon.registry")


#: Descriptors an instance keeps open for good: the journal segment it appends to and
#: the next one, made ahead so that a snapshot's cut is a swap (fnc_service.storage.store).
FDS_PER_INSTANCE = 2
#: Descriptors a create must leave free under RLIMIT_NOFILE: client sessions (one
#: socket each), snapshot and recovery files, Zenoh's own. Creates beyond that are
#: refused (too_large) instead of breaking new sessions and snapshots.
FD_RESERVE = 128
#: Longest a create or delete waits for another create/delete of the same name (e.g. a
#: delete waiting for a snapshot being written), then it is refused saying so. Short:
#: all creates share one Zenoh callback thread, so a long wait would hold up the rest.
NAME_WAIT_S = 5.0
_GRAVE = ".deleted-"  # InstanceStore.delete renames a directory to this, then removes it


class DescriptorBudgetError(TooLargeError):
    """One more instance would leave fewer than FD_RESERVE descriptors free."""

    def __init__(self, soft: int, need: int, instances: int) -> None:
        self.what, self.limit, self.got = "open file descriptors", soft, need
        InvalidError.__init__(
            self,
            (
                f"open file descriptors: {instances + 1} instances would need {need} of the "
                f"limit {soft} (RLIMIT_NOFILE): {FDS_PER_INSTANCE} each, the service's own, and "
                f"{FD_RESERVE} kept free for client sessions and snapshots; raise the daemon's "
                "open-file limit (systemd LimitNOFILE=) or delete instances"
            ),
        )


def _open_fds() -> int | None:
    """Descriptors open in this process (Linux /proc); None where that cannot be read."""
    try:
        return len(os.listdir("/proc/self/fd")) - 1  # minus the one listdir used
    except OSError:
        return None


class _NameLocks:
    """One lock per instance name, held across a whole create or delete of that name.
    Entries exist only while someone holds or waits (names come from clients)."""

    def __init__(self) -> None:
        self._guard = threading.Lock()
        self._locks: dict[str, list] = {}  # name -> [lock, holders and waiters]

    @contextlib.contextmanager
    def hold(self, name: str, busy: Callable[[], FncError]) -> Iterator[None]:
        with self._guard:
            entry = self._locks.setdefault(name, [threading.Lock(), 0])
            entry[1] += 1
        try:
            if not entry[0].acquire(timeout=NAME_WAIT_S):
                raise busy()
            try:
                yield
            finally:
                entry[0].release()
        finally:
            with self._guard:
                entry[1] -= 1
                if entry[1] == 0:
                    del self._locks[name]


#: Marks in an instance's directory during a move (SPEC 8.3): ``ARRIVING`` on the target
#: until it serves the instance (a restart drops such a directory), ``MOVING`` on the
#: source from when it stops serving (a restart lists it failed, files kept).
ARRIVING, MOVING = "ARRIVING", "MOVING"
#: Mark of a follower's copy (SPEC 8.4): the primary's service id; a restart keeps the
#: copy, not served, until it is promoted.
FOLLOWING = "FOLLOWING"
#: How long a received instance waits for its activation before it is dropped.
ARRIVAL_TIMEOUT_S = 60.0


def _mark(directory: Path, mark: str, text: str) -> None:
    """Write (and fsync) a mark file in an instance's directory."""
    directory.mkdir(parents=True, exist_ok=True)
    path = directory / mark
    with open(path, "w", encoding="utf-8") as f:
        f.write(text + "\n")
        f.flush()
        os.fsync(f.fileno())
    fsync_dir(directory)


def _read_mark(directory: Path, mark: str) -> str | None:
    """The text of a mark file (stripped), or None if there is none."""
    try:
        return (directory / mark).read_text(encoding="utf-8").strip() or "?"
    except FileNotFoundError:
        return None
    except OSError:
        return "?"


def _unmark(directory: Path, mark: str) -> None:
    try:
        (directory / mark).unlink()
    except FileNotFoundError:
        return
    fsync_dir(directory)


class Registry:
    """Name -> :class:`Instance`, with the configured limits enforced on create."""

    def __init__(
        self,
        config: Config,
        *,
        on_advance: Callable[[str], None] | None = None,
        on_change: Callable[[str, bool], None] | None = None,
    ) -> None:
        self.config = config
        self.data_dir = Path(config.service.data_dir)
        self._instances: dict[str, Instance] = {}
        self._failed: dict[str, str] = {}  # stored instances whose recovery failed: why
        self._creating: dict[str, int] = {}  # creates under way: model bytes reserved
        # Moves (SPEC 8.3): instances received and not yet served (name -> (instance,
        # deadline)), and instances being moved away, no longer served (name -> instance).
        self._arriving: dict[str, tuple[Instance, float]] = {}
        self._leaving: dict[str, Instance] = {}
        # Followers (SPEC 8.4): copies of instances other services serve, kept in step
        # with them and not served: name -> (instance, the primary's service id).
        self._following: dict[str, tuple[Instance, str]] = {}
        self._lock = threading.Lock()  # guards the dicts, not the instances
        self._names = _NameLocks()
        self._dir_lock: DataDirLock | None = None
        self._on_advance = on_advance
        # on_change(name, present): lets the service declare/undeclare liveliness tokens.
        # Called with the name's lock held, after the change, so calls for one name
        # arrive in order; ``serves(name)`` is the truth at that moment.
        self._on_change = on_change
        #: Set by the service: ``claim(name)``, a context manager held around the creation
        #: of a new name, which raises ExistsError if another service of the fabric hosts
        #: the name or wins the race to create it (SPEC 8.2). None: no fabric to ask.
        self.claim: Callable[[str], contextlib.AbstractContextManager[None]] | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        # One thread fsyncs every store's journal on its interval (started by
        # restore_all, before any store is opened; stopped by close() after the stores).
        self.flusher = Flusher()

    # ------------------------------------------------------------------ lookup
    def get(self, name: str) -> Instance:
        inst = self._instances.get(name)
        if inst is None:
            reason = self._failed.get(name)
            if reason is not None:
                raise UnavailableError(
                    f"instance {name!r} is unavailable: {reason}; its files in "
                    f"{self.data_dir / name} are kept (nothing is deleted): fix the cause and "
                    "restart the service (or delete the instance)"
                )
            raise NotFoundError(f"no instance named {name!r} on service {self.config.service.id!r}")
        return inst

    def peek(self, name: str) -> Instance | None:
        """The ready instance ``name``, or None (no error: for quick decisions)."""
        return self._instances.get(name)

    def serves(self, name: str) -> bool:
        """True while ``name`` is a ready instance (what a liveliness token announces)."""
        return name in self._instances

    def names(self) -> list[str]:
        with self._lock:
            return sorted(self._instances)

    def instances(self) -> list[Instance]:
        with self._lock:
            return [self._instances[n] for n in sorted(self._instances)]

    def failed(self) -> dict[str, str]:
        """Stored instances whose start-up recovery failed: name -> reason."""
        with self._lock:
            return dict(self._failed)

    def __len__(self) -> int:
        return len(self._instances)

    # ------------------------------------------------------------------ data dir
    def claim_data_dir(self, holder: dict | None = None) -> None:
        """Check the data dir is usable and lock it for this registry's life.

        Raises :class:`~fnc_service.storage.datadir.DataDirLocked` if another daemon holds it,
        :class:`~fnc_service.storage.datadir.DataDirError` if it cannot be used.
        """
        if self._dir_lock is None:
            info = {"service": self.config.service.id, **(holder or {})}
            self._dir_lock = DataDirLock.acquire(self.data_dir, holder=info)

    # ------------------------------------------------------------------ lifecycle
    def _store(self, name: str):
        from fnc_service.storage.store import InstanceStore

        j = self.config.journal
        return InstanceStore(
            self.data_dir / name,
            keep=self.config.snapshot.keep,
            fsync=j.fsync,
            fsync_interval_ms=j.fsync_interval_ms,
            flusher=self.flusher,
        )

    def _check_limits(self, spec: InstanceSpec) -> None:
        """Dimensions and instance count; registry lock held."""
        lim = self.config.limits
        for what, got, limit in (
            ("n_features", spec.n_features, lim.max_features),
            ("n_actions", spec.n_actions, lim.max_actions),
            ("n_rewards", spec.n_rewards, lim.max_rewards),
        ):
            if got > limit:
                raise TooLargeError(what, limit, got)
        count = (
            len(self._instances) + len(self._failed) + len(self._creating) + len(self._following)
        )
        if count >= lim.max_instances:
            raise TooLargeError("instances", lim.max_instances, count + 1)

    def _check_name_free(self, name: str) -> None:
        """Registry lock held."""
        if name in self._instances:
            raise ExistsError(f"instance {name!r} already exists")
        if name in self._arriving or name in self._leaving:
            raise ExistsError(f"instance {name!r} is being moved (SPEC 8.3); retry once it is done")
        if name in self._following:
            raise ExistsError(
                f"instance {name!r} is followed here for service "
                f"{self._following[name][1]!r} (SPEC 8.4)"
            )
        if name in self._failed:
            raise ExistsError(
                f"instance {name!r} exists but is unavailable "
                f"({self._failed[name]}); delete it first"
            )

    def _check_descriptors(self) -> None:
        """Refuse one more instance unless every instance (this one included) can hold
        its FDS_PER_INSTANCE descriptors with FD_RESERVE still free. Counted from what is
        open now, with the instances' own descriptors replaced by their full share (a
        restored instance opens its second one at its first snapshot)."""
        soft, _hard = resource.getrlimit(resource.RLIMIT_NOFILE)
        open_now = _open_fds()
        if soft == resource.RLIM_INFINITY or open_now is None:
            return
        with self._lock:
            held = [*self._instances.values(), *(i for i, _ in self._following.values())]
            stores = [i.store for i in held if i.store is not None]
            count = len(held) + len(self._creating)
        others = open_now - sum(st.open_descriptors for st in stores)
        need = others + FDS_PER_INSTANCE * (count + 1) + FD_RESERVE
        if need > soft:
            raise DescriptorBudgetError(soft, need, count)

    def _check_size(self, spec: InstanceSpec, size: int) -> None:
        """TooLargeError if a new instance of ``size`` bytes would pass its own limit or
        ``limits.max_model_bytes`` (lock held)."""
        used = sum(int(i.model.nbytes) for i in self._instances.values())
        used += sum(int(i.model.nbytes) for i, _ in self._following.values())
        used += sum(self._creating.values())
        limit = self.config.limits.max_model_bytes
        if used + size > limit:
            raise TooLargeError("total model bytes", limit, used + size)
        own = self.instance_budget(spec)
        if own is not None and size > own:
            raise TooLargeError(f"model bytes of instance {spec.name!r}", own, size)

    def instance_budget(self, spec: InstanceSpec) -> int | None:
        """An instance's own memory limit: the lower of its ``max_model_bytes`` and
        ``limits.max_instance_model_bytes`` (None: neither is set)."""
        limits = [
            v
            for v in (spec.max_model_bytes, self.config.limits.max_instance_model_bytes)
            if v is not None
        ]
        return min(limits) if limits else None

    def _budget(self, inst: Instance, growth: int) -> None:
        """Instance.budget: raise TooLargeError if ``inst`` growing by ``growth`` bytes
        (a worst case) could pass its own limit or ``limits.max_model_bytes``. Called
        with ``inst.lock`` held, only when the step may grow the model: reads the other
        instances' sizes without their locks (a moment's staleness is harmless)."""
        own = inst.nbytes  # the model and its feedback window
        limit = self.instance_budget(inst.spec)
        if limit is not None and own + growth > limit:
            raise TooLargeError(
                f"model bytes of instance {inst.name!r} if this step were applied (worst "
                f"case; its max_model_bytes / limits.max_instance_model_bytes)",
                limit,
                own + growth,
            )
        limit_total = self.config.limits.max_model_bytes
        total = sum(i.nbytes for i in list(self._instances.values()) if i is not inst)
        if total + own + growth > limit_total:
            raise TooLargeError(
                f"model bytes of all instances if this step of {inst.name!r} were applied "
                f"(worst case; limits.max_model_bytes)",
                limit_total,
                total + own + growth,
            )

    def create(
        self,
        spec: InstanceSpec,
        *,
        model: Any = None,
        meta: dict | None = None,
        how: str = "create",
        follow_of: str | None = None,
    ) -> Instance:
        """Create, persist (first snapshot) and register an instance: a fresh model, or
        (``import``, ``fork``) ``model`` with the instance state of ``meta`` (an
        ``Instance.meta()``; its streams are not taken over).

        Every refusal is logged (and raised: ExistsError, TooLargeError, InvalidError,
        StorageError).
        """
        try:
            with self._names.hold(
                spec.name,
                lambda: ExistsError(
                    f"instance {spec.name!r}: another create or delete of that name is still "
                    f"running after {NAME_WAIT_S:g} s; retry once it has finished"
                ),
            ):
                if follow_of is not None:  # a sync replaces the copy kept here
                    self._drop_following(spec.name, None)
                with self._lock:
                    self._check_name_free(spec.name)  # here: before any fabric round trip
                # The name is the mover's (or the primary's): nothing to claim.
                moving_in = how == "move"
                inst = self._create(
                    spec,
                    model,
                    meta,
                    arriving=moving_in or follow_of is not None,
                    follow_of=follow_of,
                )
        except FncError as exc:
            log.warning("%s of %s refused: %s", how, spec.name, exc.message)
            raise
        except Exception:
            log.exception("%s of %s failed", how, spec.name)
            raise
        log.info(
            "instance %s name=%s features=%d actions=%d rewards=%d seq=%s",
            {"create": "created", "import": "imported"}.get(how, how + "ed"),
            spec.name,
            spec.n_features,
            spec.n_actions,
            spec.n_rewards,
            inst.last_seq,
        )
        return inst

    def fork(self, source: str, spec_of: Callable[[InstanceSpec], InstanceSpec]) -> Instance:
        """A new instance with ``source``'s model and state at one message boundary (its
        lock held while both are taken); ``spec_of(source spec)`` gives the new spec."""
        from fnc_service.model.cartographer import Cartographer

        inst = self.get(source)
        blob, meta = inst.export_state()
        return self.create(
            spec_of(inst.spec), model=Cartographer.from_bytes(blob), meta=meta, how="fork"
        )

    def _create(
        self,
        spec: InstanceSpec,
        model: Any = None,
        meta: dict | None = None,
        *,
        arriving: bool = False,
        follow_of: str | None = None,
    ) -> Instance:
        """The name's lock held. ``arriving``: the target of a move (SPEC 8.3): the
        instance takes over the streams of ``meta`` and is kept, not served, until
        :meth:`activate` (its directory marked ``ARRIVING`` meanwhile); with
        ``follow_of``, a follower's copy of that service's instance (SPEC 8.4), kept
        until :meth:`promote` (marked ``FOLLOWING``)."""
        from fnc_service.daemon.instance import build_model
        from fnc_service.model.cartographer import initial_bytes

        name = spec.name
        with self._lock:
            self._check_name_free(name)
            self._check_limits(spec)
        self._check_descriptors()
        if model is None:  # the size it will allocate, before allocating it
            params = spec.params or {}
            storage = params.get("storage", "auto")
            with self._lock:
                self._check_size(
                    spec,
                    initial_bytes(
                        spec.n_features,
                        spec.n_actions,
                        spec.n_rewards,
                        storage if storage in ("auto", "dense", "sparse") else "auto",
                    ),
                )
        # Build once in memory first: bad params and the memory limit fail before
        # anything is written to disk.
        probe = build_model(spec) if model is None else model
        size = int(probe.nbytes)
        with self._lock:  # again: other names may have been created meanwhile
            self._check_limits(spec)
            self._check_size(spec, size)
            self._creating[name] = size
        # Every refusal of this service's own is above; now the fabric's (SPEC 8.2),
        # held until the instance's token is declared (or the create failed).
        claim = self.claim if self.claim is not None and not arriving else None
        try:
            with claim(name) if claim else contextlib.nullcontext():
                return self._make(spec, probe, meta, arriving=arriving, follow_of=follow_of)
        finally:
            with self._lock:
                self._creating.pop(name, None)

    def _make(
        self,
        spec: InstanceSpec,
        probe: Any,
        meta: dict | None,
        *,
        arriving: bool,
        follow_of: str | None = None,
    ) -> Instance:
        """The name's lock held, every check passed: write, register and announce it."""
        name = spec.name
        store = self._store(name)
        inst = Instance(
            spec,
            probe,
            store=store,
            on_advance=self._on_advance,
            feedback_window=self.config.limits.feedback_window,
            feedback_window_bytes=self.config.limits.feedback_window_bytes,
        )
        inst.budget = self._budget
        if meta is not None:  # SnapshotError: nothing written yet
            inst._load_meta(meta, streams=arriving)
        if follow_of is not None:
            inst.follower = None  # a copy follows; it has no follower of its own
        try:
            if follow_of is not None:
                _mark(self.data_dir / name, FOLLOWING, follow_of)
            elif arriving:
                _mark(self.data_dir / name, ARRIVING, "the target of a move, not served yet")
            inst.snapshot()
        except BaseException:
            try:
                store.delete()
            except StorageError as exc:
                log.error(
                    "instance %s: files of the failed create not removed: %s", name, exc.message
                )
            raise
        # The first snapshot holds the whole state: the completion of its last step too
        # (an imported or forked one may have one), unless that step is pending.
        store.recovered_completion(None if inst.pending else inst.last_seq)
        with self._lock:
            if follow_of is not None:
                self._following[name] = (inst, follow_of)
            elif arriving:
                self._arriving[name] = (inst, time.monotonic() + ARRIVAL_TIMEOUT_S)
            else:
                self._instances[name] = inst
        if not arriving:
            self._changed(name)
        return inst

    def fence(self, name: str, reason: str) -> None:
        """Stop serving ``name`` here, listed failed with ``reason``, its files kept: a
        restored instance another service serves (before its token is declared, SPEC
        8.2), or one whose move's outcome is unknown (its ``MOVING`` mark kept, 8.3)."""
        with self._lock:
            inst = self._instances.pop(name, None) or self._leaving.pop(name, None)
            self._failed[name] = reason
        self._changed(name)  # its token goes (at start: none was declared yet)
        if inst is not None and inst.store is not None:
            inst.store.close()
        log.error("instance %s not served: %s", name, reason)

    # ------------------------------------------------------------------ followers
    def following(self, name: str, primary: str | None = None) -> Instance:
        """The copy of ``name`` followed here (for ``primary``, if given): NotFoundError
        if none; ConflictError if this service serves ``name`` itself (it took it over:
        the sender is a stale primary, SPEC 8.4)."""
        with self._lock:
            served = self._instances.get(name)
            got = self._following.get(name)
        if served is not None:
            raise ConflictError(
                f"instance {name!r} is served by service {self.config.service.id!r} "
                f"(epoch {served.epoch}) since it took it over: a copy of an older "
                "epoch must not be served (SPEC 8.4)"
            )
        if got is None or (primary is not None and got[1] != primary):
            raise NotFoundError(
                f"no copy of instance {name!r} followed on service {self.config.service.id!r}"
                + ("" if primary is None else f" for service {primary!r}")
            )
        return got[0]

    def followings(self) -> list[tuple[str, Instance, str]]:
        """``(name, copy, primary)`` of every copy followed here."""
        with self._lock:
            return [(n, i, p) for n, (i, p) in sorted(self._following.items())]

    def _drop_following(self, name: str, primary: str | None) -> bool:
        """Forget the copy of ``name`` (if it follows ``primary``, when given); its files
        go. True if there was one."""
        with self._lock:
            got = self._following.get(name)
            if got is None or (primary is not None and got[1] != primary):
                return False
            del self._following[name]
        inst = got[0]
        with inst.lock:
            inst.deleted = True
        if inst.store is not None:
            inst.store.delete()
        log.info("copy of %s followed for %s dropped", name, got[1])
        return True

    def drop_following(self, name: str, primary: str | None = None) -> bool:
        """:meth:`_drop_following` under the name's lock."""
        with self._names.hold(name, lambda: NotReadyError(f"instance {name!r}: busy; retry")):
            return self._drop_following(name, primary)

    def repoint_following(self, name: str, primary: str, to: str) -> bool:
        """The copy of ``name`` kept for ``primary`` is kept for ``to`` from now on (the
        instance moved there); True if there was one."""
        with self._names.hold(name, lambda: NotReadyError(f"instance {name!r}: busy; retry")):
            with self._lock:
                got = self._following.get(name)
                if got is None or got[1] != primary:
                    return False
            _mark(self.data_dir / name, FOLLOWING, to)
            with self._lock:
                self._following[name] = (got[0], to)
        log.info("copy of %s followed for %s now for %s (moved there)", name, primary, to)
        return True

    def promote(self, name: str) -> Instance:
        """Serve the copy of ``name`` followed here (its primary is gone: SPEC 8.4): its
        generation goes up by one, written in a snapshot before its ``FOLLOWING`` mark
        goes, then it is served."""
        with self._names.hold(name, lambda: NotReadyError(f"instance {name!r}: busy; retry")):
            with self._lock:
                got = self._following.get(name)
            if got is None:
                raise NotFoundError(
                    f"no copy of instance {name!r} followed on service {self.config.service.id!r}"
                )
            inst, primary = got
            with inst.lock:
                inst.epoch += 1
            inst.snapshot()  # StorageError: still a copy, not served
            _unmark(self.data_dir / name, FOLLOWING)
            with self._lock:
                self._following.pop(name, None)
                self._instances[name] = inst
            self._changed(name)
        log.warning(
            "instance %s promoted: served here at epoch %d (its primary %s is gone)",
            name,
            inst.epoch,
            primary,
        )
        return inst

    # ------------------------------------------------------------------ moves
    def _moved_away(self, name: str) -> bool:
        """At start: an instance directory marked by a move is not served (SPEC 8.3). An
        arrival never activated is removed; a directory whose instance moved away (or
        whose move was interrupted) is listed failed with its files kept."""
        directory = self.data_dir / name
        if (directory / ARRIVING).exists():
            log.warning("instance %s: received by a move that never finished: removed", name)
            try:
                self._store(name).delete()
            except StorageError as exc:
                with self._lock:
                    self._failed[name] = f"an unfinished move's arrival: {exc.message}"
            return True
        if (directory / MOVING).exists():
            try:
                to = (directory / MOVING).read_text(encoding="utf-8").strip()
            except OSError:
                to = "?"
            reason = (
                f"moved to service {to!r} (or its move was interrupted): not served here. "
                f"If {to!r} does not serve it, remove the file {MOVING} in its directory "
                "and restart to serve it here; delete it to remove its files"
            )
            with self._lock:
                self._failed[name] = reason
            log.warning("instance %s not restored: %s", name, reason)
            return True
        return False

    def activate(self, name: str) -> Instance:
        """Serve an instance received by a move (its ``ARRIVING`` mark removed first, so a
        restart serves it too). NotFoundError if none arrived (or it expired)."""
        with self._lock:
            got = self._arriving.pop(name, None)
        if got is None:
            raise NotFoundError(
                f"no instance {name!r} arriving on service {self.config.service.id!r}"
            )
        inst = got[0]
        _unmark(self.data_dir / name, ARRIVING)
        with self._lock:
            self._instances[name] = inst
        self._changed(name)
        log.info("instance activated name=%s (moved in) seq=%s", name, inst.last_seq)
        return inst

    def arriving(self, name: str, *, touch: bool = False) -> Instance:
        """The instance received by a move and not served yet (NotFoundError if none);
        ``touch``: its mover is still at work, so its ARRIVAL_TIMEOUT_S starts again."""
        with self._lock:
            got = self._arriving.get(name)
            if got is not None and touch:
                self._arriving[name] = (got[0], time.monotonic() + ARRIVAL_TIMEOUT_S)
        if got is None:
            raise NotFoundError(
                f"no instance {name!r} arriving on service {self.config.service.id!r}"
            )
        return got[0]

    def drop_arrival(self, name: str) -> None:
        """Forget a received instance now (its move failed): its files go."""
        with self._lock:
            got = self._arriving.get(name)
            if got is not None:
                self._arriving[name] = (got[0], 0.0)
        self.expire_arrivals()

    def detach(self, name: str, to: str) -> Instance:
        """Stop serving ``name`` for a move to service ``to``: out of the served set (its
        token goes), its directory marked ``MOVING`` (a restart then does not serve it),
        kept until :meth:`finish_leave` or :meth:`reattach`."""
        with self._lock:
            inst = self._instances.get(name)
            if inst is None:
                raise NotFoundError(
                    f"no instance named {name!r} on service {self.config.service.id!r}"
                )
        _mark(self.data_dir / name, MOVING, to)
        with self._lock:
            self._instances.pop(name, None)
            self._leaving[name] = inst
        self._changed(name)
        return inst

    def reattach(self, name: str) -> None:
        """A move failed: serve ``name`` here again."""
        with self._lock:
            inst = self._leaving.pop(name, None)
        if inst is None:
            return
        _unmark(self.data_dir / name, MOVING)
        with self._lock:
            self._instances[name] = inst
        self._changed(name)

    def finish_leave(self, name: str) -> None:
        """The move is done (the target serves it): remove the files here."""
        with self._lock:
            inst = self._leaving.pop(name, None)
        if inst is None:
            return
        with inst.lock:
            inst.deleted = True
        if inst.store is not None:
            inst.store.delete()

    def expire_arrivals(self, now: float | None = None) -> list[str]:
        """Drop received instances never activated within ARRIVAL_TIMEOUT_S (the mover
        gave up or died): their files go. Returns their names."""
        now = time.monotonic() if now is None else now
        with self._lock:
            old = [n for n, (_, deadline) in self._arriving.items() if deadline <= now]
            gone = [self._arriving.pop(n)[0] for n in old]
        for inst in gone:
            log.warning("instance %s: arrived by a move, never activated: dropped", inst.name)
            with inst.lock:
                inst.deleted = True
            if inst.store is not None:
                try:
                    inst.store.delete()
                except StorageError as exc:
                    log.error("instance %s: files of the dropped arrival kept: %s", inst.name, exc)
        return old

    def delete(self, name: str) -> None:
        """Remove an instance and its files (a failed one too); refusals are logged."""
        try:
            with self._names.hold(
                name,
                lambda: NotReadyError(
                    f"instance {name!r}: another create or delete of that name is still "
                    f"running after {NAME_WAIT_S:g} s; retry once it has finished"
                ),
            ):
                self._delete(name)
        except FncError as exc:
            log.warning("delete of %s refused: %s", name, exc.message)
            raise
        log.info("instance deleted name=%s", name)

    def _delete(self, name: str) -> None:
        """The name's lock held: no create of this name can start until the files are gone."""
        with self._lock:
            inst = self._instances.pop(name, None)
            failed = name in self._failed
        if inst is None and not failed:
            raise NotFoundError(f"no instance named {name!r} on service {self.config.service.id!r}")
        if inst is None:
            self._store(name).delete()  # raises StorageError: it then stays listed failed
            with self._lock:
                self._failed.pop(name, None)
            return
        with inst.lock:  # waits for a step or to_bytes() in flight; none start after
            inst.deleted = True
        self._changed(name)  # no longer served: its token goes at once
        try:
            if inst.store is not None:
                inst.store.delete()  # waits for a snapshot being written
        except StorageError as exc:
            with self._lock:
                self._failed[name] = f"delete failed: {exc.message}"
            raise

    def _changed(self, name: str) -> None:
        if self._on_change is not None:
            self._on_change(name, self.serves(name))

    def restore_all(self) -> None:
        """Load every instance found under the data dir. One that cannot be recovered is
        logged and kept as failed (``failed()``, ``get`` raises UnavailableError) with its
        files as they are; the others are served."""
        from fnc_service.storage.store import list_instances

        self.flusher.start()
        self.claim_data_dir()
        try:
            names = list_instances(self.data_dir)
        except StorageError as exc:
            raise DataDirError(f"data directory {self.data_dir}: {exc.message}") from exc
        self._report_strays(set(names))
        for name in names:
            try:
                self._check_descriptors()
            except TooLargeError as exc:
                with self._lock:
                    self._failed[name] = f"not restored: {exc.message}"
                log.error(
                    "instance %s not restored (listed as failed, files left as they are): %s",
                    name,
                    exc.message,
                )
                continue
            if self._moved_away(name):
                continue
            store = self._store(name)
            try:
                inst, warnings = Instance.restore(
                    store,
                    on_advance=self._on_advance,
                    feedback_window=self.config.limits.feedback_window,
                    feedback_window_bytes=self.config.limits.feedback_window_bytes,
                )
            except Exception as exc:  # anything: it stays inside this instance
                reason = (
                    exc.message if isinstance(exc, FncError) else f"{type(exc).__name__}: {exc}"
                )
                try:
                    store.close()
                except Exception:  # noqa: BLE001 - already failed; the reason is above
                    pass
                with self._lock:
                    self._failed[name] = f"recovery at start failed: {reason}"
                log.error(
                    "instance %s not restored (listed as failed, files left as they are): %s",
                    name,
                    reason,
                )
                continue
            for w in warnings:
                log.warning("instance %s restore: %s", name, w)
            inst.budget = self._budget
            primary = _read_mark(self.data_dir / name, FOLLOWING)
            if primary is not None:
                inst.follower = None
                with self._lock:
                    self._following[name] = (inst, primary)
                log.info(
                    "copy restored name=%s seq=%s, followed for service %s (not served)",
                    name,
                    inst.last_seq,
                    primary,
                )
                continue
            with self._lock:
                self._instances[name] = inst
            log.info(
                "instance restored name=%s seq=%s steps=%d",
                name,
                inst.last_seq,
                inst.counters["steps"],
            )
            self._changed(name)

    def _report_strays(self, names: set[str]) -> None:
        """Finish deletes a crash interrupted; name every other entry that is not ours."""
        try:
            entries = list(os.scandir(self.data_dir))
        except OSError:
            return  # list_instances just read it; nothing to report
        for entry in entries:
            if entry.name in names or entry.name == LOCK_NAME:
                continue
            if entry.name.startswith(_GRAVE) and entry.is_dir(follow_symlinks=False):
                shutil.rmtree(entry.path, ignore_errors=True)
                log.info("removed %s, left by a delete that a crash interrupted", entry.name)
                continue
            log.warning(
                "data directory entry %s is not an instance (no snapshot or journal "
                "file in it); left as it is and ignored",
                entry.name,
            )

    def ensure_declared(self) -> None:
        """Create the ``[[instances]]`` of the config that do not exist yet."""
        for spec in self.config.instances:
            if spec.name in self._failed:
                log.warning(
                    "instance %s declared in the config: its stored state could not "
                    "be recovered; not re-created over it",
                    spec.name,
                )
                continue
            if spec.name in self._instances:
                existing = self._instances[spec.name].spec
                if (existing.n_features, existing.n_actions, existing.n_rewards) != (
                    spec.n_features,
                    spec.n_actions,
                    spec.n_rewards,
                ):
                    log.warning(
                        "instance %s: stored dimensions differ from the config; "
                        "keeping the stored instance",
                        spec.name,
                    )
                continue
            try:
                self.create(spec)
            except InvalidError as exc:  # bad params, over a limit: the config is wrong
                raise ConfigError(f"[[instances]] {spec.name}: {exc.message}") from exc
            except FncError as exc:  # e.g. the disk: only this instance is affected
                with self._lock:
                    self._failed[spec.name] = (
                        f"declared in the config, but creating it at start failed: {exc.message}"
                    )

    # ------------------------------------------------------------------ snapshots
    def snapshot(self, name: str | None = None, errors: list[dict] | None = None) -> list[dict]:
        """Snapshot one instance (its failure raises) or all of them: then one failure
        does not stop the others; each is appended to ``errors`` as ``{name, error,
        message}`` (raised if ``errors`` is None)."""
        targets = [self.get(name)] if name is not None else self.instances()
        out = []
        for inst in targets:
            try:
                record = inst.snapshot()
            except (RuntimeError, StorageError) as exc:
                if inst.deleted:  # deleted while we got here: its store is closed
                    if name is not None:
                        raise NotFoundError(f"instance {name!r} was deleted") from None
                    continue
                if name is not None or errors is None:
                    raise
                # Plain values only: an exception kept past this block would hold this
                # frame and its callers (the Zenoh query among them) in a reference cycle,
                # and Zenoh finalizes a query only when it is freed.
                message = exc.message if isinstance(exc, StorageError) else str(exc)
                log.error("snapshot of %s failed: %s", inst.name, message)
                errors.append({"name": inst.name, "error": "storage", "message": message})
                continue
            if record is not None:
                out.append({"name": inst.name, **record})
        return out

    def snapshot_all(self) -> list[dict]:
        """Snapshot every instance (and copy followed); one failure does not stop the
        others."""
        out = []
        for inst in self.instances() + [c for _, c, _ in self.followings()]:
            try:
                record = inst.snapshot()
            except Exception as exc:  # disk full etc.: log it, try the rest
                if not inst.deleted:
                    log.error("snapshot of %s failed: %s", inst.name, exc)
                continue
            if record is not None:
                out.append({"name": inst.name, **record})
        return out

    def _snapshot_loop(self) -> None:
        snap = self.config.snapshot
        tick = min(0.2, snap.every_seconds / 4) if snap.every_seconds else 0.2
        tick = max(0.05, tick)
        while not self._stop.wait(tick):
            now = time.monotonic()
            for inst in self.instances() + [c for _, c, _ in self.followings()]:
                if inst.deleted or not inst.snapshot_due(
                    every_steps=snap.every_steps, every_seconds=snap.every_seconds, now=now
                ):
                    continue
                try:
                    record = inst.snapshot()
                except Exception as exc:
                    if not inst.deleted:
                        log.error("periodic snapshot of %s failed: %s", inst.name, exc)
                    continue
                if record is not None:
                    log.info(
                        "snapshot name=%s seq=%s bytes=%s",
                        inst.name,
                        record.get("seq"),
                        record.get("bytes"),
                    )

    def start_snapshotter(self) -> None:
        # Always running, even with periodic snapshots off: it also retries snapshots of
        # instances whose journal is blocked by a storage failure.
        self._thread = threading.Thread(
            target=self._snapshot_loop, name="fnc-snapshotter", daemon=True
        )
        self._thread.start()

    def stop_snapshotter(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=30)

    def close(self) -> None:
        self.stop_snapshotter()
        for inst in self.instances() + [c for _, c, _ in self.followings()]:
            if inst.store is not None:
                inst.store.close()
        self.flusher.stop()
        if self._dir_lock is not None:
            self._dir_lock.release()
            self._dir_lock = None
