"""``fnc-service serve --workers N`` (issue 13): N service processes behind one router.

The real parent and worker processes on loopback: instances spread over the workers, one
namespace through the public endpoint, steps to a worker never dropped on its private
link, and supervision with real signals: SIGTERM stops every worker cleanly, a SIGKILLed
worker comes back with its instances and their steps, a SIGKILLed parent leaves no worker
behind. Bad ``--workers`` values and data directories of the other layout are refused.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh
from support.daemon import client_env, free_port, start_daemon
from support.steps import assert_predicts_like, reference, stream
from support.wire import info, query, query_replies, step_publisher, wait_until

from clients import AdminClient
from protocol import codec, keys
from protocol.messages import step_to_wire

SETTLE = "[service]\ncreate_settle_ms = 50\n"
M, N_ACTIONS = 8, 2


def _worker_pids(d) -> dict[int, int]:
    """Worker index -> pid of its newest start, from the parent's log."""
    out: dict[int, int] = {}
    for k, pid in re.findall(r"worker (\d+) starting id=\S+ pid=(\d+)", d.log()):
        out[int(k)] = int(pid)
    return out


def _running(pid: int) -> bool:
    """The process exists and is not a zombie."""
    try:
        status = Path(f"/proc/{pid}/status").read_text()
    except (FileNotFoundError, ProcessLookupError):
        return False
    state = re.search(r"^State:\s+(\S)", status, re.M)
    return state is not None and state.group(1) != "Z"


def _start(root: Path, n: int = 2, sid: str = "w"):
    config = root / "fnc.toml"
    config.write_text(SETTLE)
    return start_daemon(
        root / "data", service_id=sid, config_file=config, extra_args=["--workers", str(n)]
    )


def _cleanup(d) -> None:
    if d.running:
        d.stop()
    for pid in _worker_pids(d).values():  # never leave one behind, whatever failed
        if _running(pid):
            os.kill(pid, signal.SIGKILL)


@pytest.fixture
def workers(tmp_path):
    """Two workers of their own (the test may stop or kill them)."""
    d = _start(tmp_path)
    try:
        yield d
    finally:
        _cleanup(d)


@pytest.fixture(scope="module")
def shared(tmp_path_factory):
    """Two workers for the tests that leave them serving (instances of distinct names)."""
    d = _start(tmp_path_factory.mktemp("shared"))
    try:
        yield d
    finally:
        _cleanup(d)


def _create_spread(d, names: list[str]) -> dict[str, str]:
    with AdminClient(connect=d.endpoint) as adm:
        wait_until(lambda: adm.services() == ["w-0", "w-1"], what="both workers")
        return {n: adm.create(n, n_features=M, n_actions=N_ACTIONS)["service"] for n in names}


def test_two_workers_spread_instances_and_a_client_reaches_every_one_by_name(shared):
    d = shared
    hosts = _create_spread(d, ["i0", "i1", "i2", "i3"])
    # Placement by fewest model bytes (equal models): alternately on each worker.
    assert sorted(hosts.values()) == ["w-0", "w-0", "w-1", "w-1"]
    traces = {}
    with zenoh.open(d.client_config()) as s:
        for k, name in enumerate(hosts):
            traces[name] = stream(s, name, 0, 150, seed=k, m=M, n_actions=N_ACTIONS)
        for name in hosts:
            wait_until(lambda name=name: info(s, name)["seq"] == 149, what=f"{name} seq 149")
            got = info(s, name)
            assert got["service"] == hosts[name]
            assert got["counters"]["steps"] == 150
            reply = query(s, f"fnc/{name}/predict", {})
            assert_predicts_like(reply, reference(traces[name], m=M, n_actions=N_ACTIONS))
    with AdminClient(connect=d.endpoint) as adm:
        assert hosts.items() <= {i["name"]: i["service"] for i in adm.list()}.items()
        load = {e["service"]: e["load"]["instances"] for e in adm.services_load()}
    assert set(load) == {"w-0", "w-1"} and min(load.values()) >= 2
    assert (d.data_dir / "_workers" / "0" / [n for n, h in hosts.items() if h == "w-0"][0]).is_dir()


