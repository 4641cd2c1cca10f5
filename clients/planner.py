"""A reference planner for FNC predictions: one-step lookahead plus curiosity.

The paper leaves planning to the user (section 4); this is a sound default. Pure
numpy, no Zenoh: feed it any object with ``rewards`` and ``uncertainties`` arrays of
N+2 entries (a :class:`~clients.planner_client.Prediction`, say).

For each candidate action ``j`` (the N real actions, and "no action" = the model's
do-nothing column ``N`` unless ``allow_nothing=False``) the score is::

    score_j = Q_j + curiosity * delta_j

with ``Q_j`` the predicted reward (eq 12) and ``delta_j = max_i s_i / (1 + n_ij)`` the
uncertainty (eq 9-10), which is 1 for an action never tried in the active features and
falls as ``1/(1+n)``: an optimistic bonus, like UCB with FNC's own count. With
probability ``epsilon`` a uniformly random candidate is taken instead (keeps exploring
in a world that changes). Ties (scores within ``tie_tolerance``) are broken uniformly
at random, so an untrained model does not always pick action 0. Every random choice
comes from the planner's own seeded ``numpy.random.Generator``.

::

    planner = CuriousPlanner(curiosity=0.5, epsilon=0.05, seed=1)
    actions = planner.choose(prediction)    # N values 0/1: one action, or all zeros
"""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["CuriousPlanner"]


class CuriousPlanner:
    """Greedy one-step lookahead on ``Q_j + curiosity * delta_j`` with epsilon exploration."""

    def __init__(
        self,
        *,
        curiosity: float = 0.5,
        epsilon: float = 0.0,
        allow_nothing: bool = True,
        tie_tolerance: float = 1e-12,
        seed: int | np.random.Generator | None = None,
    ) -> None:
        if not (np.isfinite(curiosity) and curiosity >= 0):
            raise ValueError(f"curiosity: expected a finite number >= 0, got {curiosity!r}")
        if not (0.0 <= epsilon <= 1.0):
            raise ValueError(f"epsilon: expected a probability in [0, 1], got {epsilon!r}")
        if not (np.isfinite(tie_tolerance) and tie_tolerance >= 0):
            raise ValueError(f"tie_tolerance: expected a number >= 0, got {tie_tolerance!r}")
        self.curiosity = float(curiosity)
        self.epsilon = float(epsilon)
        self.allow_nothing = bool(allow_nothing)
        self.tie_tolerance = float(tie_tolerance)
        self.rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
        #: Index of the last choice (N means "no action"), for logging.
        self.last_choice: int | None = None

    def scores(self, rewards: Any, uncertainties: Any) -> np.ndarray:
        """The candidates' scores: N real actions, then do-nothing if allowed."""
        q = np.asarray(rewards, dtype=np.float64)
        d = np.asarray(uncertainties, dtype=np.float64)
        if q.ndim != 1 or q.shape != d.shape or q.shape[0] < 3:
            raise ValueError(
                f"rewards {q.shape} and uncertainties {d.shape}: expected two arrays of N+2 "
                "entries with N >= 1"
            )
        if not (np.isfinite(q).all() and np.isfinite(d).all()):
            raise ValueError("rewards and uncertainties must be finite")
        n = q.shape[0] - 2
        stop = n + 1 if self.allow_nothing else n
        return q[:stop] + self.curiosity * d[:stop]

    def choose_index(self, prediction: Any) -> int:
        """The chosen candidate: ``0..N-1`` a real action, ``N`` no action."""
        s = self.scores(prediction.rewards, prediction.uncertainties)
        if self.epsilon > 0 and self.rng.random() < self.epsilon:
            j = int(self.rng.integers(s.shape[0]))
        else:
            best = np.flatnonzero(s >= s.max() - self.tie_tolerance)
            j = int(best[0]) if best.shape[0] == 1 else int(self.rng.choice(best))
        self.last_choice = j
        return j

    def choose(self, prediction: Any) -> np.ndarray:
        """The N-length 0/1 action vector: one action set, or none for "no action"."""
        j = self.choose_index(prediction)
        n = np.asarray(prediction.rewards).shape[0] - 2
        actions = np.zeros(n, dtype=np.int64)
        if j < n:
            actions[j] = 1
        return actions
