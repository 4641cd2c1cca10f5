"""Offline evaluation: replay a recorded stream into fresh models with other params.

The engine behind ``fnc evaluate`` (``clients/evaluate.py`` is its command line and
brings the planner). A recorded stream is either an instance's journal in a data
directory (:func:`read_journal`: read-only, the way ``fnc replay`` reads it) or a list
of step records made from a log file (:func:`stream_from_steps`). Every candidate gets
a fresh :class:`~fnc_service.daemon.instance.Instance` (no store) whose model has the
candidate's params, and the stream's records go through the daemon's own record
interpreter (``Instance._replay``, what a restart runs): rewards arrive with the next
observation, pending steps are completed with no action by a newer one, feedback
records (with ``at_seq`` or without) and episode ends apply exactly as they did live.
A subclass of the instance (:class:`_Probe`) only listens at the moment each step is
completed, so nothing of the daemon's semantics is written twice::

    stream = read_journal(Path("var/robot1"))
    results = evaluate(stream, [{}, {"learning_rate": 0.1}], planner=lambda: Planner(seed=0))
    results[0].summary()           # the baseline: the instance's recorded params

What is measured, per candidate (README, "Offline evaluation"):

- **Reward prediction error**, per channel: right after step t's observation is applied
  (before its action: the prediction a planner querying ``predict`` between observe and
  act sees; a feedback message that arrives before the action does not change it), the
  model's prediction of channel k for the action then taken (column j; all zeros: "do
  nothing", column N) is kept; the reward of channel k that then rates step
  t (the next observation's, or a feedback record's naming ``at_seq: t``, or without
  ``at_seq`` the last completed step) is compared with it. MAE and RMSE per channel;
  an absent reward is skipped and counted. Steps whose action sets several actions at
  once are skipped (counted): the model predicts one column per action.
- **Log-likelihood** of the next observation: ``sum_k y_k log p_k + (1 - y_k) log(1 -
  p_k)`` over the M features, with ``p = outcomes[j]`` predicted at step t (eq 7-8),
  clipped to ``[1e-6, 1 - 1e-6]``, and ``y`` the sensors observed at step t+1 (fuzzy
  values are the targets of a Bernoulli cross-entropy); the mean per step. Nothing is
  paired across an episode end.
- **Agreement** (with ``planner``): a planner fed, at every completed step, the
  candidate's prediction above and the step's sensors, as an agent's planner would be; how often its
  choice equals the action logged (overall and over the last ``window`` decisions).
- **Planner replay** (with ``planner`` and ``replay=True``): the replay method of Li et
  al. (2011), "Unbiased offline evaluation of contextual-bandit-based news article
  recommendation algorithms": a second planner decides at every step that has a reward,
  from a second model fed **only** the steps where its choice equalled the logged action
  (its prediction for the step's sensors is a what-if query of that model); the mean
  reward over those matched steps estimates what the planner would have earned. It is
  unbiased when the logging policy chose uniformly at random among the N actions,
  independently of the history, and the world is a bandit (each step's reward depends
  on its sensors and action only). The planner's own state is restored after each
  unmatched decision (``copy.deepcopy``), so it too depends on matched steps only.
"""

from __future__ import annotations

import collections
import copy
import math
import os
import tempfile
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from fnc_service.daemon.config import InstanceSpec
from fnc_service.daemon.instance import Instance, build_model
from fnc_service.daemon.replay import copy_instance_files
from fnc_service.model import Prediction
from fnc_service.model.history import DEFAULT_MAX_BYTES, DEFAULT_WINDOW
from fnc_service.storage.recovery import recover_directory
from fnc_service.storage.snapshots import SnapshotDamaged, classify, read_snapshot, snapshot_name
from protocol import messages
from protocol.errors import ConflictError, GapError, InvalidError, SnapshotError, StorageError

__all__ = [
    "EPS",
    "CandidateResult",
    "Stream",
    "channel_rewards",
    "evaluate",
    "read_journal",
    "stream_from_steps",
]

#: Probabilities are clipped to [EPS, 1 - EPS] in the log-likelihood.
EPS = 1e-6
#: Completed steps whose predictions are remembered for rewards that name their step
#: (``at_seq``): the feedback window's length (``[limits] feedback_window``).
PAIR_WINDOW = 10_000


