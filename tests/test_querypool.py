"""The query pool: instances take turns, one instance never holds every thread, and a
full queue refuses at once."""

from __future__ import annotations

import threading

from fnc_service.daemon.querypool import QueryPool


def test_a_stuck_key_leaves_threads_for_the_others_and_its_queue_is_bounded():
    pool = QueryPool(threads=4, max_queued=5)
    pool.start()
    release = threading.Event()
    started = threading.Semaphore(0)
    done = threading.Event()

    def stuck() -> None:
        started.release()
        release.wait(10)

    try:
        for _ in range(5):
            assert pool.submit("stuck", stuck)
        for _ in range(pool.per_key):
            assert started.acquire(timeout=5)
        # per_key (2 of 4) threads are stuck; the rest of its jobs wait in its queue
        assert pool.per_key == 2 and pool.queued("stuck") == 3
        assert pool.submit("stuck", stuck) and pool.submit("stuck", stuck)
        assert not pool.submit("stuck", stuck)  # 5 queued: refused, nothing queued
        assert pool.submit("other", done.set)
        assert done.wait(5), "another key's job did not run beside a stuck key"
    finally:
        release.set()
        pool.close()
    assert pool.queued("stuck") == 0  # close ran everything queued
