"""The Fuzzy Naive Cartographer: the paper's model, exact, fast and compact.

Usage::

    m = Cartographer(n_features=16, n_actions=4, n_rewards=2)
    m.observe(sensors, [1.0, None])   # step t: features s_t in [0, 1], rewards (None = absent)
    p = m.predict()                   # read-only: p.outcomes, p.rewards, p.uncertainties
    m.act([0, 1, 0, 0])               # the actions taken at step t
    m2 = Cartographer.from_bytes(m.to_bytes())

Parameter names and the white paper's symbols (docs/model.md, equations 1-12):

===========================  =====================================================
``n_features`` (M)           length of the feature vector s, eq (1)
``n_actions`` (N)            number of agent actions a, eq (2); the model adds two
                             internal ones: column N is "do-nothing" max(1 - sum a, 0)
                             (Quirk 7) and column N+1 the "average" action, always 1
                             (Quirk 8)
``n_rewards`` (K)            number of reward channels r_k, eq (3); each may be absent
``feature_memory``           gamma_f, feature trace  s_bar = max(s, gamma_f s_bar), eq (4)
``trace_memory``             gamma_r, feature-action trace X = max(s_bar a, gamma_r X), eq (5)
``learning_rate``            alpha, reward update Q += alpha X (r - Q), eq (11)
``trace_floor``              decayed trace values below it count as zero (see below)
===========================  =====================================================

Predictions (eq 7-12), with s the feature trace (or a what-if vector) and
``occ[i, j]`` the all-time sum of X[i, j]:

* ``outcomes[j, k]  = max_i s_i * sum_t(X_ij s'_k) / (occ_ij + 1)``   eq (7)-(8)
* ``uncertainties[j] = max_i s_i / (occ_ij + 1)``                   eq (9)-(10)
* ``rewards[j] = sum_k sum_i Q_ijk s_i / sum_i s_i`` (0 if sum s = 0)  eq (12)

Trace floor (sparsity)
    Every trace value that comes from decay (``gamma * x``) and falls below
    ``trace_floor`` is dropped (counts as zero); fresh inputs are never dropped.
    This keeps the traces, and hence the work per step and the transition
    entries created, proportional to recent activity. Error bound: each time a
    trace value is dropped, the exact model would have added less than
    ``trace_floor / (1 - gamma)`` more to that trace's all-time sum (for a pair
    or feature activated at strength 1, at most a fraction ``trace_floor`` of
    its total mass ``1 / (1 - gamma)``); the transition sums ``sum_t(X s')``
    lose less than the same amount per dropped value, and each reward estimate
    moves less than ``alpha * trace_floor / (1 - gamma_r) * max|r - Q|`` less.
    With ``feature_memory > 0`` a dropped feature-trace value (< floor) changes a
    predicted outcome or uncertainty by less than ``trace_floor``. The default,
    0.01, loses at most 1% per activation; ``trace_floor=0.0`` is exact.

Compatibility with naive-cartographer 3.0.1 is :meth:`Cartographer.like_naive_cartographer`,
which only sets the documented options below; nothing is special-cased.

The model is not thread-safe: the service serialises access per instance.
"""

from __future__ import annotations

from typing import Any, Protocol

import numpy as np

from fnc_service.model import codec, kernels
from fnc_service.model.dense import DenseStore
from fnc_service.model.transitions import SparseTransitions
from protocol import validate
from protocol.errors import (
    FieldTypeError,
    SnapshotError,
    ValueRangeError,
)
from protocol.replies import Prediction

__all__ = ["Cartographer", "Prediction", "DEFAULT_TRACE_FLOOR", "SNAPSHOT_VERSION"]

DEFAULT_TRACE_FLOOR = 0.01


