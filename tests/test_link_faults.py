"""Nothing acknowledged is lost across link faults and storage outages (issue 8).

Real daemon, real Zenoh sessions, a real TCP proxy between the clients and the daemon
(tests/support/proxy.py) that resets every connection on ``cut()``, and a real file
size limit (RLIMIT_FSIZE, set on the running daemon with prlimit) for a journal that
suddenly cannot grow. Each test compares the daemon's final model bit for bit with a
model fed the same messages in process.
"""

from __future__ import annotations

import resource
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from support.proxy import TcpProxy

from clients import AdminClient, AgentClient, FeedbackClient
from fnc_service.model import Cartographer
from fnc_service.storage.store import read_snapshot
from protocol.errors import ConflictError, DeliveryError

M, N, K = 8, 3, 1


def _trace(n: int, seed: int):
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        s = np.zeros(M)
        s[rng.choice(M, size=2, replace=False)] = rng.random(2).round(2)
        a = np.zeros(N, dtype=int)
        a[rng.integers(N)] = 1
        out.append((s, [float(rng.normal())], a))
    return out


def _reference(steps, feedback=()) -> Cartographer:
    ref = Cartographer(n_features=M, n_actions=N, n_rewards=K)
    for s, r, a in steps:
        ref.observe(s, r)
        ref.act(a)
    for channel, value in feedback:
        ref.feedback(channel, value)
    return ref


def _snapshot_blob(daemon, name: str) -> bytes:
    with AdminClient(connect=daemon.endpoint) as admin:
        [record] = admin.snapshot(name)
    blob, _meta = read_snapshot(Path(record["path"]), record["generation"])
    return blob


def _create(daemon, name: str) -> None:
    with AdminClient(connect=daemon.endpoint) as admin:
        admin.create(name, n_features=M, n_actions=N, n_rewards=K)


