"""FeedbackClient and the fnc-feedback CLI (one-shot and interactive through a pty)."""

from __future__ import annotations

import os
import pty
import subprocess
import sys

import numpy as np
import pytest
from support.daemon import REPO_ROOT, Daemon, client_env
from support.terminal import read_until

from clients import AdminClient, AgentClient, FeedbackClient
from fnc_service.model import Cartographer
from protocol.errors import FieldTypeError, InvalidError, NotFoundError, ValueRangeError

M, N = 3, 2


def _setup(daemon: Daemon, name: str = "pet") -> Cartographer:
    """An instance with a live trace (one observed and acted step) and its in-process twin."""
    with AdminClient(connect=daemon.endpoint) as admin:
        admin.create(name, n_features=M, n_actions=N, n_rewards=2, reward_names=["task", "human"])
    ref = Cartographer(n_features=M, n_actions=N, n_rewards=2)
    with AgentClient(name, connect=daemon.endpoint) as agent:
        agent.step([1.0, 0.0, 0.5], [None, None], [1, 0])
    ref.observe([1.0, 0.0, 0.5], [None, None])
    ref.act([1, 0])
    return ref


def _human_reward(daemon: Daemon, name: str = "pet") -> np.ndarray:
    with AdminClient(connect=daemon.endpoint) as admin:
        return admin.predict(name, outcomes=False).rewards


def test_feedback_changes_the_predicted_reward_like_the_model_update(daemon):
    ref = _setup(daemon)
    before = _human_reward(daemon)
    with FeedbackClient("pet", connect=daemon.endpoint, source="test") as fb:
        assert fb.send(1.0, channel="human") == {
            "channel": "human",
            "value": 1.0,
            "source": "test",
            "writer": fb.writer,
            "n": 0,
        }
        fb.send(0.5, channel=0)
        assert fb.confirm() == 2
    ref.feedback(1, 1.0)
    ref.feedback(0, 0.5)
    after = _human_reward(daemon)
    assert after[0] > before[0]  # action 0 was taken: it gets the credit
    np.testing.assert_array_equal(after, ref.predict().rewards)


def test_feedback_the_service_refuses_is_raised_by_confirm(daemon):
    _setup(daemon)
    with FeedbackClient("pet", connect=daemon.endpoint) as fb:
        fb.send(1.0, channel="nosuch")
        with pytest.raises(InvalidError, match="nosuch"):
            fb.confirm()


def test_bad_feedback_values_are_refused_before_sending(daemon):
    _setup(daemon)
    with FeedbackClient("pet", connect=daemon.endpoint) as fb:
        with pytest.raises(ValueRangeError, match="value"):
            fb.send(float("inf"))
        with pytest.raises(FieldTypeError, match="value"):
            fb.send("lots")  # type: ignore[arg-type]
        with pytest.raises(FieldTypeError, match="channel"):
            fb.send(1.0, channel=1.5)  # type: ignore[arg-type]
        assert fb.sent == 0
    with pytest.raises(NotFoundError):
        FeedbackClient("ghost", connect=daemon.endpoint)


def _cli(*args: str, timeout: float = 30) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "clients.feedback_cli", *args],
        capture_output=True,
        text=True,
        env=client_env(),
        cwd=str(REPO_ROOT),
        timeout=timeout,
    )


def test_fnc_feedback_sends_one_value_and_reports_errors(daemon):
    ref = _setup(daemon)
    done = _cli("--connect", daemon.endpoint, "pet", "--channel", "human", "-1")
    assert done.returncode == 0, done.stderr
    assert "sent -1 to pet channel human" in done.stdout
    ref.feedback(1, -1.0)
    np.testing.assert_array_equal(_human_reward(daemon), ref.predict().rewards)

    missing = _cli("--connect", daemon.endpoint, "ghost", "1")
    assert missing.returncode == 1 and "not_found" in missing.stderr and "ghost" in missing.stderr
    bad = _cli("--connect", daemon.endpoint, "pet", "nan")
    assert bad.returncode == 2 and "finite" in bad.stderr
    neither = _cli("--connect", daemon.endpoint, "pet")
    assert neither.returncode == 2 and "VALUE or --interactive" in neither.stderr


def test_interactive_feedback_sends_a_value_per_key_press_through_a_terminal(daemon):
    ref = _setup(daemon)
    # The CLI's stdin/stdout is the slave side of a real pseudo-terminal; we type on
    # the master side, one key at a time, as a person would.
    fd, slave = pty.openpty()
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "clients.feedback_cli",
            "--connect",
            daemon.endpoint,
            "pet",
            "--channel",
            "human",
            "--interactive",
        ],
        stdin=slave,
        stdout=slave,
        stderr=slave,
        env=client_env(),
        cwd=str(REPO_ROOT),
        start_new_session=True,
    )
    os.close(slave)
    try:
        read_until(fd, "q quits")
        read_until(fd, "step 0")  # the newest step, which the keys rate
        os.write(fd, b"+")  # one key, no Enter
        read_until(fd, "sent +1 for step 0 (#1)")
        os.write(fd, b"x")  # ignored
        os.write(fd, b"-")
        read_until(fd, "sent -1 for step 0 (#2)")
        os.write(fd, b"0")
        read_until(fd, "sent 0 for step 0 (#3)")
        os.write(fd, b"+")
        read_until(fd, "sent +1 for step 0 (#4)")
        os.write(fd, b"q")
        tail = read_until(fd, "applied 4 value(s)")
        assert "sent" not in tail.split("(#4)")[-1]  # nothing sent after 'q'
        assert proc.wait(timeout=60) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        os.close(fd)
    for value in (1.0, -1.0, 0.0, 1.0):
        ref.feedback(1, value)
    np.testing.assert_array_equal(_human_reward(daemon), ref.predict().rewards)
    with AdminClient(connect=daemon.endpoint) as admin:
        assert admin.info("pet")["counters"]["feedback"] == 4


def test_interactive_mode_needs_a_terminal(daemon):
    _setup(daemon)
    done = _cli("--connect", daemon.endpoint, "pet", "--interactive")
    assert done.returncode == 2 and "terminal" in done.stderr
