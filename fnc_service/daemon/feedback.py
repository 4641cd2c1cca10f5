"""An instance's reward intake (SPEC section 4): channels, rewards tied to a step
(``at_seq``), rewards waiting for their step, and feedback writer streams.

:class:`Feedback` is the part of :class:`fnc_service.daemon.instance.Instance` that
handles reward messages; it shares the instance's lock, model, trace history, journal
and counters (the instance runs steps and rewards through one lock and one journal, so
that replay sees them in one order), and keeps the reward-only state: the writers'
stream positions and the queues of rewards waiting for their step::

    inst.feedback(messages.parse_reward(wire_map))   # -> channel | None | WAITING
    inst.drain_rewards()                            # apply or expire waiting ones
"""

from __future__ import annotations

import collections
import time
from collections import OrderedDict
from typing import Any

import numpy as np

from fnc_service.model.history import HistoryError
from protocol import messages
from protocol.errors import (
    FncError,
    GapError,
    InvalidError,
    NotReadyError,
    StorageError,
    TooLargeError,
    ValueRangeError,
)

__all__ = [
    "Feedback",
    "WAITING",
    "MAX_FEEDBACK_WRITERS",
    "MAX_WAITING_REWARDS",
    "MAX_WAITING_PER_WRITER",
]

#: Feedback writers whose stream position is remembered (least recently used go first).
MAX_FEEDBACK_WRITERS = 4096
#: Rewards that may wait for the step they rate, per instance and per feedback writer.
MAX_WAITING_REWARDS = 1000
MAX_WAITING_PER_WRITER = 250
#: What :meth:`Instance.feedback` returns for a reward that waits for its step.
WAITING = "waiting"


