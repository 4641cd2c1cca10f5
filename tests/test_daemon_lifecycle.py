"""Start, stop, restart, crash, config, liveliness: the daemon's lifecycle with real signals."""

from __future__ import annotations

import signal
import subprocess
import sys
import threading
from pathlib import Path

import pytest
import zenoh
from support import steps
from support.daemon import REPO_ROOT, client_env, free_port, start_daemon
from support.wire import admin, info, query, step_publisher, wait_for_seq, wait_until

from fnc_service.model import Cartographer
from protocol import codec, keys
from protocol.messages import step_to_wire

M, N, K = 5, 3, 1


def _stream(session, name: str, start: int, n: int, seed: int) -> list:
    return steps.stream(session, name, start, n, seed, m=M, n_actions=N)


def _reference(trace) -> Cartographer:
    return steps.reference(trace, m=M, n_actions=N, n_rewards=K)


_same_prediction = steps.assert_predicts_like


def test_sigterm_snapshots_exits_zero_and_restart_predicts_the_same(daemon):
    with zenoh.open(daemon.client_config()) as s:
        admin(s, "test", "create", name="a", n_features=M, n_actions=N)
        trace = _stream(s, "a", 0, 150, seed=1)
        wait_for_seq(s, "a", 149)
        before = query(s, keys.predict("a"))
        info_before = info(s, "a")
    assert daemon.stop(signal.SIGTERM) == 0
    log = daemon.log()
    assert "final snapshots written count=1" in log
    assert "fnc-service stopped" in log
    daemon.restart()
    with zenoh.open(daemon.client_config()) as s:
        after = query(s, keys.predict("a"))
        info_after = info(s, "a")
        assert after == before
        _same_prediction(after, _reference(trace))
        assert info_after["seq"] == 149
        assert info_after["counters"] == info_before["counters"]
        assert info_after["last_snapshot"]["seq"] == 149
        # Learning continues where it stopped; old seqs stay duplicates.
        trace += _stream(s, "a", 150, 20, seed=2)
        _stream(s, "a", 100, 5, seed=3)
        got = wait_for_seq(s, "a", 169)
        wait_until(lambda: info(s, "a")["counters"]["duplicates"] == 5, what="5 duplicates")
        _same_prediction(query(s, keys.predict("a")), _reference(trace))
        assert got["counters"]["steps"] == 170


def test_sigint_also_stops_cleanly(daemon):
    with zenoh.open(daemon.client_config()) as s:
        admin(s, "test", "create", name="a", n_features=M, n_actions=N)
    assert daemon.stop(signal.SIGINT) == 0
    assert "final snapshots written count=1" in daemon.log()


def test_a_burst_of_signals_still_stops_it(daemon):
    # systemd's SIGTERM, an operator's Ctrl-C, a process-group kill: several signals can
    # land while the first one's handler runs. A handler that took a lock (Event.set)
    # deadlocked against the one it interrupted and the daemon never exited.
    for _ in range(200):
        daemon.proc.send_signal(signal.SIGTERM)
        daemon.proc.send_signal(signal.SIGINT)
        daemon.proc.send_signal(signal.SIGUSR1)  # after the stop began: ignored
        daemon.proc.send_signal(signal.SIGHUP)
    assert daemon.stop(signal.SIGTERM, timeout=20) == 0
    assert "fnc-service stopped" in daemon.log()