class TransitionStore(Protocol):
    """The transition sums ``sum_t X_ij s'_k`` (eq 7), row ``i*(N+2)+j``, column k: what
    the model asks of a store. :class:`~fnc_service.model.dense.DenseStore` and
    :class:`~fnc_service.model.transitions.SparseTransitions` implement it with the
    same bits; the model picks one at creation."""

    grows: bool  # False: its size is fixed at creation (growth_bytes is then 0)

    def __init__(self, n_rows: int, n_cols: int) -> None: ...

    def add_outer(self, rows: Any, xs: Any, cols: Any, svals: Any) -> None: ...
    def add_outer_where_valid(
        self,
        x: np.ndarray,
        s: np.ndarray,
        thr: float,
        selected: tuple[np.ndarray, np.ndarray, int] | None = None,
    ) -> None: ...
    def outcomes(self, s: np.ndarray, thr: float, occ: np.ndarray, n2: int) -> np.ndarray: ...
    def growth_bytes(self, rows: np.ndarray, n_c: int) -> int: ...
    def to_csr(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]: ...
    @classmethod
    def from_csr(
        cls, n_rows: int, n_cols: int, indptr: np.ndarray, cols: np.ndarray, vals: np.ndarray
    ) -> TransitionStore: ...
    @property
    def nnz(self) -> int: ...
    @property
    def nbytes(self) -> int: ...


SNAPSHOT_VERSION = codec.SNAPSHOT_VERSION

_AGGREGATIONS = ("mean", "max")
_UNCERTAINTY_START = ("paper", "zero")
_STORAGE = ("auto", "dense", "sparse")
#: "auto" storage keeps transition sums in a dense array up to this size.
DENSE_LIMIT_BYTES = 32 * 2**20


def initial_bytes(n_features: int, n_actions: int, n_rewards: int, storage: str = "auto") -> int:
    """The bytes a new model allocates (its whole arrays and, if dense, its transition
    sums), known before allocating them: what a service checks a ``create`` against."""
    rows = n_features * (n_actions + 2)
    whole = (n_features + 2 * rows + max(0, n_rewards) * rows) * 8
    dense = rows * n_features * 8
    if storage == "dense" or (storage == "auto" and dense <= DENSE_LIMIT_BYTES):
        return whole + dense
    return whole


#: Up to this many feature-action rows, traces are updated as whole arrays.
WHOLE_TRACE_ROWS = 65536


def _check_int(name: str, value: Any, minimum: int) -> int:
    return validate.whole_number(value, name, minimum)


def _check_unit(name: str, value: Any) -> float:
    v = validate.finite_number(value, name)
    if not 0.0 <= v <= 1.0:
        raise ValueRangeError(name, "a number in [0, 1]", v)
    return v


def _check_choice(name: str, value: Any, choices: tuple[str, ...]) -> str:
    if value not in choices:
        raise ValueRangeError(name, f"one of {choices}", value)
    return value


