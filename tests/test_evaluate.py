"""Offline evaluation (``fnc evaluate``) and the apprentice report (``fnc apprentice``),
against a real daemon: journals it wrote (read while it runs), step logs written by
``clients.steplog.StepLog``, and live step streams heard on Zenoh."""

from __future__ import annotations

import copy
import hashlib
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from support.daemon import REPO_ROOT, client_env, start_daemon

from clients import AdminClient, AgentClient, FeedbackClient, Planner
from clients.admin_cli import main as fnc_main
from clients.apprentice import Apprentice
from clients.steplog import StepLog
from fnc_service.daemon.evaluate import channel_rewards, evaluate, read_journal
from fnc_service.model import Cartographer

PARAMS = {"trace_memory": 0.5, "feature_memory": 0.3, "learning_rate": 0.05}
M, N, K = 5, 3, 2


@pytest.fixture(scope="module")
def daemon(tmp_path_factory):
    d = start_daemon(tmp_path_factory.mktemp("evaluate") / "data", service_id="ev")
    try:
        yield d
    finally:
        if d.running:
            d.stop()


def fnc(capsys, *args: str) -> tuple[int, str, str]:
    capsys.readouterr()
    try:
        code = fnc_main(list(args))
    except SystemExit as exc:
        code = exc.code
    out, err = capsys.readouterr()
    return code, out, err


def tree(path: Path) -> dict:
    return {
        str(p.relative_to(path)): (p.stat().st_size, hashlib.sha256(p.read_bytes()).hexdigest())
        for p in sorted(path.rglob("*"))
        if p.is_file()
    }


def wait_feedback(agent: AgentClient, count: int) -> None:
    deadline = time.monotonic() + 10
    while agent.info()["counters"]["feedback"] < count:
        assert time.monotonic() < deadline, "feedback not applied"
        time.sleep(0.01)


@pytest.fixture(scope="module")
def live(daemon):
    """A stream with every kind of record: separate observe/act, one-message steps,
    auto-completions (no act), an episode end, feedback with and without at_seq (also
    between a step's observation and its action), and absent rewards; the live
    predictions between observe and act at a few seqs."""
    rng = np.random.default_rng(7)
    with AdminClient(config=daemon.client_config()) as admin:
        admin.create(
            "live",
            n_features=M,
            n_actions=N,
            n_rewards=K,
            reward_names=["task", "human"],
            params=PARAMS,
        )
    predicted = {}
    sent_feedback = 0
    with (
        AgentClient("live", config=daemon.client_config()) as agent,
        FeedbackClient("live", config=daemon.client_config()) as fb,
    ):
        for t in range(80):
            s = np.where(rng.random(M) < 0.5, rng.random(M), 0.0)
            r = [float(rng.normal()) if rng.random() < 0.8 else None, None]
            a = np.zeros(N)
            a[rng.integers(N)] = 1
            if t % 9 == 4:
                agent.step(s, r, a)
                continue
            seq = agent.observe(s, r, end=(t == 41))
            if t == 41:
                continue
            if t % 5 == 0:
                predicted[seq] = agent.predict(min_seq=seq)
            if t % 20 == 10:  # a rating between observe and act: not in the prediction above
                fb.send(float(rng.normal()), channel="human")
                sent_feedback += 1
                wait_feedback(agent, sent_feedback)
            if t % 11 != 3:  # else: completed with no action by the next observation
                agent.act(a)
            if t % 13 == 6:
                fb.send(float(rng.normal()), channel="human", at_seq=seq if t % 2 else None)
                sent_feedback += 1
                wait_feedback(agent, sent_feedback)
        agent.flush(timeout=30)
    return daemon.data_dir / "live", predicted


def test_evaluate_of_a_journal_gives_the_predictions_the_live_instance_gave(live, daemon):
    directory, predicted = live
    before = tree(directory)
    stream = read_journal(directory)  # the daemon is running on this directory
    assert stream.complete and stream.spec.params == PARAMS
    (base,) = evaluate(stream, [{}], keep_predictions=predicted)
    assert set(base.predictions) == set(predicted) and len(predicted) >= 10
    for seq, p in predicted.items():
        q = base.predictions[seq]
        assert np.array_equal(q.rewards, p.rewards), seq
        assert np.array_equal(q.uncertainties, p.uncertainties), seq
        assert np.array_equal(q.outcomes, p.outcomes), seq
    s = base.summary()
    assert s["skipped_records"] == 0
    assert s["reward_error"]["task"]["n"] > 40 and s["reward_error"]["human"]["n"] >= 5
    assert s["reward_error"]["human"]["absent"] > 40  # absent on every step: skipped, counted
    assert s["log_likelihood"]["n"] > 60 and s["log_likelihood"]["per_step"] < 0
    assert tree(directory) == before  # nothing written there


