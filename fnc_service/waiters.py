"""Predict queries that wait for ``min_seq``: parked here, answered from one thread.

A queryable callback must not block (one Python thread serves all queries of a
declared queryable), so a predict whose ``min_seq`` has not been observed yet is
parked with its ``zenoh.Query``; the query may be answered later from another
thread. The instance wakes this thread when its seq advances::

    w = Waiters(answer=..., expire=...); w.start()
    w.park(name, min_seq, deadline, query, request)   # from the queryable callback
    w.notify(name)                                    # from the step intake
    w.close()                                         # answers every parked query
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

__all__ = ["Waiters", "Parked"]

log = logging.getLogger("fnc_service.waiters")


@dataclass(eq=False)
class Parked:
    name: str
    min_seq: int
    deadline: float  # time.monotonic()
    query: Any
    request: Any
    extra: dict = field(default_factory=dict)


class Waiters:
    """Parked predict queries. ``answer(p) -> bool`` replies if ready (True = done);
    ``expire(p)`` replies ``not_ready``; both are called on the waiter thread."""

    def __init__(self, *, answer: Callable[[Parked], bool], expire: Callable[[Parked], None],
                 max_parked: int = 10_000) -> None:
        self._answer = answer
        self._expire = expire
        self.max_parked = max_parked
        self._cond = threading.Condition()
        self._parked: list[Parked] = []
        self._dirty: set[str] = set()
        self._closing = False
        self._thread = threading.Thread(target=self._run, name="fnc-waiters", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def __len__(self) -> int:
        return len(self._parked)

    def park(self, p: Parked) -> bool:
        """Park a query; False if too many are parked already (caller answers at once)."""
        with self._cond:
            if self._closing or len(self._parked) >= self.max_parked:
                return False
            self._parked.append(p)
            # The seq may have advanced between the caller's check and now.
            self._dirty.add(p.name)
            self._cond.notify()
        return True

    def notify(self, name: str) -> None:
        # Cheap when nobody waits: this runs once per accepted step.
        if not self._parked:
            return
        with self._cond:
            self._dirty.add(name)
            self._cond.notify()

    def _run(self) -> None:
        while True:
            with self._cond:
                while not self._closing:
                    if self._dirty:
                        break
                    if self._parked:
                        timeout = min(p.deadline for p in self._parked) - time.monotonic()
                        if timeout <= 0:
                            break
                        self._cond.wait(timeout)
                    else:
                        self._cond.wait()
                dirty, self._dirty = self._dirty, set()
                closing = self._closing
                now = time.monotonic()
                ready = [p for p in self._parked if p.name in dirty]
                expired = [p for p in self._parked if p.name not in dirty and
                           (closing or p.deadline <= now)]
            done: list[Parked] = []
            for p in ready:
                try:
                    if self._answer(p):
                        done.append(p)
                    elif closing or p.deadline <= now:
                        self._expire(p)
                        done.append(p)
                except Exception:  # one broken reply must not stop the others
                    log.exception("answering a parked predict failed")
                    done.append(p)
            for p in expired:
                try:
                    self._expire(p)
                except Exception:
                    log.exception("expiring a parked predict failed")
                done.append(p)
            with self._cond:
                gone = set(map(id, done))
                self._parked = [p for p in self._parked if id(p) not in gone]
                if closing and not self._parked:
                    return

    def close(self) -> None:
        """Answer (or expire) every parked query and stop the thread."""
        with self._cond:
            self._closing = True
            self._cond.notify()
        if self._thread.is_alive():
            self._thread.join(timeout=10)
