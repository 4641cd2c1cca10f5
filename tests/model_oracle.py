"""A deliberately naive, loop-by-loop evaluation of the FNC equations (issue 2), for tests.

This is the *slow oracle*: plain Python floats in nested lists, one scalar operation at a
time, written straight from the issue's "Exact semantics (paper mode)" list and the
white paper's equations (4)-(12), with no sparsity and no trace floor (an exact model).
It is independent of ``fnc_service.model`` on purpose, so a test comparing the two
catches mistakes in either.  O(M * N * M) Python work per step: keep M small.

Symbols (paper -> here):

========================  ======================  ==================================
paper                     here                    Cartographer keyword
========================  ======================  ==================================
s_t (eq 1)                ``sensors``             ``observe(sensors, ...)``
a_t (eq 2)                ``actions``             ``act(actions)``
r_t (eq 3)                ``rewards``             ``observe(..., rewards)``
\\bar s (eq 4)             ``f``                   ``feature_memory`` = gamma_f
(\\bar s_i, a_j) trace     ``X`` (eq 5-6)          ``trace_memory`` = gamma_r
sum_t (X, s'_k)           ``trans[i][j][k]``      (eq 7 numerator)
sum_t X                   ``occ[i][j]``           (eq 7 denominator - 1)
Q_ijk (eq 11)             ``Q[i][j][k]``          ``learning_rate`` = alpha
========================  ======================  ==================================

Usage::

    o = Oracle(3, 2, 1, trace_memory=0.7)
    o.observe([0.2, 1.0, 0.0], [None])
    outcomes, rewards, uncertainties = o.predict()
    o.act([1, 0])

``Oracle.like_naive_cartographer(...)`` switches on the compat semantics listed in issue 2
(each one a named flag, so tests can exercise them one at a time).
"""

from __future__ import annotations

from collections.abc import Sequence

__all__ = [
    "Oracle",
    "NAIVE_THRESHOLD",
    "fuzzy_vector",
    "random_rewards",
    "random_actions",
    "random_trace",
    "irregular_calls",
]

#: The activity threshold the naive-cartographer library applies (strictly greater than).
NAIVE_THRESHOLD = 0.1