def test_candidates_with_other_params_score_differently(live):
    directory, predicted = live
    stream = read_journal(directory)
    base, fast, other = evaluate(
        stream, [{}, {"learning_rate": 0.5}, {"trace_memory": 0.0}], keep_predictions=predicted
    )
    assert fast.params["learning_rate"] == 0.5 and fast.params["trace_memory"] == 0.5
    for cand in (fast, other):
        assert cand.summary()["reward_error"] != base.summary()["reward_error"]
        assert any(
            not np.array_equal(cand.predictions[q].rewards, base.predictions[q].rewards)
            for q in predicted
        )
    # the transition sums do not depend on the learning rate: the same likelihood
    assert fast.summary()["log_likelihood"] == base.summary()["log_likelihood"]
    assert other.summary()["log_likelihood"] != base.summary()["log_likelihood"]


def test_per_channel_rewards_sum_to_the_models_prediction():
    rng = np.random.default_rng(1)
    for aggregation in ("mean", "max"):
        m = Cartographer(4, 2, 3, reward_aggregation=aggregation, trace_memory=0.5)
        for _ in range(30):
            m.observe(np.where(rng.random(4) < 0.6, rng.random(4), 0.0), rng.normal(size=3))
            m.act((rng.random(2) < 0.5).astype(float))
        per = channel_rewards(m)
        assert per.shape == (4, 3)
        assert np.allclose(per.sum(axis=1), m.predict().rewards, rtol=0, atol=1e-12)


def test_each_reward_is_compared_with_the_prediction_for_the_step_it_rates():
    """Rewards of the next observation rate the step before; a feedback record with
    at_seq rates that step, one without it the last completed step."""
    from fnc_service.daemon.evaluate import Stream, stream_from_steps

    rng = np.random.default_rng(2)
    steps = [
        {
            "sensors": np.where(rng.random(3) < 0.7, rng.random(3), 0.0).tolist(),
            "rewards": [float(rng.normal()), float(rng.normal()) if t % 2 else None],
            "actions": np.eye(2, dtype=int)[rng.integers(2)].tolist(),
        }
        for t in range(20)
    ]
    base = stream_from_steps(steps, n_features=3, n_actions=2, n_rewards=2, source="x")
    feedback = [
        {"t": "feedback", "channel": 1, "value": 0.5, "at_seq": 10},
        {"t": "feedback", "channel": 1, "value": -1.0},
    ]
    stream = Stream(source="x", spec=base.spec, records=base.records + feedback)
    (result,) = evaluate(stream, [{}])
    model = Cartographer(3, 2, 2)
    per = []
    for st in steps:
        model.observe(st["sensors"], st["rewards"])
        per.append(channel_rewards(model)[int(np.argmax(st["actions"]))].copy())
        model.act(st["actions"])
    errors: list[list[float]] = [[], []]
    for t in range(1, 20):
        for k, r in enumerate(steps[t]["rewards"]):
            if r is not None:
                errors[k].append(r - per[t - 1][k])
    errors[1] += [0.5 - per[10][1], -1.0 - per[19][1]]
    got = result.summary()["reward_error"]
    for k, name in enumerate(("0", "1")):
        e = np.array(errors[k])
        assert got[name]["n"] == len(e)
        assert got[name]["mae"] == pytest.approx(np.abs(e).mean(), abs=1e-12)
        assert got[name]["rmse"] == pytest.approx(np.sqrt((e**2).mean()), abs=1e-12)
    assert got["1"]["absent"] == 9  # the even steps 2..18 (step 0 rates nothing)


