"""Instances are isolated, and a query never sees a half-applied step, even under a flood."""

from __future__ import annotations

import threading

import numpy as np
import zenoh
from support.wire import Events, admin, info, query, step_publisher, wait_for_seq, wait_until

from fnc_service.model import Cartographer
from protocol import codec, keys
from protocol.messages import step_to_wire


def _trace(m: int, n: int, length: int, seed: int):
    rng = np.random.default_rng(seed)
    return [
        (rng.random(m).round(3), [float(rng.normal())], (rng.random(n) < 0.5).astype(float))
        for _ in range(length)
    ]


def _predictions_after_each_step(m: int, n: int, trace) -> list[dict]:
    model = Cartographer(n_features=m, n_actions=n, n_rewards=1)
    out = []
    for s, r, a in trace:
        model.observe(s, r)
        model.act(a)
        p = model.predict()
        out.append(
            {
                "rewards": p.rewards.tolist(),
                "uncertainties": p.uncertainties.tolist(),
                "outcomes": p.outcomes.tolist(),
            }
        )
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

    threads = [
        threading.Thread(target=feed, args=("a", ta)),
        threading.Thread(target=feed, args=("b", tb)),
    ]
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
    # long enough that the flood lasts while queries are answered: a streamed flood is
    # taken in at ~100,000 steps/s (the fast lane)
    m, n, length = 5, 3, 6000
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


def test_a_client_that_stops_reading_does_not_stall_other_clients(tmp_path):
    """A separate process sends 400 predicts for a ~1 MB reply and is SIGSTOPped: other
    clients' predicts still come back promptly (before: one waited ~30 s, the daemon's
    BLOCK ``wait_before_close``, because replies were sent on the callback thread)."""
    from support.daemon import start_daemon

    with start_daemon(tmp_path / "data") as d, zenoh.open(d.client_config()) as s:
        _stuck_client_case(d, s)


def _stuck_client_case(daemon, zsession) -> None:
    import time

    from support.hostile import release, start_stuck_querier

    admin(zsession, "test", "create", name="tiny", n_features=4, n_actions=2)
    admin(zsession, "test", "create", name="big", n_features=4000, n_actions=30)
    proc = start_stuck_querier(
        daemon.endpoint, keys.predict("big"), 400, codec.encode({"outcomes": True})
    )
    try:
        took = []
        for _ in range(60):
            t = time.monotonic()
            reply = query(zsession, keys.predict("tiny"), {"outcomes": False}, timeout=40)
            took.append(time.monotonic() - t)
            assert reply["seq"] is None
            time.sleep(0.02)
        # Loose on purpose (a shared 2-core machine); the figure is in bench_isolation.
        assert max(took) < 3.0, f"a predict took {max(took):.1f} s beside a stuck client"
        # The stuck client's instance too, once the predicts queued before this info are
        # answered (up to limits.max_queued_queries, each a ~1 MB reply: seconds on a
        # loaded machine; 5 s were not enough at load ~5).
        t = time.monotonic()
        assert query(zsession, keys.info("big"), timeout=40)["name"] == "big"
        print(f"info on the stuck client's instance: {time.monotonic() - t:.2f} s")
    finally:
        release(proc)


def _error_of(reply) -> dict | None:
    if reply.ok is not None:
        return None
    return codec.decode(reply.err.payload.to_bytes())


