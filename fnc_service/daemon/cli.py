"""``fnc-service serve``: run the daemon until a stop signal.

::

    fnc-service serve                                  # router on tcp/127.0.0.1:7447, ./var
    fnc-service serve --config deploy/fnc-service.toml
    fnc-service serve --listen tcp/127.0.0.1:7500 --data-dir /tmp/fnc --id lab
    fnc-service serve --zenoh-config deploy/zenoh-router.json5 --connect tcp/10.0.0.2:7447
    fnc-service serve --metrics 127.0.0.1:9464           # Prometheus: /metrics there
    fnc-service serve --workers 2                      # 2 service processes, one router
    fnc-service build-kernels                          # compile the fast (AOT) kernels once
    fnc-service replay var/robot1 [-o FILE]            # offline: rebuild, print the sha256
    fnc-service --version

Signals::

    SIGTERM, SIGINT  clean stop: intake stopped, waiting predicts answered, every
                     instance snapshotted, exit 0
    SIGHUP           the same clean stop (the terminal or session went away; there is no
                     config or log file to reopen: logs go to stderr)
    SIGQUIT          the same clean stop (never a core dump that loses the last steps)
    SIGUSR1          snapshot every instance now and keep running (logged with the count)

At start the daemon logs which kernels run (``kernels: aot``, ``jit`` or ``numpy``) and,
unless they are the AOT ones, how to get them (``fnc-service build-kernels``).

Exit codes (``deploy/fnc-service.service`` restarts 1 and never 2, 3, 4)::

    0  clean stop (SIGTERM, SIGINT, SIGHUP, SIGQUIT: intake stopped, every instance
       snapshotted)
    1  transient: the Zenoh session, or the metrics endpoint, could not be opened (e.g.
       the address is still held by a daemon that is exiting), or an unexpected failure
    2  bad configuration (file, flags or the Zenoh config): fix it, then start
    3  the data directory cannot be used (not a directory, cannot be created,
       read-only or not writable): fix it, then start
    4  the data directory is held by another running fnc-service (named in the message)

With ``--workers N`` (``fnc_service/daemon/workers.py``) the same codes hold for the
whole service: a bad ``--workers`` value is 2, and a worker that cannot start the first
time ends the service with that worker's code (3 for its data directory, ...).

Each permanent failure is one log line. At start the daemon raises its open-file soft
limit to the hard one (each instance keeps two journal descriptors open).
"""

from __future__ import annotations

import argparse
import logging
import os
import resource
import select
import signal
import sys
from pathlib import Path

from fnc_service import __version__
from fnc_service.daemon import signals
from fnc_service.daemon.config import (
    MAX_WORKERS,
    Config,
    ConfigError,
    SessionOpenError,
    load_config,
)
from fnc_service.daemon.logs import setup_logging
from fnc_service.storage.datadir import DataDirError, DataDirLocked
from protocol.errors import FncError

__all__ = [
    "main",
    "build_parser",
    "serve_config",
    "raise_open_file_limit",
    "log_kernel_path",
    "STOP_SIGNALS",
    "EXIT_OK",
    "EXIT_TRANSIENT",
    "EXIT_CONFIG",
    "EXIT_DATA_DIR",
    "EXIT_LOCKED",
]

log = logging.getLogger("fnc_service.daemon.cli")

STOP_SIGNALS = signals.STOP_SIGNALS  # stop cleanly (final snapshots, exit 0)

EXIT_OK = 0
EXIT_TRANSIENT = 1
EXIT_CONFIG = 2
EXIT_DATA_DIR = 3
EXIT_LOCKED = 4


def _endpoints(value: str) -> list[str]:
    return [e.strip() for e in value.split(",") if e.strip()]