def test_records_that_do_not_apply_are_skipped_and_named():
    from fnc_service.daemon.evaluate import Stream, stream_from_steps

    step = {"sensors": [1.0, 0.0], "rewards": [1.0], "actions": [1, 0]}
    base = stream_from_steps([step] * 5, n_features=2, n_actions=2, n_rewards=1, source="x")
    bad = [
        {"t": "feedback", "channel": 0, "value": "x"},
        {"t": "feedback", "channel": 7, "value": 1.0},
        {"t": "weird"},
        "not a map",
        {"t": "step", "seq": 99, "sensors": [2.0, 0.0]},
        {"t": "feedback", "channel": 0, "value": 1.0, "at_seq": 1234},
    ]
    (clean,) = evaluate(base, [{}])
    (result,) = evaluate(Stream(source="x", spec=base.spec, records=base.records + bad), [{}])
    assert result.skipped == len(bad)
    for i, what in enumerate(("value", "channel", "'weird'", "None", "sensors[0]", "at_seq")):
        assert (
            result.warnings[i].startswith(f"record {5 + i} skipped: ")
            and what in result.warnings[i]
        )
    assert result.summary()["reward_error"] == clean.summary()["reward_error"]


def test_fnc_evaluate_prints_a_table_and_json(live, capsys):
    directory, _ = live
    code, out, err = fnc(
        capsys,
        "evaluate",
        "--data",
        str(directory.parent),
        "live",
        "--grid",
        "learning_rate=0.1,0.5",
        "--grid",
        "trace_memory=0,0.7",
        "--json",
    )
    assert code == 0, err
    report = json.loads(out)
    labels = [c["label"] for c in report["candidates"]]
    assert labels[0] == "baseline" and len(labels) == 5
    assert "learning_rate=0.5, trace_memory=0.7" in labels
    assert report["candidates"][0]["params"]["trace_memory"] == PARAMS["trace_memory"]
    assert report["candidates"][0]["agreement"]["n"] > 0
    code, out, err = fnc(capsys, "evaluate", str(directory), "--params", '{"learning_rate": 0.2}')
    assert code == 0, err
    lines = out.splitlines()
    assert lines[1].split()[:4] == ["#", "candidate", "mae[task]", "rmse[task]"]
    assert lines[2].split()[1] == "baseline" and "learning_rate=0.2" in lines[3]


def test_bad_input_is_named_with_its_exit_code(live, tmp_path, capsys):
    directory, _ = live
    data = str(directory.parent)
    cases = [
        (["evaluate", str(tmp_path / "nope")], 2, "nope: no such file or directory"),
        (["evaluate", "--data", str(tmp_path / "nodata"), "x"], 2, "nodata: no such directory"),
        (["evaluate", "--data", data, "ghost"], 2, "no instance 'ghost' (instances there: live)"),
        (["evaluate", str(tmp_path)], 2, "not an instance directory"),
        (
            ["evaluate", "--data", data, "live", "--params", '{"learnin_rate": 1}'],
            2,
            "unknown option(s) ['learnin_rate']",
        ),
        (["evaluate", "--data", data, "live", "--grid", "learning_rate=2"], 2, "learning_rate"),
        (["evaluate", "--data", data, "live", "--params", "[1]"], 2, "expected a JSON object"),
        (["evaluate", "--data", data, "live", "--grid", "learning_rate"], 2, "KEY=V1,V2"),
        (
            ["evaluate", "--data", data, "live"]
            + ["--grid", "learning_rate=0.1", "--grid", "learning_rate=0.2"],
            2,
            "--grid learning_rate: given twice",
        ),
        (
            ["evaluate", "--data", data, "live"]
            + ["--grid", "learning_rate=" + ",".join(str(i / 1000) for i in range(1, 41))]
            + ["--grid", "trace_memory=" + ",".join(str(i / 100) for i in range(30))],
            2,
            "1200 candidates (--params and the --grid product): at most 1000",
        ),
        (["evaluate", "--data", data, "../live"], 2, "instance name: expected a name"),
    ]
    for args, want_code, want in cases:
        code, out, err = fnc(capsys, *args)
        assert (code, out) == (want_code, ""), (args, err)
        assert want in err, (args, err)
    config = tmp_path / "bad.toml"
    config.write_text("[limits]\nfeedback_windw = 5\n")
    code, _out, err = fnc(capsys, "evaluate", str(directory), "--config", str(config))
    assert code == 2 and "--config" in err and "feedback_windw" in err, err
    import shutil

    broken = tmp_path / "broken"
    shutil.copytree(directory, broken)
    for snap in broken.glob("snapshot-*.fncs"):
        snap.write_bytes(b"not a snapshot")
    code, _out, err = fnc(capsys, "evaluate", str(broken))
    assert code == 1 and "no valid snapshot" in err and str(broken) in err, err
    log = tmp_path / "bad.jsonl"
    log.write_text('{"sensors": [0.5, 1], "actions": [1]}\n{"sensors": [0.5, 2], "actions": [1]}\n')
    code, _out, err = fnc(capsys, "evaluate", str(log))
    assert code == 1 and "line 2: sensors[1]" in err, err
    log.write_text('{"sensors": [0.5, 1], "actions": [1]}\n{"sensors": [0.5,\n')
    code, _out, err = fnc(capsys, "evaluate", str(log))
    assert code == 1 and "line 2: not JSON" in err, err
    log.write_text('{"sensors": [0.5, 1], "actions": [1], "actions": [0]}\n')
    code, _out, err = fnc(capsys, "evaluate", str(log))
    assert code == 1 and "line 1: key 'actions' appears twice" in err, err
    log.write_text('{"sensors": [0.5, 1], "actions": [1, 0]}\n{"sensors": [0.5, 2]}\n')
    code, _out, err = fnc(capsys, "evaluate", str(log))
    assert code == 1 and "nothing was evaluated" in err, err
    empty = tmp_path / "empty"
    shutil.copytree(directory, empty)
    for seg in empty.glob("journal-*.fncj"):
        seg.write_bytes(seg.read_bytes()[:3])  # its header cut: no record survives
    code, _out, err = fnc(capsys, "evaluate", str(empty))
    assert code == 1 and "no record to evaluate" in err, err


