"""Answering queries off the Zenoh callback thread, fairly across instances.

One Python thread serves every query of a declared queryable, and ``Query.reply`` can
wait on the querier's transport (a client that stops reading its socket). So the
queryable callback only queues the work here; a few worker threads run it, taking
instances in turn (round robin), each instance on at most ``per_key`` workers at once,
so one instance's slow or stuck replies cannot occupy every worker::

    pool = QueryPool(threads=4, max_queued=1000); pool.start()
    if not pool.submit("a", lambda: answer(query)):   # False: "a" has max_queued waiting
        refuse(query)
    pool.close()                                        # runs what is queued, then stops
"""

from __future__ import annotations

import logging
import threading
from collections import deque
from collections.abc import Callable

__all__ = ["QueryPool"]

log = logging.getLogger("fnc_service.daemon.querypool")


class QueryPool:
    """Per-key FIFO queues served round robin by ``threads`` workers."""

    def __init__(
        self, *, threads: int = 4, max_queued: int = 1000, per_key: int | None = None
    ) -> None:
        if threads < 1 or max_queued < 1:
            raise ValueError("threads and max_queued must be >= 1")
        self.threads = threads
        self.max_queued = max_queued
        # Leave at least one worker for the other instances whenever there are two.
        self.per_key = per_key if per_key is not None else max(1, threads // 2)
        self._cond = threading.Condition()
        self._queues: dict[str, deque[Callable[[], None]]] = {}
        self._running: dict[str, int] = {}
        self._turns: deque[str] = deque()  # keys with queued work and a free worker slot
        self._in_turns: set[str] = set()
        self._closing = False
        self._workers = [
            threading.Thread(target=self._run, name=f"fnc-query-{i}", daemon=True)
            for i in range(threads)
        ]

    def start(self) -> None:
        for t in self._workers:
            t.start()

    @property
    def closing(self) -> bool:
        return self._closing

    def queued(self, key: str) -> int:
        q = self._queues.get(key)
        return 0 if q is None else len(q)

    def idle(self, key: str) -> bool:
        """Nothing of ``key`` is queued or running (a racy read: for choosing to answer
        a cheap query on the caller's thread, where order against a job queued this
        very moment does not matter)."""
        return key not in self._queues and key not in self._running

    def submit(self, key: str, job: Callable[[], None]) -> bool:
        """Queue ``job`` under ``key``; False (nothing queued) if the key's queue is full
        or the pool is closing."""
        with self._cond:
            if self._closing:
                return False
            q = self._queues.get(key)
            if q is None:
                q = self._queues[key] = deque()
            if len(q) >= self.max_queued:
                return False
            q.append(job)
            self._offer(key)
        return True

    def _offer(self, key: str) -> None:
        # Lock held. Give the key a turn if it has work and may use one more worker.
        if (
            key not in self._in_turns
            and self._queues.get(key)
            and self._running.get(key, 0) < self.per_key
        ):
            self._turns.append(key)
            self._in_turns.add(key)
            self._cond.notify()

    def _run(self) -> None:
        while True:
            with self._cond:
                while not self._turns:
                    if self._closing and not any(self._queues.values()):
                        return
                    self._cond.wait(0.5 if self._closing else None)
                key = self._turns.popleft()
                self._in_turns.discard(key)
                q = self._queues[key]
                job = q.popleft()
                self._running[key] = self._running.get(key, 0) + 1
                self._offer(key)  # back of the line, if it still has work
            try:
                job()
            except Exception:  # a job reports its own errors; this is a bug
                log.exception("query job failed")
            with self._cond:
                n = self._running[key] - 1
                if n:
                    self._running[key] = n
                else:
                    del self._running[key]
                    if not self._queues.get(key):
                        self._queues.pop(key, None)
                self._offer(key)
                if self._closing:
                    self._cond.notify_all()

    def close(self, timeout: float = 10.0) -> None:
        """Run what is queued, then stop the workers (waits up to ``timeout`` for them)."""
        with self._cond:
            self._closing = True
            self._cond.notify_all()
        for t in self._workers:
            if t.is_alive():
                t.join(timeout)
