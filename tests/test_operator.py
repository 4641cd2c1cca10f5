"""Operator and client ergonomics of issue 9 section 4, with real daemons, real processes,
real signals and a real pseudo-terminal."""

from __future__ import annotations

import json
import os
import pty
import re
import signal
import subprocess
import sys
import time

import pytest
import zenoh
from support.daemon import REPO_ROOT, client_env, free_port, start_daemon
from support.terminal import read_until
from support.wire import admin, info, wait_until

from clients import AdminClient

M, N = 3, 2


def _create(endpoint: str, name: str = "pet") -> None:
    with AdminClient(connect=endpoint) as adm:
        adm.create(name, n_features=M, n_actions=N)


# ------------------------------------------------------------------ scripts without close()

UNCLOSED = """
import sys
from clients import AgentClient, FeedbackClient
agent = AgentClient("pet", connect=sys.argv[1], timeout=3)
fb = FeedbackClient("pet", connect=sys.argv[1], timeout=3)
print("connected", flush=True)
sys.stdin.readline()   # the test may stop the daemon meanwhile
agent.step([1.0, 0.0, 0.5], [1.0], [1, 0])
agent.step([0.0, 1.0, 0.5], [0.5], [0, 1])
fb.send(1.0)
print("sent", flush=True)
"""


def _script(endpoint: str) -> subprocess.Popen:
    proc = subprocess.Popen(
        [sys.executable, "-c", UNCLOSED, endpoint],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=client_env(),
        cwd=str(REPO_ROOT),
    )
    assert proc.stdout.readline().strip() == "connected", proc.stderr.read()
    return proc


def test_a_script_that_never_closes_its_clients_exits_with_everything_delivered(daemon):
    _create(daemon.endpoint)
    proc = _script(daemon.endpoint)
    try:
        out, err = proc.communicate("\n", timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, err
    assert "sent" in out
    with zenoh.open(daemon.client_config()) as s:
        got = info(s, "pet")
    # Flushed at exit: both steps and the feedback were applied, nothing was left behind.
    assert got["seq"] == 1 and got["counters"]["steps"] == 2 and not got["pending"]
    assert got["counters"]["feedback"] == 1
    assert got["durable_seq"] == 1


def test_a_script_that_never_closes_its_clients_reports_what_was_not_delivered(tmp_path):
    d = start_daemon(tmp_path / "data")
    try:
        _create(d.endpoint)
        proc = _script(d.endpoint)
        d.kill()  # the service is gone before the script sends anything
        started = time.monotonic()
        try:
            out, err = proc.communicate("\n", timeout=40)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
        took = time.monotonic() - started
    finally:
        d.kill()
    assert "sent" in out
    assert took < 30, f"exit took {took:.1f} s"
    # Reported on stderr at exit, not raised: which client, how many messages.
    assert re.search(r"pet: closed with 2 step message\(s\) not acknowledged", err), err
    assert re.search(r"pet: closed with 1 feedback message\(s\) not acknowledged", err), err
    assert "Traceback" not in err, err


# ------------------------------------------------------------------ interactive feedback


def test_interactive_feedback_says_at_once_when_no_service_is_reachable(tmp_path):
    d = start_daemon(tmp_path / "data")
    fd, slave = pty.openpty()
    proc = None
    try:
        _create(d.endpoint)
        proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "clients.feedback_cli",
                "--connect",
                d.endpoint,
                "pet",
                "--interactive",
                "--timeout",
                "2",
            ],
            stdin=slave,
            stdout=slave,
            stderr=slave,
            env=client_env(),
            cwd=str(REPO_ROOT),
            start_new_session=True,
        )
        os.close(slave)
        slave = -1
        read_until(fd, "q quits")
        os.write(fd, b"+")
        read_until(fd, "sent +1 (#1)")
        d.kill()
        time.sleep(1.0)  # a closed connection is noticed within milliseconds
        os.write(fd, b"-")
        started = time.monotonic()
        seen = read_until(fd, "(#2)", timeout=10)
        tail = seen.split("(#1)")[-1]
        assert time.monotonic() - started < 5
        assert "not sent" in tail and "no fnc service is reachable" in tail, tail
        os.write(fd, b"q")
        end = read_until(fd, "not acknowledged", timeout=30)
        # The -1 for sure (the +1 too if its durability was never reported back).
        assert re.search(r"closed with [12] feedback message\(s\) not acknowledged", end), end
        assert proc.wait(timeout=30) == 3
    finally:
        if slave >= 0:
            os.close(slave)
        if proc is not None and proc.poll() is None:
            proc.kill()
            proc.wait()
        os.close(fd)
        d.kill()


