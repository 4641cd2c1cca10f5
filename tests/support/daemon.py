"""Run the real daemon (``python -m fnc_service serve``) as a subprocess for tests.

::

    d = start_daemon(tmp_path / "data", service_id="t1")   # waits for the ready line
    with zenoh.open(d.client_config()) as s: ...
    assert d.stop() == 0                                    # SIGTERM, exit code

The daemon listens only on ``tcp/127.0.0.1:<free port>`` with multicast scouting
off; its stderr goes to ``log_path`` (shown in every failure). Readiness is the
log line ``fnc-service ready id=<id> endpoints=<...>``, written after every
queryable, subscriber and liveliness token is declared.
"""

from __future__ import annotations

import fcntl
import json
import os
import random
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Mapping, Sequence
from pathlib import Path

import zenoh

__all__ = [
    "free_port",
    "release_ports",
    "Daemon",
    "start_daemon",
    "client_config",
    "client_env",
    "SharedDaemon",
    "READY_MARK",
    "REPO_ROOT",
]

REPO_ROOT = Path(__file__).resolve().parents[2]
READY_MARK = "fnc-service ready id="


#: Ports handed out by free_port(), claimed for every test process of this machine: one
#: file per port in the system's temporary directory, made or taken over only under an
#: exclusive lock of the directory's ``lock`` file.
PORT_CLAIMS = Path(tempfile.gettempdir()) / "fnc-test-ports"
#: A claim older than this is free again (its test process died without withdrawing
#: it; a port a test still uses is bound by its daemon, so the kernel does not hand it
#: out anyway). Longer than any test that stops and restarts a daemon on its port.
PORT_CLAIM_S = 1800.0
_claimed: list[Path] = []


