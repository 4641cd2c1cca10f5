"""Schemas of protocol v1 messages: parse (wire map -> typed object) and build (-> wire map).

Parsing checks structure and types; checks that need an instance's dimensions
(lengths, ranges) are done by :func:`check_step` / :func:`check_predict` with
the numeric validators of :mod:`protocol.validate`. Every failure raises an
:class:`~protocol.errors.InvalidError` subclass naming the offending field.
The language-neutral description is ``protocol/SPEC.md``.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Any

import numpy as np

from . import validate
from .errors import FieldTypeError, InvalidError, ValueRangeError
from .keys import validate_name

__all__ = [
    "Step",
    "CheckedStep",
    "Reward",
    "WRITER_PATTERN",
    "parse_stream",
    "parse_info",
    "PredictRequest",
    "Event",
    "parse_step",
    "parse_batch",
    "BATCH_FIELD",
    "DEFAULT_MAX_BATCH_STEPS",
    "parse_reward",
    "parse_predict",
    "parse_event",
    "check_step",
    "check_predict",
    "step_to_wire",
    "reward_to_wire",
    "predict_to_wire",
    "prediction_to_wire",
    "event_to_wire",
]

_STEP_KEYS = frozenset({"seq", "sensors", "rewards", "actions", "writer", "n", "end"})
_REWARD_KEYS = frozenset({"channel", "value", "source", "writer", "n", "at_seq"})
_INFO_KEYS = frozenset({"writer"})
#: A writer id (the stream a step or reward message belongs to): like an instance name.
WRITER_PATTERN = re.compile(r"[A-Za-z0-9_.-]{1,64}")
_PREDICT_KEYS = frozenset({"sensors", "min_seq", "outcomes", "timeout_ms"})
_MAX_SEQ = validate.SEQ_MAX
_REWARD_MAX = validate.REWARD_MAX


def reject_unknown(obj: dict[str, Any], allowed: frozenset[str], what: str) -> None:
    extra = set(obj) - allowed
    if extra:
        names = sorted(map(str, extra))
        shown = [name if len(name) <= 64 else name[:61] + "..." for name in names[:10]]
        more = f" and {len(names) - 10} more" if len(names) > 10 else ""
        raise InvalidError(f"{what}: unknown field(s) {shown}{more}; allowed: {sorted(allowed)}")


def _list_or_none(obj: dict[str, Any], field: str) -> list[Any] | None:
    value = obj.get(field)
    if value is None:
        return None
    if not isinstance(value, list):
        raise FieldTypeError(field, "a list", value)
    return value


@dataclass(frozen=True, slots=True)
class Step:
    """One agent step as parsed from the wire (values not yet checked against an
    instance). ``sensors`` set: observe ``seq``; ``actions`` set: complete it; ``end``:
    this observation is the last of its episode (SPEC section 3.3)."""

    seq: int
    sensors: Any = None
    rewards: Any = None
    actions: Any = None
    #: The stream this message belongs to (SPEC section 3): writer id and message number.
    writer: str | None = None
    n: int | None = None
    end: bool = False


@dataclass(frozen=True, slots=True)
class CheckedStep:
    """A :class:`Step` checked against an instance's dimensions by :func:`check_step`:
    what an instance applies, with nothing left to check.

    ``sensors``: float64 (M,) in [0, 1]; ``reward_values``/``reward_present``: float64
    and bool (K,) (0.0 where absent); ``actions``: float64 (N,) of 0/1. ``source`` is the
    step as received (what a journal records).
    """

    source: Step
    sensors: np.ndarray | None
    reward_values: np.ndarray | None
    reward_present: np.ndarray | None
    actions: np.ndarray | None

    @property
    def seq(self) -> int:
        return self.source.seq

    @property
    def writer(self) -> str | None:
        return self.source.writer

    @property
    def n(self) -> int | None:
        return self.source.n

    @property
    def end(self) -> bool:
        return self.source.end

    @property
    def rewards(self) -> list[float | None] | None:
        """The rewards as a list of float-or-None (None: no observation)."""
        if self.reward_values is None or self.reward_present is None:
            return None
        return [
            float(v) if p else None
            for v, p in zip(self.reward_values.tolist(), self.reward_present.tolist(), strict=True)
        ]


def parse_stream(obj: dict[str, Any], what: str) -> tuple[str | None, int | None]:
    """The optional ``(writer, n)`` pair of a step or reward message: both or neither."""
    writer, n = obj.get("writer"), obj.get("n")
    if writer is None and n is None:
        return None, None
    if writer is None or n is None:
        raise InvalidError(
            f"{what}: 'writer' and 'n' go together; got only {'writer' if n is None else 'n'}"
        )
    if not isinstance(writer, str) or not WRITER_PATTERN.fullmatch(writer):
        raise FieldTypeError("writer", "1-64 characters of [A-Za-z0-9_.-]", writer)
    return writer, validate.seq_number(n, "n")


# The fast paths build their (frozen) values through the slots' own setters: a frozen
# dataclass's __init__ sets each field through object.__setattr__, about 1 us a value on
# this project's machine, paid twice for every step message (Step and CheckedStep).
_new = object.__new__
_STEP_SET = tuple(getattr(Step, f).__set__ for f in Step.__slots__)
_CHECKED_SET = tuple(getattr(CheckedStep, f).__set__ for f in CheckedStep.__slots__)


def _new_step(
    seq: int, sensors: Any, rewards: Any, actions: Any, writer: Any, n: Any, end: bool
) -> Step:
    """``Step(seq, sensors, rewards, actions, writer, n, end)``, faster."""
    st = _new(Step)
    s_seq, s_sensors, s_rewards, s_actions, s_writer, s_n, s_end = _STEP_SET
    s_seq(st, seq)
    s_sensors(st, sensors)
    s_rewards(st, rewards)
    s_actions(st, actions)
    s_writer(st, writer)
    s_n(st, n)
    s_end(st, end)
    return st


def _new_checked(step: Step, sensors: Any, values: Any, present: Any, actions: Any) -> CheckedStep:
    """``CheckedStep(step, sensors, values, present, actions)``, faster."""
    ch = _new(CheckedStep)
    s_source, s_sensors, s_values, s_present, s_actions = _CHECKED_SET
    s_source(ch, step)
    s_sensors(ch, sensors)
    s_values(ch, values)
    s_present(ch, present)
    s_actions(ch, actions)
    return ch


def parse_step(obj: dict[str, Any]) -> Step:
    """The step in a decoded wire map; InvalidError naming the field otherwise."""
    step = _parse_step_fast(obj)
    return step if step is not None else _parse_step(obj)


#: The one field of a step batch (SPEC 3.4, revision 1.5): ``{"steps": [step, ...]}``.
BATCH_FIELD = "steps"
#: Default of the service limit ``max_batch_steps`` (SPEC 11).
DEFAULT_MAX_BATCH_STEPS = 1024


def parse_batch(obj: dict[str, Any], max_steps: int = DEFAULT_MAX_BATCH_STEPS) -> list[Any]:
    """The messages of a step batch (a decoded map holding ``steps``), unchecked: each is
    judged on its own as a step. InvalidError for the batch as a whole otherwise (a field
    beside ``steps``, not a list, empty, or more than ``max_steps`` messages)."""
    if len(obj) != 1:
        reject_unknown(obj, frozenset({BATCH_FIELD}), "step batch")
    steps = obj[BATCH_FIELD]
    if type(steps) is not list:
        raise FieldTypeError(BATCH_FIELD, "a list of step messages", steps)
    if not 1 <= len(steps) <= max_steps:
        raise ValueRangeError(BATCH_FIELD, f"1 to {max_steps} step messages", len(steps))
    return steps


def _parse_step(obj: dict[str, Any]) -> Step:
    reject_unknown(obj, _STEP_KEYS, "step")
    if "seq" not in obj:
        raise InvalidError("step: missing field 'seq'")
    seq = validate.seq_number(obj["seq"], "seq")
    writer, n = parse_stream(obj, "step")
    sensors = _list_or_none(obj, "sensors")
    rewards = _list_or_none(obj, "rewards")
    actions = _list_or_none(obj, "actions")
    end = obj.get("end")
    if end is None:
        end = False  # nil is the field left out (SPEC 1)
    elif type(end) is not bool:
        raise FieldTypeError("end", "true, false or nil", end)
    if sensors is None:
        if rewards is not None:
            raise InvalidError("step: 'rewards' given without 'sensors'; send both in one step")
        if actions is None:
            raise InvalidError(
                "step: needs 'sensors' (observe) or 'actions' (complete), got neither"
            )
        if end:
            raise InvalidError(
                "step: 'end' marks the last observation of an episode; it needs 'sensors'"
            )
    return Step(seq, sensors, rewards, actions, writer, n, end)


_FLOAT, _INT = float, int
_WRITER = WRITER_PATTERN.fullmatch


def _parse_step_fast(obj: dict[str, Any]) -> Step | None:
    """:func:`_parse_step` for the common well-formed map in a few comparisons; None:
    anything unusual, so that the full parser decides and names the error."""
    seq = obj.get("seq")
    if type(seq) is not _INT or not 0 <= seq <= _MAX_SEQ or not _STEP_KEYS.issuperset(obj):
        return None
    sensors, rewards, actions = obj.get("sensors"), obj.get("rewards"), obj.get("actions")
    if sensors is None and (rewards is not None or actions is None):
        return None
    writer, n = obj.get("writer"), obj.get("n")
    if (writer is not None or n is not None) and (
        type(writer) is not str
        or type(n) is not _INT
        or not 0 <= n <= _MAX_SEQ
        or not _WRITER(writer)
    ):
        return None
    end = obj.get("end", False)
    if end is not False and (end is not True or sensors is None):
        return None
    return _new_step(seq, sensors, rewards, actions, writer, n, end)


def check_step(step: Step, n_features: int, n_actions: int, n_rewards: int) -> CheckedStep:
    """Validate lengths and values against an instance's dimensions (M, N, K): the one
    check a step gets. InvalidError naming the field otherwise."""
    checked = _check_step_fast(step, n_features, n_actions, n_rewards)
    return checked if checked is not None else _check_step(step, n_features, n_actions, n_rewards)


def _check_step(step: Step, n_features: int, n_actions: int, n_rewards: int) -> CheckedStep:
    sensors = values = present = actions = None
    if step.sensors is not None:
        sensors = validate.unit_vector(step.sensors, n_features, "sensors")
        if step.rewards is None:
            values, present = np.zeros(n_rewards), np.zeros(n_rewards, dtype=bool)
        else:
            values, present = validate.reward_vector(step.rewards, n_rewards, "rewards")
    if step.actions is not None:
        actions = validate.binary_vector(step.actions, n_actions, "actions")
    return CheckedStep(step, sensors, values, present, actions)


def _check_step_fast(step: Step, m: int, n: int, k: int) -> CheckedStep | None:
    """:func:`_check_step` for the common message of plain lists, in one Python pass
    (several times faster than numpy on small vectors). None: anything unusual, so that
    the full check decides and names the error. Accepts exactly what it accepts, and
    gives the same arrays (``tests/test_daemon_instance.py`` holds it to that)."""
    sensors, rewards, actions = step.sensors, step.rewards, step.actions
    s_arr = a_arr = values = present = None
    if sensors is not None:
        if type(sensors) is not list or len(sensors) != m:
            return None
        for v in sensors:
            t = type(v)
            if (t is not _FLOAT and t is not _INT) or not 0.0 <= v <= 1.0:
                return None  # also NaN: every comparison with it is False
        if rewards is None:
            values, present = np.zeros(k), np.zeros(k, dtype=bool)
        else:
            if type(rewards) is not list or len(rewards) != k:
                return None
            for v in rewards:
                if v is None:
                    continue
                t = type(v)
                if (t is not _FLOAT and t is not _INT) or not -_REWARD_MAX <= v <= _REWARD_MAX:
                    return None  # also NaN and +-inf
            values = np.array([0.0 if v is None else v for v in rewards], dtype=np.float64)
            present = np.array([v is not None for v in rewards], dtype=bool)
        s_arr = np.array(sensors, dtype=np.float64)
    if actions is not None:
        if type(actions) is not list or len(actions) != n:
            return None
        for v in actions:
            t = type(v)
            if (t is not _FLOAT and t is not _INT) or (v != 0 and v != 1):
                return None
        a_arr = np.array(actions, dtype=np.float64)
    return _new_checked(step, s_arr, values, present, a_arr)


def step_to_wire(
    seq: int,
    sensors: Any = None,
    rewards: Any = None,
    actions: Any = None,
    *,
    writer: str | None = None,
    n: int | None = None,
    end: bool = False,
) -> dict[str, Any]:
    out: dict[str, Any] = {"seq": int(seq)}
    if end:
        if sensors is None:
            raise InvalidError(
                "step: 'end' marks the last observation of an episode; it needs 'sensors'"
            )
        out["end"] = True
    if writer is not None:
        if n is None:
            raise InvalidError("'writer' and 'n' go together; got only 'writer'")
        out["writer"], out["n"] = writer, int(n)
    if sensors is not None:
        out["sensors"] = np.asarray(sensors, dtype=np.float64).tolist()
        if rewards is not None:
            out["rewards"] = [None if r is None else float(r) for r in rewards]
    if actions is not None:
        out["actions"] = [int(a) for a in np.asarray(actions).tolist()]
    return out


@dataclass(frozen=True, slots=True)
class Reward:
    """Human or external feedback on one channel, applied on arrival."""

    channel: int | str
    value: float
    source: str | None = None
    writer: str | None = None
    n: int | None = None
    #: The step this reward rates: applied with the trace right after that step (SPEC 4).
    at_seq: int | None = None


def parse_reward(obj: dict[str, Any]) -> Reward:
    reject_unknown(obj, _REWARD_KEYS, "reward")
    if "channel" not in obj or "value" not in obj:
        raise InvalidError("reward: needs fields 'channel' and 'value'")
    channel = obj["channel"]
    if isinstance(channel, str):
        if not channel:
            raise FieldTypeError("channel", "a channel index or a non-empty name", channel)
    else:
        channel = validate.whole_number(channel, "channel", 0)
    value = validate.reward_value(obj["value"], "value")
    source = obj.get("source")
    if source is not None and not isinstance(source, str):
        raise FieldTypeError("source", "a string", source)
    if source is not None and len(source) > 256:
        raise InvalidError("source: at most 256 characters")
    writer, n = parse_stream(obj, "reward")
    at_seq = obj.get("at_seq")
    if at_seq is not None:
        at_seq = validate.seq_number(at_seq, "at_seq")
    return Reward(channel, value, source, writer, n, at_seq)


def reward_to_wire(
    channel: int | str,
    value: float,
    source: str | None = None,
    *,
    writer: str | None = None,
    n: int | None = None,
    at_seq: int | None = None,
) -> dict[str, Any]:
    out: dict[str, Any] = {"channel": channel, "value": float(value)}
    if source is not None:
        out["source"] = source
    if at_seq is not None:
        out["at_seq"] = int(at_seq)
    if writer is not None:
        if n is None:
            raise InvalidError("'writer' and 'n' go together; got only 'writer'")
        out["writer"], out["n"] = writer, int(n)
    return out


def parse_info(obj: dict[str, Any]) -> str | None:
    """An ``info`` request: ``{}`` or ``{writer}`` (adds that writer's feedback stream)."""
    reject_unknown(obj, _INFO_KEYS, "info")
    writer = obj.get("writer")
    if writer is not None and (not isinstance(writer, str) or not WRITER_PATTERN.fullmatch(writer)):
        raise FieldTypeError("writer", "1-64 characters of [A-Za-z0-9_.-]", writer)
    return writer


@dataclass(frozen=True, slots=True)
class PredictRequest:
    sensors: Any = None
    min_seq: int | None = None
    outcomes: bool = True
    #: How long the service may wait for ``min_seq`` (ms); should not exceed the
    #: caller's query timeout, so that the caller gets ``not_ready`` rather than a timeout.
    timeout_ms: int | None = None


def parse_predict(obj: dict[str, Any]) -> PredictRequest:
    reject_unknown(obj, _PREDICT_KEYS, "predict")
    sensors = _list_or_none(obj, "sensors")
    min_seq = obj.get("min_seq")
    if min_seq is not None:
        min_seq = validate.seq_number(min_seq, "min_seq")
    outcomes = obj.get("outcomes", True)
    if outcomes is None:
        outcomes = True
    if not isinstance(outcomes, bool):
        raise FieldTypeError("outcomes", "a bool", outcomes)
    timeout_ms = obj.get("timeout_ms")
    if timeout_ms is not None:
        timeout_ms = validate.seq_number(timeout_ms, "timeout_ms")
    return PredictRequest(sensors, min_seq, outcomes, timeout_ms)


def check_predict(req: PredictRequest, n_features: int) -> PredictRequest:
    if req.sensors is None:
        return req
    return PredictRequest(
        validate.unit_vector(req.sensors, n_features, "sensors"),
        req.min_seq,
        req.outcomes,
        req.timeout_ms,
    )


def predict_to_wire(
    sensors: Any = None,
    min_seq: int | None = None,
    outcomes: bool = True,
    *,
    timeout_ms: int | None = None,
) -> dict[str, Any]:
    out: dict[str, Any] = {}
    if timeout_ms is not None:
        out["timeout_ms"] = int(timeout_ms)
    if sensors is not None:
        out["sensors"] = np.asarray(sensors, dtype=np.float64).tolist()
    if min_seq is not None:
        out["min_seq"] = int(min_seq)
    if not outcomes:
        out["outcomes"] = False
    return out


def prediction_to_wire(
    seq: int | None, rewards: np.ndarray, uncertainties: np.ndarray, outcomes: np.ndarray | None
) -> dict[str, Any]:
    """The predict reply: lists of N+2 (and N+2 lists of M); last two columns are internal."""
    return {
        "seq": seq,
        "rewards": np.asarray(rewards, dtype=np.float64).tolist(),
        "uncertainties": np.asarray(uncertainties, dtype=np.float64).tolist(),
        "outcomes": None if outcomes is None else np.asarray(outcomes, dtype=np.float64).tolist(),
    }


@dataclass(frozen=True, slots=True)
class Event:
    """Something the service rejected or wants its publishers to know."""

    kind: str
    reason: str
    seq: int | None = None
    extra: dict[str, Any] | None = None


def event_to_wire(kind: str, reason: str, seq: int | None = None, **extra: Any) -> dict[str, Any]:
    out: dict[str, Any] = {"kind": kind, "reason": reason}
    if seq is not None:
        out["seq"] = int(seq)
    out.update(extra)
    return out


def parse_event(obj: dict[str, Any]) -> Event:
    if not isinstance(obj.get("kind"), str) or not isinstance(obj.get("reason"), str):
        raise InvalidError("event: needs string fields 'kind' and 'reason'")
    seq = obj.get("seq")
    extra = {k: v for k, v in obj.items() if k not in ("kind", "reason", "seq")}
    return Event(obj["kind"], obj["reason"], seq, extra or None)


def instance_name(obj: dict[str, Any], field: str = "name") -> str:
    """The validated instance name in an admin request."""
    if field not in obj:
        raise InvalidError(f"missing field {field!r}")
    return validate_name(obj[field], field)
