"""Waiters on their own: who answers a parked predict, when, and on which thread."""

from __future__ import annotations

import threading
import time

import pytest

from fnc_service.daemon.waiters import Parked, Waiters
from protocol.errors import TooLargeError


class World:
    """Instance seqs and a log of what was answered, expired and on which thread."""

    def __init__(self) -> None:
        self.seq: dict[str, int | None] = {}
        self.answered: list[tuple[str, int, str]] = []
        self.expired: list[tuple[str, int, str]] = []
        self.done = threading.Condition()

    def answer(self, p: Parked) -> bool:
        seq = self.seq.get(p.name)
        if seq is None or seq < p.min_seq:
            return False
        with self.done:
            self.answered.append((p.name, p.min_seq, threading.current_thread().name))
            self.done.notify_all()
        return True

    def expire(self, p: Parked) -> None:
        with self.done:
            self.expired.append((p.name, p.min_seq, threading.current_thread().name))
            self.done.notify_all()

    def wait_for(self, pred, timeout: float = 5.0) -> None:
        with self.done:
            assert self.done.wait_for(pred, timeout), (self.answered, self.expired)


@pytest.fixture
def world():
    w = World()
    waiters = Waiters(answer=w.answer, expire=w.expire, seq_of=w.seq.get, max_per_instance=3)
    waiters.start()
    yield w, waiters
    waiters.close()


def _park(waiters: Waiters, name: str, min_seq: int, wait_s: float = 10.0) -> Parked:
    p = Parked(name, min_seq, time.monotonic() + wait_s, query=None, request=None)
    assert waiters.park(p)
    return p


def test_a_step_answers_the_queries_it_reaches_on_its_own_thread(world):
    w, waiters = world
    _park(waiters, "a", 5)
    _park(waiters, "a", 7)
    _park(waiters, "b", 5)
    w.seq["a"] = 5
    waiters.notify("a", 5)  # the step intake's call: returns with the answer handed over
    me = threading.current_thread().name
    assert w.answered == [("a", 5, me)]
    assert waiters.parked("a") == 1 and waiters.parked("b") == 1 and len(waiters) == 2
    waiters.notify("a", 6)  # below the lowest min_seq parked: nothing happens
    assert len(w.answered) == 1
    w.seq["a"] = 9
    waiters.notify("a", 9)
    assert w.answered[-1] == ("a", 7, me) and waiters.parked("a") == 0


def test_a_query_parked_after_its_step_came_is_answered_by_the_waiter_thread(world):
    w, waiters = world
    w.seq["a"] = 4  # the step came between the caller's check and park()
    _park(waiters, "a", 4)
    w.wait_for(lambda: w.answered)
    assert w.answered == [("a", 4, "fnc-waiters")]


def test_deadlines_expire_on_the_waiter_thread_and_close_answers_the_rest(world):
    w, waiters = world
    _park(waiters, "a", 50, wait_s=0.05)
    _park(waiters, "b", 50, wait_s=60)
    w.wait_for(lambda: w.expired)
    assert w.expired == [("a", 50, "fnc-waiters")] and waiters.parked("b") == 1
    waiters.close()
    assert [e[:2] for e in w.expired] == [("a", 50), ("b", 50)] and len(waiters) == 0


def test_the_per_instance_limit_refuses_and_parks_nothing(world):
    _, waiters = world
    for seq in range(3):
        _park(waiters, "a", 100 + seq)
    with pytest.raises(TooLargeError, match="max_parked_per_instance"):
        waiters.park(Parked("a", 200, time.monotonic() + 10, None, None))
    assert waiters.parked("a") == 3
    _park(waiters, "b", 1)  # another instance still has room


def test_steps_racing_parks_from_many_threads_answer_every_query_once(world):
    w, waiters = world
    names = [f"i{k}" for k in range(4)]
    for name in names:
        w.seq[name] = -1
    waiters.max_per_instance = 10_000
    per = 300

    def parker(name: str) -> None:
        for seq in range(per):
            _park(waiters, name, seq)

    def stepper(name: str) -> None:
        for seq in range(per):
            w.seq[name] = seq
            waiters.notify(name, seq)

    threads = [threading.Thread(target=f, args=(n,)) for n in names for f in (parker, stepper)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    w.wait_for(lambda: len(w.answered) == len(names) * per)
    assert sorted(a[:2] for a in w.answered) == sorted((n, s) for n in names for s in range(per))
    assert not w.expired and len(waiters) == 0
