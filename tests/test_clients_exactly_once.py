"""Exactly-once steps (issue 4): the agent's outbox + the daemon's durable_seq and dedup.

An agent streams 10,000 steps while the daemon is SIGKILLed and restarted at random
(seeded) moments, 5 times. Puts made while the daemon is down are lost by Zenoh; the
agent resends what the daemon had not made durable once it is back. The daemon's final
model must be byte-identical to a model fed the same steps without interruption.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path

import numpy as np
import pytest

from clients import AdminClient, AgentClient
from fnc_service.model import Cartographer
from fnc_service.storage.store import read_snapshot

M, N, K = 16, 4, 1
STEPS = 10_000
KILLS = 5


def _trace(seed: int):
    rng = np.random.default_rng(seed)
    for _ in range(STEPS):
        sensors = np.zeros(M)
        sensors[rng.choice(M, size=3, replace=False)] = rng.random(3).round(2)
        reward = [float(rng.normal()) if rng.random() < 0.7 else None]
        actions = np.zeros(N, dtype=int)
        actions[rng.integers(N)] = 1
        yield sensors, reward, actions


@pytest.mark.slow
def test_steps_are_applied_exactly_once_across_daemon_kills(daemon):
    with AdminClient(connect=daemon.endpoint) as admin:
        admin.create("robot", n_features=M, n_actions=N, n_rewards=K)
    rng = np.random.default_rng(2024)
    kill_at = sorted(rng.choice(np.arange(500, STEPS - 500), size=KILLS, replace=False).tolist())
    trace = list(_trace(seed=7))
    ref = Cartographer(n_features=M, n_actions=N, n_rewards=K)
    restarts: list[float] = []
    failure: list[BaseException] = []
    stop = threading.Event()

    # A generous outbox timeout: on a loaded 2-core machine a restart took up to 14 s.
    with AgentClient("robot", connect=daemon.endpoint, timeout=10, outbox_timeout=120) as agent:
        assert agent.exactly_once

        def killer() -> None:
            try:
                for point in kill_at:
                    # Kill at the chosen step, once the agent is back from the last outage
                    # (back-to-back kills would only test a daemon that is down).
                    while not (agent.next_seq >= point and agent.connected):
                        if stop.wait(0.005):
                            return
                    t0 = time.monotonic()
                    daemon.kill()  # SIGKILL: no snapshot, no goodbye
                    daemon.restart()  # same port and data directory; waits until ready
                    restarts.append(time.monotonic() - t0)
            except BaseException as exc:  # reported by the main thread
                failure.append(exc)

        thread = threading.Thread(target=killer, name="killer", daemon=True)
        thread.start()
        try:
            for t, (s, r, a) in enumerate(trace):
                if t % 3 == 0:  # exercise act-only messages too
                    agent.observe(s, r)
                    agent.act(a)
                else:
                    agent.step(s, r, a)
                ref.observe(s, r)
                ref.act(a)
                if t % 50 == 0:
                    time.sleep(0.002)  # ~10 s of streaming, so the kills land mid-stream
            thread.join(timeout=180)
        finally:
            stop.set()
            thread.join(timeout=60)
        assert not failure, failure
        assert len(restarts) == KILLS
        info = agent.flush(timeout=30)
        resent = agent.resends

    lost = STEPS - info["model_steps"] if info["model_steps"] < STEPS else 0
    duplicated = info["model_steps"] - STEPS if info["model_steps"] > STEPS else 0
    print(
        f"\nexactly-once: {STEPS} steps, {KILLS} SIGKILL+restart (each {min(restarts):.2f}-"
        f"{max(restarts):.2f} s), {resent} messages resent, lost {lost}, duplicated {duplicated}"
    )
    assert (lost, duplicated) == (0, 0)
    assert info["seq"] == STEPS - 1 and info["pending"] is False
    assert resent > 0  # the outages did cost puts, and the outbox made up for them

    with AdminClient(connect=daemon.endpoint) as admin:
        [record] = admin.snapshot("robot")
    blob, meta = read_snapshot(Path(record["path"]), record["generation"])
    assert meta["seq"] == STEPS - 1
    assert blob == ref.to_bytes()