# ------------------------------------------------------------------ config and exit codes


def _serve_once(cfg, tmp_path) -> subprocess.CompletedProcess:
    """``fnc-service serve --config cfg`` on a free port, run to its exit (a refusal)."""
    return subprocess.run(
        [
            sys.executable,
            "-m",
            "fnc_service",
            "serve",
            "--config",
            str(cfg),
            "--listen",
            f"tcp/127.0.0.1:{free_port()}",
            "--data-dir",
            str(tmp_path / "data"),
        ],
        capture_output=True,
        text=True,
        env=client_env(),
        timeout=60,
    )


@pytest.mark.parametrize(
    "body,key",
    [
        ("[limits]\nmax_instances = true\n", "limits.max_instances"),
        ("[limits]\nmax_payload_bytes = 4096.0\n", "limits.max_payload_bytes"),
        ('[snapshot]\nevery_seconds = "5"\n', "snapshot.every_seconds"),
        ("[snapshot]\nevery_steps = false\n", "snapshot.every_steps"),
        ("[service]\nserve_unknown = 1\n", "service.serve_unknown"),
        ("[journal]\nfsync_interval_ms = 5.5\n", "journal.fsync_interval_ms"),
        ('[[instances]]\nname = "a"\nn_features = 3.0\nn_actions = 2\n', "n_features"),
    ],
)
def test_config_values_of_the_wrong_type_are_refused_with_the_permanent_exit_code(
    tmp_path, body, key
):
    cfg = tmp_path / "svc.toml"
    cfg.write_text(body)
    r = _serve_once(cfg, tmp_path)
    assert r.returncode == 2, r.stderr
    assert key in r.stderr and "configuration error" in r.stderr


def test_a_bad_instance_parameter_in_the_config_is_a_permanent_error(tmp_path):
    cfg = tmp_path / "svc.toml"
    cfg.write_text(
        '[[instances]]\nname = "a"\nn_features = 3\nn_actions = 2\n'
        "params = { no_such_option = 1 }\n"
    )
    r = _serve_once(cfg, tmp_path)
    assert r.returncode == 2, r.stderr
    assert "no_such_option" in r.stderr and "learning_rate" in r.stderr
    assert "__init__()" not in r.stderr and "keyword argument" not in r.stderr


def test_the_unit_does_not_restart_permanent_exit_codes_and_restarts_transient_ones():
    from fnc_service.daemon import cli

    unit = (REPO_ROOT / "deploy" / "fnc-service.service").read_text()
    prevent = re.search(r"^RestartPreventExitStatus=(.*)$", unit, re.M).group(1).split()
    assert re.search(r"^Restart=on-failure$", unit, re.M)
    assert sorted(int(c) for c in prevent) == sorted(
        [cli.EXIT_CONFIG, cli.EXIT_DATA_DIR, cli.EXIT_LOCKED]
    )
    assert str(cli.EXIT_TRANSIENT) not in prevent


# ------------------------------------------------------------------ signals


def test_sigusr1_snapshots_every_instance_and_keeps_running(tmp_path):
    d = start_daemon(tmp_path / "data")
    try:
        with zenoh.open(d.client_config()) as s:
            admin(s, "test", "create", name="pet", n_features=M, n_actions=N)
            before = info(s, "pet")["last_snapshot"]
            from support.wire import step_publisher

            from protocol import codec
            from protocol.messages import step_to_wire

            pub = step_publisher(s, "pet")
            for seq in range(5):
                pub.put(codec.encode(step_to_wire(seq, [0.5] * M, [1.0], [1, 0])))
            wait_until(lambda: info(s, "pet")["seq"] == 4, what="seq 4")
            d.proc.send_signal(signal.SIGUSR1)
            wait_until(lambda: info(s, "pet")["last_snapshot"]["seq"] == 4, what="snapshot")
            after = info(s, "pet")["last_snapshot"]
            assert after["generation"] > before["generation"]
            assert d.running
            assert "SIGUSR1" in d.log() and "snapshots written count=1" in d.log()
        assert d.stop() == 0
    finally:
        d.kill()