@pytest.mark.slow
def test_a_second_cut_while_the_outbox_is_replayed_loses_nothing(daemon):
    """Cut, heal, and cut again right as the replay starts (the race that lost ~half of
    12,000 steps): every step is applied exactly once, in order."""
    _create(daemon, "r")
    steps = _trace(6000, seed=3)
    with TcpProxy(daemon.port) as proxy:
        with AgentClient("r", connect=proxy.endpoint, timeout=5, outbox_timeout=60) as agent:
            done = threading.Event()

            def faults() -> None:
                for gap in (0.0, 0.05, 0.125, 0.3):
                    while agent.next_seq < 800 * (proxy.cuts // 2 + 1) and not done.is_set():
                        time.sleep(0.002)
                    if done.is_set():
                        return
                    proxy.cut()
                    time.sleep(1.5)
                    proxy.heal()
                    # The second cut lands while the client replays (it reconnects within
                    # ~0.5 s and starts resending at once).
                    resends = agent.resends
                    deadline = time.monotonic() + 5
                    while agent.resends == resends and time.monotonic() < deadline:
                        time.sleep(0.001)
                    time.sleep(gap)
                    proxy.cut()
                    time.sleep(1.0)
                    proxy.heal()

            thread = threading.Thread(target=faults, daemon=True)
            thread.start()
            for i, (s, r, a) in enumerate(steps):
                if i % 4 == 0:
                    agent.observe(s, r)
                    agent.act(a)
                else:
                    agent.step(s, r, a)
                if i % 20 == 0:
                    time.sleep(0.001)
            thread.join(timeout=60)
            done.set()
            assert proxy.cuts == 8
            info = agent.flush(timeout=60)
    assert info["model_steps"] == len(steps) and info["counters"]["steps"] == len(steps)
    assert info["seq"] == len(steps) - 1 and info["pending"] is False
    assert _snapshot_blob(daemon, "r") == _reference(steps).to_bytes()


def test_close_during_an_outage_raises_with_what_was_not_delivered(daemon):
    _create(daemon, "c")
    steps = _trace(300, seed=4)
    with TcpProxy(daemon.port) as proxy:
        agent = AgentClient("c", connect=proxy.endpoint, timeout=2)
        for s, r, a in steps[:100]:
            agent.step(s, r, a)
        agent.flush()
        proxy.cut()
        for s, r, a in steps[100:]:
            agent.step(s, r, a)
        t0 = time.monotonic()
        with pytest.raises(DeliveryError) as err:
            agent.close()
        assert time.monotonic() - t0 < 15
        assert agent.closed
    assert err.value.undelivered == 200
    assert [e.seq for e in err.value.entries] == list(range(100, 300))
    assert "200 step message(s) not acknowledged" in str(err.value)


@pytest.mark.slow
def test_feedback_across_a_link_cut_is_applied_exactly_once_in_order(daemon):
    _create(daemon, "f")
    steps = _trace(5, seed=5)
    values = [float(v) for v in np.random.default_rng(6).normal(size=600).round(3)]
    with AgentClient("f", connect=daemon.endpoint) as agent:
        for s, r, a in steps:
            agent.step(s, r, a)
    with TcpProxy(daemon.port) as proxy:
        with FeedbackClient("f", connect=proxy.endpoint, timeout=5) as fb:
            for i, v in enumerate(values):
                fb.send(v)
                if i == 200:
                    proxy.cut()
                if i == 400:
                    proxy.heal()
                time.sleep(0.005)
            assert fb.confirm(timeout=30) == len(values)
            resent = fb.resends
        with AdminClient(connect=daemon.endpoint) as admin:
            counters = admin.info("f")["counters"]
    assert counters["feedback"] == len(values)
    assert resent > 0  # the cut cost puts, and the outbox made up for them
    assert _snapshot_blob(daemon, "f") == _reference(steps, [(0, v) for v in values]).to_bytes()


def test_two_agents_on_one_instance_are_detected_and_one_is_refused(daemon):
    """The second agent takes the instance over; the first is told (ConflictError) and
    nothing of it is applied after the takeover: the model is one trajectory, not two."""
    _create(daemon, "two")
    first, second = _trace(400, seed=7), _trace(200, seed=8)
    a = AgentClient("two", connect=daemon.endpoint)
    sent_a: list[tuple[int, tuple]] = []
    try:
        for step in first[:100]:
            sent_a.append((a.step(*step), step))
        a.flush()
        with AgentClient("two", connect=daemon.endpoint) as b:
            sent_b = [(b.step(*step), step) for step in second]
            # b's steps are applied before a goes on: its takeover is then certain (two
            # sessions' puts race: had a's next step arrived first, a would have kept
            # the instance and b been told, which is right too, but another test).
            info = b.flush()
            with pytest.raises(ConflictError, match="refused|took over"):
                for step in first[100:]:
                    sent_a.append((a.step(*step), step))
                    time.sleep(0.001)
                a.flush(timeout=10)
            assert a.conflict is not None
            assert b.flush()["model_steps"] == info["model_steps"]  # nothing of a applied
        assert info["writer"] == b.writer
    finally:
        with pytest.raises(DeliveryError):  # a's last steps were refused: it says so
            a.close()
    takeover = sent_b[0][0]
    applied = [step for seq, step in sent_a if seq < takeover] + [step for _, step in sent_b]
    assert info["model_steps"] == len(applied)
    assert _snapshot_blob(daemon, "two") == _reference(applied).to_bytes()


def _journal_size(data: Path, name: str) -> int:
    return max(p.stat().st_size for p in (data / name).glob("journal-*.fncj"))


@pytest.mark.slow
def test_a_journal_that_cannot_grow_for_a_while_loses_no_acknowledged_step(daemon):
    """EFBIG mid-stream (a file size limit on the running daemon, lifted 1.5 s later): the
    agent's steps are refused, then resumed once the daemon notices the journal works
    again, with every step applied exactly once and in order."""
    _create(daemon, "big")
    steps = _trace(6000, seed=9)
    pid = daemon.proc.pid
    limit_set = threading.Event()
    storage_events: list = []

    storage_gaps: list = []

    def on_event(event) -> None:
        if event.kind == "storage":
            storage_events.append(event)
        elif event.kind == "gap" and (event.extra or {}).get("storage"):
            storage_gaps.append(event)  # the gap says why: wait for recovery

    with AgentClient("big", connect=daemon.endpoint, outbox_timeout=60, on_event=on_event) as agent:

        def limit() -> None:
            while agent.next_seq < 2000:
                time.sleep(0.002)
            size = _journal_size(daemon.data_dir, "big")
            resource.prlimit(pid, resource.RLIMIT_FSIZE, (size + 4096, resource.RLIM_INFINITY))
            limit_set.set()
            time.sleep(1.5)
            resource.prlimit(
                pid, resource.RLIMIT_FSIZE, (resource.RLIM_INFINITY, resource.RLIM_INFINITY)
            )

        thread = threading.Thread(target=limit, daemon=True)
        thread.start()
        try:
            for s, r, a in steps:
                agent.step(s, r, a)
        finally:
            thread.join(timeout=30)
        assert limit_set.is_set()
        info = agent.flush(timeout=60)
    assert any((e.extra or {}).get("recovered") for e in storage_events)
    assert any("File too large" in e.reason for e in storage_events)
    assert storage_gaps and all("once the journal works again" in e.reason for e in storage_gaps)
    assert info["model_steps"] == len(steps) and info["storage_error"] is None
    assert _snapshot_blob(daemon, "big") == _reference(steps).to_bytes()


def test_a_restarted_client_with_the_same_writer_id_goes_on_with_its_stream(daemon):
    """A fixed writer id (say, a robot's name) must not make a restarted client's first
    messages look like resends of the old ones (they would be dropped as duplicates)."""
    _create(daemon, "same")
    steps = _trace(40, seed=10)
    values = [0.5, -1.0, 2.0, 0.25]
    for half in (steps[:20], steps[20:]):
        with AgentClient("same", connect=daemon.endpoint, writer="robot-7") as agent:
            for s, r, a in half:
                agent.step(s, r, a)
            info = agent.flush()
        assert info["writer"] == "robot-7"
    for pair in (values[:2], values[2:]):
        with FeedbackClient("same", connect=daemon.endpoint, writer="alice") as fb:
            for v in pair:
                fb.send(v)
            assert fb.confirm() == 2
    with AdminClient(connect=daemon.endpoint) as admin:
        counters = admin.info("same")["counters"]
    assert (counters["steps"], counters["duplicates"]) == (40, 0)
    assert (counters["feedback"], counters["feedback_duplicates"]) == (4, 0)
    assert _snapshot_blob(daemon, "same") == _reference(steps, [(0, v) for v in values]).to_bytes()


def test_a_flood_of_other_feedback_writers_cannot_knock_a_client_out(daemon):
    """4,200 forged writers push an honest client's stream out of the service's memory
    (4,096 writers): its next message is a gap expecting 0; it must go on as a new
    writer, not loop resending (found by an outside attack: ~4,000 refusals a second)."""
    import zenoh

    from protocol import codec, keys
    from protocol.messages import reward_to_wire

    _create(daemon, "flood")
    with AgentClient("flood", connect=daemon.endpoint) as agent:
        agent.step(*_trace(1, seed=11)[0])
    with FeedbackClient("flood", connect=daemon.endpoint) as fb:
        for v in (1.0, 2.0, 3.0):
            fb.send(v)
        assert fb.confirm() == 3
        with zenoh.open(daemon.client_config()) as s:
            pub = s.declare_publisher(
                keys.reward("flood"), congestion_control=zenoh.CongestionControl.BLOCK
            )
            for i in range(4200):
                pub.put(codec.encode(reward_to_wire(0, 0.0, writer=f"forged-{i}", n=0)))
        with AdminClient(connect=daemon.endpoint) as admin:
            wait_until_count = time.monotonic() + 30
            while admin.info("flood")["counters"]["feedback"] < 4203:
                assert time.monotonic() < wait_until_count
                time.sleep(0.05)
            for v in (4.0, 5.0, 6.0):
                fb.send(v)
            assert fb.confirm(timeout=20) == 6
            assert fb.restreams == 1
            time.sleep(1.0)
            counters = admin.info("flood")["counters"]
    assert counters["feedback"] == 4206
    assert counters["rejected"] < 20  # one gap, not a storm
