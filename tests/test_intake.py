"""The step intake (``fnc_service.daemon.intake``): messages reach the service in arrival
order, one judgment at a time. ``StepIntake`` (routed subscribers' callbacks): a lone
message is judged on its caller's thread, a burst is queued and handed over in groups; a
full queue holds the callers back (nothing dropped); close hands over what was queued; a
failing handler does not end the intake. ``StepDrain`` (the subscriber on every name),
over real Zenoh sessions on a loopback port: a lone message alone, a flood in order in
groups, a full handler holds a BLOCK publisher back, a failing handler does not end it.
(Through a real daemon: ``tests/test_fast_lane.py``.)"""

from __future__ import annotations

import contextlib
import json
import threading
import time

from support.daemon import client_config, free_port

from fnc_service.daemon import intake as intake_mod
from fnc_service.daemon.intake import StepDrain, StepIntake


class Recorder:
    def __init__(self, delay: float = 0.0, fail_on: object = None) -> None:
        self.seen: list[object] = []
        self.groups: list[int] = []
        self.threads: set[str] = set()
        self.by_thread: list[str] = []
        self.delay = delay
        self.fail_on = fail_on
        self.inside = 0
        self.overlaps = 0
        self.lock = threading.Lock()

    def __call__(self, samples: list) -> None:
        with self.lock:
            self.inside += 1
            if self.inside > 1:
                self.overlaps += 1
        try:
            self.threads.add(threading.current_thread().name)
            self.by_thread.append(threading.current_thread().name)
            if self.delay:
                time.sleep(self.delay)
            self.groups.append(len(samples))
            self.seen.extend(samples)
            if self.fail_on in samples:
                raise RuntimeError("handler failure (test)")
        finally:
            with self.lock:
                self.inside -= 1


def _wait(pred, timeout=10.0):
    deadline = time.monotonic() + timeout
    while not pred():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.001)


def test_a_lone_message_is_judged_on_its_callers_thread():
    rec = Recorder()
    intake = StepIntake(rec, max_group=lambda: 256, size_of=lambda s: 0)
    try:
        for i in range(5):
            intake.put(i)
            time.sleep(0.01)  # far apart: each alone
        assert rec.seen == list(range(5)) and rec.groups == [1] * 5
        assert rec.threads == {threading.current_thread().name}
    finally:
        intake.close()


def test_a_burst_is_handed_over_in_groups_in_order_and_never_judged_twice_at_once():
    rec = Recorder(delay=0.002)  # slower than the callers: a backlog builds up
    intake = StepIntake(rec, max_group=lambda: 50, size_of=lambda s: 0)
    try:
        callers = []
        for t in range(3):  # three subscriber threads, each with its own ordered stream

            def stream(t=t):
                for i in range(300):
                    intake.put((t, i))

            callers.append(threading.Thread(target=stream))
        for c in callers:
            c.start()
        for c in callers:
            c.join()
        _wait(lambda: len(rec.seen) == 900)
        for t in range(3):
            assert [i for (u, i) in rec.seen if u == t] == list(range(300))
        assert rec.overlaps == 0
        assert max(rec.groups) > 1 and max(rec.groups) <= 50
        assert "fnc-intake" in rec.threads
    finally:
        intake.close()


def _stuck_intake(rec: Recorder, gate: threading.Event, **kwargs) -> StepIntake:
    """An intake whose thread is stuck until ``gate`` is set: what is queued stays."""

    def slow(samples):
        if threading.current_thread().name == "fnc-intake":
            gate.wait(10)
        rec(samples)

    return StepIntake(slow, **kwargs)


def test_a_full_queue_holds_the_callers_back_and_loses_nothing(monkeypatch):
    monkeypatch.setattr(intake_mod, "QUEUE_LIMIT", 8)
    gate = threading.Event()
    rec = Recorder()
    intake = _stuck_intake(rec, gate, max_group=lambda: 4, size_of=lambda s: 0)
    done = threading.Event()
    try:

        def flood():
            for i in range(40):
                intake.put(i)
            done.set()

        th = threading.Thread(target=flood)
        th.start()
        time.sleep(0.3)
        assert not done.is_set()  # held back: the handler is stuck, the queue full
        assert intake.pending() == 8
        gate.set()
        th.join(10)
        _wait(lambda: len(rec.seen) == 40)
        assert rec.seen == list(range(40))
    finally:
        gate.set()
        intake.close()