def test_a_torn_last_record_is_cut_off_in_the_copy_and_reported(live, tmp_path, capsys):
    import shutil

    directory, _ = live
    torn = tmp_path / "live"
    shutil.copytree(directory, torn)
    last = max(torn.glob("journal-*.fncj"))
    whole = evaluate(read_journal(torn), [{}])[0].summary()
    with open(last, "ab") as f:
        f.write(b"\x40\x00\x00\x00\x12\x34")  # a record's head, its payload never written
    before = tree(torn)
    code, out, err = fnc(capsys, "evaluate", str(torn), "--json")
    assert code == 0, err
    assert "torn tail" in err and last.name in err
    got = json.loads(out)["candidates"][0]
    assert got["reward_error"] == whole["reward_error"]
    assert tree(torn) == before  # the torn file itself is left as it is


def test_a_journal_whose_beginning_was_pruned_starts_after_the_oldest_snapshot(daemon):
    """Snapshots taken while a step is pending: the stream starts in that state (its
    completion is the first record), from empty models, and says so."""
    rng = np.random.default_rng(3)
    with AdminClient(config=daemon.client_config()) as admin:
        admin.create("pruned", n_features=3, n_actions=2)
        with AgentClient("pruned", config=daemon.client_config()) as agent:
            for t in range(120):
                agent.observe(rng.random(3), [float(rng.random())])
                if t % 30 == 29:
                    agent.flush(timeout=10)
                    admin.snapshot("pruned")  # step t is pending in it
                agent.act(np.eye(2, dtype=int)[rng.integers(2)])
            agent.flush(timeout=10)
    directory = daemon.data_dir / "pruned"
    assert not (directory / "journal-0000000000.fncj").exists()  # keep = 3 pruned it
    stream = read_journal(directory)
    assert not stream.complete and stream.start["pending"] is True
    assert any("was pruned" in w for w in stream.warnings)
    first = stream.records[0]
    assert first["seq"] == stream.start["last_seq"] and "sensors" not in first
    (result,) = evaluate(stream, [{}])
    assert result.skipped == 0, result.warnings
    assert result.decisions == 120 - 1 - stream.start["last_seq"] + 1


def test_evaluate_reads_a_journal_while_the_daemon_appends_to_it(daemon):
    import threading

    with AdminClient(config=daemon.client_config()) as admin:
        admin.create("busy", n_features=4, n_actions=2, n_rewards=1)
    stop = threading.Event()
    failures: list[BaseException] = []

    def stream() -> None:
        rng = np.random.default_rng(11)
        try:
            with AgentClient("busy", config=daemon.client_config()) as agent:
                while not stop.is_set():
                    agent.step(rng.random(4), [float(rng.random())], np.eye(2)[rng.integers(2)])
                    time.sleep(0.0005)
                agent.flush(timeout=30)
        except BaseException as exc:  # noqa: BLE001 - reported by the test
            failures.append(exc)

    writer = threading.Thread(target=stream)
    writer.start()
    try:
        seen = []
        for _ in range(4):
            time.sleep(0.15)
            stream_ = read_journal(daemon.data_dir / "busy")
            (result,) = evaluate(stream_, [{}])
            assert result.skipped == 0, result.warnings
            assert result.decisions == len(stream_.records)  # one completion a record
            seen.append(len(stream_.records))
    finally:
        stop.set()
        writer.join(timeout=30)
    assert not failures, failures
    assert seen == sorted(seen) and seen[-1] > seen[0] > 0