@dataclass
class Stream:
    """A recorded stream: the instance's spec and its records in order.

    ``start`` is the snapshot meta the stream starts after when the journal's beginning
    was pruned (then the models start empty at that point: ``complete`` False)."""

    source: str
    spec: InstanceSpec
    records: list[dict]
    complete: bool = True
    start: dict | None = None
    warnings: list[str] = field(default_factory=list)


# ---------------------------------------------------------------------- sources
def read_journal(directory: Path, *, tmp_dir: Path | None = None) -> Stream:
    """The stream journalled in an instance's directory ``<data-dir>/<name>``, read only.

    The files are copied first (:func:`fnc_service.daemon.replay.copy_instance_files`: a
    consistent prefix even while a daemon appends), and the storage package's recovery
    reads the copy: a torn last record is cut off there, with a warning. The stream
    starts at the beginning (``journal-0000000000``) while the directory still holds it
    (until the ``[snapshot] keep``-th snapshot prunes it), else after the oldest snapshot
    kept. The spec (dimensions, params) comes from the newest valid snapshot."""
    directory = Path(directory)
    if not directory.exists():
        raise StorageError(f"{directory}: no such directory")
    if not directory.is_dir():
        raise StorageError(f"{directory}: not a directory")
    try:
        names = os.listdir(directory)
    except OSError as exc:
        raise StorageError(f"{directory}: cannot read: {exc.strerror or exc}") from exc
    kinds = [c for n in names if (c := classify(n)) and (directory / n).is_file()]
    if not any(kind in ("snapshot", "segment") for kind, _ in kinds):
        raise StorageError(
            f"{directory}: not an instance directory (no snapshot-*.fncs or journal-*.fncj "
            "files; give <data-dir>/<name>, or --data <data-dir> NAME)"
        )
    warnings: list[str] = []
    with tempfile.TemporaryDirectory(prefix="fnc-evaluate-", dir=tmp_dir) as tmp:
        work = Path(tmp) / directory.name
        work.mkdir()
        copy_instance_files(directory, work)
        snaps = sorted(
            g for n in os.listdir(work) if (c := classify(n)) for k, g in [c] if k == "snapshot"
        )
        segs = {g for n in os.listdir(work) if (c := classify(n)) for k, g in [c] if k == "segment"}
        metas: dict[int, dict] = {}
        for gen in snaps:
            try:
                metas[gen] = read_snapshot(work / snapshot_name(gen), gen)[1]
            except (SnapshotDamaged, OSError) as exc:
                warnings.append(f"{snapshot_name(gen)}: skipped ({exc})")
        if not metas:
            raise SnapshotError(
                f"{directory}: no valid snapshot, so the instance's spec (dimensions, "
                "params) is unknown"
            )
        try:
            spec = InstanceSpec.model_validate(metas[max(metas)]["spec"])
        except Exception as exc:  # pydantic ValidationError, KeyError
            raise SnapshotError(f"{directory}: snapshot meta.spec invalid: {exc}") from exc
        start: dict | None = None
        oldest = min(metas)
        if 0 in segs:
            keep = None  # the journal from the beginning: every snapshot goes
        elif _empty(metas[oldest]):
            keep = oldest  # the snapshot taken at create: the stream starts there
        else:
            keep = oldest
            start = metas[keep]
            warnings.append(
                f"the journal before snapshot {keep} (seq {start.get('last_seq')}) was "
                "pruned with its snapshots ([snapshot] keep): the evaluation covers the "
                "steps after it, from empty models"
            )
        for gen in snaps:
            if gen != keep:
                os.unlink(work / snapshot_name(gen))
        rec = recover_directory(work)
        if rec.tail is not None:
            os.close(rec.tail.fd)
        warnings += [w.replace(str(work), str(directory)) for w in rec.warnings]
    return Stream(
        source=str(directory),
        spec=spec,
        records=list(rec.records),
        complete=start is None,
        start=start,
        warnings=warnings,
    )


