"""``fnc watch NAME`` against a real daemon: plain lines in a pipe, a refreshing view on
a real pseudo-terminal, and its exit codes."""

from __future__ import annotations

import json
import os
import pty
import select
import signal
import subprocess
import sys
import time

import numpy as np
import zenoh
from support.daemon import REPO_ROOT, Daemon, client_env, free_port
from support.terminal import read_until

from clients import AdminClient, AgentClient
from protocol import codec, keys

M, N = 5, 2


def _create(daemon: Daemon, name: str = "pet") -> None:
    with AdminClient(connect=daemon.endpoint) as admin:
        admin.create(name, n_features=M, n_actions=N, n_rewards=2, reward_names=["task", "human"])


def _ctrl_c_as_on_a_terminal() -> None:
    # A test run started in the background by a non-interactive shell (`nohup pytest &`)
    # has SIGINT ignored, and its children inherit that: `fnc watch` then never sees
    # the Ctrl-C these tests send, and each test waited out its timeouts and failed.
    # A user's Ctrl-C on a terminal is the default disposition.
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _watch(daemon_endpoint: str, *args: str, **kw) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "clients.admin_cli", "--connect", daemon_endpoint, *args],
        env=client_env(),
        cwd=str(REPO_ROOT),
        text=True,
        preexec_fn=_ctrl_c_as_on_a_terminal,
        **kw,
    )


class _Reader:
    """Lines of a pipe, read as they come (from the descriptor: no buffer hides any)."""

    def __init__(self, stream) -> None:
        self.fd, self.lines, self._tail = stream.fileno(), [], b""

    def until(self, test, timeout: float = 30.0) -> str:
        deadline = time.monotonic() + timeout
        seen = 0
        while True:
            for line in self.lines[seen:]:
                if test(line):
                    return line
            seen = len(self.lines)
            left = deadline - time.monotonic()
            if left <= 0:
                raise AssertionError("not seen; output so far:\n" + "".join(self.lines))
            ready, _, _ = select.select([self.fd], [], [], left)
            if ready:
                chunk = os.read(self.fd, 65536)
                if not chunk:
                    raise AssertionError("ended; output:\n" + "".join(self.lines))
                *done, self._tail = (self._tail + chunk).split(b"\n")
                self.lines += [line.decode() + "\n" for line in done]