def test_one_session_parking_min_seq_predicts_cannot_take_every_slot(daemon, zsession):
    """One session parks 10,000 min_seq predicts on instance a (the service's old global
    cap): it gets at most the per-instance limit, the rest are refused ``too_large``
    naming the limit; other instances' min_seq predicts still wait and are answered,
    and a's own step intake still wakes exactly the queries whose seq arrived."""
    import time

    admin(zsession, "test", "create", name="a", n_features=3, n_actions=2)
    admin(zsession, "test", "create", name="b", n_features=3, n_actions=2)
    with zenoh.open(daemon.client_config()) as hostile:
        early = [
            hostile.get(
                keys.predict("a"),
                timeout=30,
                payload=codec.encode({"min_seq": 2, "outcomes": False}),
            )
            for _ in range(3)
        ]
        handlers = []
        for i in range(10_000):
            handlers.append(
                hostile.get(
                    keys.predict("a"),
                    timeout=30,
                    payload=codec.encode(
                        {"min_seq": 1_000_000 + i, "outcomes": False, "timeout_ms": 20_000}
                    ),
                )
            )
            if i % 250 == 249:
                # Paced (10,000 in ~1 s) so that the queue of predicts waiting for a query
                # thread (limits.max_queued_queries, also 1,000) is not what refuses them.
                time.sleep(0.02)
        # A different client, instance b: parks, then is answered when step 0 arrives.
        waiting = zsession.get(
            keys.predict("b"),
            timeout=15,
            payload=codec.encode({"min_seq": 0, "outcomes": False, "timeout_ms": 8000}),
        )
        time.sleep(0.5)
        pub_b = step_publisher(zsession, "b")
        pub_b.put(codec.encode(step_to_wire(0, [0.5] * 3, [1.0], [1.0, 0.0])))
        got_b = list(waiting)
        assert got_b and got_b[0].ok is not None, (
            f"b's min_seq predict was not answered: {[_error_of(r) for r in got_b]}"
        )
        assert codec.decode(got_b[0].ok.payload.to_bytes())["seq"] == 0

        # The over-limit ones were refused at once, naming the limit (not "not_ready").
        refused = []
        for h in handlers[-200:]:
            replies = list(h)
            assert len(replies) == 1
            refused.append(_error_of(replies[0]))
        assert all(e is not None and e["error"] == "too_large" for e in refused), refused[:3]
        assert all(
            "limits.max_parked_per_instance" in e["message"]
            or "limits.max_queued_queries" in e["message"]
            for e in refused
        ), refused[:3]
        named = [e for e in refused if "max_parked_per_instance" in e["message"]]
        assert named and "limit is 1000" in named[0]["message"], refused[:3]

        # Another client on a: refused the same way while a's slots are taken.
        err = list(
            zsession.get(
                keys.predict("a"),
                timeout=5,
                payload=codec.encode({"min_seq": 5, "outcomes": False}),
            )
        )
        assert _error_of(err[0])["error"] == "too_large"

        # Intake on a still works and wakes the queries waiting for seq 2, only those.
        pub_a = step_publisher(zsession, "a")
        for seq in range(50):
            pub_a.put(codec.encode(step_to_wire(seq, [0.25] * 3, [0.0], [0.0, 1.0])))
        for h in early:
            replies = list(h)
            assert replies and replies[0].ok is not None, _error_of(replies[0])
            assert codec.decode(replies[0].ok.payload.to_bytes())["seq"] >= 2
        assert wait_for_seq(zsession, "a", 49)["counters"]["steps"] == 50
        first = list(handlers[0])
        assert first == [] or _error_of(first[0])["error"] in ("not_ready", "too_large")


def _budget_daemon(tmp_path, **limits):
    from support.daemon import start_daemon

    cfg = tmp_path / "svc.toml"
    cfg.write_text(
        "[snapshot]\nevery_steps = 0\nevery_seconds = 0\n[limits]\n"
        + "".join(f"{k} = {v}\n" for k, v in limits.items())
    )
    return start_daemon(tmp_path / "data", config_file=cfg)


