"""Planners for FNC predictions: :class:`Planner` (recommended) and :class:`CuriousPlanner`.

The paper leaves planning to the user (section 4). Both are pure numpy, no Zenoh: feed
them any object with ``rewards`` and ``uncertainties`` arrays of N+2 entries (and
``outcomes`` for :class:`Planner`), a :class:`~protocol.replies.Prediction` say.
:class:`Planner` (below) looks ahead through the predicted outcomes and is what an agent
should use; ``CuriousPlanner`` is the one-step planner it replaced, kept for one-step
worlds where outcomes are not worth their bytes. Figures: README, "Learning".

``CuriousPlanner``: for each candidate action ``j`` (the N real actions, and "no
action" = the model's do-nothing column ``N`` unless ``allow_nothing=False``) the
score is::

    score_j = Q_j + curiosity * delta_j

with ``Q_j`` the predicted reward (eq 12) and ``delta_j = max_i s_i / (1 + n_ij)`` the
uncertainty (eq 9-10), which is 1 for an action never tried in the active features and
falls as ``1/(1+n)``: an optimistic bonus, like UCB with FNC's own count. With
probability ``epsilon`` a uniformly random candidate is taken instead (keeps exploring
in a world that changes). Ties (scores within ``tie_tolerance``) are broken uniformly
at random, so an untrained model does not always pick action 0. Every random choice
comes from the planner's own seeded ``numpy.random.Generator``. Cost per decision over the
wire: one ``predict`` with ``outcomes=False`` (N+2 rewards and uncertainties).

::

    planner = Planner(seed=1)
    actions = planner.choose(prediction, sensors)   # prediction with outcomes

    planner = CuriousPlanner(curiosity=0.5, epsilon=0.05, seed=1)
    actions = planner.choose(prediction)    # N values 0/1: one action, or all zeros
"""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["CuriousPlanner", "Planner"]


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