def _end(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.kill()
    proc.communicate()  # reaps it and closes its pipes


def _steps(n: int, seed: int):
    rng = np.random.default_rng(seed)
    for _ in range(n):
        s = ((rng.random(M) < 0.5) * rng.random(M)).round(3)
        yield s, [round(float(rng.normal()), 3), None], (rng.random(N) < 0.5).astype(int)


def test_fnc_watch_prints_each_step_its_rewards_and_the_events_as_an_agent_streams(daemon):
    _create(daemon)
    proc = _watch(daemon.endpoint, "watch", "pet", stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    out = _Reader(proc.stdout)
    try:
        out.until(lambda line: line.startswith("watching 'pet' (M=5 N=2 K=2)"))
        out.until(lambda line: line.startswith("service reachable"))
        sent = {}
        with AgentClient("pet", connect=daemon.endpoint) as agent:
            for i, (s, r, a) in enumerate(_steps(30, seed=3)):
                sent[agent.step(s, r, a, end=i in (9, 29))] = (s, r, a)  # two episodes end
                time.sleep(0.03)
            agent.flush()
        last = max(sent)
        out.until(lambda line: line.startswith(f"step {last} "))
        for seq, (s, r, a) in sent.items():
            line = out.until(lambda line, seq=seq: line.startswith(f"step {seq} "))
            for i in np.nonzero(s)[0]:
                assert f"f{i}={s[i]:.3g}" in line, line
            taken = ", ".join(f"a{j}" for j in np.nonzero(a)[0]) or "nothing"
            assert f"action {taken} " in line and f"task={r[0]:.4g} human=-" in line, line
        ends = [line.split()[1] for line in out.lines if line.endswith("(episode ends)\n")]
        assert ends == [str(min(sent) + 9), str(last)]
        # every step once, in order
        seqs = [int(line.split()[1]) for line in out.lines if line.startswith("step ")]
        assert seqs == sorted(sent)
        out.until(lambda line: line.startswith(f"predict (after step {last}):"))
        # a step the daemon refuses shows as an event
        with zenoh.open(daemon.client_config()) as session:
            session.put(keys.step("pet"), codec.encode({"seq": last + 1, "sensors": [7] * M}))
            out.until(
                lambda line: line.startswith(
                    "event rejected: sensors[0]: expected a number in [0, 1], got 7"
                )
            )
        proc.send_signal(signal.SIGINT)  # Ctrl-C
        assert proc.wait(timeout=20) == 0
    finally:
        _end(proc)


def test_fnc_watch_json_lines_and_an_outage_watched_through(daemon):
    """--json: one object a line. The daemon is stopped (SIGTERM) and restarted: the
    watch says so both ways and goes on; SIGTERM ends it with 0."""
    _create(daemon)
    proc = _watch(
        daemon.endpoint, "--json", "watch", "pet", stdout=subprocess.PIPE, stderr=subprocess.PIPE
    )
    out = _Reader(proc.stdout)

    def has(kind, test=lambda obj: True):
        def check(line):
            obj = json.loads(line)
            return kind in obj and test(obj[kind])

        return check

    try:
        out.until(has("status", lambda s: s["reachable"]))
        with AgentClient("pet", connect=daemon.endpoint) as agent:
            steps = list(_steps(3, seed=5))
            for s, r, a in steps:
                seq = agent.step(s, r, a)
            agent.flush()
        step = json.loads(out.until(has("step", lambda st: st["seq"] == seq)))["step"]
        s, r, a = steps[-1]
        assert step["active"] == [[int(i), float(s[i])] for i in np.nonzero(s)[0]]
        assert step["rewards"] == r and step["actions"] == a.tolist()
        assert daemon.stop() == 0
        out.until(has("status", lambda st: not st["reachable"] and st["problem"]))
        daemon.restart()
        n_down = len(out.lines)
        out.until(
            lambda line: (
                line in out.lines[n_down:] and has("status", lambda st: st["reachable"])(line)
            ),
            timeout=30,
        )
        with AgentClient("pet", connect=daemon.endpoint) as agent:
            seq = agent.step(*steps[0])
            agent.flush()
        out.until(has("step", lambda st: st["seq"] == seq))
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=20) == 0
    finally:
        _end(proc)


def test_fnc_watch_on_a_terminal_redraws_a_view_and_shows_an_outage(daemon):
    _create(daemon)
    fd, slave = pty.openpty()
    proc = _watch(
        daemon.endpoint,
        "watch",
        "pet",
        stdin=slave,
        stdout=slave,
        stderr=slave,
        start_new_session=True,
    )
    os.close(slave)
    try:
        screen = read_until(fd, "last steps")
        assert "\x1b[H\x1b[2J" in screen and "predicted reward ± uncertainty" in screen
        with AgentClient("pet", connect=daemon.endpoint) as agent:
            for s, r, a in _steps(4, seed=9):
                seq = agent.step(s, r, a)
            agent.flush()
        read_until(fd, f"step {seq} ")
        assert daemon.stop() == 0
        read_until(fd, "SERVICE UNREACHABLE", timeout=20)
        daemon.restart()
        # Redrawn without the banner once the service is back.
        deadline = time.monotonic() + 30
        while True:
            frame = read_until(fd, "events", timeout=30).rsplit("\x1b[H\x1b[2J", 1)[-1]
            if "fnc watch pet" in frame and "UNREACHABLE" not in frame:
                break
            assert time.monotonic() < deadline, frame
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=20) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        os.close(fd)


def test_fnc_watch_exit_codes_unknown_instance_and_no_service(daemon):
    unknown = subprocess.run(
        [sys.executable, "-m", "clients.admin_cli", "--connect", daemon.endpoint, "watch", "ghost"],
        capture_output=True,
        text=True,
        env=client_env(),
        cwd=str(REPO_ROOT),
        timeout=60,
    )
    assert unknown.returncode == 1 and "not_found" in unknown.stderr
    nobody = subprocess.run(
        [
            sys.executable,
            "-m",
            "clients.admin_cli",
            "--connect",
            f"tcp/127.0.0.1:{free_port()}",
            "watch",
            "pet",
        ],
        capture_output=True,
        text=True,
        env=client_env(),
        cwd=str(REPO_ROOT),
        timeout=60,
    )
    assert nobody.returncode == 3 and "cannot open a Zenoh session" in nobody.stderr
