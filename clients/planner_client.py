"""PlannerClient: ask the service what each action is expected to bring.

::

    with PlannerClient("robot1") as planner:
        p = planner.predict()                 # from the instance's current trace
        p.rewards[:p.n_actions]               # Q_j of the N real actions
        p.rewards[p.do_nothing]               # ... of doing nothing
        planner.predict(sensors=s, outcomes=False)   # what-if, without the (N+2, M) table

Errors the service sends back (``reply_err``) are raised as the matching
:class:`~protocol.errors.FncError` subclass (``NotFoundError``, ``NotReadyError``,
``DimensionError``'s parent ``InvalidError``, ...); no reply at all raises ``TimeoutError``.
"""

from __future__ import annotations

from typing import Any, Unpack

import zenoh

from protocol import keys, messages, replies, validate
from protocol.errors import FieldTypeError
from protocol.replies import Prediction

from .base import ClientBase, length_of
from .config import ConnectionKwargs, ConnectionOptions
from .transport import DEFAULT_TIMEOUT, query_one

__all__ = ["Prediction", "PlannerClient", "predict_query"]


def predict_query(
    session: zenoh.Session,
    key: str,
    sensors: Any = None,
    *,
    min_seq: int | None = None,
    outcomes: bool = True,
    timeout: float = DEFAULT_TIMEOUT,
) -> Prediction:
    """One predict query on ``key`` (shared by the planner and admin clients)."""
    if not isinstance(outcomes, bool):
        raise FieldTypeError("outcomes", "a bool", outcomes)
    if min_seq is not None:
        min_seq = validate.seq_number(min_seq, "min_seq")
    if sensors is not None:
        # What can be checked without the instance's size is checked here: a clear local
        # error beats an error reply.
        sensors = validate.unit_vector(sensors, length_of(sensors, "sensors"), "sensors")
    # The service may wait for min_seq a little less than we wait for its reply, so an
    # unreached min_seq comes back as NotReadyError rather than as a bare timeout.
    # The service answers not_ready after wait_ms; leave room for the reply to arrive
    # before our own query timeout (200 ms, or half the timeout when it is short).
    wait_ms = None if min_seq is None else int(max(timeout * 1000 - 200, timeout * 500))
    request = messages.predict_to_wire(
        sensors=sensors, min_seq=min_seq, outcomes=outcomes, timeout_ms=wait_ms
    )
    return replies.parse_prediction(query_one(session, key, request, timeout=timeout))


class PlannerClient(ClientBase):
    """Queries ``predict`` and ``info`` of one instance over its own Zenoh session."""

    def __init__(
        self,
        name: str,
        *,
        connection: ConnectionOptions | None = None,
        **options: Unpack[ConnectionKwargs],
    ) -> None:
        super().__init__(connection=connection, **options)
        self.name = keys.validate_name(name)
        self._predict_key = keys.predict(self.name, self.prefix)
        self._info_key = keys.info(self.name, self.prefix)
        self._session = self._open()

    @property
    def session(self) -> zenoh.Session:
        return self._session

    def predict(
        self,
        sensors: Any = None,
        *,
        min_seq: int | None = None,
        outcomes: bool = True,
        timeout: float | None = None,
    ) -> Prediction:
        """Predicted rewards, uncertainties and (optionally) outcomes of every action.

        ``sensors``: a what-if feature vector (M values in [0, 1]) instead of the trace.
        ``min_seq``: wait (up to ``timeout``) until the service has observed that step;
        raises ``NotReadyError`` if it has not by then.
        """
        self._check_open()
        return predict_query(
            self._session,
            self._predict_key,
            sensors,
            min_seq=min_seq,
            outcomes=outcomes,
            timeout=self._wait(timeout),
        )

    def info(self, *, timeout: float | None = None) -> dict:
        """The instance's ``info`` map: dimensions, params, last seq, counters, snapshot."""
        self._check_open()
        reply = query_one(self._session, self._info_key, None, timeout=self._wait(timeout))
        replies.protocol_from_reply(reply)  # another major: ProtocolVersionError (SPEC 13)
        return reply
