"""A client that stops reading: a separate process that sends queries, then is SIGSTOPped.

::

    proc = start_stuck_querier(daemon.endpoint, keys.predict("big"), 400,
                               codec.encode({"outcomes": True}))
    try: ...                       # proc is stopped: its socket fills, nobody reads it
    finally: release(proc)         # SIGCONT + SIGKILL + wait

Run as a script (``python tests/support/hostile.py ENDPOINT KEY COUNT PAYLOAD_HEX``) it
opens a client session, sends COUNT queries on KEY without reading any reply, prints
``sent`` and sleeps until killed; ``python tests/support/hostile.py ENDPOINT --subscribe
KEY`` subscribes to KEY instead and prints ``subscribed``.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

__all__ = ["start_stuck_querier", "start_stuck_subscriber", "release", "StepFlood"]

_TESTS = Path(__file__).resolve().parents[1]
_ROOT = _TESTS.parent


class StepFlood:
    """A thread publishing ~3 KB BLOCK steps to ``name`` as fast as it can (each is
    refused for its junk field, so the instance itself never changes); ``sent`` counts::

        with StepFlood(session, "x") as flood: ...; flood.sent   # or .start() / .stop()
    """

    def __init__(self, session: Any, name: str) -> None:
        from protocol import codec  # late: the script mode of this file needs neither
        from support.wire import step_publisher

        self._pub = step_publisher(session, name)
        self._encode = codec.encode
        self.sent = 0
        self._done = threading.Event()
        self._thread = threading.Thread(target=self._run, name="step-flood", daemon=True)

    def _run(self) -> None:
        junk = "A" * 3000
        while not self._done.is_set():
            self._pub.put(
                self._encode(
                    {"seq": self.sent, "sensors": [1.0, 0.0], "actions": [1.0], "junk": junk}
                )
            )
            self.sent += 1

    def start(self) -> StepFlood:
        self._thread.start()
        return self

    @property
    def alive(self) -> bool:
        return self._thread.is_alive()

    def __enter__(self) -> StepFlood:
        return self.start()

    def stop(self, timeout: float = 60.0) -> None:
        self._done.set()
        self._thread.join(timeout)

    def __exit__(self, *exc: object) -> None:
        self.stop()


def start_stuck_querier(
    endpoint: str, key: str, count: int, payload: bytes, *, settle: float = 0.3
) -> subprocess.Popen:
    """Start the process, wait for ``sent``, give the queries ``settle`` s to reach the
    daemon, then SIGSTOP it. The caller must :func:`release` it (in ``finally``)."""
    return _start_stopped([endpoint, key, str(count), payload.hex()], "sent", settle)


def start_stuck_subscriber(endpoint: str, key: str, *, settle: float = 0.5) -> subprocess.Popen:
    """A separate process subscribed to ``key`` (a callback that does nothing), SIGSTOPped
    once its subscription had ``settle`` s to reach the daemon. :func:`release` it."""
    return _start_stopped([endpoint, "--subscribe", key], "subscribed", settle)


def _start_stopped(argv: list[str], ready: str, settle: float) -> subprocess.Popen:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(
        [str(_ROOT), str(_TESTS), *filter(None, [env.get("PYTHONPATH")])]
    )
    proc = subprocess.Popen(
        [sys.executable, __file__, *argv],
        stdout=subprocess.PIPE,
        stdin=subprocess.DEVNULL,
        env=env,
        text=True,
    )
    try:
        line = proc.stdout.readline() if proc.stdout is not None else ""
        if line.strip() != ready:
            raise RuntimeError(f"stuck client did not start (said {line!r})")
        time.sleep(settle)
        os.kill(proc.pid, signal.SIGSTOP)
    except BaseException:
        release(proc)
        raise
    return proc


def release(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        os.kill(proc.pid, signal.SIGCONT)
        proc.kill()
    proc.wait()
    if proc.stdout is not None:
        proc.stdout.close()


def _main() -> None:
    import zenoh

    from support.daemon import client_config

    if sys.argv[2] == "--subscribe":
        session = zenoh.open(client_config(sys.argv[1]))
        sub = session.declare_subscriber(sys.argv[3], lambda sample: None)
        print("subscribed", flush=True)
        time.sleep(3600)
        del sub
        return
    endpoint, key, count, payload = (
        sys.argv[1],
        sys.argv[2],
        int(sys.argv[3]),
        bytes.fromhex(sys.argv[4]),
    )
    session = zenoh.open(client_config(endpoint))
    # Keep the handlers (never read): the replies pile up in this process's socket.
    pending = [session.get(key, payload=payload, timeout=120) for _ in range(count)]
    print("sent", flush=True)
    time.sleep(3600)
    del pending


if __name__ == "__main__":
    _main()
