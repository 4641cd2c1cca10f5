"""``fnc-service serve --workers N``: N service processes on one host behind one router.

::

    fnc-service serve --workers 2              # or [service] workers = 2
    # parent: the Zenoh router on the public endpoints (tcp/127.0.0.1:7447 by default)
    #         and on <data_dir>/_workers/router.sock, the workers' private link
    # worker k: a full service, id "<id>-<k>", data <data_dir>/_workers/<k>

One Python process applies steps on one core (the GIL); a worker per core uses them all.
The parent runs no model: it routes (Zenoh's own threads, no Python per message) and
supervises. The workers are services of one prefix (SPEC 8.2): names unique through
``@claim`` tokens, ``list`` and ``services`` fan out to all of them, ``create`` without a
service goes to the one with the fewest model bytes.

- **Links.** Each worker is a Zenoh client of the parent's router over a unix socket in
  the data directory, under a Zenoh id the parent chose; the router's rules
  (:func:`fnc_service.daemon.zenoh_config.router_config`) keep what it sends the workers
  BLOCK (steps are not made droppable by ``fnc-forward-drop``) and give queries to them
  a priority lane of their own.
- **Data.** The parent locks ``<data_dir>`` (so no single-process daemon serves it
  meanwhile) and each worker its own ``_workers/<k>``. A data directory with instances of
  a single-process daemon at its top level is refused (exit 3), and so is one whose
  ``_workers/<k>`` for a ``k >= N`` holds instances: nothing is ever served twice or
  silently left out. ``[[instances]]`` go to the worker that has them, new ones round
  robin.
- **Supervision.** SIGTERM/SIGINT/SIGHUP/SIGQUIT stop every worker (each snapshots, as a
  single daemon does) and then the router; SIGUSR1 is passed on to every worker. A worker
  that dies is started again (backoff 0.5 s doubling to 30 s, reset after 30 s up) and
  restores its instances from its directory. A worker that cannot start the first time
  stops the whole service with its exit code. Workers stop by themselves when the parent
  is gone, however it ended: a pipe whose other end only the parent holds reaches end of
  file, and ``PR_SET_PDEATHSIG`` sends SIGTERM.
- **Ready.** ``fnc-service ready id=<id> endpoints=... workers=N`` once every worker's
  service token is up; the workers log ``fnc-service worker ready id=<id>-<k>``.
"""

from __future__ import annotations

import ctypes
import json
import logging
import os
import secrets
import select
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from fnc_service.daemon import signals
from fnc_service.daemon.config import Config, ConfigError, SessionOpenError, metrics_address
from fnc_service.storage.datadir import DataDirError, DataDirLock
from protocol import keys

__all__ = [
    "WORKERS_DIR",
    "Supervisor",
    "worker_dir",
    "worker_id",
    "check_single_process_dir",
    "run_worker",
]

log = logging.getLogger("fnc_service.daemon.workers")

#: Under the data directory; not a valid instance name, so never taken for an instance.
WORKERS_DIR = "_workers"
SOCKET_NAME = "router.sock"
#: How long the first start of all workers may take before the service gives up (exit 1).
READY_TIMEOUT_S = 120.0
#: How long the workers may take to snapshot and exit after SIGTERM (systemd's
#: ``TimeoutStopSec`` in deploy/ is 120 s) before they are killed.
STOP_TIMEOUT_S = 100.0
BACKOFF_FIRST_S = 0.5
BACKOFF_MAX_S = 30.0
#: A worker up this long has its backoff reset.
BACKOFF_RESET_S = 30.0
_SUN_PATH_MAX = 100  # sockaddr_un.sun_path is 108 bytes on Linux; leave a margin
_PR_SET_PDEATHSIG = 1
#: Where this process's ``fnc_service`` (and ``protocol``) were imported from.
_PACKAGE_ROOT = str(Path(__file__).resolve().parents[2])