def test_steps_flooded_to_a_worker_are_never_dropped_on_its_link(shared):
    """A raw BLOCK publisher, far faster than a worker applies steps: with the router's
    ``fnc-forward-drop`` rule on the worker's link most of them were lost (measured: 2,928
    of 50,000 bare messages arrived); with the workers' exemption every one is applied,
    and a query sent during the flood is answered."""
    d = shared
    hosts = _create_spread(d, ["flood"])
    total = 20_000
    rng = np.random.default_rng(7)
    payloads = [
        codec.encode(step_to_wire(seq, rng.random(M).round(3), [float(rng.random())], [1.0, 0.0]))
        for seq in range(total)
    ]
    with zenoh.open(d.client_config()) as s, zenoh.open(d.client_config()) as q:
        pub = step_publisher(s, "flood")
        for p in payloads:
            pub.put(p)
        during = info(q, "flood")  # the flood is still being applied
        assert during["service"] == hosts["flood"]
        with AdminClient(connect=d.endpoint) as adm:  # admin ops reach both workers meanwhile
            assert "flood" in [i["name"] for i in adm.list()] and not adm.unanswered
        wait_until(
            lambda: info(q, "flood")["seq"] == total - 1, timeout=60, what="every step applied"
        )
        got = info(q, "flood")
    assert got["counters"]["steps"] == total
    assert got["counters"]["rejected"] == 0 and got["hole"] is None
    assert during["counters"]["steps"] < total or during["seq"] == total - 1


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_a_stop_signal_stops_every_worker_cleanly_with_final_snapshots(workers, sig):
    d = workers
    _create_spread(d, ["a", "b"])
    pids = _worker_pids(d)
    assert sorted(pids) == [0, 1] and all(_running(p) for p in pids.values())
    if sig == signal.SIGTERM:  # SIGUSR1 first: passed on, each worker snapshots
        d.proc.send_signal(signal.SIGUSR1)
        wait_until(lambda: d.log().count("SIGUSR1: snapshots written count=1") == 2, what="usr1")
        assert "passed on to 2 worker(s)" in d.log()
    assert d.stop(sig) == 0
    assert not any(_running(p) for p in pids.values())
    log = d.log()
    for sid in ("w-0", "w-1"):
        assert f"fnc-service stopped id={sid}" in log
    assert log.count("final snapshots written count=1") == 2
    assert re.search(r"fnc-service stopped id=w$", log, re.M)


def test_a_killed_worker_is_restarted_and_serves_its_instances_with_their_steps(shared):
    d = shared
    victim = "k1"
    with AdminClient(connect=d.endpoint, service="w-1") as on_w1:
        assert on_w1.create(victim, n_features=M, n_actions=N_ACTIONS)["service"] == "w-1"
    with zenoh.open(d.client_config()) as s:
        trace = stream(s, victim, 0, 120, seed=3, m=M, n_actions=N_ACTIONS)
        wait_until(lambda: info(s, victim)["durable_seq"] == 119, what="durable")
        old = _worker_pids(d)[1]
        os.kill(old, signal.SIGKILL)
        # While it is away, its sibling does not answer for its instance (no false
        # not_found: a client waits for it instead).
        answers = []
        while "worker 1 serving again" not in d.log() and len(answers) < 200:
            answers += query_replies(s, keys.info(victim), timeout=0.5)
        # (A query that outlives its 0.5 s gets Zenoh's own "Timeout" error: waiting, which
        # is allowed. Any answer from a daemon would be a msgpack map.)
        said = [r.err.payload.to_bytes() for r in answers if r.err is not None]
        assert not [e for e in said if e != b"Timeout"], said
        wait_until(lambda: "worker 1 serving again" in d.log(), timeout=30, what="restart")
        assert re.search(r"worker 1 \(id w-1, pid \d+\) exited with signal SIGKILL", d.log())
        new = _worker_pids(d)[1]
        assert new != old and _running(new) and not _running(old)
        wait_until(lambda: info(s, victim).get("seq") == 119, what="served again")
        got = info(s, victim)
        assert got["service"] == "w-1" and got["counters"]["steps"] == 120
        assert_predicts_like(
            query(s, f"fnc/{victim}/predict", {}), reference(trace, m=M, n_actions=N_ACTIONS)
        )


def test_a_killed_parent_leaves_no_worker_running(workers):
    d = workers
    _create_spread(d, ["p0"])
    pids = _worker_pids(d)
    assert len(pids) == 2 and all(_running(p) for p in pids.values())
    d.kill()  # SIGKILL the parent: no cleanup of its own
    deadline = time.monotonic() + 15
    while any(_running(p) for p in pids.values()) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not [p for p in pids.values() if _running(p)], d.log()
    # (Each worker learns it from its pipe or from PDEATHSIG's SIGTERM, whichever comes
    # first: whether it logs "parent process gone" is a race, the clean stop is not.)
    # They stopped cleanly (final snapshots), so a new parent serves the instance again.
    assert d.log().count("final snapshots written") == 2


def _serve(args: list[str], cwd: Path, timeout: float = 60) -> subprocess.CompletedProcess:
    env = client_env()
    return subprocess.run(
        [sys.executable, "-m", "fnc_service", "serve", *args],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,
        stdin=subprocess.DEVNULL,
    )


