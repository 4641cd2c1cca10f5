"""The instance registry: which instances this service hosts, their limits and snapshots.

Knows nothing about Zenoh. The service calls ``create`` / ``delete`` / ``get`` /
``snapshot`` from its callbacks; a background thread takes the periodic
snapshots (every N steps or T seconds, from ``[snapshot]``)::

    reg = Registry(config, on_advance=waiters.notify)
    reg.restore_all()                 # load <data_dir>/<name>/ for every stored instance
    reg.start_snapshotter()
    reg.create(InstanceSpec(name="a", n_features=16, n_actions=4))
    reg.snapshot_all(); reg.close()
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from pathlib import Path

from protocol.errors import ExistsError, FncError, NotFoundError, TooLargeError

from .config import Config, InstanceSpec
from .instance import Instance

__all__ = ["Registry"]

log = logging.getLogger("fnc_service.registry")


class Registry:
    """Name -> :class:`Instance`, with the configured limits enforced on create."""

    def __init__(self, config: Config, *, on_advance: Callable[[str], None] | None = None,
                 on_change: Callable[[str, bool], None] | None = None) -> None:
        self.config = config
        self.data_dir = Path(config.service.data_dir)
        self._instances: dict[str, Instance] = {}
        self._lock = threading.Lock()  # guards the dict, not the instances
        self._on_advance = on_advance
        # on_change(name, present): lets the service declare/undeclare liveliness tokens.
        self._on_change = on_change
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    # ------------------------------------------------------------------ lookup
    def get(self, name: str) -> Instance:
        inst = self._instances.get(name)
        if inst is None:
            raise NotFoundError(f"no instance named {name!r} on service {self.config.service.id!r}")
        return inst

    def names(self) -> list[str]:
        with self._lock:
            return sorted(self._instances)

    def instances(self) -> list[Instance]:
        with self._lock:
            return [self._instances[n] for n in sorted(self._instances)]

    def __len__(self) -> int:
        return len(self._instances)

    # ------------------------------------------------------------------ lifecycle
    def _store(self, name: str):
        from .store import InstanceStore

        j = self.config.journal
        return InstanceStore(self.data_dir / name, keep=self.config.snapshot.keep,
                             fsync=j.fsync, fsync_interval_ms=j.fsync_interval_ms)

    def _check_limits(self, spec: InstanceSpec) -> None:
        lim = self.config.limits
        for what, got, limit in (("n_features", spec.n_features, lim.max_features),
                                 ("n_actions", spec.n_actions, lim.max_actions),
                                 ("n_rewards", spec.n_rewards, lim.max_rewards)):
            if got > limit:
                raise TooLargeError(what, limit, got)
        if len(self._instances) >= lim.max_instances:
            raise TooLargeError("instances", lim.max_instances, len(self._instances) + 1)

    def instance_budget(self, spec: InstanceSpec) -> int | None:
        """An instance's own memory limit: the lower of its ``max_model_bytes`` and
        ``limits.max_instance_model_bytes`` (None: neither is set)."""
        limits = [v for v in (spec.max_model_bytes, self.config.limits.max_instance_model_bytes)
                  if v is not None]
        return min(limits) if limits else None

    def _budget(self, inst: Instance, growth: int) -> None:
        """Instance.budget: raise TooLargeError if ``inst`` growing by ``growth`` bytes
        (a worst case) could pass its own limit or ``limits.max_model_bytes``. Called
        with ``inst.lock`` held, only when the step may grow the model: reads the other
        instances' sizes without their locks (a moment's staleness is harmless)."""
        own = int(inst.model.nbytes)
        limit = self.instance_budget(inst.spec)
        if limit is not None and own + growth > limit:
            raise TooLargeError(
                f"model bytes of instance {inst.name!r} if this step were applied (worst "
                f"case; its max_model_bytes / limits.max_instance_model_bytes)", limit,
                own + growth)
        limit_total = self.config.limits.max_model_bytes
        total = sum(int(i.model.nbytes) for i in list(self._instances.values()) if i is not inst)
        if total + own + growth > limit_total:
            raise TooLargeError(
                f"model bytes of all instances if this step of {inst.name!r} were applied "
                f"(worst case; limits.max_model_bytes)", limit_total, total + own + growth)

    def total_model_bytes(self) -> int:
        return sum(int(i.model.nbytes) for i in self.instances())

    def create(self, spec: InstanceSpec) -> Instance:
        """Create, persist (first snapshot) and register an instance."""
        with self._lock:
            if spec.name in self._instances:
                raise ExistsError(f"instance {spec.name!r} already exists")
            self._check_limits(spec)
            from .instance import build_model

            # Build once in memory first: bad params and the memory limit fail
            # before anything is written to disk.
            probe = build_model(spec)
            used = sum(int(i.model.nbytes) for i in self._instances.values())
            limit = self.config.limits.max_model_bytes
            if used + int(probe.nbytes) > limit:
                raise TooLargeError("total model bytes", limit, used + int(probe.nbytes))
            own = self.instance_budget(spec)
            if own is not None and int(probe.nbytes) > own:
                raise TooLargeError(f"model bytes of instance {spec.name!r}", own,
                                    int(probe.nbytes))
            store = self._store(spec.name)
            inst = Instance(spec, probe, store=store, on_advance=self._on_advance)
            inst.budget = self._budget
            try:
                inst.snapshot()
            except BaseException:
                store.delete()
                raise
            self._instances[spec.name] = inst
        log.info("instance created name=%s features=%d actions=%d rewards=%d", spec.name,
                 spec.n_features, spec.n_actions, spec.n_rewards)
        if self._on_change is not None:
            self._on_change(spec.name, True)
        return inst

    def delete(self, name: str) -> None:
        with self._lock:
            inst = self.get(name)
            del self._instances[name]
        with inst.lock:
            inst.deleted = True
            if inst.store is not None:
                inst.store.delete()
        log.info("instance deleted name=%s", name)
        if self._on_change is not None:
            self._on_change(name, False)

    def restore_all(self) -> None:
        """Load every instance found under the data dir; a broken one is logged and skipped."""
        from .store import list_instances

        self.data_dir.mkdir(parents=True, exist_ok=True)
        for name in list_instances(self.data_dir):
            store = self._store(name)
            try:
                inst, warnings = Instance.restore(store, on_advance=self._on_advance)
            except FncError as exc:
                store.close()
                log.error("instance %s not restored: %s", name, exc)
                continue
            for w in warnings:
                log.warning("instance %s restore: %s", name, w)
            inst.budget = self._budget
            with self._lock:
                self._instances[name] = inst
            log.info("instance restored name=%s seq=%s steps=%d", name, inst.last_seq,
                     inst.counters["steps"])
            if self._on_change is not None:
                self._on_change(name, True)

    def ensure_declared(self) -> None:
        """Create the ``[[instances]]`` of the config that do not exist yet."""
        for spec in self.config.instances:
            if spec.name in self._instances:
                existing = self._instances[spec.name].spec
                if (existing.n_features, existing.n_actions, existing.n_rewards) != (
                        spec.n_features, spec.n_actions, spec.n_rewards):
                    log.warning("instance %s: stored dimensions differ from the config; "
                                "keeping the stored instance", spec.name)
                continue
            self.create(spec)

    # ------------------------------------------------------------------ snapshots
    def snapshot(self, name: str | None = None) -> list[dict]:
        targets = [self.get(name)] if name is not None else self.instances()
        out = []
        for inst in targets:
            record = inst.snapshot()
            if record is not None:
                out.append({"name": inst.name, **record})
        return out

    def snapshot_all(self) -> list[dict]:
        """Snapshot every instance; one failure does not stop the others."""
        out = []
        for inst in self.instances():
            try:
                record = inst.snapshot()
            except Exception as exc:  # disk full etc.: log it, try the rest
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
            for inst in self.instances():
                if inst.deleted or not inst.snapshot_due(
                        every_steps=snap.every_steps, every_seconds=snap.every_seconds, now=now):
                    continue
                try:
                    record = inst.snapshot()
                except Exception as exc:
                    log.error("periodic snapshot of %s failed: %s", inst.name, exc)
                    continue
                if record is not None:
                    log.info("snapshot name=%s seq=%s bytes=%s", inst.name, record.get("seq"),
                             record.get("bytes"))

    def start_snapshotter(self) -> None:
        # Always running, even with periodic snapshots off: it also retries snapshots of
        # instances whose journal is blocked by a storage failure.
        self._thread = threading.Thread(target=self._snapshot_loop, name="fnc-snapshotter",
                                        daemon=True)
        self._thread.start()

    def stop_snapshotter(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=30)

    def close(self) -> None:
        self.stop_snapshotter()
        for inst in self.instances():
            if inst.store is not None:
                inst.store.close()