@pytest.mark.parametrize("sig", [signal.SIGHUP, signal.SIGQUIT])
def test_sighup_and_sigquit_stop_cleanly_with_final_snapshots(tmp_path, sig):
    d = start_daemon(tmp_path / "data")
    try:
        with zenoh.open(d.client_config()) as s:
            admin(s, "test", "create", name="pet", n_features=M, n_actions=N)
            from support.wire import step_publisher

            from protocol import codec
            from protocol.messages import step_to_wire

            pub = step_publisher(s, "pet")
            for seq in range(3):
                pub.put(codec.encode(step_to_wire(seq, [0.5] * M, [1.0], [1, 0])))
            wait_until(lambda: info(s, "pet")["seq"] == 2, what="seq 2")
        assert d.stop(sig) == 0
        log = d.log()
        assert f"signal {signal.Signals(sig).name} received" in log
        assert "final snapshots written count=1" in log
    finally:
        d.kill()


# ------------------------------------------------------------------ CLIs


def _fnc(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "clients.admin_cli", *args],
        capture_output=True,
        text=True,
        env=client_env(),
        cwd=str(REPO_ROOT),
        timeout=60,
    )


def test_fnc_takes_json_after_the_subcommand_too(daemon):
    _create(daemon.endpoint)
    for args in (("--json", "list"), ("list", "--json")):
        r = _fnc("--connect", daemon.endpoint, *args)
        assert r.returncode == 0, r.stderr
        assert [i["name"] for i in json.loads(r.stdout)] == ["pet"]
    r = _fnc("--connect", daemon.endpoint, "info", "pet", "--json")
    assert r.returncode == 0 and json.loads(r.stdout)["name"] == "pet"


def test_fnc_info_prints_times_as_utc_dates(daemon):
    _create(daemon.endpoint)
    r = _fnc("--connect", daemon.endpoint, "info", "pet")
    assert r.returncode == 0, r.stderr
    line = next(x for x in r.stdout.splitlines() if x.startswith("last_snapshot:"))
    assert re.search(r"\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d(\.\d+)?Z", line), line
    assert not re.search(r"\b1\d{9}\.\d+", line), line  # no raw epoch float


def test_fnc_create_with_an_unknown_param_names_the_accepted_ones(daemon):
    r = _fnc(
        "--connect", daemon.endpoint, "create", "pet", "-m", "3", "-n", "2", "--param", "bogus=1"
    )
    assert r.returncode == 1
    assert "bogus" in r.stderr and "learning_rate" in r.stderr
    assert "__init__()" not in r.stderr and "keyword argument" not in r.stderr


@pytest.mark.parametrize("module", ["fnc_service", "clients.admin_cli", "clients.feedback_cli"])
def test_every_cli_has_a_version_flag(module):
    from fnc_service import __version__

    r = subprocess.run(
        [sys.executable, "-m", module, "--version"],
        capture_output=True,
        text=True,
        env=client_env(),
        cwd=str(REPO_ROOT),
        timeout=60,
    )
    assert r.returncode == 0, r.stderr
    assert __version__ in r.stdout


def test_make_serve_takes_port_and_data_dir_variables():
    r = subprocess.run(
        [
            "make",
            "-n",
            "-C",
            str(REPO_ROOT),
            "serve",
            "PORT=7511",
            "DATA=/tmp/fnc-elsewhere",
            "ID=lab",
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 0, r.stderr
    line = next(x for x in r.stdout.splitlines() if "fnc-service serve" in x)
    assert "tcp/127.0.0.1:7511" in line and "/tmp/fnc-elsewhere" in line and "lab" in line


def test_the_daemon_logs_which_kernels_it_runs_and_how_to_get_the_fast_ones(tmp_path):
    d = start_daemon(tmp_path / "data", env={"FNC_NO_AOT": "1"})
    try:
        log = d.log()
    finally:
        d.stop()
    assert re.search(r"kernels: jit\b", log), log
    assert "fnc-service build-kernels" in log


def test_the_license_is_declared():
    import tomllib

    meta = tomllib.loads((REPO_ROOT / "pyproject.toml").read_text())["project"]
    assert meta["license"] == "Apache-2.0"
    assert "Apache License" in (REPO_ROOT / "LICENSE").read_text()


def test_fnc_names_the_service_that_refused(daemon):
    _create(daemon.endpoint)
    r = _fnc("--connect", daemon.endpoint, "create", "pet", "-m", "3", "-n", "2")
    assert r.returncode == 1
    assert "error (exists) from service test:" in r.stderr, r.stderr