class Feedback:
    """Reward intake of an instance (mixed into ``Instance``, whose state it uses)."""

    # Set by Instance.__init__ (declared here for readers and type checkers).
    feedback_streams: OrderedDict[str, list[int]]
    _waiting: dict[str | None, collections.deque[tuple[float, messages.Reward]]]
    waiting_rewards: int

    def resolve_channel(self, channel: int | str) -> int:
        if isinstance(channel, str):
            if channel in self.channel_names:
                return self.channel_names.index(channel)
            raise ValueRangeError("channel", f"one of {self.channel_names}", channel)
        if not 0 <= channel < self.model.n_rewards:
            raise ValueRangeError(
                "channel", f"a channel index in [0, {self.model.n_rewards - 1}]", channel
            )
        return channel

    def feedback(self, reward: messages.Reward, *, wait_s: float = 10.0) -> int | str | None:
        """Apply one feedback message (eq 11 on one channel): returns the channel index,
        None for a resend of a stream message already applied (a duplicate), or
        ``WAITING`` when it waits for the step it rates (``at_seq``) or behind rewards
        that do (at most ``wait_s``; :meth:`drain_rewards` applies or expires them)."""
        with self.lock:
            if self.deleted:
                raise InvalidError(f"instance {self.name!r} was deleted")
            queue = self._waiting.get(reward.writer)
            if queue or (reward.at_seq is not None and not self._completed(reward.at_seq)):
                mine = 0 if queue is None else len(queue)
                for what, limit, got in (
                    (
                        "rewards waiting for their step",
                        MAX_WAITING_REWARDS,
                        self.waiting_rewards + 1,
                    ),
                    (
                        "rewards of one writer waiting for their step",
                        MAX_WAITING_PER_WRITER,
                        mine + 1,
                    ),
                ):
                    if got > limit:
                        self.counters["rejected"] += 1
                        raise TooLargeError(what, limit, got)
                if queue is None:
                    queue = self._waiting[reward.writer] = collections.deque()
                queue.append((time.monotonic() + wait_s, reward))
                self.waiting_rewards += 1
                return WAITING
            return self._feedback_locked(reward)

    def drain_rewards(self, now: float | None = None) -> list[tuple[messages.Reward, Any]]:
        """Apply the waiting rewards whose step is complete, in order, and refuse those
        whose wait is over; returns ``(reward, channel | None | FncError)`` for each."""
        now = time.monotonic() if now is None else now
        out: list[tuple[messages.Reward, Any]] = []
        with self.lock:
            for writer, waiting in list(self._waiting.items()):
                while waiting:
                    deadline, reward = waiting[0]
                    if reward.at_seq is not None and not self._completed(reward.at_seq):
                        if now < deadline:
                            break
                        waiting.popleft()
                        self.waiting_rewards -= 1
                        self.counters["rejected"] += 1
                        error = NotReadyError(
                            f"reward at_seq {reward.at_seq}: that step was not completed "
                            f"within the wait (last observed {self.last_seq}, "
                            f"{'pending' if self.pending else 'completed'})"
                        )
                        out.append((reward, self._judged(reward, error)))
                        continue
                    waiting.popleft()
                    self.waiting_rewards -= 1
                    try:
                        out.append((reward, self._feedback_locked(reward)))
                    except FncError as exc:
                        out.append((reward, exc))
                if not waiting:
                    del self._waiting[writer]
        return out

    def take_waiting_rewards(self) -> list[messages.Reward]:
        """Every reward still waiting, removed (the instance is being deleted)."""
        with self.lock:
            out = [r for queue in self._waiting.values() for _, r in queue]
            self._waiting.clear()
            self.waiting_rewards = 0
        return out

    def _completed(self, seq: int) -> bool:
        last = self.last_seq
        return last is not None and (seq < last or (seq == last and not self.pending))

    def _judged(self, reward: messages.Reward, error: FncError) -> FncError:
        """A stream reward refused for good uses up its number (lock held)."""
        writer, n = reward.writer, reward.n
        if writer is not None:
            state = self.feedback_streams.get(writer)
            if n == (0 if state is None else state[0]):
                try:
                    number = self._journal({"t": "fskip", "writer": writer, "n": n})
                except StorageError as exc:
                    return exc  # not used up: the sender resends it
                self._feedback_done(writer, n, number)  # type: ignore[arg-type]
        return error

    def _feedback_locked(self, reward: messages.Reward) -> int | None:
        writer, n = reward.writer, reward.n
        if writer is not None:
            state = self.feedback_streams.get(writer)
            expected = 0 if state is None else state[0]
            if n < expected:  # type: ignore[operator]
                self.counters["feedback_duplicates"] += 1
                return None
            if n > expected:  # type: ignore[operator]
                self.counters["rejected"] += 1
                raise GapError(
                    f"reward: message {n} of writer {writer!r} skips one; resend from "
                    f"message {expected}",
                    writer=writer,
                    n=n,
                    expected_n=expected,
                )
        try:
            k = self.resolve_channel(reward.channel)
            trace = None if reward.at_seq is None else self._trace_at(reward.at_seq)
        except InvalidError as exc:
            self.counters["rejected"] += 1
            raise self._judged(reward, exc) from None
        record: dict[str, Any] = {"t": "feedback", "channel": k, "value": reward.value}
        if reward.at_seq is not None:
            record["at_seq"] = reward.at_seq
        if writer is not None:
            record["writer"], record["n"] = writer, n
        number = self._journal(record)
        self._apply_feedback(k, reward.value, trace)
        self.counters["feedback"] += 1
        self.changes_since_snapshot += 1
        if writer is not None:
            self._feedback_done(writer, n, number)  # type: ignore[arg-type]
        return k

    def _trace_at(self, seq: int) -> tuple[np.ndarray, np.ndarray]:
        try:
            return self.history.trace_at(seq)
        except HistoryError as exc:
            raise ValueRangeError(
                "at_seq", f"a completed step within the feedback window ({exc})", seq
            ) from None

    def _apply_feedback(
        self, k: int, value: float, trace: tuple[np.ndarray, np.ndarray] | None
    ) -> None:
        if trace is None:
            self.model.feedback(k, value)  # the current trace
        else:
            self.model.feedback_trace(k, value, *trace)

    def _feedback_done(self, writer: str, n: int, number: int) -> None:
        """Writer's message ``n`` is journalled as record ``number`` (lock held)."""
        streams = self.feedback_streams
        state = streams.get(writer)
        durable = 0
        if state is not None:
            durable = state[2]
            if self.store is None or state[1] <= self.store.durable_records:
                durable = state[0]  # everything before this message is durable
        streams[writer] = [n + 1, number, durable]
        streams.move_to_end(writer)
        while len(streams) > MAX_FEEDBACK_WRITERS:
            streams.popitem(last=False)

    def feedback_stream(self, writer: str) -> dict:
        """``{writer, next, durable}``: how many of ``writer``'s feedback messages were
        applied (or judged: ``next``), and how many of those are durable."""
        with self.lock:
            state = self.feedback_streams.get(writer)
            if state is None:
                return {
                    "writer": writer,
                    "next": 0,
                    "durable": 0,
                    "waiting": len(self._waiting.get(writer, ())),
                }
            if self.store is None or state[1] <= self.store.durable_records:
                state[2] = state[0]
            waiting = len(self._waiting.get(writer, ()))
            return {"writer": writer, "next": state[0], "durable": state[2], "waiting": waiting}