class Cartographer:
    """An online FNC learner: transition probabilities, rewards and uncertainties.

    Keyword options (defaults chosen from ``bench/bench_learning.py``, README "Learning";
    the paper's are ``trace_memory=0.7, learning_rate=0.01, reward_boost=False``):
    ``feature_memory`` (gamma_f),
    ``trace_memory`` (gamma_r), ``learning_rate`` (alpha), ``trace_floor``
    (0.0 = exact), and the options that reproduce naive-cartographer's
    documented differences from the paper:

    ``reward_boost``
        False: rate alpha (eq 11). True: rate ``alpha + 1/(1 + occ_ij)`` per pair.
    ``transition_threshold``
        Transition sums are updated only where ``X_ij > t`` and ``s'_k > t`` (0: all).
    ``outcome_threshold``
        Predicted outcomes use only features with ``s_i > t``; 0 where none passes.
    ``reward_aggregation``
        ``"mean"``: eq (12). ``"max"``: ``sum_k max_i s_i Q_ijk``.
    ``uncertainty_before_first_act``
        ``"paper"``: ``s_i / (0 + 1)`` before any action. ``"zero"``: 0 until the first act.
    ``storage``
        ``"auto"`` (dense when small, else sparse), ``"dense"`` or ``"sparse"``
        for the transition sums. Results do not depend on it.
    """

    def __init__(
        self,
        n_features: int,
        n_actions: int,
        n_rewards: int = 1,
        *,
        feature_memory: float = 0.0,
        trace_memory: float = 0.0,
        learning_rate: float = 0.03,
        trace_floor: float = DEFAULT_TRACE_FLOOR,
        reward_boost: bool = True,
        transition_threshold: float = 0.0,
        outcome_threshold: float = 0.0,
        reward_aggregation: str = "mean",
        uncertainty_before_first_act: str = "paper",
        storage: str = "auto",
    ) -> None:
        M = _check_int("n_features", n_features, 1)
        N = _check_int("n_actions", n_actions, 0)
        K = _check_int("n_rewards", n_rewards, 0)
        if not isinstance(reward_boost, bool):
            raise FieldTypeError("reward_boost", "a bool", reward_boost)
        self._params: dict[str, Any] = {
            "feature_memory": _check_unit("feature_memory", feature_memory),
            "trace_memory": _check_unit("trace_memory", trace_memory),
            "learning_rate": _check_unit("learning_rate", learning_rate),
            "trace_floor": _check_unit("trace_floor", trace_floor),
            "reward_boost": reward_boost,
            "transition_threshold": _check_unit("transition_threshold", transition_threshold),
            "outcome_threshold": _check_unit("outcome_threshold", outcome_threshold),
            "reward_aggregation": _check_choice(
                "reward_aggregation", reward_aggregation, _AGGREGATIONS
            ),
            "uncertainty_before_first_act": _check_choice(
                "uncertainty_before_first_act", uncertainty_before_first_act, _UNCERTAINTY_START
            ),
            "storage": _check_choice("storage", storage, _STORAGE),
        }
        self.n_features, self.n_actions, self.n_rewards = M, N, K
        self._n2 = N + 2
        p = self._params
        self._gf, self._gr = p["feature_memory"], p["trace_memory"]
        self._alpha, self._floor = p["learning_rate"], p["trace_floor"]
        self._tthr, self._othr = p["transition_threshold"], p["outcome_threshold"]
        self._max_rewards = p["reward_aggregation"] == "max"
        self._zero_u0 = p["uncertainty_before_first_act"] == "zero"
        rows = M * self._n2
        self._f = np.zeros(M)  # feature trace s_bar, eq (4)
        self._x = np.zeros(rows)  # feature-action trace X, eq (5), row r = i*(N+2) + j
        self._xa = np.zeros(0, dtype=np.int64)  # rows where X > 0, sorted
        self._occ = np.zeros(rows)  # sum_t X, eq (7) denominator
        # Q_ijk, eq (11): one contiguous row of the M * (N+2) pairs per channel k
        self._q = np.zeros((K, rows))
        # Transition sums sum_t X s', eq (7): a dense (rows, M) array for small models
        # (every operation then runs on whole arrays, the fastest way at M ~ 16), else a
        # sparse store that grows with the co-activations actually observed.
        # The store is chosen here, once; the rest of the model sees one interface.
        dense = p["storage"] == "dense" or (
            p["storage"] == "auto" and rows * M * 8 <= DENSE_LIMIT_BYTES
        )
        self._store_type: type[TransitionStore] = DenseStore if dense else SparseTransitions
        self._t: TransitionStore = self._store_type(rows, M)
        # Traces as whole arrays, or as a list of active rows: the list only pays off
        # when the floor keeps it short relative to a large number of rows.
        self._whole = dense or self._floor == 0.0 or rows <= WHOLE_TRACE_ROWS
        # Compiled loops when numba is there (same bits): predictions on every path, trace
        # updates on the whole-array path.
        self._pk = kernels.model_table()
        self._k = self._pk if self._whole else None
        # The compiled act lists the rows of X > transition_threshold (ascending) and their
        # values here, for the next observation's eq 7: (rows, values, count), the count
        # -1 while unknown (no act yet on this object, or X changed otherwise).
        self._sel: tuple[np.ndarray, np.ndarray, int] | None = None
        if self._k is not None:
            # two lists, used in turn: each act reads the one the previous act made
            self._sel_bufs = [(np.empty(rows, dtype=np.int64), np.empty(rows)) for _ in "ab"]
        self.steps = 0  # observations so far
        self.acts = 0  # actions so far

    # ----------------------------------------------------------------- factories

    @classmethod
    def like_naive_cartographer(
        cls,
        n_sensors: int,
        n_actions: int,
        n_rewards: int = 1,
        feature_decay_rate: float = 1.0,
        trace_decay_rate: float = 0.3,
        reward_update_rate: float = 0.01,
        *,
        storage: str = "auto",
    ) -> Cartographer:
        """A model that gives the same numbers as naive-cartographer 3.0.1's ``NaiveCartographer``.

        Library name -> option: ``feature_decay_rate`` -> ``feature_memory = 1 - rate``,
        ``trace_decay_rate`` -> ``trace_memory = 1 - rate``, ``reward_update_rate`` ->
        ``learning_rate``; plus ``reward_boost=True``, thresholds 0.1,
        ``reward_aggregation="max"``, ``uncertainty_before_first_act="zero"`` and no floor.
        ``storage`` is passed on (results do not depend on it).
        """
        o = cls.naive_cartographer_options(
            feature_decay_rate, trace_decay_rate, reward_update_rate, storage=storage
        )
        return cls(
            n_sensors,
            n_actions,
            n_rewards,
            feature_memory=1 - o["feature_decay_rate"],
            trace_memory=1 - o["trace_decay_rate"],
            learning_rate=o["reward_update_rate"],
            trace_floor=0.0,
            reward_boost=True,
            transition_threshold=0.1,
            outcome_threshold=0.1,
            reward_aggregation="max",
            uncertainty_before_first_act="zero",
            storage=o["storage"],
        )

    @staticmethod
    def naive_cartographer_options(
        feature_decay_rate: float = 1.0,
        trace_decay_rate: float = 0.3,
        reward_update_rate: float = 0.01,
        *,
        storage: str = "auto",
    ) -> dict[str, Any]:
        """The keywords of :meth:`like_naive_cartographer`, checked (errors name them) and
        with their defaults filled in: what the service's ``info`` reports as ``params``
        of a preset instance, so that ``create`` accepts them back (SPEC section 8)."""
        return {
            "feature_decay_rate": _check_unit("feature_decay_rate", feature_decay_rate),
            "trace_decay_rate": _check_unit("trace_decay_rate", trace_decay_rate),
            "reward_update_rate": _check_unit("reward_update_rate", reward_update_rate),
            "storage": _check_choice("storage", storage, _STORAGE),
        }

    # ----------------------------------------------------------------- learning

    @property
    def params(self) -> dict[str, Any]:
        """The keyword options this model was built with (a copy)."""
        return dict(self._params)

    def observe(self, sensors: Any, rewards: Any = None) -> None:
        """Step t: learn from features ``s_t`` (M values in [0, 1]) and rewards ``r_t``.

        ``rewards`` has K entries, each a number or None (absent this step: that
        channel is not updated, Quirk 10); ``rewards=None`` means all absent.
        Raises an :class:`~protocol.errors.InvalidError` subclass and changes
        nothing if any input is invalid.
        """
        s = self._unit_vector(sensors, "sensors")
        if rewards is None:
            r, present = np.zeros(self.n_rewards), np.zeros(self.n_rewards, dtype=bool)
        else:
            r, present = validate.reward_vector(rewards, self.n_rewards, "rewards")
        self._observe(s, r, present)

    def _unit_vector(self, values: Any, field: str) -> np.ndarray:
        """``validate.unit_vector(values, M, field)``: the same array (a fresh float64
        copy) or the same error. A float64 numpy vector of M values is checked by the
        compiled loop when there is one; anything else, or anything it rejects, goes
        through ``validate.unit_vector``, which then names what is wrong."""
        pk = self._pk
        if (
            pk is not None
            and type(values) is np.ndarray
            and values.dtype == np.float64
            and values.shape == (self.n_features,)
        ):
            arr = values.copy()
            if pk.in_unit_interval(arr):
                return arr
        return validate.unit_vector(values, self.n_features, field)

    def observe_valid(self, sensors: np.ndarray, rewards: np.ndarray, present: np.ndarray) -> None:
        """:meth:`observe` for inputs that already passed :mod:`protocol.validate`.

        ``sensors`` is what ``validate.unit_vector`` returned (a fresh float64 array the
        model may keep), ``rewards, present`` what ``validate.reward_vector`` returned.
        Skips the checks (the service validates each message once); anything else
        corrupts the model.
        """
        self._observe(sensors, rewards, present)

    def _observe(self, s: np.ndarray, r: np.ndarray, present: np.ndarray) -> None:
        # Everything below works on validated data and cannot fail.
        if self._whole:
            self._observe_whole(s, r, present)
        else:
            self._observe_active(s, r, present)
        # Feature trace, eq (4); a decayed value under the floor counts as zero.
        if self._gf > 0.0:
            decayed = self._f * self._gf
            if self._floor > 0.0:
                decayed[decayed < self._floor] = 0.0
            self._f = np.maximum(s, decayed)
        else:
            self._f = s
        self.steps += 1

    def _observe_active(self, s: np.ndarray, r: np.ndarray, present: np.ndarray) -> None:
        xa = self._xa
        if not xa.size:
            return
        x = self._x[xa]
        # Transition sums, eq (7): X from the previous act times the outcome s_t.
        if self._tthr > 0.0:
            rows = xa[x > self._tthr]
            cols = np.flatnonzero(s > self._tthr)
        else:
            rows = xa
            cols = np.flatnonzero(s)
        if rows.size and cols.size:
            self._t.add_outer(rows, self._x[rows], cols, s[cols])
        ks = np.flatnonzero(present)
        if ks.size:
            self._update_rewards(xa, x, ks, r[ks])

    def _observe_whole(self, s: np.ndarray, r: np.ndarray, present: np.ndarray) -> None:
        # The same equations on whole arrays: rows with X = 0 and outcomes with s = 0
        # add exact zeros, so the results do not depend on the path.
        if not self.acts:
            return  # X is all zeros before the first act
        x = self._x
        k = self._k
        self._t.add_outer_where_valid(x, s, self._tthr, self._sel)
        if k is not None:
            if self.n_rewards:
                k.rewards_whole(
                    x, self._q, r, present, self._occ, self._alpha, self._params["reward_boost"]
                )
        else:
            rate = self._rate()
            for ch in np.flatnonzero(present):
                q = self._q[ch]
                q += (r[ch] - q) * x * rate

    def _rate(self, rows: np.ndarray | None = None) -> Any:
        """The eq-11 learning rate: alpha, or per row alpha + 1/(1 + occ) with the boost."""
        if self._params["reward_boost"]:
            occ = self._occ if rows is None else self._occ[rows]
            return self._alpha + 1.0 / (1.0 + occ)
        return self._alpha

    def _update_rewards(
        self, xa: np.ndarray, x: np.ndarray, ks: np.ndarray, rk: np.ndarray
    ) -> None:
        """Eq (11) for channels ``ks`` over the active trace rows ``xa`` (values ``x``)."""
        rate = self._rate(xa)
        for ch, v in zip(ks.tolist(), rk.tolist(), strict=True):
            q = self._q[ch, xa]
            q += (v - q) * x * rate
            self._q[ch, xa] = q

    def feedback(self, channel: int, value: float) -> None:
        """One reward update of one channel with the current trace (eq 11, section 1.8).

        This is how intermittent, human-given reward reaches the model between steps.
        """
        k = validate.whole_number(channel, "channel", 0, self.n_rewards - 1)
        v = validate.reward_value(value, "value")
        if self._whole:
            if self.acts:
                q = self._q[k]
                q += (v - q) * self._x * self._rate()
            return
        if self._xa.size:
            self._update_rewards(self._xa, self._x[self._xa], np.array([k]), np.array([v]))

    def feedback_trace(
        self, channel: int, value: float, rows: np.ndarray, values: np.ndarray
    ) -> None:
        """One reward update of one channel (eq 11) with a given feature-action trace:
        ``rows`` (sorted, unique row indices i*(N+2)+j) and their X values, as returned by
        :meth:`trace` (or rebuilt by :class:`fnc_service.model.history.TraceHistory`).
        With ``reward_boost`` the rate uses the occupancy as it is now."""
        k = validate.whole_number(channel, "channel", 0, self.n_rewards - 1)
        v = validate.reward_value(value, "value")
        rows = np.asarray(rows, dtype=np.int64)
        if rows.size:
            self._update_rewards(
                rows, np.asarray(values, dtype=np.float64), np.array([k]), np.array([v])
            )

    def trace(self) -> tuple[np.ndarray, np.ndarray]:
        """The feature-action trace X (eq 5) as ``(rows, values)``: the sorted rows
        i*(N+2)+j where X > 0 and their values (copies)."""
        rows = np.flatnonzero(self._x) if self._whole else self._xa.copy()
        return rows.astype(np.int64), self._x[rows]

    def feature_trace_ref(self) -> np.ndarray:
        """s_bar (eq 4) itself, not a copy: the model never changes it in place (each
        observation makes a new one), and neither may the caller."""
        return self._f

    def end_episode(self) -> None:
        """The episode ends (SPEC 3.3): the feature trace s_bar (eq 4) and the
        feature-action trace X (eq 5) restart from zero, so the next observation learns
        no transition and no reward from this episode's last step (eq 7 and 11 add
        nothing with X = 0) and the next act starts a fresh trace. What was learned (the
        transition sums, occupancies, reward estimates and counters) stays."""
        self._f = np.zeros(self.n_features)  # a new array: feature_trace_ref stays valid
        self._x = np.zeros(self._x.shape[0])
        self._xa = np.zeros(0, dtype=np.int64)
        self._sel = None  # X changed: the rows act listed no longer hold

    def act(self, actions: Any) -> None:
        """Register the N binary actions taken at step t (eq 5-6, Quirks 7-8)."""
        self.act_valid(validate.binary_vector(actions, self.n_actions, "actions"))

    @property
    def steps_in_one_call(self) -> bool:
        """Whether :meth:`steps_valid` runs here: a dense model on the compiled
        whole-array path."""
        return self._k is not None and self._whole and type(self._t) is DenseStore

    def steps_valid(
        self, s: np.ndarray, r: np.ndarray, present: np.ndarray, a: np.ndarray
    ) -> np.ndarray:
        """B steps in one compiled call: for each row b, :meth:`observe_valid` of
        ``s[b], r[b], present[b]`` then :meth:`act_valid` of ``a[b]``, with the same bits
        (only where :attr:`steps_in_one_call`; the arguments C-contiguous float64 (B, M),
        (B, K), bool (B, K), float64 (B, N), validated as for those methods).

        Returns the feature traces s_bar after each observation, (B, M): a new array the
        model never changes (row b is what :meth:`feature_trace_ref` gave after step b's
        observation; the last row is the model's trace now)."""
        assert self._k is not None and type(self._t) is DenseStore
        count = s.shape[0]
        f_out = np.empty((count, self.n_features))
        if count:
            self._k.steps_whole(
                self._t._a,
                self._x,
                self._f,
                self._q,
                self._occ,
                s,
                r,
                present,
                a,
                f_out,
                self.acts,
                self._gf,
                self._floor,
                self._tthr,
                self._gr,
                self._alpha,
                self._params["reward_boost"],
            )
            self._f = f_out[count - 1]
            self._sel = None  # the rows of X > threshold are not listed (dense store)
            self.steps += count
            self.acts += count
        return f_out

    def act_valid(self, a: np.ndarray) -> None:
        """:meth:`act` for actions that already passed ``validate.binary_vector``."""
        if self._whole:
            self._act_whole(a)
            return
        n2 = self._n2
        x, xa = self._x, self._xa
        if xa.size:
            decayed = x[xa] * self._gr
            keep = decayed >= self._floor if self._floor > 0.0 else decayed > 0.0
            x[xa] = np.where(keep, decayed, 0.0)
            xa = xa[keep]
        feats = np.flatnonzero(self._f)
        if feats.size:
            # A = [a, do-nothing, average]; every A_j is 0 or 1, so s_bar_i * A_j is
            # s_bar_i on the columns where A_j = 1.
            cols = np.flatnonzero(a)
            if cols.size == 0:
                cols = np.array([self.n_actions, self.n_actions + 1])
            else:
                cols = np.append(cols, self.n_actions + 1)
            new = (feats[:, None] * n2 + cols[None, :]).ravel()
            fv = np.repeat(self._f[feats], cols.size)
            x[new] = np.maximum(x[new], fv)
            xa = np.union1d(xa, new) if xa.size else new
        self._xa = xa
        if xa.size:
            self._occ[xa] += x[xa]
        self.acts += 1

    def _act_whole(self, a: np.ndarray) -> None:
        if self._k is not None:
            prev = self._sel
            # the list not holding the previous one
            busy = prev is not None and prev[0] is self._sel_bufs[0][0]
            rows, vals = self._sel_bufs[1 if busy else 0]
            n = self._k.act_whole(
                self._x,
                self._f,
                a,
                self._n2,
                self._gr,
                self._floor,
                self._occ,
                self._tthr,
                prev[0] if prev is not None else rows,
                prev[2] if prev is not None else -1,
                rows,
                vals,
            )
            self._sel = (rows, vals, n) if n >= 0 else None
            self.acts += 1
            return
        n = self.n_actions
        big_a = np.empty(self._n2)
        big_a[:n] = a
        big_a[n] = 1.0 if not a.any() else 0.0  # max(1 - sum a, 0) for 0/1 actions
        big_a[n + 1] = 1.0
        x = self._x.reshape(self.n_features, self._n2)
        x *= self._gr
        if self._floor > 0.0:
            x[x < self._floor] = 0.0
        np.maximum(x, self._f[:, None] * big_a[None, :], out=x)
        self._occ += self._x
        self.acts += 1

    # ----------------------------------------------------------------- prediction

    def predict(self, sensors: Any = None, *, outcomes: bool = True) -> Prediction:
        """Predictions for the current feature trace, or for a what-if vector ``sensors``.

        ``outcomes=False`` leaves the outcome prediction out (``Prediction.outcomes`` is
        None): the transition rows, the bulk of a long trace's memory traffic, are then
        not read. Rewards and uncertainties are the same bits either way. Never changes
        the model.
        """
        if not isinstance(outcomes, bool):
            raise FieldTypeError("outcomes", "a bool", outcomes)
        if sensors is None:
            return self.predict_valid(None, outcomes=outcomes)
        return self.predict_valid(self._unit_vector(sensors, "sensors"), outcomes=outcomes)

    def predict_valid(self, s: np.ndarray | None, *, outcomes: bool = True) -> Prediction:
        """:meth:`predict` for a what-if vector already checked by ``validate.unit_vector``
        (float64, M values in [0, 1]; ``protocol.messages.check_predict`` makes one), or
        None for the current trace; ``outcomes`` a bool."""
        if s is None:
            s = self._f
        n2 = self._n2
        out = self._t.outcomes(s, self._othr, self._occ, n2) if outcomes else None
        zero_u = self.acts == 0 and self._zero_u0
        if self._pk is not None:
            unc, rewards = np.empty(n2), np.empty(n2)
            self._pk.unc_rewards(unc, rewards, self._occ, s, self._q, self._max_rewards, zero_u, n2)
        else:
            unc, rewards = self._unc_rewards_np(s, zero_u)
        for arr in (out, rewards, unc):
            if arr is not None:
                arr.flags.writeable = False
        return Prediction(out, rewards, unc)

    def _unc_rewards_np(self, s: np.ndarray, zero_u: bool) -> tuple[np.ndarray, np.ndarray]:
        """Uncertainties (eq 9-10) and rewards (eq 12 or max) over the features s_i > 0.

        Maxima over features in index order, sums sequential (axis-0 reductions and
        cumsum, never pairwise or BLAS): the same bits as the compiled unc_rewards.
        """
        M, n2, K = self.n_features, self._n2, self.n_rewards
        active = np.flatnonzero(s)
        sa = s[active]
        if zero_u or not active.size:
            unc = np.zeros(n2)
        else:
            inv = 1.0 / (1.0 + self._occ.reshape(M, n2)[active])
            unc = (sa[:, None] * inv).max(axis=0)
        if K == 0 or not active.size:
            return unc, np.zeros(n2)
        q = np.moveaxis(self._q.reshape(K, M, n2)[:, active], 0, -1)  # (A, N+2, K)
        if self._max_rewards:
            per = (sa[:, None, None] * q).max(axis=0)
            if active.size < M:
                per = np.maximum(per, 0.0)  # the inactive features' s_i * Q = 0
        else:
            per = (sa[:, None, None] * q).sum(axis=0) / np.cumsum(sa)[-1]
        return unc, np.cumsum(per, axis=1)[:, -1]

    # ----------------------------------------------------------------- inspection

    def growth_bound(self, sensors: np.ndarray, *, act_first: bool = False) -> int:
        """Most bytes :attr:`nbytes` can grow by in the next :meth:`observe_valid` of
        ``sensors`` (preceded by ``act_valid`` of no actions when ``act_first``: the
        service auto-completes a pending step). Read-only, O(active trace pairs).

        It bounds the growth of the sparse transition store, the only part that grows
        without bound (a dense model's size is fixed at creation). On the active-rows
        path the index of active pairs (``_xa``, int64) also changes size, but never
        exceeds 8 bytes per feature-action pair, the size of the trace itself; it is
        not counted. The bound covers every row that can be active after that act.
        """
        if not self._t.grows:
            return 0
        thr = self._tthr
        n_c = int(np.count_nonzero(sensors > thr))
        if n_c == 0:
            return 0
        if self._whole:
            if not self.acts and not act_first:
                return 0  # X is all zeros before the first act
            rows = np.flatnonzero(self._x > (0.0 if act_first else thr))
        else:
            xa = self._xa
            rows = xa if act_first or thr == 0.0 else xa[self._x[xa] > thr]
        if act_first:
            feats = np.flatnonzero(self._f)
            if feats.size:
                idle = np.array([self.n_actions, self.n_actions + 1])  # do-nothing, average
                rows = np.union1d(rows, (feats[:, None] * self._n2 + idle[None, :]).ravel())
        return int(self._t.growth_bytes(rows, n_c)) if rows.size else 0

    @property
    def grows(self) -> bool:
        """Whether the model's size can grow with what it learns (its sparse transition
        store); False: fixed at creation, :meth:`growth_bound` is always 0."""
        return bool(self._t.grows)

    @property
    def feature_trace(self) -> np.ndarray:
        """A copy of s_bar (eq 4)."""
        return self._f.copy()

    @property
    def nbytes(self) -> int:
        """Approximate bytes held by the model's state."""
        arrays = (self._f, self._x, self._xa, self._occ, self._q)
        held = self._t.nbytes
        return int(sum(a.nbytes for a in arrays) + held)

    @property
    def n_transitions(self) -> int:
        """Stored (feature, action, outcome) co-activations."""
        return int(self._t.nnz)

    def __repr__(self) -> str:
        return (
            f"Cartographer(n_features={self.n_features}, n_actions={self.n_actions}, "
            f"n_rewards={self.n_rewards}, steps={self.steps}, transitions={self.n_transitions})"
        )

    # ----------------------------------------------------------------- snapshots

    def to_bytes(self) -> bytes:
        """A versioned, self-describing, checksummed binary snapshot (no pickle); the
        format is :mod:`fnc_service.model.codec`'s."""
        return codec.encode(self.state())

    @classmethod
    def from_bytes(cls, blob: bytes) -> Cartographer:
        """Restore a model from :meth:`to_bytes`; raises SnapshotError on any defect."""
        return cls.from_state(codec.decode(blob))

    def state(self) -> codec.ModelState:
        """The model's whole state as a value (arrays are the model's own: read only)."""
        ptr, cols, vals = self._t.to_csr()
        rows = np.flatnonzero(self._x)
        return codec.ModelState(
            dims=(self.n_features, self.n_actions, self.n_rewards),
            params=dict(self._params),
            steps=self.steps,
            acts=self.acts,
            f=self._f,
            x_rows=rows.astype(np.int64),
            x_vals=self._x[rows],
            occ=self._occ,
            q=self._q,
            t_ptr=ptr,
            t_cols=cols,
            t_vals=vals,
        )

    @classmethod
    def from_state(cls, state: codec.ModelState) -> Cartographer:
        """A model holding ``state`` (as checked by :func:`codec.decode`; copied)."""
        M, N, K = state.dims
        try:
            model = cls(M, N, K, **state.params)
        except (TypeError, ValueError) as exc:
            raise SnapshotError(f"invalid header ({exc})") from exc
        rows = M * model._n2
        model._t = model._store_type.from_csr(rows, M, state.t_ptr, state.t_cols, state.t_vals)
        model._f = state.f.astype(np.float64, copy=True)
        model._x = np.zeros(rows)
        model._x[state.x_rows] = state.x_vals
        # Whole-array traces keep no list of active rows.
        model._xa = (
            np.zeros(0, np.int64) if model._whole else state.x_rows.astype(np.int64, copy=True)
        )
        model._occ = state.occ.astype(np.float64, copy=True)
        model._q = np.array(state.q, dtype=np.float64, order="C", copy=True)
        model.steps, model.acts = state.steps, state.acts
        return model
