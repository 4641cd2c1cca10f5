"""The step intake (``fnc_service.daemon.intake.StepIntake``): messages reach the
service in arrival order, one judgment at a time; a lone message is judged on its
caller's thread, a burst is queued and handed over in groups; a full queue holds the
callers back (nothing dropped); close hands over what was queued; a failing handler
does not end the intake. (Through a real daemon: ``tests/test_fast_lane.py``.)"""

from __future__ import annotations

import threading
import time

from fnc_service.daemon import intake as intake_mod
from fnc_service.daemon.intake import StepIntake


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