def test_close_hands_over_what_was_queued_and_a_failing_handler_does_not_end_the_intake():
    rec = Recorder(delay=0.001, fail_on=3)
    intake = StepIntake(rec, max_group=lambda: 256, size_of=lambda s: 0)
    for i in range(200):
        intake.put(i)
    intake.close()
    assert rec.seen == list(range(200))  # the failure on 3 did not stop the rest
    intake.put(999)  # after close: dropped (the service stopped taking messages first)
    assert 999 not in rec.seen


def test_lone_messages_that_follow_each_other_closely_are_not_queued_each_time():
    """A lock-step agent sends its act right after its observation was judged (the
    reply went out), then nothing until the next decision: pairs of messages close
    together, no stream. The first such pair costs a thread hop; then, for
    DIRECT_AFTER_ALONE messages, they are judged directly on the caller's thread."""
    rec = Recorder()
    intake = StepIntake(rec, max_group=lambda: 256, size_of=lambda s: 0)
    try:
        for i in range(0, 300, 2):
            intake.put(i)  # the observation
            _wait(lambda i=i: len(rec.seen) == i + 1)
            intake.put(i + 1)  # the act, at once
            _wait(lambda i=i: len(rec.seen) == i + 2)
            time.sleep(0.001)  # the agent's next decision
        assert rec.seen == list(range(300))
        me = threading.current_thread().name
        assert sum(1 for name in rec.by_thread if name == me) >= 280  # judged directly
    finally:
        intake.close()


def test_a_stream_keeps_being_queued_while_the_intake_thread_keeps_up():
    """A stream the intake thread keeps up with (it often finds one message queued) is
    still a stream: its messages keep being queued, not judged directly."""
    rec = Recorder()
    intake = StepIntake(rec, max_group=lambda: 256, size_of=lambda s: 0)
    try:
        for i in range(2000):
            intake.put(i)
            if i % 50 == 0:
                time.sleep(0.00005)  # short pauses: the intake thread catches up
        _wait(lambda: len(rec.seen) == 2000)
        assert rec.seen == list(range(2000))
        me = threading.current_thread().name
        assert sum(1 for name in rec.by_thread if name == me) < 200
    finally:
        intake.close()


def test_the_queue_is_bounded_by_payload_bytes_too(monkeypatch):
    monkeypatch.setattr(intake_mod, "QUEUE_BYTES", 100)
    gate = threading.Event()
    rec = Recorder()
    sizes = {i: 30 for i in range(20)}
    sizes[20] = 1000  # larger than the bound: goes in alone once the queue is empty
    intake = _stuck_intake(rec, gate, max_group=lambda: 256, size_of=lambda s: sizes[s])
    try:
        th = threading.Thread(target=lambda: [intake.put(i) for i in range(21)])
        th.start()
        time.sleep(0.3)
        assert intake.pending() == 3  # 3 x 30 bytes fit in 100, the 4th waits
        gate.set()
        th.join(10)
        _wait(lambda: len(rec.seen) == 21)
        assert rec.seen == list(range(21))
    finally:
        gate.set()
        intake.close()


# ---------------------------------------------------------------- StepDrain (real Zenoh)
@contextlib.contextmanager
def _sessions():
    """A listening session (as the service's) and a client connected to it, loopback."""
    import zenoh

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    listen = zenoh.Config()
    listen.insert_json5("listen/endpoints", json.dumps([endpoint]))
    listen.insert_json5("scouting/multicast/enabled", "false")
    server = zenoh.open(listen)
    try:
        client = zenoh.open(client_config(endpoint))
        try:
            yield server, client
        finally:
            client.close()
    finally:
        server.close()


def _publisher(session, key: str):
    import zenoh

    pub = session.declare_publisher(
        key,
        congestion_control=zenoh.CongestionControl.BLOCK,
        reliability=zenoh.Reliability.RELIABLE,
    )
    _wait(lambda: pub.matching_status.matching)
    return pub


def _payloads(samples: list) -> list[int]:
    return [int(s.payload.to_bytes().split(b" ", 1)[0]) for s in samples]


class _Drained(Recorder):
    def __call__(self, samples: list) -> None:
        super().__call__(_payloads(samples))