def worker_id(service_id: str, k: int) -> str:
    return f"{service_id}-{k}"


def worker_dir(data_dir: Path, k: int) -> Path:
    return Path(data_dir) / WORKERS_DIR / str(k)


def _instances_in(path: Path) -> list[str]:
    from fnc_service.storage.store import list_instances

    try:
        return list_instances(path)
    except Exception as exc:  # noqa: BLE001 - reported as what it is
        raise DataDirError(f"data directory {path}: cannot list instances: {exc}") from exc


def _worker_dirs(data_dir: Path) -> dict[int, list[str]]:
    """``k -> instance names`` of every ``_workers/<k>`` that exists."""
    out: dict[int, list[str]] = {}
    root = Path(data_dir) / WORKERS_DIR
    try:
        entries = list(os.scandir(root))
    except (FileNotFoundError, NotADirectoryError):  # the lock's own checks say more
        return out
    except OSError as exc:
        raise DataDirError(f"data directory {root}: cannot list it: {exc}") from exc
    for entry in entries:
        if entry.is_dir(follow_symlinks=False) and entry.name.isdigit():
            out[int(entry.name)] = _instances_in(Path(entry.path))
    return out


def check_single_process_dir(data_dir: Path) -> None:
    """A single-process ``serve`` refuses a data directory whose instances belong to
    workers (it would serve none of them while clients believe they are gone)."""
    held = {k: names for k, names in _worker_dirs(data_dir).items() if names}
    if held:
        raise DataDirError(
            f"data directory {data_dir}: its instances are served by workers "
            f"({_describe(held)}): start it with `serve --workers {max(held) + 1}` (or more), "
            "or move the instance directories out of "
            f"{Path(data_dir) / WORKERS_DIR}/<k>/ to {data_dir}/ while it is stopped"
        )


def _describe(held: dict[int, list[str]]) -> str:
    parts = []
    for k in sorted(held):
        names = held[k]
        more = f" and {len(names) - 3} more" if len(names) > 3 else ""
        parts.append(f"{WORKERS_DIR}/{k}: {', '.join(names[:3])}{more}")
    return "; ".join(parts)


def _zid() -> str:
    """A Zenoh id: 16 hex digits, the first non-zero (Zenoh refuses leading zeros)."""
    return f"{secrets.randbits(64) | (1 << 63):016x}"


def _metrics_for(listen: str | None, k: int) -> str | None:
    """Worker ``k``'s metrics endpoint: the configured port plus ``k``."""
    if listen is None:
        return None
    host, port = metrics_address(listen)
    if port + k > 65535:
        raise ConfigError(
            f"[metrics] listen {listen!r}: worker {k} would listen on port {port + k}, past "
            "65535 (worker k serves its metrics on the port plus k): choose a lower port"
        )
    return f"[{host}]:{port + k}" if ":" in host else f"{host}:{port + k}"


@dataclass
class _Worker:
    index: int
    sid: str
    zid: str
    spec_path: Path
    proc: subprocess.Popen | None = None
    started_at: float = 0.0
    restarts: int = 0
    backoff: float = BACKOFF_FIRST_S
    next_start: float | None = None
    ready: bool = False