def test_steps_with_several_actions_are_counted_not_scored(tmp_path):
    path = tmp_path / "multi.jsonl"
    with StepLog(path) as log:
        log.observe([1.0, 0.0], [0.5])
        log.act([1, 1])  # two actions at once
        log.observe([0.0, 1.0], [1.0])  # rates the double action: not compared
        log.act([0, 1])
        log.observe([1.0, 0.0], [0.0], end=True)  # rates [0, 1]
        log.observe([0.0, 1.0], [2.0])  # first of an episode: rates nothing
    from clients.load import read_experience
    from fnc_service.daemon.evaluate import stream_from_steps

    steps = [
        {"sensors": r.sensors, "rewards": r.rewards, "actions": r.actions, "end": r.end}
        for r in read_experience(path)
    ]
    assert [s["actions"] for s in steps] == [[1, 1], [0, 1], None, None]
    (result,) = evaluate(
        stream_from_steps(steps, n_features=2, n_actions=2, n_rewards=1, source=str(path)), [{}]
    )
    s = result.summary()
    assert (s["decisions"], s["multi_action_steps"]) == (2, 1)  # the last two: no action
    assert s["reward_error"]["0"]["n"] == 1 and s["log_likelihood"]["n"] == 1


def bandit_log(path: Path, steps: int, seed: int) -> tuple[np.ndarray, list]:
    """A contextual bandit (4 contexts one-hot, 3 arms) logged by a uniformly random
    policy, its reward arriving with the next observation; written by StepLog."""
    rng = np.random.default_rng(seed)
    means = np.array([[0.2, 0.8, 0.5], [0.9, 0.1, 0.3], [0.4, 0.5, 0.9], [0.1, 0.7, 0.2]])
    events = []
    reward = None
    with StepLog(path) as log:
        for t in range(steps):
            s = np.zeros(4)
            s[rng.integers(4)] = 1.0
            a = np.zeros(3, dtype=int)
            a[rng.integers(3)] = 1
            log.step(s, None if reward is None else [reward], a)
            if t:
                events[-1] = (*events[-1][:2], reward)
            reward = float(rng.random() < means[int(s.argmax()), int(a.argmax())])
            events.append((s, a, None))
    return means, events[:-1]  # the last step's reward never arrived


def test_planner_replay_on_a_uniform_bandit_log_matches_a_direct_computation(tmp_path, capsys):
    path = tmp_path / "bandit.jsonl"
    means, events = bandit_log(path, 1500, seed=5)
    code, out, err = fnc(capsys, "evaluate", str(path), "--planner-replay", "--seed", "4", "--json")
    assert code == 0, err
    got = json.loads(out)["candidates"][0]["planner_replay"]
    # Li et al.'s replay, written out on the model's own API: a model fed only the
    # matched steps (observe, act, then the reward as feedback on that trace), and a
    # planner whose state is restored after each unmatched decision.
    model, planner = Cartographer(4, 3, 1), Planner(seed=4)
    matched, total = 0, 0.0
    for s, a, r in events:
        saved = copy.deepcopy(planner)
        if planner.choose_index(model.predict(s), s) != int(a.argmax()):
            planner = saved
            continue
        model.observe(s)
        model.act(a)
        model.feedback(0, r)
        matched += 1
        total += r
    assert got["events"] == len(events) and got["matched"] == matched
    assert got["reward_per_step"] == pytest.approx(total / matched, abs=1e-12)
    assert 0.25 < matched / len(events) < 0.42  # about 1/N of a uniform log
    logged = np.mean([r for _s, _a, r in events])
    assert got["logged_reward_per_step"] == pytest.approx(logged, abs=1e-12)
    assert got["reward_per_step"] > logged + 0.15  # the planner learns the bandit


def bandit_sensors(rng: np.random.Generator) -> np.ndarray:
    s = np.zeros(4)
    s[rng.integers(4)] = 1.0
    return s