def stream_from_steps(
    steps: Iterable[dict],
    *,
    n_features: int,
    n_actions: int,
    n_rewards: int,
    source: str,
    name: str = "log",
) -> Stream:
    """A stream of step maps ``{sensors, rewards?, actions?, end?}`` (a log file's), seq
    0, 1, 2, ... in order; the spec has default params (a log records none)."""
    records = []
    for seq, step in enumerate(steps):
        rec: dict[str, Any] = {"t": "step", "seq": seq}
        for key in ("sensors", "rewards", "actions"):
            if step.get(key) is not None:
                rec[key] = step[key]
        if step.get("end"):
            rec["end"] = True
        records.append(rec)
    spec = InstanceSpec(name=name, n_features=n_features, n_actions=n_actions, n_rewards=n_rewards)
    return Stream(source=source, spec=spec, records=records)


def _empty(meta: dict) -> bool:
    """A snapshot of an instance before anything was applied (the one ``create`` takes)."""
    counters = meta.get("counters") or {}
    return (
        meta.get("last_seq") is None and not counters.get("steps") and not counters.get("feedback")
    )


# ---------------------------------------------------------------------- model reads
def channel_rewards(model: Any, sensors: np.ndarray | None = None) -> np.ndarray:
    """Eq (12) per channel, ``(N+2, K)``: the predicted reward of each action on each
    channel for the current trace (or ``sensors``); ``predict().rewards`` is their sum
    over channels. The model's ``predict`` sums the channels, so this reads its Q."""
    s = model.feature_trace_ref() if sensors is None else sensors
    M, n2, K = model.n_features, model.n_actions + 2, model.n_rewards
    active = np.flatnonzero(s)
    if K == 0 or not active.size:
        return np.zeros((n2, K))
    sa = s[active]
    q = np.moveaxis(model._q.reshape(K, M, n2)[:, active], 0, -1)  # (A, N+2, K)
    if model.params["reward_aggregation"] == "max":
        per = (sa[:, None, None] * q).max(axis=0)
        if active.size < M:
            per = np.maximum(per, 0.0)
    else:
        per = (sa[:, None, None] * q).sum(axis=0) / np.cumsum(sa)[-1]
    return np.asarray(per)


def _view(model: Any) -> tuple[Prediction, np.ndarray]:
    """The model's prediction now (copies) and its rewards per channel."""
    p = model.predict_valid(None, outcomes=True)
    return (
        Prediction(np.array(p.outcomes), np.array(p.rewards), np.array(p.uncertainties)),
        channel_rewards(model).copy(),
    )


def _column(actions: np.ndarray, n: int) -> int | None:
    """The prediction column of an action vector: j, N for none, None for several."""
    ones = np.flatnonzero(actions)
    if ones.size == 0:
        return n
    return int(ones[0]) if ones.size == 1 else None


# ---------------------------------------------------------------------- scoring
@dataclass
class _Done:
    """A completed step: what was predicted for it before its action was applied."""

    seq: int
    column: int | None
    rewards: np.ndarray | None  # (K,) per channel, for the column
    outcomes: np.ndarray | None  # (M,) for the column


@dataclass
class CandidateResult:
    """What one candidate scored (see the module docstring)."""

    label: str
    overrides: dict
    params: dict
    channels: list[str]
    records: int = 0
    skipped: int = 0
    decisions: int = 0
    multi_action: int = 0
    err_n: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    err_abs: np.ndarray = field(default_factory=lambda: np.zeros(0))
    err_sq: np.ndarray = field(default_factory=lambda: np.zeros(0))
    absent: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    ll_n: int = 0
    ll_sum: float = 0.0
    agree_n: int = 0
    agree: int = 0
    agree_window: collections.deque = field(default_factory=collections.deque)
    replay_events: int = 0
    replay_matched: int = 0
    replay_reward: float = 0.0
    logged_reward: float = 0.0
    warnings: list[str] = field(default_factory=list)
    predictions: dict[int, Any] = field(default_factory=dict)

    def summary(self) -> dict:
        """JSON-ready figures (None where nothing was measured)."""
        channels = {}
        for k, name in enumerate(self.channels):
            n = int(self.err_n[k])
            channels[name] = {
                "n": n,
                "absent": int(self.absent[k]),
                "mae": float(self.err_abs[k] / n) if n else None,
                "rmse": math.sqrt(self.err_sq[k] / n) if n else None,
            }
        window = len(self.agree_window)
        out: dict[str, Any] = {
            "label": self.label,
            "overrides": self.overrides,
            "params": self.params,
            "records": self.records,
            "skipped_records": self.skipped,
            "decisions": self.decisions,
            "multi_action_steps": self.multi_action,
            "reward_error": channels,
            "log_likelihood": {
                "n": self.ll_n,
                "per_step": self.ll_sum / self.ll_n if self.ll_n else None,
            },
        }
        if self.agree_n:
            out["agreement"] = {
                "n": self.agree_n,
                "rate": self.agree / self.agree_n,
                "window": window,
                "rate_window": sum(self.agree_window) / window if window else None,
            }
        if self.replay_events:
            m = self.replay_matched
            out["planner_replay"] = {
                "events": self.replay_events,
                "matched": m,
                "reward_per_step": self.replay_reward / m if m else None,
                "logged_reward_per_step": self.logged_reward / self.replay_events,
            }
        if self.warnings:
            out["warnings"] = self.warnings
        return out


