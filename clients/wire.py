"""Reading the service's ``info`` and ``events`` maps: the one place that knows their fields.

Field names follow ``protocol/SPEC.md``. A service that does not report ``durable_seq``
gets None from :func:`durability_from_info`, so a client can tell "not supported" from
"nothing durable yet" (``Durability(seq=None)``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from protocol.errors import RemoteError
from protocol.messages import Event

__all__ = [
    "Durability",
    "dims_from_info",
    "last_seq_from_info",
    "durability_from_info",
    "durability_from_event",
    "feedback_count_from_info",
    "refused_step_seq",
    "storage_refusal",
]


def _count(info: dict, field: str) -> int:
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


def dims_from_info(info: dict) -> tuple[int, int, int]:
    """``(n_features, n_actions, n_rewards)`` of the instance."""
    return _count(info, "n_features"), _count(info, "n_actions"), _count(info, "n_rewards")


def last_seq_from_info(info: dict) -> int | None:
    """The last observed seq (None before the first step)."""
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


def durability_from_info(info: dict) -> Durability | None:
    """The instance's durability, or None if the service does not report ``durable_seq``."""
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


def feedback_count_from_info(info: dict) -> int:
    """How many feedback messages the instance applied (``counters.feedback``)."""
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
