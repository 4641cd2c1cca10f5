"""Seeded step streams sent to a real daemon, and the in-process model they should build."""

from __future__ import annotations

import numpy as np
import zenoh

from fnc_service.model import Cartographer
from protocol import codec
from protocol.messages import step_to_wire

from .wire import step_publisher

__all__ = ["stream", "reference", "assert_predicts_like"]


def stream(
    session: zenoh.Session, name: str, start: int, n: int, seed: int, *, m: int, n_actions: int
) -> list:
    """Publish steps ``start .. start+n-1`` (sensors, one reward, actions); returns them."""
    rng = np.random.default_rng(seed)
    pub = step_publisher(session, name)
    sent = []
    for seq in range(start, start + n):
        s = rng.random(m).round(4)
        r = [float(rng.normal())]
        a = (rng.random(n_actions) < 0.5).astype(float)
        pub.put(codec.encode(step_to_wire(seq, s, r, a)))
        sent.append((s, r, a))
    pub.undeclare()
    return sent


def reference(trace: list, *, m: int, n_actions: int, n_rewards: int = 1) -> Cartographer:
    """A default Cartographer fed ``trace`` in-process."""
    model = Cartographer(n_features=m, n_actions=n_actions, n_rewards=n_rewards)
    for s, r, a in trace:
        model.observe(s, r)
        model.act(a)
    return model


def assert_predicts_like(reply: dict, model: Cartographer) -> None:
    """A predict reply equals ``model.predict()`` bit for bit."""
    p = model.predict()
    np.testing.assert_array_equal(np.array(reply["rewards"]), p.rewards)
    np.testing.assert_array_equal(np.array(reply["uncertainties"]), p.uncertainties)
    np.testing.assert_array_equal(np.array(reply["outcomes"]), p.outcomes)