def _catches(pid: int, sig: int) -> bool:
    """Whether process ``pid`` has a handler for ``sig`` (Linux: SigCgt in its status)."""
    try:
        status = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return False
    for line in status.splitlines():
        if line.startswith("SigCgt:"):
            return bool(int(line.split()[1], 16) >> (sig - 1) & 1)
    return False


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGHUP, signal.SIGINT, signal.SIGUSR1])
@pytest.mark.parametrize("delay", [0.1, 0.3])
def test_a_signal_during_start_up_is_served_once_up(tmp_path, sig, delay):
    """A signal during start-up (the daemon's imports, ~0.5 s) is noted, not left its
    default action (which killed the process with no log line): a stop signal stops it
    cleanly once up, a SIGUSR1 snapshots once up and the daemon goes on."""
    log = tmp_path / "stderr.log"
    with log.open("w") as err_file:
        proc = subprocess.Popen(
            [sys.executable, "-m", "fnc_service", "serve", "--data-dir", str(tmp_path / "d")]
            + ["--listen", f"tcp/127.0.0.1:{free_port()}", "--id", "early"],
            stdout=subprocess.DEVNULL,
            stderr=err_file,
            env=client_env(),
        )
    try:
        # Before the entry point runs, the interpreter itself starts (its own imports): a
        # signal then gets the default action whatever the daemon does. So: wait until the
        # handlers are installed (SIGTERM's bit in /proc/PID/status SigCgt: Python catches
        # SIGINT itself from the start, never SIGTERM), which the entry point does before
        # its heavy imports, then signal during those.
        wait_until(
            lambda: _catches(proc.pid, signal.SIGTERM), timeout=20, interval=0.002, what="handlers"
        )
        threading.Event().wait(delay - 0.1)
        proc.send_signal(sig)
        if sig == signal.SIGUSR1:
            wait_until(
                lambda: "SIGUSR1: snapshots written" in log.read_text() or proc.poll() is not None,
                timeout=20,
                what="the SIGUSR1 served once up",
            )
            assert proc.poll() is None, "SIGUSR1 must not stop the daemon"
            proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    err = log.read_text()
    assert proc.returncode == 0, err[-2000:]
    assert "fnc-service stopped" in err
    if sig == signal.SIGUSR1:
        assert "signal SIGUSR1 received: snapshotting every instance" in err
    else:
        assert f"signal {signal.Signals(sig).name} received" in err


def test_sigkill_then_restart_replays_the_journal(daemon):
    with zenoh.open(daemon.client_config()) as s:
        admin(s, "test", "create", name="a", n_features=M, n_actions=N)
        trace = _stream(s, "a", 0, 300, seed=4)
        wait_for_seq(s, "a", 299)
        wait_until(lambda: info(s, "a")["durable_seq"] == 299, what="durable_seq 299")
        before = query(s, keys.predict("a"))
    daemon.kill()
    daemon.restart()
    with zenoh.open(daemon.client_config()) as s:
        after = query(s, keys.predict("a"))
        assert after == before
        _same_prediction(after, _reference(trace))
        assert info(s, "a")["seq"] == 299


def test_periodic_snapshots_and_on_demand_snapshot(tmp_path):
    cfg = tmp_path / "svc.toml"
    cfg.write_text("[snapshot]\nevery_steps = 40\nevery_seconds = 0\n")
    with start_daemon(tmp_path / "data", config_file=cfg) as d, zenoh.open(d.client_config()) as s:
        admin(s, "test", "create", name="a", n_features=M, n_actions=N)
        _stream(s, "a", 0, 100, seed=5)
        wait_for_seq(s, "a", 99)
        wait_until(
            lambda: (info(s, "a")["last_snapshot"] or {}).get("seq") is not None,
            what="a periodic snapshot",
        )
        snap_seq = info(s, "a")["last_snapshot"]["seq"]
        assert 39 <= snap_seq <= 99
        out = admin(s, "test", "snapshot", name="a")
        assert [x["name"] for x in out["snapshots"]] == ["a"]
        assert out["snapshots"][0]["seq"] == 99
        assert info(s, "a")["last_snapshot"]["seq"] == 99
        admin(s, "test", "create", name="b", n_features=2, n_actions=2)
        every = admin(s, "test", "snapshot")
        assert sorted(x["name"] for x in every["snapshots"]) == ["a", "b"]


def test_instances_declared_in_the_config_exist_at_start_and_survive_restart(tmp_path):
    cfg = tmp_path / "svc.toml"
    cfg.write_text("""
[service]
id = "cfgd"

[[instances]]
name = "bandit"
n_features = 16
n_actions = 4
reward_names = ["reward"]
params = { learning_rate = 0.05, trace_memory = 0.5 }

[[instances]]
name = "compat"
n_features = 3
n_actions = 2
preset = "naive-cartographer"
params = { trace_decay_rate = 0.4 }
""")
    # --id on the command line wins over the file.
    d = start_daemon(tmp_path / "data", service_id="flagid", config_file=cfg)
    try:
        with zenoh.open(d.client_config()) as s:
            listed = admin(s, "flagid", "list")
            assert [i["name"] for i in listed["instances"]] == ["bandit", "compat"]
            got = info(s, "bandit")
            assert got["params"]["learning_rate"] == 0.05
            assert got["reward_names"] == ["reward"]
            assert info(s, "compat")["preset"] == "naive-cartographer"
        d.restart()
        with zenoh.open(d.client_config()) as s:
            assert [i["name"] for i in admin(s, "flagid", "list")["instances"]] == [
                "bandit",
                "compat",
            ]
    finally:
        d.stop()