class _Probe(Instance):
    """An instance that tells its scorer about each message it applies and each step it
    is about to complete."""

    scorer: _Scorer

    def _apply(self, step: messages.CheckedStep) -> bool:
        self.scorer.before_apply(self, step)
        advanced = super()._apply(step)
        self.scorer.after_apply(self, step)
        return advanced

    def _act(self, seq: int, actions: np.ndarray) -> None:
        self.scorer.before_act(self, seq, actions)
        super()._act(seq, actions)


class _Scorer:
    """Listens to one candidate's instance and keeps its figures."""

    def __init__(
        self,
        result: CandidateResult,
        spec: InstanceSpec,
        *,
        planner: Callable[[], Any] | None,
        replay: bool,
        window: int,
        keep: set[int],
        pair_window: int = PAIR_WINDOW,
    ) -> None:
        self.r = result
        self.pair_window = pair_window
        self.keep = keep
        self.window = window
        self.agreer = planner() if planner is not None else None
        self.replayer = planner() if planner is not None and replay else None
        self.filtered: Instance | None = None
        if self.replayer is not None:
            self.filtered = Instance(spec, build_model(spec))
        self.filtered_seq = 0
        self.last: _Done | None = None
        self.done: collections.OrderedDict[int, _Done] = collections.OrderedDict()
        self.incoming: messages.CheckedStep | None = None
        self.paired = False
        self.sensors: np.ndarray | None = None  # of the last observed step
        self.decision: tuple[_Done, int, np.ndarray, np.ndarray] | None = None
        # The prediction (and its channels) right after the last observation, while that
        # step waits for its action: what a planner querying predict then sees.
        self.observed: tuple[int, Any, np.ndarray] | None = None

    # -- hooks (the instance's lock is not taken in replay; single thread)
    def before_apply(self, inst: Instance, step: messages.CheckedStep) -> None:
        self.incoming, self.paired = step, step.sensors is None

    def before_act(self, inst: Instance, seq: int, actions: np.ndarray) -> None:
        step = self.incoming
        own = step is not None and step.sensors is not None and seq == step.seq
        if own and not self.paired:
            self._pair_observation(step)  # type: ignore[arg-type]
        sensors = step.sensors if own else self.sensors  # type: ignore[union-attr]
        model = inst.model
        n = model.n_actions
        if self.observed is not None and self.observed[0] == seq:
            _seq, p, per = self.observed  # taken when the step's observation was applied
        else:  # observation and action in one message: this is that moment
            p, per = _view(model)
        self.observed = None
        if seq in self.keep:
            self.r.predictions[seq] = p
        j = _column(actions, n)
        self.r.decisions += 1
        done = _Done(seq, j, None, None)
        if j is None:
            self.r.multi_action += 1
        else:
            done.rewards = per[j].copy()
            done.outcomes = np.array(p.outcomes[j])
        if self.agreer is not None and j is not None and sensors is not None:
            agreed = int(self.agreer.choose_index(p, sensors) == j)
            if hasattr(self.agreer, "taken"):  # its counts follow the logged actions
                self.agreer.taken(j)
            self.r.agree_n += 1
            self.r.agree += agreed
            self.r.agree_window.append(agreed)
            if len(self.r.agree_window) > self.window:
                self.r.agree_window.popleft()
        if self.replayer is not None and j is not None and sensors is not None:
            self._replay_decide(done, sensors, actions)
        self.last = done
        self.done[seq] = done
        if len(self.done) > self.pair_window:
            self.done.popitem(last=False)

    def after_apply(self, inst: Instance, step: messages.CheckedStep) -> None:
        if not self.paired:
            self._pair_observation(step)
        if step.sensors is not None:
            self.sensors = step.sensors
            if step.actions is None and not step.end:  # its action comes later
                self.observed = (step.seq, *_view(inst.model))
        if step.end:
            self.last = None  # nothing rates the end step; the next episode starts fresh
            self._replay_unrated()
        self.incoming = None

    def before_feedback(self, inst: Instance, record: dict) -> tuple[int, float, _Done | None]:
        """What a feedback record will rate (before it is applied; InvalidError for a
        channel the instance does not have, as its replay would raise)."""
        k = inst.resolve_channel(record.get("channel"))  # type: ignore[arg-type]
        at, value = record.get("at_seq"), record.get("value")
        target = self.last if at is None else self.done.get(at)
        if isinstance(value, bool) or not isinstance(value, int | float):
            return k, 0.0, None  # not a number: the replay refuses the record
        return k, float(value), target

    def feedback_applied(self, k: int, value: float, target: _Done | None) -> None:
        if target is not None and target.rewards is not None:
            self._error(k, value, target)

    # -- measures
    def _error(self, k: int, value: float, done: _Done) -> None:
        e = value - float(done.rewards[k])  # type: ignore[index]
        self.r.err_n[k] += 1
        self.r.err_abs[k] += abs(e)
        self.r.err_sq[k] += e * e

    def _pair_observation(self, step: messages.CheckedStep) -> None:
        """The observation ``step`` rates the last completed step (SPEC 15, step 1)."""
        self.paired = True
        done = self.last
        if done is None or done.column is None:
            if done is not None:
                self._replay_unrated()
            return
        present = step.reward_present
        values = step.reward_values
        for k in range(len(self.r.channels)):
            if present is not None and present[k]:
                self._error(k, float(values[k]), done)  # type: ignore[index]
            else:
                self.r.absent[k] += 1
        y = step.sensors
        p = np.clip(done.outcomes, EPS, 1.0 - EPS)  # type: ignore[arg-type]
        self.r.ll_n += 1
        self.r.ll_sum += float(np.sum(y * np.log(p) + (1.0 - y) * np.log1p(-p)))  # type: ignore[operator]
        done.outcomes = None  # kept for at_seq rewards: only its K predicted rewards
        self._replay_rated(step)

    # -- the replay method (Li et al. 2011)
    def _replay_decide(self, done: _Done, sensors: np.ndarray, actions: np.ndarray) -> None:
        assert self.filtered is not None and self.replayer is not None
        saved = copy.deepcopy(self.replayer)
        p = self.filtered.model.predict_valid(np.asarray(sensors, dtype=np.float64))
        choice = self.replayer.choose_index(p, sensors)
        if choice != done.column:
            self.replayer = saved  # unmatched: the planner's state depends on matched steps only
            self.decision = (done, 0, sensors, actions)
            return
        seq = self.filtered_seq
        self.filtered_seq += 1
        self.filtered._replay(
            {
                "t": "step",
                "seq": seq,
                "sensors": np.asarray(sensors).tolist(),
                "actions": np.asarray(actions).tolist(),
            }
        )
        self.decision = (done, 1, sensors, actions)

    def _replay_rated(self, step: messages.CheckedStep) -> None:
        """The reward of the pending replay decision arrived with ``step``."""
        if self.decision is None:
            return
        _done, matched, _s, _a = self.decision
        self.decision = None
        present = step.reward_present
        if present is None or not present.any():
            return  # no reward: not an event of the estimate
        total = float(step.reward_values[present].sum())  # type: ignore[index]
        self.r.replay_events += 1
        self.r.logged_reward += total
        if matched:
            assert self.filtered is not None
            self.r.replay_matched += 1
            self.r.replay_reward += total
            # Right after that step's completion, before any other step of the filtered
            # model: the current trace is the one the step left (``at_seq`` without the
            # history's replay of it).
            for k in np.flatnonzero(present).tolist():
                self.filtered._replay(
                    {
                        "t": "feedback",
                        "channel": k,
                        "value": float(step.reward_values[k]),  # type: ignore[index]
                    }
                )

    def _replay_unrated(self) -> None:
        self.decision = None


