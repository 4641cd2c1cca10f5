"""``fnc plot`` and ``feature_names`` against a real daemon: the numbers drawn are the
instance's predictions, the PNGs are real images, the labels are the instance's names."""

from __future__ import annotations

import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from PIL import Image
from support.daemon import REPO_ROOT, client_env

from clients import AdminClient, AgentClient, PlannerClient
from clients import plot as fplot
from clients.admin_cli import main
from protocol.errors import InvalidError

NAMES = ["door closed", "door open", "light", "dark"]


def _train(endpoint: str, name: str, steps: int = 60, start_t: int = 0) -> list:
    """A small deterministic agent; returns the (seq, rewards) it sent."""
    sent = []
    with AgentClient(name, connect=endpoint) as agent:
        for t in range(start_t, start_t + steps):
            state = (t // 3) % 2
            s = np.zeros(4)
            s[state] = 1.0
            s[2 + t % 2] = 0.7
            act = [1, 0] if t % 4 < 2 else [0, 1]
            rewards = [1.0 if state == 1 and act[0] else 0.0, round(0.1 * (t % 5), 3)]
            seq = agent.step(s, rewards, act)
            sent.append((seq, rewards))
        agent.flush()
    return sent


@pytest.fixture
def trained(daemon):
    with AdminClient(connect=daemon.endpoint) as admin:
        admin.create(
            "door",
            n_features=4,
            n_actions=2,
            n_rewards=2,
            reward_names=["task", "human"],
            feature_names=NAMES,
        )
    _train(daemon.endpoint, "door")
    return daemon


def test_the_plotted_numbers_are_the_one_hot_predictions(trained):
    data = fplot.collect("door", window=0, connect=trained.endpoint)
    assert data.feature_labels == NAMES and data.reward_names == ["task", "human"]
    assert data.action_labels == ["a0", "a1", "nothing", "average"]
    assert data.features == [0, 1, 2, 3] and not data.partial
    with PlannerClient("door", connect=trained.endpoint) as planner:
        for i in range(4):
            p = planner.predict(np.eye(4)[i])
            np.testing.assert_array_equal(data.q[i], p.rewards)
            np.testing.assert_array_equal(data.uncertainty[i], p.uncertainties)
            np.testing.assert_array_equal(data.outcomes[i], p.outcomes)
        assert data.seq == p.seq == 59
    assert np.any(data.q != 0) and np.any(data.outcomes > 0)  # it did learn something
    # The strongest transitions, ranked independently from the same predictions.
    top = fplot.transitions(data, top=5)
    flat = sorted(
        (-data.outcomes[i, j, k], i, j, k)
        for i in range(4)
        for j in range(2)
        for k in range(4)
        if data.outcomes[i, j, k] > 0
    )[:5]
    assert top == [(i, j, k, -v) for v, i, j, k in flat]
    assert [v for *_, v in top] == sorted((v for *_, v in top), reverse=True)
    assert data.strongest == fplot.transitions(data)  # kept while querying, the same


def test_a_large_outcome_table_keeps_only_the_strongest_transitions(trained, monkeypatch):
    full = fplot.collect("door", window=0, connect=trained.endpoint)
    monkeypatch.setattr(fplot, "OUTCOME_CELLS", 10)
    small = fplot.collect("door", window=0, connect=trained.endpoint)
    assert small.outcomes is None and full.outcomes is not None
    np.testing.assert_array_equal(small.q, full.q)
    assert fplot.transitions(small) == fplot.transitions(full)
    positive = int(np.sum(full.outcomes[:, :2, :] > 0))
    assert len(fplot.transitions(small)) == min(fplot.TOP_TRANSITIONS, positive) > 0


def test_the_pngs_are_images_with_the_instance_labels(trained, tmp_path):
    data = fplot.collect("door", window=0, connect=trained.endpoint)
    paths = fplot.render(data, tmp_path / "out")
    assert [p.name for p in paths] == list(fplot.FILES)
    for path in paths:
        with Image.open(path) as img:
            img.verify()
        with Image.open(path) as img:
            assert img.format == "PNG"
            w, h = img.size
            assert 400 <= w <= 3000 and 250 <= h <= 3000, (path.name, img.size)
    fig = fplot._q(data)
    ax = fig.axes[0]
    assert [t.get_text() for t in ax.get_yticklabels()] == NAMES
    assert [t.get_text() for t in ax.get_xticklabels()] == data.action_labels
    # The cell texts are the values drawn.
    cells = [float(t.get_text()) for t in ax.texts]
    np.testing.assert_allclose(cells, data.q.ravel(), rtol=1e-2, atol=1e-3)
    bars = fplot._transitions(data).axes[0]
    labels = [t.get_text() for t in bars.get_yticklabels()]
    i, j, k, _ = fplot.transitions(data)[0]
    assert labels[0] == f"{NAMES[i]}  --a{j}-->  {NAMES[k]}"


def test_the_reward_curve_is_the_steps_sent_while_plotting(trained, tmp_path):
    sent: list = []

    def agent() -> None:
        time.sleep(0.5)  # the plot's subscription is declared first
        sent.extend(_train(trained.endpoint, "door", steps=40, start_t=60))

    t = threading.Thread(target=agent)
    t.start()
    data = fplot.collect("door", window=6.0, connect=trained.endpoint)
    t.join()
    assert data.window == 6.0
    assert data.steps == sent  # every step, in seq order, with its rewards
    fig = fplot._rewards(data)
    lines = fig.axes[0].get_lines()
    np.testing.assert_array_equal(lines[0].get_xdata(), [s for s, _ in sent])
    np.testing.assert_array_equal(lines[0].get_ydata(), [r[0] for _, r in sent])
    np.testing.assert_array_equal(lines[2].get_ydata(), [r[1] for _, r in sent])
    assert [t.get_text() for t in fig.axes[0].get_legend().get_texts()][0].startswith("task")
    fplot.render(data, tmp_path)
    assert (tmp_path / "rewards.png").stat().st_size > 10_000


def test_fnc_plot_writes_the_pngs(trained, tmp_path, capsys):
    out = tmp_path / "plots"
    code = main(
        [
            "--connect",
            trained.endpoint,
            "plot",
            "door",
            "-o",
            str(out),
            "--window",
            "0",
            "--max-features",
            "3",
        ]
    )
    printed = capsys.readouterr()
    assert code == 0, printed.err
    assert sorted(p.name for p in out.iterdir()) == sorted(fplot.FILES)
    assert "3 of 4 features" in printed.out
    code = main(["--connect", trained.endpoint, "plot", "nothere", "-o", str(out), "--window", "0"])
    assert code == 1 and "not_found" in capsys.readouterr().err


def test_fnc_plot_without_matplotlib_names_the_extra(tmp_path):
    blocker = tmp_path / "block"
    (blocker / "matplotlib").mkdir(parents=True)
    (blocker / "matplotlib" / "__init__.py").write_text(
        "raise ImportError('No module named matplotlib (blocked by the test)')\n"
    )
    env = client_env()
    env["PYTHONPATH"] = f"{blocker}:{REPO_ROOT}"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "clients.admin_cli",
            "--connect",
            "tcp/127.0.0.1:1",
            "plot",
            "x",
            "-o",
            str(tmp_path / "o"),
        ],
        capture_output=True,
        text=True,
        env=env,
        timeout=60,
    )
    assert proc.returncode == 2
    assert "pip install 'fnc-service[plot]'" in proc.stderr
    assert not (tmp_path / "o").exists()


def test_feature_names_are_checked_reported_and_kept_across_a_restart(daemon):
    with AdminClient(connect=daemon.endpoint) as admin:
        for bad, what in (
            (["a"], "expected 2 names"),
            (["a", "a"], "distinct"),
            (["a", ""], "non-empty"),
            (["a", 3], "feature_names"),
            ("ab", "feature_names"),
        ):
            with pytest.raises(InvalidError, match=what):
                admin.create("x", n_features=2, n_actions=1, feature_names=bad)
        assert admin.list() == []  # nothing was created by a refused create
        created = admin.create("x", n_features=2, n_actions=1, feature_names=["left", "right"])
        assert created["feature_names"] == ["left", "right"]
        plain = admin.create("y", n_features=2, n_actions=1)
        assert plain["feature_names"] is None
    daemon.restart()
    with AdminClient(connect=daemon.endpoint) as admin:
        assert admin.info("x")["feature_names"] == ["left", "right"]
        assert admin.info("y")["feature_names"] is None
