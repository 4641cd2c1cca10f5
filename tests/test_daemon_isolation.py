"""Instances are isolated, and a query never sees a half-applied step, even under a flood."""

from __future__ import annotations

import threading

import numpy as np
import zenoh
from support.wire import Events, admin, info, query, step_publisher, wait_for_seq

from fnc_service.model import Cartographer
from protocol import codec, keys
from protocol.messages import step_to_wire


def _trace(m: int, n: int, length: int, seed: int):
    rng = np.random.default_rng(seed)
    return [(rng.random(m).round(3), [float(rng.normal())], (rng.random(n) < 0.5).astype(float))
            for _ in range(length)]


def _predictions_after_each_step(m: int, n: int, trace) -> list[dict]:
    model = Cartographer(n_features=m, n_actions=n, n_rewards=1)
    out = []
    for s, r, a in trace:
        model.observe(s, r)
        model.act(a)
        p = model.predict()
        out.append({"rewards": p.rewards.tolist(), "uncertainties": p.uncertainties.tolist(),
                    "outcomes": p.outcomes.tolist()})
    return out


def test_two_instances_learn_only_their_own_steps(daemon, zsession):
    admin(zsession, "test", "create", name="a", n_features=6, n_actions=2)
    admin(zsession, "test", "create", name="b", n_features=3, n_actions=4)
    ta, tb = _trace(6, 2, 120, seed=1), _trace(3, 4, 80, seed=2)

    def feed(name, trace):
        with zenoh.open(daemon.client_config()) as s:
            pub = step_publisher(s, name)
            for seq, (sv, r, a) in enumerate(trace):
                pub.put(codec.encode(step_to_wire(seq, sv, r, a)))
            wait_for_seq(s, name, len(trace) - 1)

    threads = [threading.Thread(target=feed, args=("a", ta)),
               threading.Thread(target=feed, args=("b", tb))]
    for t in threads:
        t.start()
    for t in threads:
        t.join(30)
    with Events(zsession, keys.events("a")) as ev_a:
        # A step shaped for b sent to a is rejected by a and does not reach b.
        zsession.put(keys.step("a"), codec.encode(step_to_wire(500, *tb[0])))
        ev_a.wait_for(lambda e: e["kind"] == "rejected")
    for name, (m, n, trace) in (("a", (6, 2, ta)), ("b", (3, 4, tb))):
        got = info(zsession, name)
        assert got["seq"] == len(trace) - 1
        assert got["counters"]["steps"] == len(trace)
        reply = query(zsession, keys.predict(name))
        expected = _predictions_after_each_step(m, n, trace)[-1]
        assert {k: reply[k] for k in expected} == expected
    assert info(zsession, "a")["counters"]["rejected"] == 1
    assert info(zsession, "b")["counters"]["rejected"] == 0


def test_queries_during_a_step_flood_always_see_a_whole_step(daemon, zsession):
    m, n, length = 5, 3, 400
    admin(zsession, "test", "create", name="a", n_features=m, n_actions=n)
    trace = _trace(m, n, length, seed=3)
    expected = _predictions_after_each_step(m, n, trace)
    replies: list[dict] = []
    failures: list[BaseException] = []
    done = threading.Event()

    def ask() -> None:
        try:
            with zenoh.open(daemon.client_config()) as s:
                while not done.is_set():
                    r = query(s, keys.predict("a"))
                    if r["seq"] is not None:
                        replies.append(r)
        except BaseException as exc:  # reported below, with the daemon's log
            failures.append(exc)

    asker = threading.Thread(target=ask)
    asker.start()
    try:
        with zenoh.open(daemon.client_config()) as s:
            pub = step_publisher(s, "a")
            for seq, (sv, r, a) in enumerate(trace):
                pub.put(codec.encode(step_to_wire(seq, sv, r, a)))
            wait_for_seq(s, "a", length - 1)
    finally:
        done.set()
        asker.join(30)
    assert not failures, f"querying failed: {failures!r}; daemon log:\n{daemon.log()[-3000:]}"
    assert len(replies) >= 5, "the flood starved every query"
    for r in replies:
        exp = expected[r["seq"]]
        assert {k: r[k] for k in exp} == exp, f"prediction at seq {r['seq']} is not a whole step"
    assert len({r["seq"] for r in replies}) >= 2
