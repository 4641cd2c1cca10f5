"""The background fsync of journals under the ``interval`` policy.

One :class:`Flusher` is one thread that calls back each store whose deadline has come
(its interval fsync, or the check of a completion at its journal's tail). Its
owner starts and stops it: the daemon's registry shares one among all its stores (so 200
instances cost one thread) and stops it when it closes; a store given none runs its own,
started at its first need and stopped by :meth:`InstanceStore.close`. A store schedules
itself once per dirty interval (the first append after a sync), which keeps the
per-append cost to a flag check.
"""

from __future__ import annotations

import heapq
import itertools
import threading
import time
import weakref
from collections.abc import Callable

__all__ = ["Flusher"]


class Flusher:
    """Calls scheduled store methods when their deadline comes (see the module docstring).

    It holds them weakly: a store dropped without being closed is simply skipped."""

    def __init__(self, name: str = "fnc-journal-flusher") -> None:
        self._name = name
        self._cond = threading.Condition()
        self._heap: list[tuple[float, int, weakref.WeakMethod]] = []
        self._counter = itertools.count()
        self._thread: threading.Thread | None = None
        self._stopped = False

    @property
    def running(self) -> bool:
        return self._thread is not None and not self._stopped

    def start(self) -> None:
        """Start the thread (once; a stopped flusher stays stopped)."""
        with self._cond:
            if self._stopped:
                raise RuntimeError("flusher: stopped, cannot start again")
            if self._thread is None:
                self._thread = threading.Thread(target=self._run, name=self._name, daemon=True)
                self._thread.start()

    def stop(self, timeout: float = 10.0) -> None:
        """Stop the thread, then flush whatever was still scheduled, in this thread."""
        with self._cond:
            self._stopped = True
            thread = self._thread
            self._cond.notify_all()
        if thread is not None and thread is not threading.current_thread():
            thread.join(timeout)
        with self._cond:
            pending, self._heap = self._heap, []
        for _deadline, _n, ref in pending:
            _flush(ref)

    def schedule(self, method: Callable[[], object], deadline: float) -> bool:
        """Call the bound ``method`` at ``deadline`` (monotonic) in the flusher's thread;
        False if it is not running (the caller must then do the work itself)."""
        entry = (deadline, next(self._counter), weakref.WeakMethod(method))  # type: ignore[arg-type]
        with self._cond:
            if self._thread is None or self._stopped:
                return False
            heapq.heappush(self._heap, entry)
            if self._heap[0] is entry:
                self._cond.notify()
            return True

    def _run(self) -> None:
        while True:
            with self._cond:
                while not self._heap and not self._stopped:
                    self._cond.wait()
                if self._stopped:
                    return
                deadline, _, ref = self._heap[0]
                delay = deadline - time.monotonic()
                if delay > 0:
                    self._cond.wait(delay)
                    continue
                heapq.heappop(self._heap)
            _flush(ref)


def _flush(ref: weakref.WeakMethod) -> None:
    method = ref()
    if method is not None:
        try:
            method()
        except Exception:  # noqa: BLE001 - the store records its own failures
            pass
