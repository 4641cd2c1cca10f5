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
from .errors import FieldTypeError, InvalidError
from .keys import validate_name

__all__ = [
    "Step",
    "Reward",
    "WRITER_PATTERN",
    "parse_stream",
    "parse_info",
    "PredictRequest",
    "Event",
    "parse_step",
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

_STEP_KEYS = frozenset({"seq", "sensors", "rewards", "actions", "writer", "n"})
_REWARD_KEYS = frozenset({"channel", "value", "source", "writer", "n", "at_seq"})
_INFO_KEYS = frozenset({"writer"})
#: A writer id (the stream a step or reward message belongs to): like an instance name.
WRITER_PATTERN = re.compile(r"[A-Za-z0-9_.-]{1,64}")
_PREDICT_KEYS = frozenset({"sensors", "min_seq", "outcomes", "timeout_ms"})
_MAX_SEQ = 2**63 - 1


def _reject_unknown(obj: dict[str, Any], allowed: frozenset[str], what: str) -> None:
    extra = set(obj) - allowed
    if extra:
        raise InvalidError(
            f"{what}: unknown field(s) {sorted(extra)}; allowed: {sorted(allowed)}"
        )


def _list_or_none(obj: dict[str, Any], field: str) -> list[Any] | None:
    value = obj.get(field)
    if value is None:
        return None
    if not isinstance(value, list):
        raise FieldTypeError(field, "a list", value)
    return value


@dataclass(frozen=True, slots=True)
class Step:
    """One agent step. ``sensors`` set: observe ``seq``; ``actions`` set: complete it."""

    seq: int
    sensors: Any = None
    rewards: Any = None
    actions: Any = None
    #: The stream this message belongs to (SPEC section 3): writer id and message number.
    writer: str | None = None
    n: int | None = None

    @property
    def observes(self) -> bool:
        return self.sensors is not None


def parse_stream(obj: dict[str, Any], what: str) -> tuple[str | None, int | None]:
    """The optional ``(writer, n)`` pair of a step or reward message: both or neither."""
    writer, n = obj.get("writer"), obj.get("n")
    if writer is None and n is None:
        return None, None
    if writer is None or n is None:
        raise InvalidError(f"{what}: 'writer' and 'n' go together; got only "
                           f"{'writer' if n is None else 'n'}")
    if not isinstance(writer, str) or not WRITER_PATTERN.fullmatch(writer):
        raise FieldTypeError("writer", "1-64 characters of [A-Za-z0-9_.-]", writer)
    return writer, validate.whole_number(n, "n", 0, _MAX_SEQ)


def parse_step(obj: dict[str, Any]) -> Step:
    _reject_unknown(obj, _STEP_KEYS, "step")
    if "seq" not in obj:
        raise InvalidError("step: missing field 'seq'")
    seq = validate.whole_number(obj["seq"], "seq", 0, _MAX_SEQ)
    writer, n = parse_stream(obj, "step")
    sensors = _list_or_none(obj, "sensors")
    rewards = _list_or_none(obj, "rewards")
    actions = _list_or_none(obj, "actions")
    if sensors is None:
        if rewards is not None:
            raise InvalidError("step: 'rewards' given without 'sensors'; send both in one step")
        if actions is None:
            raise InvalidError(
                "step: needs 'sensors' (observe) or 'actions' (complete), got neither"
            )
    return Step(seq, sensors, rewards, actions, writer, n)


def check_step(step: Step, n_features: int, n_actions: int, n_rewards: int) -> Step:
    """Validate lengths and values against an instance; returns a Step holding numpy arrays.

    ``rewards`` becomes a list of float-or-None of length ``n_rewards`` (all None if omitted).
    """
    sensors: np.ndarray | None = None
    rewards: list[float | None] | None = None
    actions: np.ndarray | None = None
    if step.sensors is not None:
        sensors = validate.unit_vector(step.sensors, n_features, "sensors")
        if step.rewards is None:
            rewards = [None] * n_rewards
        else:
            vals, present = validate.reward_vector(step.rewards, n_rewards, "rewards")
            rewards = [float(v) if p else None for v, p in zip(vals, present, strict=True)]
    if step.actions is not None:
        actions = validate.binary_vector(step.actions, n_actions, "actions")
    return Step(step.seq, sensors, rewards, actions, step.writer, step.n)


def step_to_wire(seq: int, sensors: Any = None, rewards: Any = None, actions: Any = None,
                 *, writer: str | None = None, n: int | None = None) -> dict[str, Any]:
    out: dict[str, Any] = {"seq": int(seq)}
    if writer is not None:
        out["writer"], out["n"] = writer, int(n)  # type: ignore[arg-type]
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
    _reject_unknown(obj, _REWARD_KEYS, "reward")
    if "channel" not in obj or "value" not in obj:
        raise InvalidError("reward: needs fields 'channel' and 'value'")
    channel = obj["channel"]
    if isinstance(channel, str):
        if not channel:
            raise FieldTypeError("channel", "a channel index or a non-empty name", channel)
    else:
        channel = validate.whole_number(channel, "channel", 0)
    value = validate.finite_number(obj["value"], "value")
    source = obj.get("source")
    if source is not None and not isinstance(source, str):
        raise FieldTypeError("source", "a string", source)
    if source is not None and len(source) > 256:
        raise InvalidError("source: at most 256 characters")
    writer, n = parse_stream(obj, "reward")
    at_seq = obj.get("at_seq")
    if at_seq is not None:
        at_seq = validate.whole_number(at_seq, "at_seq", 0, _MAX_SEQ)
    return Reward(channel, value, source, writer, n, at_seq)


def reward_to_wire(channel: int | str, value: float, source: str | None = None, *,
                   writer: str | None = None, n: int | None = None,
                   at_seq: int | None = None) -> dict[str, Any]:
    out: dict[str, Any] = {"channel": channel, "value": float(value)}
    if source is not None:
        out["source"] = source
    if at_seq is not None:
        out["at_seq"] = int(at_seq)
    if writer is not None:
        out["writer"], out["n"] = writer, int(n)  # type: ignore[arg-type]
    return out


def parse_info(obj: dict[str, Any]) -> str | None:
    """An ``info`` request: ``{}`` or ``{writer}`` (adds that writer's feedback stream)."""
    _reject_unknown(obj, _INFO_KEYS, "info")
    writer = obj.get("writer")
    if writer is not None and (not isinstance(writer, str)
                               or not WRITER_PATTERN.fullmatch(writer)):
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
    _reject_unknown(obj, _PREDICT_KEYS, "predict")
    sensors = _list_or_none(obj, "sensors")
    min_seq = obj.get("min_seq")
    if min_seq is not None:
        min_seq = validate.whole_number(min_seq, "min_seq", 0, _MAX_SEQ)
    outcomes = obj.get("outcomes", True)
    if outcomes is None:
        outcomes = True
    if not isinstance(outcomes, bool):
        raise FieldTypeError("outcomes", "a bool", outcomes)
    timeout_ms = obj.get("timeout_ms")
    if timeout_ms is not None:
        timeout_ms = validate.whole_number(timeout_ms, "timeout_ms", 0, _MAX_SEQ)
    return PredictRequest(sensors, min_seq, outcomes, timeout_ms)


def check_predict(req: PredictRequest, n_features: int) -> PredictRequest:
    if req.sensors is None:
        return req
    return PredictRequest(
        validate.unit_vector(req.sensors, n_features, "sensors"), req.min_seq, req.outcomes,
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