class Oracle:
    """Slow exact FNC. Every public method mirrors the one of ``Cartographer``."""

    def __init__(
        self,
        n_features: int,
        n_actions: int,
        n_rewards: int = 1,
        *,
        feature_memory: float = 0.0,
        # The model's defaults (fnc_service.model.Cartographer), so that the two built
        # with the same keywords compute the same thing; the paper's example values are
        # trace_memory=0.7, learning_rate=0.01, reward_boost=False.
        trace_memory: float = 0.0,
        learning_rate: float = 0.03,
        reward_boost: bool = True,
        # Compat switches (all off but reward_boost = the paper's equations):
        transition_threshold: float | None = None,
        outcome_threshold: float | None = None,
        reward_aggregation: str = "mean",
        uncertainty_zero_before_act: bool = False,
    ) -> None:
        if reward_aggregation not in ("mean", "max"):
            raise ValueError(reward_aggregation)
        self.M, self.N, self.K = n_features, n_actions, n_rewards
        self.J = n_actions + 2  # + do-nothing + average
        self.gamma_f = float(feature_memory)
        self.gamma_r = float(trace_memory)
        self.alpha = float(learning_rate)
        self.reward_boost = reward_boost
        self.transition_threshold = transition_threshold
        self.outcome_threshold = outcome_threshold
        self.reward_aggregation = reward_aggregation
        self.uncertainty_zero_before_act = uncertainty_zero_before_act
        M, J, K = self.M, self.J, self.K
        self.f = [0.0] * M
        self.X = [[0.0] * J for _ in range(M)]
        self.occ = [[0.0] * J for _ in range(M)]
        self.trans = [[[0.0] * M for _ in range(J)] for _ in range(M)]
        self.Q = [[[0.0] * K for _ in range(J)] for _ in range(M)]
        self.acted = False  # has act() run at least once?
        self.steps = 0

    @classmethod
    def like_naive_cartographer(
        cls,
        n_sensors: int,
        n_actions: int,
        n_rewards: int = 1,
        feature_decay_rate: float = 1.0,
        trace_decay_rate: float = 0.3,
        reward_update_rate: float = 0.01,
    ) -> Oracle:
        """The compat semantics of issue 2, section "Compatibility with naive-cartographer"."""
        return cls(
            n_sensors,
            n_actions,
            n_rewards,
            feature_memory=1.0 - feature_decay_rate,
            trace_memory=1.0 - trace_decay_rate,
            learning_rate=reward_update_rate,
            reward_boost=True,
            transition_threshold=NAIVE_THRESHOLD,
            outcome_threshold=NAIVE_THRESHOLD,
            reward_aggregation="max",
            uncertainty_zero_before_act=True,
        )

    # -- learning ---------------------------------------------------------------------------

    def _rate(self, i: int, j: int) -> float:
        # Compat: alpha + 1/(1 + occ) with occ as of the last act (occ only changes in act,
        # so the current occ *is* the last act's), and no boost before the first act.
        if self.reward_boost and self.acted:
            return self.alpha + 1.0 / (1.0 + self.occ[i][j])
        return self.alpha

    def observe(self, sensors: Sequence[float], rewards: Sequence[float | None]) -> None:
        """Eq (7) numerator, eq (11), then eq (4)."""
        s = [float(v) for v in sensors]
        r = list(rewards)
        if len(s) != self.M or len(r) != self.K:
            raise ValueError(f"oracle.observe: want {self.M} sensors, {self.K} rewards")
        M, J, K = self.M, self.J, self.K
        tt = self.transition_threshold
        # Transitions: the trace X left by the previous act, times the new outcome s_t.
        for i in range(M):
            for j in range(J):
                x = self.X[i][j]
                if tt is not None and not x > tt:
                    continue
                for k in range(M):
                    if tt is not None and not s[k] > tt:
                        continue
                    self.trans[i][j][k] += x * s[k]
        # Rewards: absent channels are skipped, not treated as 0 (Quirk 10).
        for i in range(M):
            for j in range(J):
                x = self.X[i][j]
                rate = self._rate(i, j)
                for k in range(K):
                    if r[k] is None:
                        continue
                    q = self.Q[i][j][k]
                    self.Q[i][j][k] = q + rate * x * (float(r[k]) - q)
        # Feature trace, eq (4).
        for i in range(M):
            self.f[i] = max(s[i], self.gamma_f * self.f[i])
        self.steps += 1

    def act(self, actions: Sequence[float]) -> None:
        """Eq (5)-(6) with the two internal actions, then the occurrence sums."""
        a = [float(v) for v in actions]
        if len(a) != self.N:
            raise ValueError(f"oracle.act: want {self.N} actions")
        total = 0.0
        for v in a:
            total += v
        A = a + [max(1.0 - total, 0.0), 1.0]
        for i in range(self.M):
            for j in range(self.J):
                self.X[i][j] = max(self.f[i] * A[j], self.gamma_r * self.X[i][j])
                self.occ[i][j] += self.X[i][j]
        self.acted = True

    def feedback(self, channel: int, value: float) -> None:
        """One eq-(11) update of one reward channel with the current trace X."""
        if not 0 <= channel < self.K:
            raise ValueError(f"oracle.feedback: channel {channel} not in [0, {self.K})")
        for i in range(self.M):
            for j in range(self.J):
                x = self.X[i][j]
                rate = self._rate(i, j)
                q = self.Q[i][j][channel]
                self.Q[i][j][channel] = q + rate * x * (float(value) - q)

    # -- prediction -------------------------------------------------------------------------

    def predict(
        self, sensors: Sequence[float] | None = None
    ) -> tuple[list[list[float]], list[float], list[float]]:
        """(outcomes[j][k], rewards[j], uncertainties[j]), eq (7)-(10) and (12)."""
        s = list(self.f) if sensors is None else [float(v) for v in sensors]
        M, J, K = self.M, self.J, self.K
        ot = self.outcome_threshold
        outcomes = [[0.0] * M for _ in range(J)]
        for j in range(J):
            for k in range(M):
                best = None
                for i in range(M):
                    if ot is not None and not s[i] > ot:
                        continue
                    v = s[i] * self.trans[i][j][k] / (self.occ[i][j] + 1.0)
                    if best is None or v > best:
                        best = v
                outcomes[j][k] = 0.0 if best is None else best
        uncertainties = [0.0] * J
        if not (self.uncertainty_zero_before_act and not self.acted):
            for j in range(J):
                best = None
                for i in range(M):
                    v = s[i] / (self.occ[i][j] + 1.0)
                    if best is None or v > best:
                        best = v
                uncertainties[j] = 0.0 if best is None else best
        rewards = [0.0] * J
        total_s = 0.0
        for v in s:
            total_s += v
        for j in range(J):
            acc = 0.0
            for k in range(K):
                if self.reward_aggregation == "mean":
                    if total_s == 0.0:
                        continue
                    num = 0.0
                    for i in range(M):
                        num += self.Q[i][j][k] * s[i]
                    acc += num / total_s
                else:
                    best = None
                    for i in range(M):
                        v = s[i] * self.Q[i][j][k]
                        if best is None or v > best:
                            best = v
                    acc += 0.0 if best is None else best
            rewards[j] = acc
        return outcomes, rewards, uncertainties