@pytest.mark.parametrize("value", ["0", "-1", "65", "100000000000000000000", "two", "1.5"])
def test_bad_workers_values_are_refused_with_exit_2(tmp_path, value):
    data = tmp_path / "data"
    port = free_port()
    r = _serve(
        ["--workers", value, "--data-dir", str(data), "--listen", f"tcp/127.0.0.1:{port}"], tmp_path
    )
    assert r.returncode == 2, r.stderr
    assert "--workers" in r.stderr and "1 to 64" in r.stderr
    assert not data.exists()  # nothing was started or created


@pytest.mark.parametrize("line", ["workers = 0", "workers = 65", 'workers = "2"', "workers = 1.0"])
def test_bad_workers_in_the_config_file_is_refused_with_exit_2(tmp_path, line):
    config = tmp_path / "fnc.toml"
    config.write_text(f"[service]\n{line}\n")
    data = tmp_path / "data"
    r = _serve(["--config", str(config), "--data-dir", str(data)], tmp_path)
    assert r.returncode == 2, r.stderr
    assert "service.workers" in r.stderr
    assert not data.exists()


def test_serve_unknown_true_is_refused_with_workers(tmp_path):
    config = tmp_path / "fnc.toml"
    config.write_text("[service]\nworkers = 2\nserve_unknown = true\n")
    r = _serve(["--config", str(config), "--data-dir", str(tmp_path / "data")], tmp_path)
    assert r.returncode == 2, r.stderr
    assert "serve_unknown = true with workers" in r.stderr


def test_a_data_dir_is_never_served_by_both_layouts(tmp_path):
    # A single-process data dir: refused by --workers (its instances would be hidden).
    single = start_daemon(tmp_path / "one", service_id="s")
    try:
        with AdminClient(connect=single.endpoint) as adm:
            adm.create("solo", n_features=2, n_actions=1)
        # ... and while the single daemon runs, --workers on it is refused: it is locked.
        r = _serve(
            [
                "--workers",
                "2",
                "--data-dir",
                str(single.data_dir),
                "--listen",
                f"tcp/127.0.0.1:{free_port()}",
            ],
            tmp_path,
        )
        assert r.returncode == 4, r.stderr
    finally:
        assert single.stop() == 0
    r = _serve(
        [
            "--workers",
            "2",
            "--data-dir",
            str(single.data_dir),
            "--listen",
            f"tcp/127.0.0.1:{free_port()}",
        ],
        tmp_path,
    )
    assert r.returncode == 3, r.stderr
    assert "single-process" in r.stderr and "solo" in r.stderr
    # A workers data dir: refused by a single-process serve, and by fewer workers.
    (tmp_path / "two").mkdir()
    d = _start(tmp_path / "two")
    try:
        with AdminClient(connect=d.endpoint) as adm:
            wait_until(lambda: adm.services() == ["w-0", "w-1"], what="both workers")
            adm.create("x0", n_features=2, n_actions=1)
            adm.create("x1", n_features=2, n_actions=1)
    finally:
        assert d.stop() == 0
    r = _serve(
        ["--data-dir", str(d.data_dir), "--listen", f"tcp/127.0.0.1:{free_port()}"], tmp_path
    )
    assert r.returncode == 3, r.stderr
    assert "served by workers" in r.stderr and "--workers 2" in r.stderr
    r = _serve(
        [
            "--workers",
            "1",
            "--data-dir",
            str(d.data_dir),
            "--listen",
            f"tcp/127.0.0.1:{free_port()}",
        ],
        tmp_path,
    )
    assert r.returncode == 3, r.stderr
    assert "_workers/1: x" in r.stderr


def test_a_worker_that_cannot_start_stops_the_service_with_a_clear_message(tmp_path):
    data = tmp_path / "data"
    # Worker 1's data directory is a file: that worker exits 3 at start.
    (data / "_workers").mkdir(parents=True)
    (data / "_workers" / "1").write_text("not a directory")
    r = _serve(
        ["--workers", "2", "--data-dir", str(data), "--listen", f"tcp/127.0.0.1:{free_port()}"],
        tmp_path,
    )
    assert r.returncode == 3, r.stderr
    assert re.search(r"cannot start: worker 1 \(id default-1\) exited with code 3", r.stderr)
    assert "fnc-service ready" not in r.stderr
    # Nothing left running: every worker pid the parent logged is gone.
    for pid in re.findall(r"worker \d+ starting id=\S+ pid=(\d+)", r.stderr):
        assert not _running(int(pid))