def _workers(value: str) -> int:
    text = value.strip()
    if not (text.isascii() and text.isdigit()) or not 1 <= int(text) <= MAX_WORKERS:
        raise argparse.ArgumentTypeError(
            f"expected a whole number of worker processes from 1 to {MAX_WORKERS} "
            f"(one per core), got {value!r}"
        )
    return int(text)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="fnc-service", description=__doc__.split("\n")[0])
    parser.add_argument("--version", action="version", version=f"fnc-service {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)
    kernels = sub.add_parser(
        "build-kernels",
        help="compile the AOT kernels (needs numba and "
        "a C compiler); the daemon then starts without numba's JIT",
    )
    kernels.add_argument("--force", action="store_true", help="rebuild even if up to date")
    sub.add_parser(
        "replay",
        add_help=False,
        help="rebuild models offline from a data "
        "directory and print their sha256 (`fnc-service replay --help`)",
    )
    serve = sub.add_parser("serve", help="run the daemon")
    serve.add_argument("--config", type=Path, help="TOML service config")
    serve.add_argument("--zenoh-config", type=Path, help="Zenoh JSON5 config (transport)")
    serve.add_argument(
        "--listen",
        type=_endpoints,
        action="extend",
        help="Zenoh endpoint(s) to listen on, e.g. tcp/127.0.0.1:7447 (repeat or comma-separate)",
    )
    serve.add_argument(
        "--connect", type=_endpoints, action="extend", help="Zenoh endpoint(s) to connect to"
    )
    serve.add_argument("--mode", choices=("router", "peer", "client"), help="Zenoh mode")
    serve.add_argument("--data-dir", type=Path, help="where snapshots and journals live")
    serve.add_argument("--id", dest="service_id", help="service id (admin key space)")
    serve.add_argument(
        "--metrics",
        metavar="HOST:PORT",
        help="serve Prometheus metrics on http://HOST:PORT/metrics, e.g. "
        "127.0.0.1:9464 (overrides [metrics] listen)",
    )
    serve.add_argument(
        "--workers",
        type=_workers,
        metavar="N",
        help="run N service processes (ids <id>-0 ...) behind one router on this host "
        "(overrides [service] workers; README: Workers)",
    )
    serve.add_argument("--log-level", default="info", choices=("debug", "info", "warning", "error"))
    # One worker of `serve --workers` (started by it, never by hand).
    worker = sub.add_parser("worker", help="(internal) one worker process of serve --workers")
    worker.add_argument("--spec", type=Path, required=True)
    worker.add_argument("--parent-fd", type=int, required=True)
    worker.add_argument(
        "--log-level", default="info", choices=("debug", "info", "warning", "error")
    )
    return parser


def _serve(args: argparse.Namespace) -> int:
    cfg = load_config(args.config).with_overrides(
        service_id=args.service_id,
        data_dir=args.data_dir,
        listen=args.listen,
        connect=args.connect,
        zenoh_config=args.zenoh_config,
        mode=args.mode,
        metrics=args.metrics,
        workers=args.workers,
    )
    if cfg.service.workers is not None:
        from fnc_service.daemon.workers import Supervisor

        signals.install()
        return Supervisor(cfg, log_level=args.log_level).run()
    from fnc_service.daemon.workers import check_single_process_dir

    check_single_process_dir(cfg.service.data_dir)
    return serve_config(cfg)


def serve_config(cfg: Config, *, joining: bool | None = None) -> int:
    """Run one service with ``cfg`` until a stop signal (``serve``, and each worker;
    ``joining``: whether it meets a fabric at start, default from its connect endpoints)."""
    from fnc_service.daemon.service import Service  # late: imports zenoh and the model

    # Installed before start (by the entry point, before the imports, when it is
    # fnc_service.daemon.signals.main) so a signal during start-up still stops cleanly,
    # and a SIGUSR1 then is served once the instances are up.
    signals.install()
    received, snapshot_requests = signals.received, signals.snapshot_requests
    raise_open_file_limit()
    tuned = tune_allocator()
    if tuned:
        log.info("allocator: %s", " ".join(tuned))
    log_kernel_path()
    svc = Service(cfg, joining=joining)
    # Before Zenoh opens a port: a daemon refused here has announced nothing.
    svc.registry.claim_data_dir({"endpoints": list(cfg.zenoh.listen or [])})
    try:
        svc.start()
    except BaseException:
        svc.stop()
        raise
    # A signal writes a byte to this pipe (besides running its handler), which ends the
    # wait at once: a sleep would be resumed after the handler and finish its time.
    wake_r, wake_w = os.pipe()
    os.set_blocking(wake_r, False)
    os.set_blocking(wake_w, False)
    previous_wakeup = signal.set_wakeup_fd(wake_w, warn_on_full_buffer=False)
    try:
        while not received:
            select.select([wake_r], [], [], 1.0)
            try:
                os.read(wake_r, 512)
            except BlockingIOError:
                pass
            if snapshot_requests and not received:
                del snapshot_requests[:]
                log.info("signal SIGUSR1 received: snapshotting every instance")
                done = svc.registry.snapshot_all()
                log.info("SIGUSR1: snapshots written count=%d", len(done))
        log.info("signal %s received", signal.Signals(received[0]).name)
    finally:
        signals.ignore()  # stopping: later signals change nothing (see the module)
        signal.set_wakeup_fd(previous_wakeup)
        os.close(wake_r)
        os.close(wake_w)
        svc.stop()
    return 0


#: Zenoh's receive threads. Under a step flood from several BLOCK publishers the few
#: default ones are all held by back-pressure and queries wait behind them (p99 of
#: hundreds of ms, bench/bench_load.py); more than the flooding publishers keeps the query
#: tail in milliseconds. An explicit ZENOH_RUNTIME in the environment wins.
DEFAULT_ZENOH_RUNTIME = "(rx: (worker_threads: 8))"


def log_kernel_path() -> None:
    """One line saying which kernels run and, unless they are the AOT ones, how to get them."""
    from fnc_service.model.kernels import kernel_path

    path = kernel_path()
    if path == "aot":
        log.info("kernels: aot (compiled ahead of time; no numba import)")
    elif path == "jit":
        log.info(
            "kernels: jit (numba compiles each kernel on first use: an instance's first "
            "steps take seconds and the process ~130 MB more; run `fnc-service "
            "build-kernels` once for the AOT module)"
        )
    else:
        log.warning(
            "kernels: numpy (numba missing or FNC_NO_NUMBA set: same results, several "
            "times slower; install numba, then run `fnc-service build-kernels`)"
        )


def raise_open_file_limit() -> None:
    """Soft RLIMIT_NOFILE up to the hard limit (the registry refuses creates that would
    leave too few descriptors, so this decides how many instances fit)."""
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    target = hard if hard != resource.RLIM_INFINITY else max(soft, 1 << 20)
    if soft != resource.RLIM_INFINITY and soft >= target:
        return
    try:
        resource.setrlimit(resource.RLIMIT_NOFILE, (target, hard))
    except (ValueError, OSError) as exc:
        log.warning("open-file limit stays at %d (raising it to %d failed: %s)", soft, target, exc)
        return
    log.info("open-file limit raised from %d to %d", soft, target)


#: glibc's mallopt() parameters (malloc.h) and what the daemon sets them to: at most 2
#: malloc arenas (one per thread by default: Zenoh's receive threads each kept the
#: buffers of large messages in an arena of its own). Under rounds of floods of 4 MiB
#: payloads the daemon's RSS settled at ~480-490 MB with it, ~540-610 MB without
#: (README, "Hostile input and limits"). A fixed 1 MiB mmap threshold kept it at
#: 160-240 MB but made predicts with ~1 MB replies ~60 % slower, so it is not set. An
#: environment variable of glibc's own (MALLOC_ARENA_MAX) leaves the setting alone.
_MALLOPT = (("MALLOC_ARENA_MAX", -8, 2),)


def tune_allocator() -> list[str]:
    """Apply :data:`_MALLOPT` where the C library is glibc; the settings applied."""
    import ctypes
    import platform

    if platform.libc_ver()[0] != "glibc":
        return []
    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):
        return []
    mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    done = []
    for env, param, value in _MALLOPT:
        if env not in os.environ and mallopt(param, value) == 1:
            done.append(f"{env.rstrip('_').lower()}={value}")
    return done


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["replay"]:  # its own parser (fnc_service.daemon.replay)
        from fnc_service.daemon.replay import main as replay_main

        return replay_main(argv[1:])
    args = build_parser().parse_args(argv)
    if args.command == "build-kernels":
        from fnc_service.model.kernels.build import main as build_main

        return build_main(["--force"] if args.force else [], prog="fnc-service build-kernels")
    os.environ.setdefault("ZENOH_RUNTIME", DEFAULT_ZENOH_RUNTIME)
    setup_logging(args.log_level)
    try:
        if args.command == "worker":
            from fnc_service.daemon.workers import run_worker

            return run_worker(args.spec, args.parent_fd)
        return _serve(args)
    except SessionOpenError as exc:
        log.error("cannot start (transient, retried): %s", exc)
        return EXIT_TRANSIENT
    except ConfigError as exc:
        log.error("configuration error: %s", exc)
        return EXIT_CONFIG
    except DataDirLocked as exc:
        log.error("cannot start: %s", exc)
        return EXIT_LOCKED
    except DataDirError as exc:
        log.error("cannot start: %s", exc)
        return EXIT_DATA_DIR
    except FncError as exc:
        log.error("cannot start: %s", exc)
        return EXIT_TRANSIENT


if __name__ == "__main__":
    sys.exit(main())