# -- random traces shared by the oracle, contract and compat tests ----------------------------


def fuzzy_vector(rng, m: int) -> list[float]:
    """M activities mixing exact 0, exact 1, the 0.1 threshold itself and fuzzy values."""
    if rng.random() < 0.08:
        return [0.0] * m
    out = []
    for _ in range(m):
        u = rng.random()
        if u < 0.35:
            out.append(0.0)
        elif u < 0.5:
            out.append(1.0)
        elif u < 0.56:
            out.append(0.1)  # exactly on the compat threshold, which is strict (> 0.1)
        elif u < 0.62:
            out.append(float(rng.uniform(0.0, 0.15)))  # around the threshold
        else:
            out.append(float(rng.random()))
    return out


def random_rewards(rng, k: int, p_absent: float = 0.3) -> list[float | None]:
    out: list[float | None] = []
    for _ in range(k):
        u = rng.random()
        if u < p_absent:
            out.append(None)
        elif u < p_absent + 0.1:
            out.append(0.0)
        else:
            out.append(float(rng.uniform(-1.0, 2.0)))
    return out


def random_actions(rng, n: int) -> list[int]:
    """No action, one action, or several at once, in roughly equal measure."""
    u = rng.random()
    if u < 0.3 or n == 0:
        return [0] * n
    if u < 0.65:
        a = [0] * n
        a[int(rng.integers(n))] = 1
        return a
    return [int(v) for v in (rng.random(n) < 0.5)]


def random_trace(
    rng, m: int, n: int, k: int, steps: int, *, p_absent: float = 0.3, p_whatif: float = 0.25
) -> list[dict]:
    """A list of steps ``{sensors, rewards, actions, whatif}`` (whatif may be None)."""
    trace = []
    for _ in range(steps):
        trace.append(
            {
                "sensors": fuzzy_vector(rng, m),
                "rewards": random_rewards(rng, k, p_absent),
                "actions": random_actions(rng, n),
                "whatif": fuzzy_vector(rng, m) if rng.random() < p_whatif else None,
            }
        )
    return trace


def irregular_calls(
    rng, trace: list[dict], *, p_skip_act: float = 0.15, p_extra_act: float = 0.1
) -> list[tuple]:
    """The trace as a call list with some acts missing and some doubled.

    The equations say what observe and act each do, whatever the order: a second observe
    with no act in between adds the same trace again, an act with no observe decays and
    refreshes the trace from the same features.  Items: ("observe", sensors, rewards),
    ("act", actions).
    """
    calls: list[tuple] = []
    if rng.random() < 0.5:
        calls.append(("act", random_actions(rng, len(trace[0]["actions"]))))  # act first
    for step in trace:
        calls.append(("observe", step["sensors"], step["rewards"]))
        if rng.random() >= p_skip_act:
            calls.append(("act", step["actions"]))
        if rng.random() < p_extra_act:
            calls.append(("act", random_actions(rng, len(step["actions"]))))
    return calls
