"""Predict queries that wait for ``min_seq``: parked here, answered from one thread.

A queryable callback must not block, so a predict whose ``min_seq`` has not been
observed yet is parked with its ``zenoh.Query``; the query may be answered later from
another thread. The instance wakes this thread when its seq advances::

    w = Waiters(answer=..., expire=..., seq_of=..., max_parked=10_000,
                max_per_instance=1_000)
    w.start()
    w.park(Parked(name, min_seq, deadline, query, request))  # raises TooLargeError if full
    w.notify(name, seq)                                      # from the step intake
    w.close()                                                # answers every parked query

Parked queries are indexed per instance by ``min_seq`` (a heap) and globally by
deadline (a heap), so a step costs a dict lookup and a comparison unless it reaches the
smallest ``min_seq`` parked on its instance, however many queries are parked. Two
limits keep one client from taking every slot: per instance and for the service; a
refusal is ``too_large`` naming the limit.
"""

from __future__ import annotations

import heapq
import itertools
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from protocol.errors import TooLargeError

__all__ = ["Waiters", "Parked"]

log = logging.getLogger("fnc_service.daemon.waiters")


@dataclass(eq=False)
class Parked:
    name: str
    min_seq: int
    deadline: float  # time.monotonic()
    query: Any
    request: Any
    extra: dict = field(default_factory=dict)
    #: 0 parked, 1 taken by the waiter thread, 2 finished. A heap entry whose query is
    #: not parked is stale and skipped (each query sits in two heaps).
    state: int = 0


