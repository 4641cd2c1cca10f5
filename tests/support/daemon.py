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

import json
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path

import zenoh

__all__ = [
    "free_port",
    "Daemon",
    "start_daemon",
    "client_config",
    "client_env",
    "READY_MARK",
    "REPO_ROOT",
]

REPO_ROOT = Path(__file__).resolve().parents[2]
READY_MARK = "fnc-service ready id="


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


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