def run_agent(daemon, name: str, steps: int, *, planner: Planner | None, seed: int) -> None:
    """A lock-step agent on a 4-arm contextual bandit; with a planner it thinks for 15 ms
    before acting (a policy slower than one round trip), without one it acts at random."""
    rng = np.random.default_rng(seed)
    reward = None
    with AgentClient(name, config=daemon.client_config()) as agent:
        for _ in range(steps):
            s = bandit_sensors(rng)
            seq = agent.observe(s, None if reward is None else [reward])
            if planner is not None:
                action = planner.choose(agent.predict(min_seq=seq), s)
                time.sleep(0.015)
            else:
                action = np.zeros(4, dtype=int)
                action[rng.integers(4)] = 1
            agent.act(action)
            arm = int(np.argmax(action))
            reward = float(rng.random() < (0.8 if arm == int(s.argmax()) else 0.3))


def test_apprentice_agrees_with_an_agent_driven_by_the_same_planner(daemon):
    with AdminClient(config=daemon.client_config()) as admin:
        admin.create("twin", n_features=4, n_actions=4)
    import zenoh

    puts: list[str] = []
    watcher = zenoh.open(daemon.client_config())
    subs = [
        watcher.declare_subscriber(f"fnc/twin/{topic}", lambda s: puts.append(str(s.key_expr)))
        for topic in ("step", "reward")
    ]
    with Apprentice(
        "twin", planner=Planner(seed=3), window=50, config=daemon.client_config()
    ) as app:
        time.sleep(0.3)  # the subscription reaches the router
        run_agent(daemon, "twin", 150, planner=Planner(seed=3), seed=1)
        assert app.wait(149, timeout=10), app.report()
        report = app.report()
    assert report["decisions"] >= 149 and report["late"] + report["missed"] <= 1
    assert report["rate"] >= 0.97, report
    time.sleep(0.2)
    for sub in subs:
        sub.undeclare()
    watcher.close()
    assert puts.count("fnc/twin/step") == 300 and len(puts) == 300  # the agent's alone
    with AdminClient(config=daemon.client_config()) as admin:
        info = admin.info("twin")
    assert info["counters"]["steps"] == 150 and info["counters"]["rejected"] == 0


def test_fnc_apprentice_with_a_random_agent_agrees_about_one_in_n(daemon):
    with AdminClient(config=daemon.client_config()) as admin:
        admin.create("rand", n_features=4, n_actions=4)
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "clients.admin_cli",
            "--connect",
            daemon.endpoint,
            "apprentice",
            "rand",
            "--steps",
            "200",
            "--every",
            "0.2",
            "--json",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=client_env(),
        cwd=REPO_ROOT,
    )
    try:
        first = proc.stdout.readline()  # it reports before anything happened
        assert json.loads(first)["decisions"] == 0, proc.stderr.read()
        run_agent(daemon, "rand", 201, planner=None, seed=2)
        out, err = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, err
    report = json.loads(out.splitlines()[-1])
    assert report["decisions"] >= 200, report
    assert 0.12 < report["rate"] < 0.40, report  # 1/N = 0.25 for a random policy


def test_apprentice_takes_each_message_of_a_batch_as_if_it_came_alone(daemon):
    with AdminClient(config=daemon.client_config()) as admin:
        admin.create("batched", n_features=4, n_actions=4)
    rng = np.random.default_rng(4)
    sensors = np.eye(4)[rng.integers(4, size=120)]
    actions = np.eye(4, dtype=int)[rng.integers(4, size=120)]
    rewards = [[float(v)] for v in rng.random(120)]
    with Apprentice("batched", window=50, config=daemon.client_config()) as app:
        time.sleep(0.3)
        with AgentClient("batched", config=daemon.client_config()) as agent:
            agent.step_batch(sensors, rewards, actions)
        assert app.wait(120, timeout=10), app.report()
        report = app.report()
    assert report["invalid"] == 0 and report["after_action"] == 120, report
    assert 0.08 < report["rate"] < 0.45, report  # random actions: about 1/N
    (result,) = evaluate(read_journal(daemon.data_dir / "batched"), [{}])  # batches journalled
    assert (result.decisions, result.skipped, result.summary()["reward_error"]["0"]["n"]) == (
        120,
        0,
        119,
    )


def test_fnc_apprentice_names_an_unknown_instance(daemon, capsys):
    code, _out, err = fnc(
        capsys, "--connect", daemon.endpoint, "apprentice", "nobody", "--steps", "1"
    )
    assert code == 1 and "nobody" in err, err