def test_workers_run_the_parents_code_whatever_the_working_directory_holds(tmp_path):
    """Started from a directory that holds another ``fnc_service`` package, the workers
    still run the parent's code (they once imported the directory's)."""
    bad = tmp_path / "fnc_service"
    bad.mkdir()
    (bad / "__init__.py").write_text("raise SystemExit('the wrong fnc_service was imported')\n")
    (bad / "__main__.py").write_text("raise SystemExit('the wrong fnc_service was run')\n")
    env = client_env()  # PYTHONPATH: this checkout (what the parent runs)
    proc = subprocess.Popen(
        # -P: the parent itself does not put the directory first either
        [sys.executable, "-P", "-m", "fnc_service", "serve", "--workers", "1"]
        + ["--data-dir", str(tmp_path / "data"), "--listen", f"tcp/127.0.0.1:{free_port()}"],
        cwd=tmp_path,
        env=env,
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    lines: list[str] = []
    try:
        deadline = time.monotonic() + 60
        assert proc.stdout is not None
        while time.monotonic() < deadline:
            line = proc.stdout.readline()
            if not line:
                break
            lines.append(line)
            if "fnc-service ready" in line:
                break
        assert any("fnc-service ready" in x for x in lines), "".join(lines)
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=60)
    assert proc.returncode == 0, "".join(lines) + out
    assert "wrong fnc_service" not in "".join(lines) + out


def test_an_instance_moved_between_workers_takes_its_steps_on_the_new_one(shared):
    """Routed intake follows the instance: after a move its steps reach the new worker
    (and only it), none lost, none applied twice."""
    d = shared
    with AdminClient(connect=d.endpoint, service="w-0") as on_w0:
        on_w0.create("mover", n_features=M, n_actions=N_ACTIONS)
    with zenoh.open(d.client_config()) as s:
        trace = stream(s, "mover", 0, 60, seed=11, m=M, n_actions=N_ACTIONS)
        wait_until(lambda: info(s, "mover")["durable_seq"] == 59, what="durable before move")
        with AdminClient(connect=d.endpoint) as adm:
            adm.move("mover", "w-1")
            assert {i["name"]: i["service"] for i in adm.list()}["mover"] == "w-1"
        trace += stream(s, "mover", 60, 60, seed=12, m=M, n_actions=N_ACTIONS)
        wait_until(lambda: info(s, "mover").get("seq") == 119, what="steps after the move")
        got = info(s, "mover")
        assert got["service"] == "w-1" and got["counters"]["steps"] == 120
        assert got["counters"]["duplicates"] == 0 and got["hole"] is None
        assert_predicts_like(
            query(s, "fnc/mover/predict", {}), reference(trace, m=M, n_actions=N_ACTIONS)
        )


def test_declared_instances_are_spread_and_stay_on_their_worker_when_n_changes(tmp_path):
    config = tmp_path / "fnc.toml"
    declared = "".join(
        f'[[instances]]\nname = "{n}"\nn_features = 2\nn_actions = 1\n\n'
        for n in ("d0", "d1", "d2")
    )
    config.write_text(SETTLE + "\n" + declared)
    hosts = {}
    for n in (2, 3):
        d = start_daemon(
            tmp_path / "data", service_id="w", config_file=config, extra_args=["--workers", str(n)]
        )
        try:
            with AdminClient(connect=d.endpoint) as adm:
                want = [f"w-{k}" for k in range(n)]
                wait_until(lambda adm=adm, want=want: adm.services() == want, what="workers")
                hosts[n] = {i["name"]: i["service"] for i in adm.list()}
        finally:
            _cleanup(d)
    assert hosts[2] == {"d0": "w-0", "d1": "w-1", "d2": "w-0"}  # round robin
    assert hosts[3] == hosts[2]  # each stays with the worker that has it


def test_a_data_dir_too_long_for_a_socket_path_uses_a_private_temporary_one(tmp_path):
    deep = tmp_path / ("d" * 60) / ("e" * 60)  # the socket path would pass 108 bytes
    deep.mkdir(parents=True)
    d = _start(deep, n=1)
    try:
        found = re.search(r"private=unixsock-stream/(\S+)", d.log())
        assert found is not None, d.log()
        sock = Path(found.group(1))
        assert sock.is_socket() and sock.parent.name.startswith("fnc-workers-")
        assert oct(sock.stat().st_mode & 0o777) == "0o600"
        with AdminClient(connect=d.endpoint) as adm:
            wait_until(lambda: adm.services() == ["w-0"], what="the worker")
            assert adm.create("deep", n_features=2, n_actions=1)["service"] == "w-0"
    finally:
        _cleanup(d)
    assert d.proc.returncode == 0 and not sock.parent.exists()  # removed at the stop