def test_the_drain_hands_a_lone_message_over_alone_and_a_flood_in_order_in_groups():
    with _sessions() as (server, client):
        rec = _Drained(delay=0.0)
        drain = StepDrain(server, "t/*/step", rec, max_group=lambda: 64)
        try:
            pub = _publisher(client, "t/a/step")
            pub.put(b"0")
            _wait(lambda: rec.seen == [0])
            assert rec.groups == [1]
            rec.delay = 0.002  # slower than the flood: messages wait in the handler
            for i in range(1, 3001):
                pub.put(str(i).encode())
            _wait(lambda: len(rec.seen) == 3001, timeout=60)
            assert rec.seen == list(range(3001))  # nothing lost, nothing reordered
            assert max(rec.groups) > 1 and max(rec.groups) <= 64
            assert rec.overlaps == 0 and rec.threads == {"fnc-step-drain"}
        finally:
            drain.undeclare()
            drain.join()
        assert not drain._thread.is_alive()


def test_a_full_drain_holds_a_block_publisher_back_and_loses_nothing():
    """More messages than the handler's slots while the handler is stuck: the
    publisher waits (BLOCK), every message arrives once the handler goes on."""
    with _sessions() as (server, client):
        gate = threading.Event()
        rec = _Drained()
        first = threading.Event()

        def handle(samples):
            first.set()
            gate.wait(30)
            rec(samples)

        drain = StepDrain(server, "t/*/step", handle, max_group=lambda: 256)
        try:
            pub = _publisher(client, "t/a/step")
            # 8 KB each: far more than the slots, the link's queues and the sockets hold
            n = intake_mod.DRAIN_SLOTS * 16
            pad = b" " + b"x" * 8192
            done = threading.Event()

            def flood():
                for i in range(n):
                    pub.put(str(i).encode() + pad)
                done.set()

            sender = threading.Thread(target=flood)
            sender.start()
            assert first.wait(10)
            time.sleep(0.5)
            assert not done.is_set()  # held back while the handler is stuck
            gate.set()
            sender.join(60)
            _wait(lambda: len(rec.seen) == n, timeout=60)
            assert rec.seen == list(range(n))
        finally:
            gate.set()
            drain.undeclare()
            drain.join()


def test_a_failing_handler_does_not_end_the_drain_and_undeclare_ends_its_thread():
    with _sessions() as (server, client):
        rec = _Drained(fail_on=1)
        drain = StepDrain(server, "t/*/step", rec, max_group=lambda: 256)
        pub = _publisher(client, "t/a/step")
        for i in range(3):
            pub.put(str(i).encode())
            time.sleep(0.05)  # apart: one group each, the second fails
        _wait(lambda: len(rec.seen) == 3)
        assert rec.seen == [0, 1, 2]
        drain.undeclare()
        drain.join(10)
        assert not drain._thread.is_alive()
        pub.put(b"3")  # undeclared: nobody takes it
        time.sleep(0.2)
        assert rec.seen == [0, 1, 2]


def test_a_drained_group_is_bounded_by_payload_bytes_too():
    """Large messages waiting together are not all taken at once: the handler copies
    what it gets, so a group stops once QUEUE_BYTES of payload are in it."""
    with _sessions() as (server, client):
        gate = threading.Event()
        sizes: list[tuple[int, int]] = []  # (messages, payload bytes) per group
        seen: list[int] = []

        def handle(samples):
            gate.wait(30)
            sizes.append((len(samples), sum(len(s.payload) for s in samples)))
            seen.extend(_payloads(samples))

        drain = StepDrain(server, "t/*/step", handle, max_group=lambda: 256)
        try:
            pub = _publisher(client, "t/a/step")
            big = b" " + b"x" * (1 << 20)  # 1 MiB each: 48 of them wait at once
            for i in range(48):
                pub.put(str(i).encode() + big)
            time.sleep(0.5)
            gate.set()
            _wait(lambda: len(seen) == 48, timeout=60)
            assert seen == list(range(48))
            cap = intake_mod.QUEUE_BYTES + len(big) + 8
            assert all(b <= cap for _, b in sizes), sizes
            assert max(n for n, _ in sizes) > 1  # still taken together, up to the cap
        finally:
            gate.set()
            drain.undeclare()
            drain.join()


def test_the_drains_queue_holds_at_most_drain_bytes_of_the_largest_messages():
    slots = intake_mod.drain_slots
    assert slots(4 << 20) == intake_mod.DRAIN_BYTES // (4 << 20) == 64  # the default cap
    assert slots(200) == intake_mod.DRAIN_SLOTS  # small messages: every slot
    assert slots(1 << 30) == 8  # never fewer than 8
    for cap in (64, 1 << 16, 3 << 20, 16 << 20, 64 << 20):
        assert 8 <= slots(cap) <= intake_mod.DRAIN_SLOTS
        assert slots(cap) == 8 or slots(cap) * cap <= intake_mod.DRAIN_BYTES
