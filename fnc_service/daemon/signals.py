"""The daemon's signals, noted from the first moment of ``fnc-service serve``.

This module imports nothing heavy, so the entry point (:func:`main`) installs the
handlers before the imports of the daemon (~0.4 s of pydantic, numpy, zenoh): a signal
that arrives during them is noted instead of killing the process with its default action
(README "Signals"). Only the few milliseconds of the interpreter's own start remain
unprotected.

- SIGTERM, SIGINT, SIGHUP, SIGQUIT (:data:`STOP_SIGNALS`): noted in :data:`received`;
  the serve loop stops cleanly (final snapshots, exit 0).
- SIGUSR1: noted in :data:`snapshot_requests`; the serve loop snapshots every instance.

The handlers only append to a list: no locks, so a burst of signals landing inside an
earlier handler cannot deadlock. :func:`ignore` is for when the daemon is stopping: at
exit Python puts the default action back on every handled signal (a late SIGTERM of a
burst would then kill the process in its last milliseconds), not on ignored ones.
"""

from __future__ import annotations

import signal
import sys

__all__ = ["STOP_SIGNALS", "received", "snapshot_requests", "install", "ignore", "main"]

#: Signals that stop the daemon cleanly (final snapshots, exit 0).
STOP_SIGNALS = (signal.SIGTERM, signal.SIGINT, signal.SIGHUP, signal.SIGQUIT)

received: list[int] = []
snapshot_requests: list[int] = []


def _on_stop(signum: int, _frame: object) -> None:
    received.append(signum)


def _on_usr1(signum: int, _frame: object) -> None:
    snapshot_requests.append(signum)


def install() -> None:
    """Note every stop signal and SIGUSR1 from now on (idempotent)."""
    for sig in STOP_SIGNALS:
        signal.signal(sig, _on_stop)
    signal.signal(signal.SIGUSR1, _on_usr1)


def ignore() -> None:
    """Stopping now: later stop signals and SIGUSR1 change nothing."""
    for sig in (*STOP_SIGNALS, signal.SIGUSR1):
        signal.signal(sig, signal.SIG_IGN)


def main(argv: list[str] | None = None) -> int:
    """The ``fnc-service`` entry point: the handlers first when serving, then the CLI."""
    args = sys.argv[1:] if argv is None else argv
    if args[:1] in (["serve"], ["worker"]):
        install()
    from fnc_service.daemon.cli import main as cli_main

    return cli_main(argv)