class Waiters:
    """Parked predict queries. ``answer(p) -> bool`` replies if ready (True = done);
    ``expire(p)`` replies ``not_ready``; both are called on the waiter thread, and
    ``answer`` also on the thread that calls :meth:`notify`.
    ``seq_of(name)`` is the instance's last observed seq (None: none, or no instance)."""

    def __init__(
        self,
        *,
        answer: Callable[[Parked], bool],
        expire: Callable[[Parked], None],
        seq_of: Callable[[str], int | None],
        max_parked: int = 10_000,
        max_per_instance: int = 1_000,
    ) -> None:
        self._answer = answer
        self._expire = expire
        self._seq_of = seq_of
        self.max_parked = max_parked
        self.max_per_instance = max_per_instance
        self._cond = threading.Condition()
        self._tie = itertools.count()
        self._by_name: dict[str, list[tuple[int, int, Parked]]] = {}
        self._live: dict[str, int] = {}  # parked (state 0) per instance
        # Smallest min_seq parked per instance: read without the lock by notify().
        self._head: dict[str, int] = {}
        self._by_deadline: list[tuple[float, int, Parked]] = []
        self._count = 0
        self._dirty: set[str] = set()
        self._closing = False
        self._thread = threading.Thread(target=self._run, name="fnc-waiters", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def __len__(self) -> int:
        return self._count

    def parked(self, name: str) -> int:
        return self._live.get(name, 0)

    def park(self, p: Parked) -> bool:
        """Park a query. False if closing (caller answers at once); TooLargeError (nothing
        parked) when the instance or the service has its limit of parked queries."""
        with self._cond:
            if self._closing:
                return False
            n = self._live.get(p.name, 0)
            if n >= self.max_per_instance:
                raise TooLargeError(
                    f"predicts waiting for min_seq on instance {p.name!r} "
                    f"(limits.max_parked_per_instance)",
                    self.max_per_instance,
                    n + 1,
                )
            if self._count >= self.max_parked:
                raise TooLargeError(
                    "predicts waiting for min_seq on this service (limits.max_parked)",
                    self.max_parked,
                    self._count + 1,
                )
            self._push(p)
            # The seq may have advanced between the caller's check and now.
            self._dirty.add(p.name)
            self._cond.notify()
        return True

    def _push(self, p: Parked) -> None:
        # Lock held.
        p.state = 0
        tie = next(self._tie)
        heap = self._by_name.setdefault(p.name, [])
        heapq.heappush(heap, (p.min_seq, tie, p))
        self._head[p.name] = heap[0][0]
        heapq.heappush(self._by_deadline, (p.deadline, tie, p))
        self._live[p.name] = self._live.get(p.name, 0) + 1
        self._count += 1

    def _take(self, p: Parked) -> None:
        # Lock held: parked -> taken.
        p.state = 1
        self._count -= 1
        n = self._live[p.name] - 1
        if n:
            self._live[p.name] = n
        else:
            del self._live[p.name]

    def notify(self, name: str, seq: int | None) -> None:
        """Step ``seq`` of ``name`` was observed. Cheap unless a query parked on ``name``
        waits for a seq this low: it runs once per accepted step. The queries it makes
        ready are answered here, on the caller's thread (``answer`` only hands each to
        the query pool), rather than by waking the waiter thread: one thread hop less
        between a step and the predict that waited for it."""
        head = self._head.get(name)
        if head is None or seq is None or seq < head:
            return
        with self._cond:
            if self._closing:  # close() answers everything from the waiter thread
                return
            ready = self._take_ready(name)
        if ready:
            self._settle(ready, [], closing=False)

    def _fix_head(self, name: str) -> None:
        # Lock held: drop stale entries from the top; keep _head true.
        heap = self._by_name.get(name)
        while heap and heap[0][2].state != 0:
            heapq.heappop(heap)
        if heap:
            self._head[name] = heap[0][0]
            if len(heap) > 64 and len(heap) > 2 * self._live.get(name, 0):
                heap[:] = [e for e in heap if e[2].state == 0]
                heapq.heapify(heap)
        else:
            self._by_name.pop(name, None)
            self._head.pop(name, None)

    def _take_ready(self, name: str) -> list[Parked]:
        # Lock held: take the parked queries of ``name`` whose min_seq is reached.
        heap = self._by_name.get(name)
        if not heap:
            return []
        seq = self._seq_of(name)
        out = []
        while heap and seq is not None and heap[0][0] <= seq:
            p = heapq.heappop(heap)[2]
            if p.state == 0:
                self._take(p)
                out.append(p)
        self._fix_head(name)
        return out

    def _take_expired(self, now: float, closing: bool) -> list[Parked]:
        # Lock held.
        out = []
        dl = self._by_deadline
        while dl and (closing or dl[0][0] <= now or dl[0][2].state != 0):
            p = heapq.heappop(dl)[2]
            if p.state == 0:
                self._take(p)
                out.append(p)
        for name in {p.name for p in out}:
            self._fix_head(name)
        if len(dl) > 2 * self._count + 1024:
            self._by_deadline = [e for e in dl if e[2].state == 0]
            heapq.heapify(self._by_deadline)
        return out

    def _run(self) -> None:
        while True:
            with self._cond:
                while not self._closing and not self._dirty:
                    dl = self._by_deadline
                    while dl and dl[0][2].state != 0:
                        heapq.heappop(dl)
                    if dl:
                        timeout = dl[0][0] - time.monotonic()
                        if timeout <= 0:
                            break
                        self._cond.wait(timeout)
                    else:
                        self._cond.wait()
                dirty, self._dirty = self._dirty, set()
                closing = self._closing
                ready = [p for name in sorted(dirty) for p in self._take_ready(name)]
                expired = self._take_expired(time.monotonic(), closing)
            self._settle(ready, expired, closing=closing)
            if closing:
                with self._cond:
                    if self._count == 0:
                        return

    def _settle(self, ready: list[Parked], expired: list[Parked], *, closing: bool) -> None:
        """Answer the taken queries (lock not held): ``ready`` ones whose seq was reached
        (parked again if ``answer`` says not yet), ``expired`` ones with ``not_ready``."""
        again: list[Parked] = []
        now = time.monotonic()
        for p in ready:
            try:
                if self._answer(p):
                    pass
                elif closing or p.deadline <= now:
                    self._expire(p)
                else:
                    again.append(p)
            except Exception:  # one broken reply must not stop the others
                log.exception("answering a parked predict failed")
        for p in expired:
            try:
                self._expire(p)
            except Exception:
                log.exception("expiring a parked predict failed")
        with self._cond:
            for p in ready + expired:
                p.state = 2
            late = again if self._closing and not closing else []
            for p in [] if late else again:  # not ready after all: park it again
                self._push(p)
            if again:
                self._cond.notify()  # the waiter thread keeps their deadlines
        for p in late:  # close() began meanwhile: the waiter thread may be gone
            try:
                self._expire(p)
            except Exception:
                log.exception("expiring a parked predict failed")
            p.state = 2

    def close(self) -> None:
        """Answer (or expire) every parked query and stop the thread."""
        with self._cond:
            self._closing = True
            self._cond.notify()
        if self._thread.is_alive():
            self._thread.join(timeout=10)
