"""Start-up of the real daemon: its data directory, its exit codes, its file descriptors.

Issue 8, items 2, 4 and 5: a second daemon on the same data directory must exit at once
naming the holder; an unusable data directory must exit with one clear line and the
documented (not restarted) exit code; the daemon raises its open-file soft limit and
refuses creates before descriptors run out, logging every refused create.
"""

from __future__ import annotations

import os
import re
import resource
import subprocess
import sys
import time

import pytest
import zenoh
from support import steps
from support.daemon import REPO_ROOT, free_port, start_daemon
from support.tmpfs import small_tmpfs
from support.wire import admin, info, query, wait_for_seq, wait_until

from fnc_service.daemon.cli import EXIT_CONFIG, EXIT_DATA_DIR, EXIT_LOCKED, EXIT_TRANSIENT
from protocol import keys
from protocol.errors import TooLargeError

M, N = 4, 2


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO_ROOT), *filter(None, [env.get("PYTHONPATH")])])
    return env


def _serve(*args: str, timeout: float = 20) -> subprocess.CompletedProcess:
    """Run ``fnc-service serve`` expecting it to exit by itself; a daemon that stays up
    (it should have refused to start) is stopped and reported."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "fnc_service", "serve", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=_env(),
        cwd=REPO_ROOT,
    )
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired as exc:
        proc.terminate()
        out, err = proc.communicate(timeout=30)
        raise AssertionError(
            f"the daemon kept running instead of refusing to start:\n{err}"
        ) from exc
    return subprocess.CompletedProcess(proc.args, proc.returncode, out, err)


def _one_clear_line(stderr: str) -> str:
    assert "Traceback" not in stderr, stderr
    errors = [line for line in stderr.splitlines() if " ERROR " in line or "error" in line]
    assert len(errors) == 1, stderr
    return errors[0]


def test_a_second_daemon_on_the_same_data_dir_exits_at_once_naming_the_holder(tmp_path):
    first = start_daemon(tmp_path / "data", service_id="one")
    try:
        with zenoh.open(first.client_config()) as s:
            admin(s, "one", "create", name="a", n_features=M, n_actions=N)
            trace = steps.stream(s, "a", 0, 40, seed=1, m=M, n_actions=N)
            wait_for_seq(s, "a", 39)
        started = time.monotonic()
        res = _serve(
            "--listen",
            f"tcp/127.0.0.1:{free_port()}",
            "--data-dir",
            str(tmp_path / "data"),
            "--id",
            "two",
        )
        assert time.monotonic() - started < 15
        assert res.returncode == EXIT_LOCKED, res.stderr
        line = _one_clear_line(res.stderr)
        assert str(tmp_path / "data") in line and f"pid {first.proc.pid}" in line, line
        assert "one" in line, "the holder's service id is named"
        # The first daemon is untouched: it still learns and its final snapshot works.
        with zenoh.open(first.client_config()) as s:
            trace += steps.stream(s, "a", 40, 10, seed=2, m=M, n_actions=N)
            wait_for_seq(s, "a", 49)
        assert first.stop() == 0
        assert "final snapshots written count=1" in first.log()
        first.restart()
        with zenoh.open(first.client_config()) as s:
            assert info(s, "a")["seq"] == 49
            steps.assert_predicts_like(
                query(s, keys.predict("a")), steps.reference(trace, m=M, n_actions=N)
            )
    finally:
        first.stop()
    # The lock dies with its holder: after a SIGKILL the next daemon starts.
    first.restart()
    first.kill()
    again = start_daemon(tmp_path / "data", service_id="two")
    assert again.stop() == 0


def test_removing_the_lock_file_does_not_let_a_second_daemon_in(tmp_path):
    """A careless `rm <data_dir>/.fnc-service.lock` while the daemon runs: the directory
    itself stays locked, so a second daemon is still refused."""
    first = start_daemon(tmp_path / "data", service_id="one")
    try:
        (tmp_path / "data" / ".fnc-service.lock").unlink()
        res = _serve(
            "--listen",
            f"tcp/127.0.0.1:{free_port()}",
            "--data-dir",
            str(tmp_path / "data"),
            "--id",
            "two",
        )
        assert res.returncode == EXIT_LOCKED, res.stderr
        assert "lock file was removed" in _one_clear_line(res.stderr)
    finally:
        assert first.stop() == 0


def test_a_data_dir_that_is_a_file_exits_with_the_data_dir_code(tmp_path):
    path = tmp_path / "not-a-dir"
    path.write_text("x")
    res = _serve("--listen", f"tcp/127.0.0.1:{free_port()}", "--data-dir", str(path))
    assert res.returncode == EXIT_DATA_DIR, res.stderr
    line = _one_clear_line(res.stderr)
    assert str(path) in line and "not a directory" in line


def test_a_read_only_data_dir_exits_with_the_data_dir_code(tmp_path):
    with small_tmpfs(tmp_path / "mnt", "4m") as mnt:
        data = mnt / "data"
        d = start_daemon(tmp_path / "d", extra_args=["--data-dir", str(data)])
        try:
            with zenoh.open(d.client_config()) as s:
                admin(s, "test", "create", name="a", n_features=M, n_actions=N)
        finally:
            assert d.stop() == 0
        ro = subprocess.run(["mount", "-o", "remount,ro", str(mnt)], capture_output=True, text=True)
        if ro.returncode != 0:
            pytest.skip(f"cannot remount read-only: {ro.stderr.strip()}")
        res = _serve("--listen", f"tcp/127.0.0.1:{free_port()}", "--data-dir", str(data))
        assert res.returncode == EXIT_DATA_DIR, res.stderr
        line = _one_clear_line(res.stderr)
        assert str(data) in line and "Read-only file system" in line
        assert (data / "a").is_dir()  # nothing was removed


def test_exit_codes_a_bad_config_and_a_port_in_use(daemon, tmp_path):
    cfg = tmp_path / "bad.toml"
    cfg.write_text("[limits]\nmax_instances = 0\n")
    assert _serve("--config", str(cfg), "--data-dir", str(tmp_path / "d")).returncode == EXIT_CONFIG
    res = _serve("--listen", daemon.endpoint, "--data-dir", str(tmp_path / "d2"))
    assert res.returncode == EXIT_TRANSIENT, res.stderr
    assert "cannot open Zenoh session" in _one_clear_line(res.stderr)


def test_the_systemd_unit_does_not_restart_the_permanent_exit_codes():
    unit = (REPO_ROOT / "deploy" / "fnc-service.service").read_text()
    prevent = re.search(r"^RestartPreventExitStatus=(.*)$", unit, re.M)
    assert prevent is not None
    codes = {int(c) for c in prevent.group(1).split()}
    assert {EXIT_CONFIG, EXIT_DATA_DIR, EXIT_LOCKED} <= codes
    assert EXIT_TRANSIENT not in codes and re.search(r"^Restart=on-failure$", unit, re.M)


def _nofile(pid: int) -> tuple[int, int]:
    with open(f"/proc/{pid}/limits") as fh:
        for line in fh:
            if line.startswith("Max open files"):
                soft, hard = line.split()[3:5]
                return int(soft), int(hard)
    raise AssertionError("no open-files line")


def test_the_daemon_raises_its_open_file_soft_limit_to_the_hard_one(tmp_path):
    def low_soft() -> None:
        resource.setrlimit(resource.RLIMIT_NOFILE, (256, 4096))

    d = start_daemon(tmp_path / "data", preexec_fn=low_soft)
    try:
        assert _nofile(d.proc.pid) == (4096, 4096)
        assert "open-file limit raised from 256 to 4096" in d.log()
    finally:
        d.stop()


def test_creates_are_refused_before_descriptors_run_out_and_each_refusal_is_logged(tmp_path):
    def low_hard() -> None:
        resource.setrlimit(resource.RLIMIT_NOFILE, (300, 300))

    d = start_daemon(tmp_path / "data", preexec_fn=low_hard)
    try:
        refused: list[TooLargeError] = []
        created = 0
        with zenoh.open(d.client_config()) as s:
            for i in range(300):
                try:
                    admin(s, "test", "create", name=f"i{i}", n_features=2, n_actions=2)
                    created += 1
                except TooLargeError as exc:
                    refused.append(exc)
                    if len(refused) == 3:
                        break
            assert len(refused) == 3, f"{created} creates and never refused"
            assert created >= 50
            assert all("file descriptors" in e.message and "300" in e.message for e in refused), (
                refused[0].message
            )
            # Nothing broke: new client sessions, snapshots and steps still work.
            sessions = [zenoh.open(d.client_config()) for _ in range(20)]
            try:
                for extra in sessions:
                    assert len(admin(extra, "test", "list")["instances"]) == created
            finally:
                for extra in sessions:
                    extra.close()
            assert len(admin(s, "test", "snapshot")["snapshots"]) == created
            steps.stream(s, "i0", 0, 5, seed=3, m=2, n_actions=2)
            wait_until(lambda: info(s, "i0")["durable_seq"] == 4, what="durable_seq 4")
        log = d.log()
        refusals = [
            line
            for line in log.splitlines()
            if "create of" in line and "refused" in line and "file descriptors" in line
        ]
        assert len(refusals) == 3, log[-3000:]
        assert d.stop() == 0
        assert f"final snapshots written count={created}" in d.log()
    finally:
        d.stop()


def test_a_restart_under_a_lower_descriptor_limit_restores_what_fits_and_lists_the_rest(tmp_path):
    d = start_daemon(tmp_path / "data")
    names = [f"i{i:02d}" for i in range(40)]
    try:
        with zenoh.open(d.client_config()) as s:
            for name in names:
                admin(s, "test", "create", name=name, n_features=2, n_actions=2)
    finally:
        assert d.stop() == 0

    def low_hard() -> None:
        resource.setrlimit(resource.RLIMIT_NOFILE, (200, 200))

    d = start_daemon(tmp_path / "data", preexec_fn=low_hard)
    try:
        with zenoh.open(d.client_config()) as s:
            listed = {i["name"]: i for i in admin(s, "test", "list")["instances"]}
            assert set(listed) == set(names)
            ready = sorted(n for n, i in listed.items() if i["state"] == "ready")
            failed = sorted(n for n, i in listed.items() if i["state"] == "failed")
            assert ready and failed, listed
            assert all("file descriptors" in listed[n]["error"] for n in failed)
            # What was restored works, and so do new sessions and snapshots.
            sessions = [zenoh.open(d.client_config()) for _ in range(20)]
            try:
                for extra in sessions:
                    assert info(extra, ready[0])["n_features"] == 2
            finally:
                for extra in sessions:
                    extra.close()
            assert len(admin(s, "test", "snapshot")["snapshots"]) == len(ready)
        assert "Traceback" not in d.log()
    finally:
        assert d.stop() == 0
    d = start_daemon(tmp_path / "data")  # the operator raises the limit: all come back
    try:
        with zenoh.open(d.client_config()) as s:
            states = {i["name"]: i["state"] for i in admin(s, "test", "list")["instances"]}
            assert states == dict.fromkeys(names, "ready")
    finally:
        d.stop()


def test_the_daemon_tunes_glibcs_allocator_unless_the_environment_already_does(
    tmp_path, monkeypatch
):
    import platform

    from fnc_service.daemon import cli

    if platform.libc_ver()[0] != "glibc":
        pytest.fail("this project's machines run glibc; the test needs it")
    for env, _, _ in cli._MALLOPT:
        monkeypatch.delenv(env, raising=False)
    assert cli.tune_allocator() == ["malloc_arena_max=2"]
    d = start_daemon(tmp_path / "data")
    try:
        [line] = [x for x in d.log().splitlines() if "allocator:" in x]
        assert line.endswith("allocator: malloc_arena_max=2"), line
    finally:
        assert d.stop() == 0
    monkeypatch.setenv("MALLOC_ARENA_MAX", "4")  # the operator's own choice stays
    assert cli.tune_allocator() == []
    d = start_daemon(tmp_path / "data2")  # it inherits MALLOC_ARENA_MAX=4
    try:
        assert "allocator:" not in d.log()
    finally:
        assert d.stop() == 0
