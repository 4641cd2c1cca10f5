"""Load (issue 4): 200 instances on one daemon, several agents streaming, planners querying.

The scenario lives in ``tests/support/load.py`` (shared with ``bench/bench_load.py``):
every instance has its own dimensions, options and seed; four agent processes stream
all of them at once (interleaved, with every form of step message and resends) while
three planner sessions query ``predict`` on random instances. Afterwards each instance's
counters and predictions must equal an in-process Cartographer fed exactly its own
messages, and every reply seen during the run must equal a state that instance really
went through. Latency under this load is printed by the benchmark, not asserted here.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from support.daemon import start_daemon
from support.load import Reply, make_plans, messages_for, run_scenario, verify

N_INSTANCES = 200
STEPS = 60  # observed steps per instance (~80 messages with completions and resends)


@pytest.fixture(scope="module")
def load_run(tmp_path_factory: pytest.TempPathFactory):
    tmp: Path = tmp_path_factory.mktemp("load")
    d = start_daemon(tmp / "data", service_id="load")
    try:
        # Paced over >= 3 s: with a fast daemon an unpaced stream can end before the
        # planners' first replies, and the mid-stream checks below would see nothing.
        run = run_scenario(
            d,
            make_plans(N_INSTANCES, seed=7),
            steps=STEPS,
            agents=4,
            planners=3,
            min_stream_seconds=3.0,
        )
    finally:
        code = d.stop()
    assert code == 0, d.log()[-3000:]
    return run


def test_the_plans_would_expose_a_mix_up():
    plans = make_plans(N_INSTANCES, seed=7)
    dims = {(p.n_features, p.n_actions, p.n_rewards) for p in plans}
    assert len(dims) == N_INSTANCES  # a step sent to another instance is the wrong size
    msgs = [m for p in plans[:20] for m in messages_for(p, STEPS)]
    kinds = {("sensors" in m, "actions" in m) for m in msgs}
    assert kinds == {(True, True), (True, False), (False, True)}


def test_every_message_of_every_instance_is_counted_exactly_once(load_run):
    assert load_run.errors == []
    assert load_run.sent == sum(len(messages_for(p, STEPS)) for p in load_run.plans)
    total = {
        k: sum(i["counters"][k] for i in load_run.infos.values())
        for k in ("steps", "duplicates", "rejected")
    }
    assert total["steps"] == N_INSTANCES * STEPS
    assert total["rejected"] == 0
    assert total["duplicates"] > 0  # resends happened and were recognised


def test_each_instance_predicts_what_its_own_reference_model_predicts(load_run):
    assert verify(load_run) == []


def test_planners_got_answers_from_many_instances_during_the_stream(load_run):
    # A reply whose seq is below the instance's final seq was answered mid-stream.
    final = {name: i["seq"] for name, i in load_run.infos.items()}
    streaming = [r for r in load_run.replies if r.seq is not None and r.seq < final[r.name]]
    assert len(streaming) >= 20, f"only {len(streaming)} of {len(load_run.replies)} replies"
    assert len({r.name for r in streaming}) >= 10
    assert len(load_run.latencies) == len(load_run.replies)


def test_verify_notices_a_reply_taken_from_another_instance(load_run):
    # The check above can fail: swap one recorded reply onto another instance's name.
    replies = [r for r in load_run.replies if r.seq is not None]
    a = replies[0]
    other = next(
        p for p in load_run.plans if p.name != a.name and p.n_actions == len(a.rewards) - 2
    )
    bad = Reply(other.name, a.seq, a.rewards, a.uncertainties, a.outcomes)
    load_run.replies.append(bad)
    try:
        problems = verify(load_run)
    finally:
        load_run.replies.remove(bad)
    assert any(other.name in p for p in problems)


def test_verify_notices_a_counter_off_by_one(load_run):
    name = load_run.plans[5].name
    info = load_run.infos[name]
    info["counters"]["duplicates"] += 1
    try:
        problems = verify(load_run)
    finally:
        info["counters"]["duplicates"] -= 1
    assert any(name in p and "counters" in p for p in problems)


def test_verify_notices_a_final_prediction_off_by_a_little(load_run):
    name = load_run.plans[9].name
    plain, what_if = load_run.final[name]
    saved = plain["rewards"]
    plain["rewards"] = (np.asarray(saved) + 1e-9).tolist()
    try:
        problems = verify(load_run)
    finally:
        plain["rewards"] = saved
    assert any(name in p and "final" in p for p in problems)
