"""Reading what the service sends back: predict replies, ``info`` maps and events.

The other direction of :mod:`protocol.messages` (which builds them: ``prediction_to_wire``,
``event_to_wire``): the one place that knows these fields, shared by the clients and by
the model (:class:`Prediction` is also what ``Cartographer.predict`` returns). Field names
follow ``protocol/SPEC.md``. A malformed reply raises :class:`~protocol.errors.RemoteError`
naming the field. A service that does not report ``durable_seq`` gets None from
:func:`durability_from_info`, so a client can tell "not supported" from "nothing durable
yet" (``Durability(seq=None)``)::

    p = parse_prediction(reply)          # p.rewards[:p.n_actions], p.rewards[p.do_nothing]
    m, n, k = dims_from_info(info)
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from .errors import ConflictError, RemoteError
from .messages import Event
from .version import check_revision

__all__ = [
    "Prediction",
    "parse_prediction",
    "protocol_from_reply",
    "Durability",
    "dims_from_info",
    "last_seq_from_info",
    "durability_from_info",
    "durability_from_event",
    "feedback_count_from_info",
    "refused_step_seq",
    "storage_refusal",
    "storage_recovered",
    "step_gap",
    "stream_writer",
    "conflict_for",
    "feedback_stream_from_info",
]


@dataclass(frozen=True, slots=True)
class Prediction:
    """What is expected of each of the N+2 actions (columns ``N`` and ``N+1``: the
    internal do-nothing and average actions), as numpy arrays.

    ``rewards`` and ``uncertainties``: (N+2,), eq (12) and eq (9)-(10); ``outcomes``:
    (N+2, M), p(s'_k | a_j), or None when a query did not ask for it; ``seq``: the last
    observed step a service's reply reflects (None from the model itself, or before any).
    """

    outcomes: np.ndarray | None
    rewards: np.ndarray
    uncertainties: np.ndarray
    seq: int | None = None

    @property
    def n_actions(self) -> int:
        """N, the number of real actions."""
        return int(self.rewards.shape[0]) - 2

    @property
    def do_nothing(self) -> int:
        """Column index of the internal do-nothing action."""
        return self.n_actions

    @property
    def average(self) -> int:
        """Column index of the internal average action."""
        return self.n_actions + 1


def _float_array(obj: dict[str, Any], field: str, ndim: int) -> np.ndarray:
    try:
        arr = np.asarray(obj[field], dtype=np.float64)
    except KeyError:
        raise RemoteError(f"predict reply: missing field {field!r}") from None
    except (TypeError, ValueError) as exc:
        raise RemoteError(f"predict reply: field {field!r} is not numeric ({exc})") from exc
    if arr.ndim != ndim:
        raise RemoteError(f"predict reply: field {field!r} has {arr.ndim} dimensions, not {ndim}")
    return arr


def parse_prediction(obj: dict[str, Any]) -> Prediction:
    """Decode a predict reply map (``messages.prediction_to_wire``), checking its shapes."""
    if not isinstance(obj, dict):
        raise RemoteError(f"predict reply: expected a map, got {type(obj).__name__}")
    rewards = _float_array(obj, "rewards", 1)
    uncertainties = _float_array(obj, "uncertainties", 1)
    outcomes = None if obj.get("outcomes") is None else _float_array(obj, "outcomes", 2)
    if rewards.shape != uncertainties.shape or rewards.shape[0] < 2:
        raise RemoteError(
            f"predict reply: rewards {rewards.shape} and uncertainties {uncertainties.shape} "
            "must both have N+2 entries"
        )
    if outcomes is not None and outcomes.shape[0] != rewards.shape[0]:
        raise RemoteError(f"predict reply: outcomes has {outcomes.shape[0]} rows, expected N+2")
    seq = obj.get("seq")
    if seq is not None and (isinstance(seq, bool) or not isinstance(seq, int)):
        raise RemoteError(f"predict reply: seq must be an integer or nil, got {seq!r}")
    return Prediction(outcomes, rewards, uncertainties, seq)


def _count(info: dict[str, Any], field: str) -> int:
    value = info.get(field)
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise RemoteError(f"info reply: {field!r} should be a whole number, got {value!r}")
    return value


def _seq(value: Any, field: str) -> int | None:
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, int):
        raise RemoteError(f"info reply: {field!r} should be an integer or nil, got {value!r}")
    return value


def protocol_from_reply(reply: dict[str, Any]) -> tuple[int, int]:
    """``(major, minor)`` of an ``info`` or ``list`` reply, by the client rule of SPEC
    section 13: same major, use it (unknown fields are ignored); no ``protocol`` field,
    revision 1.0; another major or a malformed value: ``ProtocolVersionError``. Every
    reader below applies it first."""
    return check_revision(reply.get("protocol"), missing="protocol" not in reply)


def dims_from_info(info: dict[str, Any]) -> tuple[int, int, int]:
    """``(n_features, n_actions, n_rewards)`` of the instance."""
    protocol_from_reply(info)
    return _count(info, "n_features"), _count(info, "n_actions"), _count(info, "n_rewards")


def last_seq_from_info(info: dict[str, Any]) -> int | None:
    """The last observed seq (None before the first step)."""
    protocol_from_reply(info)
    return _seq(info.get("seq"), "seq")


@dataclass(frozen=True, slots=True)
class Durability:
    """What the service has made durable for an instance.

    ``seq``: the highest durable step seq (None: nothing yet). ``completed``: whether the
    completion (``actions``) of step ``seq`` is durable too; None when the service does
    not say (field ``durable_completed``), in which case the client must assume not.
    """

    seq: int | None
    completed: bool | None = None


def _completed(value: Any) -> bool | None:
    return value if isinstance(value, bool) else None


def durability_from_info(info: dict[str, Any]) -> Durability | None:
    """The instance's durability, or None if the service does not report ``durable_seq``."""
    protocol_from_reply(info)
    if "durable_seq" not in info:
        return None
    return Durability(
        _seq(info["durable_seq"], "durable_seq"), _completed(info.get("durable_completed"))
    )


def durability_from_event(event: Event) -> Durability | None:
    """The durability a ``durable`` event announces, else None."""
    if event.kind != "durable":
        return None
    extra = event.extra or {}
    value = event.seq if event.seq is not None else extra.get("durable_seq")
    if not isinstance(value, int) or isinstance(value, bool):
        return None
    return Durability(value, _completed(extra.get("durable_completed")))


def feedback_count_from_info(info: dict[str, Any]) -> int:
    """How many feedback messages the instance applied (``counters.feedback``)."""
    protocol_from_reply(info)
    counters = info.get("counters")
    if not isinstance(counters, dict):
        raise RemoteError(f"info reply: 'counters' should be a map, got {counters!r}")
    return _count(counters, "feedback")


def refused_step_seq(event: Event) -> int | None:
    """The seq of a step the service refused as invalid (kind ``rejected``), else None.

    Other refusals, such as ``storage`` (the disk is full), are not final: the step may
    be accepted when resent, so they are not reported here.
    """
    if event.kind != "rejected" or (event.extra or {}).get("topic") != "step":
        return None
    seq = event.seq
    return seq if isinstance(seq, int) and not isinstance(seq, bool) else None


def storage_refusal(event: Event) -> bool:
    """True for a step the service could not journal (kind ``storage``): resend it later."""
    return event.kind == "storage" and (event.extra or {}).get("topic") == "step"


def storage_recovered(event: Event) -> bool:
    """True for the service's announcement that an instance's journal works again."""
    return event.kind == "storage" and (event.extra or {}).get("recovered") is True


def step_gap(event: Event) -> bool:
    """True for a step refused because an earlier one is missing (kind ``gap``)."""
    return event.kind == "gap" and (event.extra or {}).get("topic") == "step"


def stream_writer(event: Event) -> str | None:
    """The writer id an event is about (a refused stream message), if it names one."""
    writer = (event.extra or {}).get("writer")
    return writer if isinstance(writer, str) else None


def conflict_for(event: Event, writer: str, topic: str = "step") -> ConflictError | None:
    """The conflict an event reports to ``writer``: one of its messages refused because
    another writer holds the instance, or a takeover of its stream; else None."""
    extra = event.extra or {}
    if extra.get("topic") != topic:
        return None
    if event.kind == "conflict" and extra.get("writer") == writer:
        return ConflictError(event.reason, holder=extra.get("holder"))
    if event.kind == "writer" and extra.get("previous") == writer:
        return ConflictError(
            f"{event.reason}: this client's steps are refused from now on",
            holder=extra.get("writer"),
        )
    return None


def feedback_stream_from_info(info: dict[str, Any], writer: str) -> tuple[int, int, int]:
    """``(next, durable, waiting)`` of ``writer``'s feedback stream in an ``info`` reply."""
    protocol_from_reply(info)
    stream = info.get("feedback_stream")
    if not isinstance(stream, dict) or stream.get("writer") != writer:
        raise RemoteError(f"info reply: no 'feedback_stream' for writer {writer!r}")
    waiting = stream.get("waiting", 0)
    return (
        _count(stream, "next"),
        _count(stream, "durable"),
        waiting if isinstance(waiting, int) and not isinstance(waiting, bool) else 0,
    )