class Planner:
    """The recommended planner: lookahead through predicted outcomes, plus UCB curiosity.

    What it is for: any agent whose N actions are alternatives (it takes exactly one
    each step, or "no action" when ``allow_nothing=True``), on an instance with default
    params, in bandits and in episodic worlds alike: it learns values of states from the
    model's own predictions, so reward that comes only at the end of a path (FrozenLake's
    goal) reaches the first steps of that path; and it re-explores an action left
    untried for long, so a world that changes (the best arm becoming the worst) is
    learned again. Construct it with ``seed=`` only; the other keywords are the settings
    measured in ``bench/bench_learning.py``.

    Each decision, from one prediction of the current trace (with ``outcomes``) and the
    sensors of the step (pass them: ``choose(prediction, sensors)``)::

        look_j  = gamma * ((1 - delta_j) * V(o_j) + delta_j * max(V))
        value_j = Q_j + look_j
        score_j = value_j + bonus * scale * sqrt(ln(1 + t) / (n_j + 0.01))
        V_i    += step * s_i * (max_j value_j - V(s))        for the sensed features i

    ``Q_j`` is the predicted reward (eq 12), ``delta_j`` the uncertainty (eq 9-10),
    ``o_j`` the predicted next features (eq 7-8); ``V`` a value per feature kept by the
    planner, ``V(x) = sum x_i V_i / sum x_i`` (0 where nothing is predicted, e.g. after
    the last step of an episode). An action little tried is looked ahead optimistically
    (towards the best value known). The bonus is UCB1's; ``t`` counts decisions and
    ``scale`` is the largest ``|Q_j|`` predicted so far (1 before any), so rewards of any
    unit work and a sparse reward (a goal found once) keeps the bonus alive.

    ``n_j``, the count of the bonus, is kept by the planner from the sensors and its own
    choices: ``c_ij`` sums ``s_i`` over the decisions that took ``j`` while feature ``i``
    was sensed. Since ``Q_j`` is a weighted mean of per-feature estimates (eq 12, weights
    ``w_i = s_i / sum s``), its variance goes as ``sum_i w_i^2 / (1 + c_ij)``, and ``n_j``
    is the count that variance implies: ``n_j = 1 / sum_i (w_i^2 / (1 + c'_ij)) -
    1 / sum_i w_i^2`` (0 for an action never taken in these features, ``c_ij`` for a
    single feature). Not the model's occupancy through ``delta_j``: eq 10 keeps the
    least-visited feature, and with several features sensed at once (a contextual bandit)
    that made every decision look untried and the planner explore far too long. The count
    is discounted for being left untried: ``c'_ij = c_ij * patience / (patience +
    idle_ij)``, with ``idle_ij`` the weight of feature ``i`` sensed since ``j`` was last
    taken with it, so an action not taken for about ``patience`` visits of its features
    counts half, and an estimate gone stale (the model's reward estimates forget at rate
    alpha only when the action is taken) is tried again. Without ``sensors`` the count is
    the model's occupancy ``max(s) / delta_j - 1`` and V is not updated.

    Ties are broken at random from the planner's own seeded generator; ``sample > 0``
    adds Thompson-style noise ``sample * scale * sqrt(delta_j) * z``. With a prediction
    without outcomes (``outcomes=False``) it is a one-step UCB planner.

    Cost per decision over the wire: one ``predict`` query with outcomes, an (N+2) x M
    table of floats (M=16, N=4: about 1 KB; M=500, N=6: 32 KB), plus the agent's
    observation and completion puts; O(N M) arithmetic in the client, and three M x N
    arrays of float64 kept (Taxi: 24 KB each). See README "Learning" for what the
    lock-step loop achieves.
    """

    wants_outcomes = True
    wants_sensors = True

    def __init__(
        self,
        *,
        seed: int | np.random.Generator | None = None,
        bonus: float = 0.3,
        gamma: float = 0.98,
        step: float = 0.5,
        patience: float = 2000.0,
        sample: float = 0.0,
        allow_nothing: bool = False,
    ) -> None:
        for name, v, lo, hi in (
            ("bonus", bonus, 0.0, np.inf),
            ("gamma", gamma, 0.0, 1.0),
            ("step", step, 0.0, 1.0),
            ("patience", patience, 0.0, np.inf),
            ("sample", sample, 0.0, np.inf),
        ):
            if (
                isinstance(v, bool)
                or not isinstance(v, int | float | np.floating)
                or not (np.isfinite(v) and lo <= v <= hi)
            ):
                raise ValueError(f"{name}: expected a number in [{lo:g}, {hi:g}], got {v!r}")
        if gamma >= 1.0:
            raise ValueError(f"gamma: expected a number in [0, 1), got {gamma!r}")
        if patience <= 0:
            raise ValueError(f"patience: expected a number > 0, got {patience!r}")
        self.bonus, self.gamma, self.step = float(bonus), float(gamma), float(step)
        self.patience = float(patience)
        self.sample = float(sample)
        self.allow_nothing = bool(allow_nothing)
        self.rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
        #: Decisions made so far (t of the bonus).
        self.decisions = 0
        #: The largest |Q_j| predicted so far (1 until one is not 0): the unit of the bonus.
        self.scale = 0.0
        #: V, one value per feature (None until the first prediction with outcomes).
        self.values: np.ndarray | None = None
        #: c_ij: sum of s_i over the decisions that took candidate j (M x candidates).
        self.counts: np.ndarray | None = None
        #: Sum of s_i over all decisions, per feature (the clock of idle_ij).
        self.visits: np.ndarray | None = None
        #: ``visits_i`` when candidate j was last taken with feature i sensed.
        self.last: np.ndarray | None = None
        #: Index of the last choice (N means "no action"), for logging.
        self.last_choice: int | None = None
        self._undo: tuple[np.ndarray, np.ndarray, int, np.ndarray] | None = None

    def _lookahead(self, outcomes: np.ndarray, d: np.ndarray) -> np.ndarray:
        v = self.values
        assert v is not None
        mass = outcomes.sum(axis=1)
        nxt = np.where(mass > 0, outcomes @ v / np.where(mass > 0, mass, 1.0), 0.0)
        conf = np.clip(1.0 - d, 0.0, 1.0)
        look: np.ndarray = self.gamma * (conf * nxt + (1.0 - conf) * float(v.max()))
        return look

    def _counts(self, s: np.ndarray, stop: int) -> tuple[np.ndarray, np.ndarray] | None:
        """(n_j, the sensed features' indices), or None when no feature is sensed."""
        if self.counts is None or self.counts.shape != (s.shape[0], stop):
            self.counts = np.zeros((s.shape[0], stop))
            self.last = np.zeros((s.shape[0], stop))
            self.visits = np.zeros(s.shape[0])
        assert self.last is not None and self.visits is not None
        act = np.flatnonzero(s > 0)
        if not act.size:
            return None
        sa = s[act]
        w2 = (sa / sa.sum()) ** 2
        idle = self.visits[act][:, None] - self.last[act]
        c = self.counts[act] * (self.patience / (self.patience + idle))
        var = (w2[:, None] / (1.0 + c)).sum(axis=0)
        return np.maximum(1.0 / var - 1.0 / float(w2.sum()), 0.0), act

    def bonus_counts(self, sensors: Any) -> np.ndarray:
        """The counts ``n_j`` the bonus would use for these sensors now (idle discount
        included), one per candidate; read-only, for logging. Needs one decision made
        with sensors first (it sets M and the number of candidates)."""
        if self.counts is None:
            raise ValueError("bonus_counts: no decision with sensors made yet")
        s = np.asarray(sensors, dtype=np.float64).ravel()
        if s.shape[0] != self.counts.shape[0] or not np.isfinite(s).all():
            raise ValueError(f"sensors: expected {self.counts.shape[0]} finite values")
        own = self._counts(s, self.counts.shape[1])
        return np.zeros(self.counts.shape[1]) if own is None else own[0]

    def choose_index(self, prediction: Any, sensors: Any = None) -> int:
        """The chosen candidate: ``0..N-1`` a real action, ``N`` no action."""
        q = np.asarray(prediction.rewards, dtype=np.float64)
        d = np.asarray(prediction.uncertainties, dtype=np.float64)
        if q.ndim != 1 or q.shape != d.shape or q.shape[0] < 3:
            raise ValueError(
                f"rewards {q.shape} and uncertainties {d.shape}: expected two "
                "arrays of N+2 entries with N >= 1"
            )
        if not (np.isfinite(q).all() and np.isfinite(d).all()):
            raise ValueError("rewards and uncertainties must be finite")
        n = q.shape[0] - 2
        stop = n + 1 if self.allow_nothing else n
        q, d = q[:stop], d[:stop]
        s = None if sensors is None else np.asarray(sensors, dtype=np.float64).ravel()
        if s is not None:
            if not np.isfinite(s).all():
                raise ValueError("sensors must be finite")
            known = self.values if self.values is not None else self.counts
            if known is not None and s.shape[0] != known.shape[0]:
                raise ValueError(f"sensors: expected {known.shape[0]} values, got {s.shape[0]}")
        self.decisions += 1
        self.scale = max(self.scale, float(np.abs(q).max()))
        value = q.copy()
        outcomes = getattr(prediction, "outcomes", None)
        if outcomes is not None and self.gamma > 0:
            o = np.asarray(outcomes, dtype=np.float64)
            if o.ndim != 2 or o.shape[0] != n + 2:
                raise ValueError(f"outcomes {o.shape}: expected (N+2, M) = ({n + 2}, M)")
            if s is not None and s.shape[0] != o.shape[1]:
                raise ValueError(f"sensors: expected {o.shape[1]} values, got {s.shape[0]}")
            if self.values is None or self.values.shape[0] != o.shape[1]:
                self.values = np.zeros(o.shape[1])
            value += self._lookahead(o[:stop], d)
            if s is not None:
                tot = float(s.sum())
                if tot > 0:
                    cur = float(s @ self.values) / tot
                    self.values += self.step * s * (float(value.max()) - cur)
        scale = self.scale if self.scale > 0 else 1.0
        own = None if s is None else self._counts(s, stop)
        if own is not None:
            count = own[0]
        else:
            smax = 1.0 if s is None else (float(s.max(initial=0.0)) or 1.0)
            count = np.maximum(smax / np.maximum(d, 1e-300) - 1.0, 0.0)
        score = value + scale * self.bonus * np.sqrt(np.log1p(self.decisions) / (count + 0.01))
        if self.sample:
            score = score + scale * self.sample * np.sqrt(d) * self.rng.standard_normal(stop)
        top = score.max()
        best = np.flatnonzero(score >= top - 1e-12 * max(1.0, abs(top)))
        j = int(best[0]) if best.shape[0] == 1 else int(self.rng.choice(best))
        self._undo = None
        if own is not None:
            assert self.counts is not None and self.visits is not None and self.last is not None
            act = own[1]
            self._undo = (act, s[act], j, self.last[act, j].copy())  # type: ignore[index]
            self.visits[act] += s[act]  # type: ignore[index]
            self.counts[act, j] += s[act]  # type: ignore[index]
            self.last[act, j] = self.visits[act]
        self.last_choice = j
        return j

    def taken(self, j: int | None) -> None:
        """Say that the action taken after the last decision was ``j``, not the one the
        planner chose (an agent that overrides it; the apprentice report and ``fnc
        evaluate`` replay someone else's actions): the bonus counts then count ``j``.
        ``None`` or a number outside the candidates (e.g. "no action" when
        ``allow_nothing=False``): no candidate was taken. Once per decision; nothing
        happens when the decision had no sensors or ``j`` is the choice."""
        undo, self._undo = self._undo, None
        if undo is None or j == undo[2]:
            return
        assert self.counts is not None and self.last is not None and self.visits is not None
        act, sa, chosen, prev = undo
        self.counts[act, chosen] -= sa
        self.last[act, chosen] = prev
        if j is not None and 0 <= j < self.counts.shape[1]:
            self.counts[act, j] += sa
            self.last[act, j] = self.visits[act]

    def choose(self, prediction: Any, sensors: Any = None) -> np.ndarray:
        """The N-length 0/1 action vector: one action set (or none for "no action")."""
        j = self.choose_index(prediction, sensors)
        n = np.asarray(prediction.rewards).shape[0] - 2
        actions = np.zeros(n, dtype=np.int64)
        if j < n:
            actions[j] = 1
        return actions