def test_liveliness_tokens_for_the_service_and_each_instance(daemon):
    with zenoh.open(daemon.client_config()) as s:
        seen: dict[str, str] = {}
        lock = threading.Lock()

        def on_token(sample: zenoh.Sample) -> None:
            with lock:
                seen[str(sample.key_expr)] = str(sample.kind)

        sub = s.liveliness().declare_subscriber(keys.live_all(), on_token, history=True)
        wait_until(lambda: keys.live_service("test") in seen, what="service token")
        admin(s, "test", "create", name="a", n_features=2, n_actions=2)
        wait_until(lambda: keys.live_instance("a") in seen, what="instance token")
        admin(s, "test", "delete", name="a")
        wait_until(
            lambda: "DELETE" in seen.get(keys.live_instance("a"), ""), what="instance token gone"
        )
        daemon.kill()
        wait_until(
            lambda: "DELETE" in seen.get(keys.live_service("test"), ""),
            what="service token gone after SIGKILL",
        )
        sub.undeclare()


def _serve(*args: str, timeout: float = 20) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "fnc_service", "serve", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=REPO_ROOT,
    )


@pytest.mark.parametrize(
    "text, words",
    [
        ("[service]\nid = 'bad id!'\n", "service.id"),
        ("[limits]\nmax_instances = 0\n", "limits.max_instances"),
        ("[snapshots]\nevery_steps = 5\n", "snapshots"),
        ("[[instances]]\nname = 'a'\nn_features = 2\n", "instances.0.n_actions"),
        ("not toml at all [", "TOML"),
    ],
)
def test_a_bad_config_exits_2_naming_the_key(tmp_path, text, words):
    cfg = tmp_path / "bad.toml"
    cfg.write_text(text)
    res = _serve("--config", str(cfg), "--data-dir", str(tmp_path / "d"))
    assert res.returncode == 2, res.stderr
    assert "configuration error" in res.stderr and words in res.stderr


def test_a_port_in_use_fails_clearly(daemon, tmp_path):
    # Exit 1 (restarted by systemd): the port may be held by a daemon still exiting.
    res = _serve("--listen", daemon.endpoint, "--data-dir", str(tmp_path / "d2"))
    assert res.returncode == 1
    assert "cannot open Zenoh session" in res.stderr


def test_durable_seq_and_completion_are_reported_in_info_and_events(daemon):
    with zenoh.open(daemon.client_config()) as s:
        admin(s, "test", "create", name="a", n_features=M, n_actions=N)
        assert info(s, "a")["durable_seq"] is None
        from support.wire import Events

        with Events(s, keys.events("a")) as ev:
            pub = step_publisher(s, "a")
            pub.put(codec.encode(step_to_wire(0, [0.5] * M, [1.0], [1, 0, 0])))
            ev.wait_for(
                lambda e: (
                    e["kind"] == "durable"
                    and e["durable_seq"] == 0
                    and e["durable_completed"] is True
                )
            )
            pub.put(codec.encode(step_to_wire(1, [0.5] * M, [1.0])))  # observe only
            ev.wait_for(
                lambda e: (
                    e["kind"] == "durable"
                    and e["durable_seq"] == 1
                    and e["durable_completed"] is False
                )
            )
            got = info(s, "a")
            assert got["pending"] is True and got["durable_completed"] is False
            pub.put(codec.encode(step_to_wire(1, actions=[0, 0, 1])))  # complete it
            ev.wait_for(
                lambda e: (
                    e["kind"] == "durable"
                    and e["durable_seq"] == 1
                    and e["durable_completed"] is True
                )
            )
        got = info(s, "a")
        assert (got["durable_seq"], got["durable_completed"], got["pending"]) == (1, True, False)
    daemon.kill()
    daemon.restart()
    with zenoh.open(daemon.client_config()) as s:
        got = info(s, "a")
        assert (got["seq"], got["pending"], got["counters"]["actions"]) == (1, False, 2)
        assert (got["durable_seq"], got["durable_completed"]) == (1, True)
