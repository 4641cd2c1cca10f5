"""The bandit demo (examples/bandit_demo.py) learns through the real daemon.

Margin: over seeds 0-9 (1500 steps) the agent's mean reward beat the random agent's
by 0.42 to 0.48 (agent 0.83-0.875, random 0.38-0.43, best possible 0.9); the test asks
for 0.30, which a broken planner, model or step numbering would not reach.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

from support.daemon import REPO_ROOT

from clients import AdminClient

MARGIN = 0.30


def test_the_bandit_demo_beats_a_random_agent_by_a_clear_margin(daemon):
    env = dict(os.environ, PYTHONPATH=str(REPO_ROOT))
    done = subprocess.run(
        [
            sys.executable,
            str(REPO_ROOT / "examples" / "bandit_demo.py"),
            "--connect",
            daemon.endpoint,
            "--seed",
            "3",
            "--steps",
            "1500",
            "--json",
        ],
        capture_output=True,
        text=True,
        env=env,
        timeout=120,
    )
    assert done.returncode == 0, done.stderr
    result = json.loads(done.stdout.strip().splitlines()[-1])
    assert result["steps"] == 1500
    assert result["agent_mean"] >= result["random_mean"] + MARGIN, result
    assert result["agent_late_mean"] >= result["agent_mean"]  # it keeps getting better
    assert "100% 1500/1500" in done.stderr  # the progress bar reached the end
    with AdminClient(connect=daemon.endpoint) as admin:
        assert admin.list() == []  # the demo removed its instance


def test_the_demo_says_so_when_no_service_is_running():
    from support.daemon import free_port

    env = dict(os.environ, PYTHONPATH=str(REPO_ROOT))
    done = subprocess.run(
        [
            sys.executable,
            str(REPO_ROOT / "examples" / "bandit_demo.py"),
            "--connect",
            f"tcp/127.0.0.1:{free_port()}",
            "--quiet",
        ],
        capture_output=True,
        text=True,
        env=env,
        timeout=60,
    )
    assert done.returncode == 3
    assert "cannot open a Zenoh session" in done.stderr


def test_the_gymnasium_examples_run_through_the_daemon_and_draw_their_curves(daemon, tmp_path):
    """examples/gym_learning.py on two envs (a short run): exit 0 and one readable PNG of
    return curves per env (the learning itself is checked in tests/test_learning.py)."""
    from PIL import Image

    env = dict(os.environ, PYTHONPATH=str(REPO_ROOT))
    done = subprocess.run(
        [
            sys.executable,
            str(REPO_ROOT / "examples" / "gym_learning.py"),
            "--connect",
            daemon.endpoint,
            "--env",
            "frozenlake",
            "--env",
            "cartpole",
            "--steps",
            "600",
            "--out",
            str(tmp_path),
            "--quiet",
        ],
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    for name in ("frozenlake", "cartpole"):
        png = tmp_path / f"{name}.png"
        with Image.open(png) as im:
            assert im.format == "PNG" and im.size[0] >= 400 and im.size[1] >= 250, im.size
