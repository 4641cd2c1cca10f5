"""The admin CLI ``fnc`` against the real daemon: every command, JSON and text, errors."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time

import pytest
from support.daemon import REPO_ROOT, free_port

from clients.admin import AdminClient
from clients.admin_cli import main
from clients.exits import EXIT_REFUSED, EXIT_UNREACHABLE, EXIT_USAGE


def fnc(capsys, *args: str) -> tuple[int, str, str]:
    capsys.readouterr()
    try:
        code = main(list(args))
    except SystemExit as exc:  # argparse usage errors
        code = exc.code
    out, err = capsys.readouterr()
    return code, out, err


def test_every_admin_command_works_end_to_end(daemon, capsys):
    c = ["--connect", daemon.endpoint]
    code, out, err = fnc(
        capsys,
        *c,
        "--json",
        "create",
        "robot",
        "-m",
        "4",
        "-n",
        "2",
        "-k",
        "2",
        "--reward-names",
        "task,human",
        "--param",
        "learning_rate=0.2",
    )
    assert code == 0, err
    created = json.loads(out)
    assert (created["n_features"], created["n_actions"], created["n_rewards"]) == (4, 2, 2)
    assert created["params"]["learning_rate"] == 0.2
    assert created["reward_names"] == ["task", "human"]

    code, out, _ = fnc(capsys, *c, "list")
    assert code == 0
    header, row = out.strip().splitlines()
    assert header.split() == ["NAME", "SERVICE", "M", "N", "K", "SEQ", "STATE"]
    assert row.split() == ["robot", "test", "4", "2", "2", "None", "ready"]
    code, out, _ = fnc(capsys, *c, "--json", "list")
    assert [i["name"] for i in json.loads(out)] == ["robot"]

    code, out, _ = fnc(capsys, *c, "info", "robot")
    assert code == 0 and "n_features: 4" in out and '"human"' in out

    code, out, _ = fnc(capsys, *c, "--json", "predict", "robot")
    assert code == 0
    p = json.loads(out)
    assert len(p["rewards"]) == 4 and len(p["outcomes"]) == 4 and len(p["outcomes"][0]) == 4
    code, out, _ = fnc(capsys, *c, "predict", "robot", "--sensors", "1,0,0,0.5", "--no-outcomes")
    assert code == 0
    labels = [line.split()[0] for line in out.strip().splitlines()[2:]]
    assert labels == ["a0", "a1", "nothing", "average"]
    assert "outcomes" not in out

    code, out, err = fnc(capsys, *c, "snapshot", "robot")
    assert code == 0, err
    assert out.startswith("robot: snapshot at seq None")
    code, out, _ = fnc(capsys, *c, "--json", "snapshot")
    assert code == 0 and [s["name"] for s in json.loads(out)] == ["robot"]

    code, out, _ = fnc(capsys, *c, "delete", "robot")
    assert code == 0 and "deleted: true" in out
    code, out, _ = fnc(capsys, *c, "list")
    assert code == 0 and out.strip() == "no instances"


def test_refusals_print_the_error_code_and_exit_nonzero(daemon, capsys):
    c = ["--connect", daemon.endpoint]
    assert fnc(capsys, *c, "create", "a", "-m", "3", "-n", "1")[0] == 0
    code, _, err = fnc(capsys, *c, "create", "a", "-m", "3", "-n", "1")
    assert code == EXIT_REFUSED and "error (exists)" in err and "'a'" in err
    code, _, err = fnc(capsys, *c, "info", "ghost")
    assert code == EXIT_REFUSED and "error (not_found)" in err and "ghost" in err
    code, _, err = fnc(capsys, *c, "delete", "ghost")
    assert code == EXIT_REFUSED and "not_found" in err
    code, _, err = fnc(capsys, *c, "create", "b", "-m", "0", "-n", "1")
    assert code == EXIT_REFUSED and "error (invalid)" in err and "n_features" in err
    code, _, err = fnc(capsys, *c, "create", "c", "-m", "3", "-n", "1", "--param", "bogus=1")
    assert code == EXIT_REFUSED and "bogus" in err
    code, _, err = fnc(capsys, *c, "predict", "a", "--sensors", "1,0")
    assert code == EXIT_REFUSED and "sensors" in err and "expected 3" in err
    code, _, err = fnc(capsys, *c, "--timeout", "0.5", "predict", "a", "--min-seq", "3")
    assert code == EXIT_REFUSED and "not_ready" in err
    code, _, err = fnc(capsys, *c, "create", "bad/name", "-m", "3", "-n", "1")
    assert code == EXIT_REFUSED and "name" in err


def test_bad_command_lines_exit_with_usage(capsys):
    for args in (
        ["create", "a", "-m", "3"],
        ["create", "a", "-m", "3", "-n", "1", "--param", "x"],
        ["frobnicate"],
        ["predict", "a", "--sensors", "one,two"],
    ):
        code, _, err = fnc(capsys, *args)
        assert code == EXIT_USAGE, args
        assert "usage:" in err


def test_no_service_to_talk_to_exits_3(capsys):
    code, _, err = fnc(capsys, "--connect", f"tcp/127.0.0.1:{free_port()}", "list")
    assert code == EXIT_UNREACHABLE and "cannot open a Zenoh session" in err


def test_no_service_under_the_prefix_exits_3(daemon, capsys):
    code, _, err = fnc(capsys, "--connect", daemon.endpoint, "--prefix", "other", "list")
    assert code == EXIT_UNREACHABLE and "no fnc service" in err
    code, _, err = fnc(
        capsys,
        "--connect",
        daemon.endpoint,
        "--prefix",
        "other",
        "create",
        "a",
        "-m",
        "1",
        "-n",
        "1",
    )
    assert code == EXIT_UNREACHABLE and "no fnc service found" in err


@pytest.mark.parametrize("how", ["FNC_CONNECT", "--zenoh-config"])
def test_the_installed_entry_point_runs_as_a_program(daemon, tmp_path, how):
    env = dict(os.environ, PYTHONPATH=str(REPO_ROOT))
    args = [sys.executable, "-m", "clients.admin_cli", "--json", "list"]
    if how == "FNC_CONNECT":
        env["FNC_CONNECT"] = daemon.endpoint
    else:
        conf = tmp_path / "c.json5"
        conf.write_text(json.dumps({"connect": {"endpoints": [daemon.endpoint]}}))
        args[3:3] = ["--zenoh-config", str(conf)]
    done = subprocess.run(args, capture_output=True, text=True, env=env, timeout=30)
    assert done.returncode == 0, done.stderr
    assert json.loads(done.stdout) == []


def test_several_services_are_listed_together_and_create_is_placed(daemon, tmp_path, capsys):
    from support.daemon import start_daemon

    # A second daemon joins the first one's fabric; clients still connect to the first.
    other = start_daemon(
        tmp_path / "other", service_id="other", extra_args=["--connect", daemon.endpoint]
    )
    try:
        c = ["--connect", daemon.endpoint]
        deadline = time.monotonic() + 10
        while True:  # the second service's liveliness token travels through the first
            with AdminClient(connect=daemon.endpoint) as admin:
                if admin.services() == ["other", "test"]:
                    break
            assert time.monotonic() < deadline, "second service never showed up"
            time.sleep(0.05)
        # Without --service, create goes to the service with the fewest model bytes.
        with AdminClient(connect=daemon.endpoint) as admin:
            load = {e["service"]: e["load"]["model_bytes"] for e in admin.services_load()}
        placed = min(load, key=lambda sid: (load[sid], sid))
        rest = ({"other", "test"} - {placed}).pop()
        code, out, _ = fnc(capsys, *c, "--json", "create", "x", "-m", "2", "-n", "1")
        assert code == 0 and json.loads(out)["service"] == placed
        assert fnc(capsys, *c, "--service", rest, "create", "y", "-m", "3", "-n", "1")[0] == 0
        code, out, _ = fnc(capsys, *c, "--json", "list")
        assert code == 0
        assert [(i["name"], i["service"]) for i in json.loads(out) if i["name"] in "xy"] == [
            ("x", placed),
            ("y", rest),
        ]
        code, out, _ = fnc(capsys, *c, "info", "x")  # info is routed by the instance key
        assert code == 0 and f'service: "{placed}"' in out
        code, out, _ = fnc(capsys, *c, "delete", "x")  # delete finds the service hosting x
        assert code == 0 and f'service: "{placed}"' in out
        code, _, err = fnc(capsys, *c, "delete", "x")
        assert code == EXIT_REFUSED and "not_found" in err
    finally:
        other.stop()