def _label(overrides: dict) -> str:
    if not overrides:
        return "baseline"
    return ", ".join(f"{k}={v}" for k, v in overrides.items())


def evaluate(
    stream: Stream,
    candidates: list[dict],
    *,
    planner: Callable[[], Any] | None = None,
    replay: bool = False,
    window: int = 1000,
    keep_predictions: Iterable[int] = (),
    feedback_window: int | None = None,
    feedback_window_bytes: int | None = None,
) -> list[CandidateResult]:
    """Replay ``stream`` once per candidate (a dict of params overriding the recorded
    ones; ``{}`` is the baseline) and score each (module docstring). ``planner``: a
    factory of planners (``lambda: Planner(seed=0)``) for the agreement and, with
    ``replay``, the planner replay. ``keep_predictions``: seqs whose prediction (taken
    right after the step's observation) is kept in ``CandidateResult.predictions``.
    ``feedback_window*``: the daemon's ``[limits]`` of those names, if not the defaults
    (rewards with ``at_seq`` then rate the steps that window kept, as live).

    InvalidError naming the candidate and the option for params the model refuses."""
    if not isinstance(window, int) or window < 1:
        raise InvalidError(f"window: expected an integer >= 1, got {window!r}")
    specs = []
    for i, overrides in enumerate(candidates):
        if not isinstance(overrides, dict):
            raise InvalidError(
                f"candidate {i}: params: expected a JSON object, got {type(overrides).__name__}"
            )
        spec = stream.spec.model_copy(update={"params": {**stream.spec.params, **overrides}})
        try:
            model = build_model(spec)
        except (InvalidError, ValueError, TypeError) as exc:
            msg = getattr(exc, "message", None) or str(exc)
            raise InvalidError(f"candidate {i} ({_label(overrides)}): {msg}") from None
        specs.append((overrides, spec, model))
    keep = set(keep_predictions)
    history = {
        "feedback_window": DEFAULT_WINDOW if feedback_window is None else feedback_window,
        "feedback_window_bytes": DEFAULT_MAX_BYTES
        if feedback_window_bytes is None
        else feedback_window_bytes,
    }
    channels = stream.spec.channel_names()
    out = []
    for overrides, spec, model in specs:
        K = spec.n_rewards
        result = CandidateResult(
            label=_label(overrides),
            overrides=dict(overrides),
            params=dict(model.params),
            channels=list(channels),
            err_n=np.zeros(K, dtype=np.int64),
            err_abs=np.zeros(K),
            err_sq=np.zeros(K),
            absent=np.zeros(K, dtype=np.int64),
        )
        inst = _Probe(spec, model, **history)
        scorer = _Scorer(
            result,
            spec,
            planner=planner,
            replay=replay,
            window=window,
            keep=keep,
            pair_window=history["feedback_window"],
        )
        inst.scorer = scorer
        if stream.start is not None:  # the stream starts after a snapshot: its positions
            inst._load_meta({k: v for k, v in stream.start.items() if k != "trace_history"})
        for i, record in enumerate(stream.records):
            result.records += 1
            fb = None
            try:
                if isinstance(record, dict) and record.get("t") == "feedback":
                    fb = scorer.before_feedback(inst, record)
                inst._replay(record)
            except (InvalidError, GapError, ConflictError) as exc:  # skipped, never half-applied
                result.skipped += 1
                scorer.incoming = None
                if len(result.warnings) < 10:
                    result.warnings.append(f"record {i} skipped: {exc}")
                continue
            if fb is not None:
                scorer.feedback_applied(*fb)
        out.append(result)
    return out