def test_steps_that_would_grow_a_model_past_the_memory_budget_are_refused(tmp_path):
    """max_model_bytes was only checked at create: three all-ones steps took an M=4000,
    N=1 instance from 0.7 MB to 577 MB under a 100 MB limit. Now a step that could pass
    the service's budget, or the instance's own, is refused too_large before it is
    journalled: model, seq and predictions unchanged; steps that fit still apply."""
    m = 4000
    ones = [1.0] * m
    with (
        _budget_daemon(tmp_path, max_model_bytes=100_000_000) as d,
        zenoh.open(d.client_config()) as s,
    ):
        for name, extra in (("big", {}), ("own", {"max_model_bytes": 2_000_000})):
            admin(s, "test", "create", name=name, n_features=m, n_actions=1, **extra)
            pub = step_publisher(s, name)
            with Events(s, keys.events(name)) as ev:
                pub.put(codec.encode(step_to_wire(0, ones, [1.0], [1.0])))
                wait_for_seq(s, name, 0)
                before = info(s, name)
                pred = query(s, keys.predict(name), {"outcomes": True})
                for seq in (1, 2, 3):
                    pub.put(codec.encode(step_to_wire(seq, ones, [1.0], [1.0])))
                ev.wait_for(
                    lambda e: e.get("code") == "too_large" and e.get("seq") == 3, timeout=20
                )
                refused = [e for e in ev.items if e.get("code") == "too_large"]
                assert [e["seq"] for e in refused] == [1, 2, 3], ev.items
                assert "max_model_bytes" in refused[0]["reason"]
                # A step that adds nothing still applies: intake goes on.
                pub.put(codec.encode(step_to_wire(4, [0.0] * m, [0.5], [0.0])))
                after = wait_for_seq(s, name, 4)
                got = query(s, keys.predict(name), {"outcomes": True})
            assert after["counters"]["steps"] == before["counters"]["steps"] + 1
            assert after["counters"]["rejected"] == before["counters"]["rejected"] + 3
            assert before["model_bytes"] < 100_000_000
            # Nothing of the refused steps reached the model: steps 0 and 4 offline (step
            # 4 adds no transition, but its eq 7 pass makes the store's selection buffers).
            model = Cartographer(n_features=m, n_actions=1, n_rewards=1)
            model.observe(np.ones(m), [1.0])
            model.act([1.0])
            assert pred["outcomes"] == model.predict().outcomes.tolist()
            assert before["model_bytes"] == model.nbytes
            model.observe(np.zeros(m), [0.5])
            model.act([0.0])
            p = model.predict()
            assert got["outcomes"] == p.outcomes.tolist()
            assert got["rewards"] == p.rewards.tolist()
            assert after["model_bytes"] == model.nbytes
        assert d.stop() == 0


def test_a_stopped_subscriber_beside_a_step_flood_does_not_stall_the_daemon(tmp_path):
    """A separate process subscribes to ``fnc/**`` and is SIGSTOPped; one session floods
    ``fnc/x/step`` with ~3 KB BLOCK puts. Another instance's steps are still applied and
    another session's info is still answered, and every flood step reaches the daemon
    (before: none of y's steps was applied while the flood ran and info got no reply, the
    daemon's router waiting on the stuck link)."""
    import time

    from support.daemon import start_daemon
    from support.hostile import StepFlood, release, start_stuck_subscriber

    with (
        start_daemon(tmp_path / "data") as d,
        zenoh.open(d.client_config()) as s,
        zenoh.open(d.client_config()) as flooder,
        zenoh.open(d.client_config()) as planner,
    ):
        admin(s, "test", "create", name="x", n_features=2, n_actions=1)
        admin(s, "test", "create", name="y", n_features=2, n_actions=1)
        proc = start_stuck_subscriber(d.endpoint, f"{keys.DEFAULT_PREFIX}/**")
        flood = StepFlood(flooder, "x").start()
        try:
            time.sleep(2.0)  # the stuck subscriber's socket and queue fill meanwhile
            y = step_publisher(s, "y")
            took = []
            for seq in range(4):
                t = time.monotonic()
                y.put(codec.encode(step_to_wire(seq, [0.5, 0.5], [1.0], [1.0])))
                # Loose on purpose (a shared 2-core machine); figures in bench_isolation.
                wait_for_seq(planner, "y", seq, timeout=5.0)
                took.append(time.monotonic() - t)
                time.sleep(0.5)
            with zenoh.open(d.client_config()) as fresh:
                assert info(fresh, "y")["seq"] == 3
            flood.stop(30)
            assert flood.sent > 1000, f"the flood sent only {flood.sent} steps"

            def taken() -> int:  # every flood put reached the daemon (loss-free intake)
                c = info(planner, "x")["counters"]
                return c["steps"] + c["duplicates"] + c["rejected"]

            wait_until(lambda: taken() >= flood.sent, timeout=30, what="all flood steps")
            assert taken() == flood.sent
        finally:
            flood.stop(30)
            release(proc)
        assert not flood.alive
