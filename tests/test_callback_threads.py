"""Clients opened from daemon threads leave nothing that can abort the process at exit.

zenoh-python runs each Python callback (a subscriber's, a matching listener's) on a
``threading.Thread`` it starts at the declaration, which inherits the declaring thread's
daemon flag. A daemon one is not joined at exit; when it wakes while the interpreter
finalizes, the process aborts ("FATAL: exception not rethrown", exit -6). The web
console opens its clients from HTTP request threads (daemon threads), and its stop
aborted about one time in ten on a loaded machine (docs/zenoh.md, "Callback threads").
"""

from __future__ import annotations

import subprocess
import sys
import threading
import time

from support.daemon import REPO_ROOT, Daemon, client_env

from clients import AdminClient, AgentClient, FeedbackClient
from clients.apprentice import Apprentice
from clients.watch import InstanceWatch

M, N, K = 4, 2, 2


def _create(daemon: Daemon) -> None:
    with AdminClient(connect=daemon.endpoint) as admin:
        admin.create("pet", n_features=M, n_actions=N, n_rewards=K)


def _on_daemon_thread(fn):
    """``fn()`` on a daemon thread (as an HTTP server's request thread runs it)."""
    out: list = []
    thread = threading.Thread(target=lambda: out.append(fn()), daemon=True)
    thread.start()
    thread.join(30)
    assert out, "the client did not open"
    return out[0]


def test_clients_opened_on_a_daemon_thread_start_no_daemon_thread_and_leave_none(daemon):
    _create(daemon)
    ep = daemon.endpoint
    openers = {
        "AgentClient": lambda: AgentClient("pet", connect=ep),
        "FeedbackClient": lambda: FeedbackClient("pet", connect=ep),
        "InstanceWatch": lambda: InstanceWatch("pet", connect=ep),
        "Apprentice": lambda: Apprentice("pet", connect=ep),
    }
    for what, opener in openers.items():
        before = set(threading.enumerate())
        client = _on_daemon_thread(opener)
        try:
            started = [t for t in threading.enumerate() if t not in before]
            own = {t for t in started if t.name.startswith("fnc-")}  # the client's own
            assert started, what
            # Zenoh's callback threads: not daemon threads, so exit waits for them.
            assert [t.name for t in started if t.daemon and t not in own] == [], what
        finally:
            client.close()
        deadline = time.monotonic() + 10
        while (left := [t for t in started if t.is_alive()]) and time.monotonic() < deadline:
            time.sleep(0.01)
        # Closed: every thread it started has ended (its own ones are joined by close).
        assert left == [], (what, [t.name for t in left])


_SCRIPT = """
import sys, threading, time
sys.path.insert(0, {root!r})
from clients import AgentClient, FeedbackClient
from clients.watch import InstanceWatch
ep = {ep!r}
made = []
def open_all():
    made.append(InstanceWatch("pet", connect=ep))
    made.append(FeedbackClient("pet", connect=ep))
    agent = AgentClient("pet", connect=ep)
    made.append(agent)
    agent.step([0.5] * {m}, [1.0, None], [1, 0])
    made[1].send(0.5, channel=1)
t = threading.Thread(target=open_all, daemon=True)
t.start(); t.join()
time.sleep(0.2)
for c in made:
    c.close()
"""


def test_a_process_that_opened_clients_on_a_daemon_thread_exits_cleanly(daemon):
    """The end-to-end form: each run exits 0 (before the fix, about one in ten aborted
    on a loaded machine; several runs give the abort a chance to show)."""
    _create(daemon)
    script = _SCRIPT.format(root=str(REPO_ROOT), ep=daemon.endpoint, m=M)
    for _ in range(6):
        done = subprocess.run(
            [sys.executable, "-c", script],
            env=client_env(),
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert done.returncode == 0, done.stderr[-2000:]