def _claim(port: int) -> bool:
    PORT_CLAIMS.mkdir(exist_ok=True)
    path = PORT_CLAIMS / str(port)
    with open(PORT_CLAIMS / "lock", "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # released when the file closes
        try:
            if time.time() - path.stat().st_mtime < PORT_CLAIM_S:
                return False
        except FileNotFoundError:
            pass
        path.write_text(f"{os.getpid()}\n")  # new, or a stale claim taken over
    _claimed.append(path)
    return True


def release_ports() -> None:
    """Withdraw the claims of this process (conftest.py does at the end of a session)."""
    while _claimed:
        _claimed.pop().unlink(missing_ok=True)


#: free_port() draws from these, below the kernel's ephemeral range (32768-60999 on
#: Linux by default): the local port of a client's outgoing connection, which the
#: kernel takes from that range, is then never one a daemon is about to bind.
PORT_RANGE = (20000, 32767)


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now, and that no other
    free_port() call on this machine hands out for PORT_CLAIM_S: test processes running
    side by side (pytest-xdist workers, a second test run) never get the same port in
    the moment between this call and the daemon binding it, nor while a test restarts a
    daemon on its port."""
    rng = random.SystemRandom()
    for _ in range(10_000):
        port = rng.randint(*PORT_RANGE)
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                continue  # in use
        if _claim(port):
            return port
    raise RuntimeError(f"no free port in {PORT_RANGE} on 127.0.0.1")


def client_env() -> dict[str, str]:
    """The environment for a client CLI subprocess: this checkout first on the path, and
    none of the connection variables of whoever runs the tests."""
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO_ROOT)
    env.pop("ZENOH_CONFIG", None)
    env.pop("FNC_CONNECT", None)
    return env


def client_config(endpoint: str, *, timeout_ms: int = 5000) -> zenoh.Config:
    """A client-mode Zenoh config connecting only to ``endpoint`` (no scouting)."""
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("connect/timeout_ms", str(timeout_ms))
    # Reconnect quickly after a daemon restart (~0.45 s with these: docs/zenoh.md,
    # Reconnecting).
    conf.insert_json5("connect/retry", '{"period_init_ms": 200, "period_max_ms": 500}')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "false")
    return conf


class Daemon:
    """A running ``fnc-service serve`` subprocess."""

    def __init__(
        self,
        *,
        data_dir: Path,
        service_id: str,
        port: int,
        args: list[str],
        env: dict[str, str],
        log_path: Path,
        ready_timeout: float,
        preexec_fn=None,
    ) -> None:
        self.data_dir = data_dir
        self.service_id = service_id
        self.port = port
        self.endpoint = f"tcp/127.0.0.1:{port}"
        self.log_path = log_path
        self.ready_timeout = ready_timeout
        self._args = args
        self._env = env
        self._preexec_fn = preexec_fn  # run in the child before exec (e.g. lower rlimits)
        self.proc: subprocess.Popen = None  # type: ignore[assignment]
        self._log_file = None
        self._launch()

    # ------------------------------------------------------------------ process
    def _launch(self) -> None:
        # Append: the log of every run of this daemon stays in one file.
        self._log_file = open(self.log_path, "ab")  # noqa: SIM115 (closed in _reap)
        self._log_offset = self.log_path.stat().st_size
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "fnc_service", "serve", *self._args],
            stdin=subprocess.DEVNULL,
            stdout=self._log_file,
            stderr=subprocess.STDOUT,
            env=self._env,
            cwd=str(self.data_dir.parent),
            preexec_fn=self._preexec_fn,
        )
        try:
            self._wait_ready()
        except BaseException:
            self.kill()
            raise

    def log(self) -> str:
        try:
            return self.log_path.read_text(errors="replace")
        except OSError:
            return ""

    def _run_log(self) -> str:
        with open(self.log_path, "rb") as f:
            f.seek(self._log_offset)
            return f.read().decode(errors="replace")

    def _wait_ready(self) -> None:
        deadline = time.monotonic() + self.ready_timeout
        while time.monotonic() < deadline:
            if READY_MARK in self._run_log():
                return
            if self.proc.poll() is not None:
                raise RuntimeError(
                    f"fnc-service exited with {self.proc.returncode} before it was ready; "
                    f"log:\n{self._run_log()}"
                )
            time.sleep(0.02)
        raise TimeoutError(
            f"fnc-service not ready after {self.ready_timeout} s; log:\n{self._run_log()}"
        )

    def _reap(self) -> None:
        if self._log_file is not None:
            self._log_file.close()
            self._log_file = None

    @property
    def running(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def stop(self, sig: int = signal.SIGTERM, timeout: float = 15.0) -> int:
        """Send ``sig`` and wait for the exit code (SIGKILL after ``timeout``, then raise)."""
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
                self._reap()
                raise TimeoutError(
                    f"fnc-service did not exit {timeout} s after {signal.Signals(sig).name}; "
                    f"log:\n{self._run_log()}"
                ) from None
        self._reap()
        return self.proc.returncode

    def kill(self) -> None:
        """SIGKILL: no snapshot, no cleanup (what a crash looks like)."""
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait()
        self._reap()

    def restart(self) -> None:
        """Stop (SIGTERM) if still running, then start again on the same port and data."""
        if self.running:
            self.stop()
        self._launch()

    def client_config(self, *, timeout_ms: int = 5000) -> zenoh.Config:
        return client_config(self.endpoint, timeout_ms=timeout_ms)

    def __enter__(self) -> Daemon:
        return self

    def __exit__(self, *exc: object) -> None:
        if self.running:
            try:
                self.stop()
            except TimeoutError:
                pass


def start_daemon(
    data_dir: Path | str,
    *,
    service_id: str = "test",
    port: int | None = None,
    extra_args: Sequence[str] = (),
    config_file: Path | str | None = None,
    zenoh_config: Path | str | None = None,
    env: Mapping[str, str] | None = None,
    ready_timeout: float = 20.0,
    preexec_fn=None,
) -> Daemon:
    """Start a daemon on 127.0.0.1 and return once it logged its ready line."""
    data_dir = Path(data_dir)
    data_dir.mkdir(parents=True, exist_ok=True)
    port = free_port() if port is None else port
    args = ["--listen", f"tcp/127.0.0.1:{port}", "--data-dir", str(data_dir), "--id", service_id]
    if config_file is not None:
        args += ["--config", str(config_file)]
    if zenoh_config is not None:
        args += ["--zenoh-config", str(zenoh_config)]
    args += list(extra_args)
    full_env = dict(os.environ)
    # The checkout first, so the subprocess runs this tree's code whatever is installed.
    full_env["PYTHONPATH"] = os.pathsep.join(
        [str(REPO_ROOT), *filter(None, [full_env.get("PYTHONPATH")])]
    )
    if env:
        full_env.update(env)
    log_path = data_dir.parent / f"daemon-{service_id}-{port}.log"
    return Daemon(
        data_dir=data_dir,
        service_id=service_id,
        port=port,
        args=args,
        env=full_env,
        log_path=log_path,
        ready_timeout=ready_timeout,
        preexec_fn=preexec_fn,
    )


class SharedDaemon:
    """One daemon (service id ``test``) for tests that leave it running, each handed it as
    a fresh one looks: running, no instance, no directory in its data dir. What a test
    leaves is deleted after it; a daemon that cannot be brought back to that state (gone,
    an instance or a directory left) is stopped and a fresh one started for the next
    test, so one test's failure never becomes another's starting point."""

    def __init__(self, root: Path) -> None:
        self.root, self.rounds = root, 0
        self.daemon: Daemon | None = None

    def _clean(self) -> bool:
        from clients import AdminClient
        from protocol.errors import FncError

        d = self.daemon
        if d is None or not d.running:
            return False
        try:
            with AdminClient(connect=d.endpoint) as adm:
                if adm.list():
                    return False
        except (FncError, TimeoutError):
            return False
        return not [p for p in d.data_dir.iterdir() if p.is_dir()]

    def get(self) -> Daemon:
        if not self._clean():
            self.close()
            self.rounds += 1
            self.daemon = start_daemon(self.root / f"round{self.rounds}" / "data")
            assert self._clean(), "a fresh daemon has instances or directories"
        assert self.daemon is not None
        return self.daemon

    def after(self) -> None:
        """Delete every instance the test left (the next get() checks it worked)."""
        from clients import AdminClient
        from protocol.errors import FncError

        d = self.daemon
        if d is None or not d.running:
            return
        try:
            with AdminClient(connect=d.endpoint) as adm:
                for name in sorted({i["name"] for i in adm.list()}):
                    adm.delete(name)
        except (FncError, TimeoutError):
            pass  # the next get() sees what is left and starts a fresh daemon

    def close(self) -> None:
        d, self.daemon = self.daemon, None
        if d is not None and d.running:
            try:
                d.stop()
            except TimeoutError:
                pass  # SIGKILLed by stop()