class Supervisor:
    """The parent of ``serve --workers``: router, worker processes, signals."""

    def __init__(self, config: Config, *, log_level: str = "info") -> None:
        if config.service.workers is None:
            raise ValueError("Supervisor needs [service] workers")
        if config.service.serve_unknown is True:
            raise ConfigError(
                "[service] serve_unknown = true with workers: every worker would answer "
                'not_found for the names the others host; use "auto" (the default) or false'
            )
        self.config = config
        self.n = config.service.workers
        self.id = config.service.id
        self.prefix = config.service.prefix
        self.data_dir = config.service.data_dir.resolve()
        self.log_level = log_level
        self.workers: list[_Worker] = []
        self.endpoints: list[str] = []
        self._alive: set[str] = set()
        self._alive_lock = threading.Lock()
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_r, False)
        os.set_blocking(self._wake_w, False)
        # Only this process holds the write end (pipes are not inherited; the workers get
        # the read end): when this process ends, however, the workers read end of file.
        self._life_r, self._life_w = os.pipe()
        self._router: Any = None
        self._token_sub: Any = None
        self._lock: DataDirLock | None = None
        self._socket: Path | None = None
        self._socket_dir: Path | None = None

    # ------------------------------------------------------------------ preparation
    def _check_layout(self) -> dict[int, list[str]]:
        top = _instances_in(self.data_dir)
        if top:
            more = f" and {len(top) - 3} more" if len(top) > 3 else ""
            raise DataDirError(
                f"data directory {self.data_dir} holds instances of a single-process "
                f"service ({', '.join(top[:3])}{more}); serve it without --workers, or, "
                f"while it is stopped, move each instance directory into "
                f"{self.data_dir / WORKERS_DIR}/<k>/ (k < {self.n}) first"
            )
        held = _worker_dirs(self.data_dir)
        beyond = {k: names for k, names in held.items() if k >= self.n and names}
        if beyond:
            raise DataDirError(
                f"data directory {self.data_dir}: workers beyond --workers {self.n} hold "
                f"instances ({_describe(beyond)}): start with --workers "
                f"{max(beyond) + 1} (or more), or move those instances first "
                "(fnc move, or their directories while stopped)"
            )
        return held

    def _private_endpoint(self) -> str:
        path = self.data_dir / WORKERS_DIR / SOCKET_NAME
        if len(os.fsencode(str(path))) > _SUN_PATH_MAX:
            # A unix socket path is limited to 108 bytes: a private directory instead.
            self._socket_dir = Path(tempfile.mkdtemp(prefix="fnc-workers-"))
            path = self._socket_dir / SOCKET_NAME
        try:
            path.unlink()  # left by a parent that was killed (the data dir lock is ours)
        except FileNotFoundError:
            pass
        self._socket = path
        return f"unixsock-stream/{path}"

    def _write_specs(self, held: dict[int, list[str]], endpoint: str) -> None:
        from fnc_service.daemon.zenoh_config import worker_zenoh

        run = self.data_dir / WORKERS_DIR
        run.mkdir(parents=True, exist_ok=True)
        # [[instances]]: to the worker that has it, else round robin.
        where = {name: k for k, names in held.items() for name in names}
        assigned: dict[int, list[dict]] = {k: [] for k in range(self.n)}
        fresh = 0
        for spec in self.config.instances:
            k = where.get(spec.name)
            if k is None:
                k, fresh = fresh % self.n, fresh + 1
            assigned[k].append(spec.model_dump(mode="json"))
        base = self.config.model_dump(mode="json")
        # The workers meet other services only through this router's own connect
        # endpoints: without any, a worker need not wait for the fabric at its start.
        joining = bool(_connects_out(self.config))
        for k in range(self.n):
            w = _Worker(k, worker_id(self.id, k), _zid(), run / f"worker-{k}.json")
            zpath = run / f"zenoh-{k}.json5"
            zpath.write_text(json.dumps(worker_zenoh(private_endpoint=endpoint, zid=w.zid)))
            raw = json.loads(json.dumps(base))
            raw["service"].update(
                id=w.sid,
                data_dir=str(worker_dir(self.data_dir, k)),
                workers=None,
            )
            if self.n > 1 and raw["service"].get("serve_unknown") == "auto":
                # A worker never answers for names it does not host: alone for a moment
                # while a sibling restarts, it would answer not_found for that
                # sibling's names (SPEC 8.2).
                raw["service"]["serve_unknown"] = False
            raw["zenoh"] = {"config_file": str(zpath)}
            raw["metrics"] = {"listen": _metrics_for(self.config.metrics.listen, k)}
            raw["instances"] = assigned[k]
            try:
                Config.model_validate(raw)  # what the worker will read: fail here, once
            except Exception as exc:
                raise ConfigError(f"worker {k}: {exc}") from exc
            w.spec_path.write_text(
                json.dumps(
                    {"index": k, "parent_pid": os.getpid(), "config": raw, "joining": joining}
                )
            )
            self.workers.append(w)

    def _open_router(self, endpoint: str) -> None:
        import zenoh

        from fnc_service.daemon.zenoh_config import listen_endpoints, router_config

        conf = router_config(
            self.config.zenoh,
            prefix=self.prefix,
            private_endpoint=endpoint,
            worker_zids=[w.zid for w in self.workers],
        )
        self.endpoints = [e for e in listen_endpoints(conf) if e != endpoint]
        try:
            self._router = zenoh.open(conf)
        except zenoh.ZError as exc:
            raise SessionOpenError(f"cannot open Zenoh session on {self.endpoints}: {exc}") from exc
        if self._socket is not None:
            os.chmod(self._socket, 0o600)  # the workers run as this user
        self._token_sub = self._router.liveliness().declare_subscriber(
            keys.live_services(self.prefix), self._on_token, history=True
        )
        log.info(
            "router open endpoints=%s workers=%d private=%s",
            ",".join(self.endpoints),
            self.n,
            endpoint,
        )

    def _on_token(self, sample: Any) -> None:
        import zenoh

        sid = str(sample.key_expr).rsplit("/", 1)[-1]
        with self._alive_lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self._alive.add(sid)
            else:
                self._alive.discard(sid)
        self._wake()

    def _wake(self) -> None:
        try:
            os.write(self._wake_w, b"x")
        except (BlockingIOError, OSError):
            pass

    # ------------------------------------------------------------------ processes
    def _spawn(self, w: _Worker) -> None:
        # The worker runs the parent's own code: -P keeps the working directory off its
        # path (a directory holding another ``fnc_service`` would be imported instead),
        # and the parent's package root goes first on PYTHONPATH.
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join([_PACKAGE_ROOT, *filter(None, [env.get("PYTHONPATH")])])
        cmd = [
            sys.executable,
            "-P",
            "-m",
            "fnc_service",
            "worker",
            "--spec",
            str(w.spec_path),
            "--parent-fd",
            str(self._life_r),
            "--log-level",
            self.log_level,
        ]
        w.proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, pass_fds=(self._life_r,), env=env)
        w.started_at = time.monotonic()
        w.next_start = None
        w.ready = False
        log.info("worker %d starting id=%s pid=%d", w.index, w.sid, w.proc.pid)

    def _alive_ids(self) -> set[str]:
        with self._alive_lock:
            return set(self._alive)

    def _wait(self, timeout: float) -> None:
        select.select([self._wake_r], [], [], timeout)
        try:
            while os.read(self._wake_r, 512):
                pass
        except (BlockingIOError, OSError):
            pass

    def _start_all(self) -> int | None:
        """Start every worker and wait until each serves: None, or the exit code."""
        for w in self.workers:
            self._spawn(w)
        deadline = time.monotonic() + READY_TIMEOUT_S
        while True:
            if signals.received:
                log.info(
                    "signal %s received while starting", signal.Signals(signals.received[0]).name
                )
                return 0
            alive = self._alive_ids()
            for w in self.workers:
                assert w.proc is not None
                code = w.proc.poll()
                if code is not None:
                    log.error(
                        "cannot start: worker %d (id %s) exited with %s before it served "
                        "(its log lines are above)",
                        w.index,
                        w.sid,
                        _exit_text(code),
                    )
                    return code if code > 0 else 1
                w.ready = w.sid in alive
            if all(w.ready for w in self.workers):
                return None
            if time.monotonic() >= deadline:
                slow = [w.sid for w in self.workers if not w.ready]
                log.error(
                    "cannot start: worker(s) %s not serving after %g s",
                    ",".join(slow),
                    READY_TIMEOUT_S,
                )
                return 1
            self._wait(0.2)

    def _supervise(self) -> None:
        while not signals.received:
            self._wait(0.5)
            if signals.snapshot_requests and not signals.received:
                del signals.snapshot_requests[:]
                sent = self._signal_all(signal.SIGUSR1)
                log.info("signal SIGUSR1 received: passed on to %d worker(s)", sent)
            now = time.monotonic()
            alive = self._alive_ids()
            for w in self.workers:
                if w.proc is None:
                    if w.next_start is not None and now >= w.next_start and not signals.received:
                        w.restarts += 1
                        self._spawn(w)
                    continue
                code = w.proc.poll()
                if code is None:
                    if not w.ready and w.sid in alive:
                        w.ready = True
                        if w.restarts:
                            log.info(
                                "worker %d serving again id=%s pid=%d", w.index, w.sid, w.proc.pid
                            )
                    if w.ready and now - w.started_at >= BACKOFF_RESET_S:
                        w.backoff = BACKOFF_FIRST_S
                    continue
                up = now - w.started_at
                delay = w.backoff
                w.backoff = min(w.backoff * 2, BACKOFF_MAX_S)
                log.error(
                    "worker %d (id %s, pid %d) exited with %s after %.1f s; restarting in %g s",
                    w.index,
                    w.sid,
                    w.proc.pid,
                    _exit_text(code),
                    up,
                    delay,
                )
                w.proc = None
                w.ready = False
                w.next_start = now + delay
        log.info("signal %s received", signal.Signals(signals.received[0]).name)

    def _signal_all(self, sig: int) -> int:
        sent = 0
        for w in self.workers:
            if w.proc is not None and w.proc.poll() is None:
                try:
                    w.proc.send_signal(sig)
                    sent += 1
                except ProcessLookupError:
                    pass
        return sent

    def _stop_all(self) -> bool:
        """SIGTERM every worker, wait for them (SIGKILL after STOP_TIMEOUT_S); True if
        every one stopped cleanly (exit 0)."""
        self._signal_all(signal.SIGTERM)
        clean = True
        deadline = time.monotonic() + STOP_TIMEOUT_S
        for w in self.workers:
            if w.proc is None:
                continue
            try:
                code = w.proc.wait(max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                log.error(
                    "worker %d (pid %d) still running after %g s: killed",
                    w.index,
                    w.proc.pid,
                    STOP_TIMEOUT_S,
                )
                w.proc.kill()
                code = w.proc.wait()
            if code != 0:
                clean = False
                log.warning("worker %d (id %s) stopped with %s", w.index, w.sid, _exit_text(code))
            w.proc = None
        return clean

    def _close(self) -> None:
        for entity in (self._token_sub,):
            if entity is not None:
                try:
                    entity.undeclare()
                except Exception:  # noqa: BLE001 - closing anyway
                    pass
        self._token_sub = None
        if self._router is not None:
            try:
                self._router.close()
            except Exception as exc:  # noqa: BLE001
                log.warning("closing the router failed: %s", exc)
            self._router = None
        if self._socket is not None:
            try:
                self._socket.unlink()
            except OSError:
                pass
        if self._socket_dir is not None:
            try:
                self._socket_dir.rmdir()
            except OSError:
                pass
        if self._lock is not None:
            self._lock.release()
            self._lock = None

    # ------------------------------------------------------------------ main
    def run(self) -> int:
        """Serve until a stop signal: 0 after a clean stop, else an exit code of cli.py."""
        self._lock = DataDirLock.acquire(
            self.data_dir,
            holder={
                "service": self.id,
                "workers": self.n,
                "endpoints": list(self.config.zenoh.listen or []),
            },
        )
        wakeup = None
        try:
            held = self._check_layout()
            endpoint = self._private_endpoint()
            try:
                self._write_specs(held, endpoint)
            except OSError as exc:
                raise DataDirError(
                    f"data directory {self.data_dir}: cannot write the workers' files in "
                    f"{WORKERS_DIR}/: {exc.strerror or exc}"
                ) from exc
            self._open_router(endpoint)
            wakeup = signal.set_wakeup_fd(self._wake_w, warn_on_full_buffer=False)
            failed = self._start_all()
            if failed is not None:
                signals.ignore()
                self._stop_all()
                return failed
            log.info(
                "fnc-service ready id=%s endpoints=%s workers=%d services=%s",
                self.id,
                ",".join(self.endpoints),
                self.n,
                ",".join(w.sid for w in self.workers),
            )
            self._supervise()
            signals.ignore()
            log.info("fnc-service stopping id=%s workers=%d", self.id, self.n)
            clean = self._stop_all()
            log.info(
                "fnc-service stopped id=%s%s",
                self.id,
                "" if clean else " (not every worker cleanly)",
            )
            return 0
        except BaseException:
            signals.ignore()
            self._stop_all()
            raise
        finally:
            if wakeup is not None:
                signal.set_wakeup_fd(wakeup)
            self._close()


def _exit_text(code: int) -> str:
    if code < 0:
        try:
            return f"signal {signal.Signals(-code).name}"
        except ValueError:
            return f"signal {-code}"
    return f"code {code}"


# ---------------------------------------------------------------------- the worker side
def _die_with_parent() -> None:
    """SIGTERM when the parent ends (Linux ``prctl``; elsewhere the pipe alone)."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0)
    except (OSError, AttributeError):
        pass


def _watch_parent(fd: int) -> None:
    while True:
        try:
            data = os.read(fd, 64)
        except InterruptedError:
            continue
        except OSError:
            break
        if not data:
            break
    log.warning("parent process gone: stopping")
    os.kill(os.getpid(), signal.SIGTERM)


class _WorkerLog(logging.Filter):
    """The worker's lines name it, and its ready line is not the service's."""

    def filter(self, record: logging.LogRecord) -> bool:
        if isinstance(record.msg, str) and record.msg.startswith("fnc-service ready"):
            record.msg = "fnc-service worker ready" + record.msg[len("fnc-service ready") :]
        return True


def _connects_out(config: Config) -> list[str]:
    """The connect endpoints of the parent's router (its config file's or [zenoh]'s)."""
    from fnc_service.daemon.zenoh_config import front_config

    got = front_config(config.zenoh, prefix=config.service.prefix).get_json("connect/endpoints")
    found = json.loads(got) if got else []
    return [e for e in found if isinstance(e, str)] if isinstance(found, list) else []


def run_worker(spec_path: Path, parent_fd: int) -> int:
    """``fnc-service worker``: one worker of a Supervisor (not for people)."""
    from fnc_service.daemon.cli import serve_config
    from fnc_service.daemon.logs import LOG_FORMAT

    _die_with_parent()
    try:
        spec = json.loads(Path(spec_path).read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise ConfigError(f"worker spec {spec_path}: {exc}") from exc
    root = logging.getLogger("fnc_service")
    for handler in root.handlers:
        handler.setFormatter(
            logging.Formatter(LOG_FORMAT.replace("%(name)s", f"%(name)s[w{spec['index']}]"))
        )
        handler.addFilter(_WorkerLog())
    if os.getppid() != spec["parent_pid"]:
        log.error("parent process %s gone before this worker started", spec["parent_pid"])
        return 1
    threading.Thread(
        target=_watch_parent, args=(parent_fd,), name="fnc-parent", daemon=True
    ).start()
    try:
        cfg = Config.model_validate(spec["config"])
    except Exception as exc:
        raise ConfigError(f"worker spec {spec_path}: {exc}") from exc
    return serve_config(cfg, joining=bool(spec.get("joining", True)))
