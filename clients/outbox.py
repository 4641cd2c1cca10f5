"""Outbox: the step messages an agent sent that the service has not yet made durable.

Pure bookkeeping (no I/O), so it is tested on its own. Zenoh drops puts made while a
link is down (docs/zenoh.md, Outages), and a daemon may die before it journals what it
received; the agent keeps every message here until the service's ``durable_seq`` covers
it, and resends the rest after a reconnect. The service's seq dedup makes resends harmless.

Acknowledgement rule for ``ack(d)`` (``d`` = the service's durable seq):

* a message that observes step ``s`` (``sensors`` given, with or without ``actions``)
  is durable once ``s <= d``;
* an act-only message completing step ``s`` is durable once ``s < d`` (the journal is
  in order, so a durable later observation implies it), or once ``s == d`` if the
  service says the completion of ``d`` is durable too (``completed=True``). Otherwise
  ``durable_seq == s`` may only mean that step ``s`` was *observed* durably, so its
  completion is kept and resent; a service that had already completed ``s`` ignores
  the resend as a duplicate.
"""

from __future__ import annotations

import collections
from typing import NamedTuple

__all__ = ["OutboxEntry", "Outbox"]


class OutboxEntry(NamedTuple):
    # A NamedTuple, not a frozen dataclass: one is built per step sent (~10x cheaper).
    seq: int
    observes: bool  # True: carries sensors (observe or full step); False: act-only
    payload: bytes
    n: int | None = None  # the message's number in its writer's stream (SPEC 3)


class Outbox:
    """A bounded FIFO of :class:`OutboxEntry` in send order (seq never decreases)."""

    def __init__(self, capacity: int) -> None:
        if isinstance(capacity, bool) or not isinstance(capacity, int) or capacity < 1:
            raise ValueError(f"outbox capacity: expected an integer >= 1, got {capacity!r}")
        self.capacity = capacity
        self._entries: collections.deque[OutboxEntry] = collections.deque()
        self.durable_seq: int | None = None

    def __len__(self) -> int:
        return len(self._entries)

    @property
    def full(self) -> bool:
        return len(self._entries) >= self.capacity

    def add(self, seq: int, observes: bool, payload: bytes, n: int | None = None) -> None:
        """Append a sent message; the caller checks :attr:`full` first (raises if full)."""
        entries = self._entries
        if len(entries) >= self.capacity:
            raise OverflowError(f"outbox full ({self.capacity} unacknowledged messages)")
        if entries and seq < entries[-1][0]:
            raise ValueError(f"outbox: seq {seq} after {entries[-1][0]}")
        entries.append(OutboxEntry(seq, observes, payload, n))

    @staticmethod
    def _covered(entry: OutboxEntry, durable_seq: int, completed: bool) -> bool:
        if entry.observes or completed:
            return entry.seq <= durable_seq
        return entry.seq < durable_seq

    def ack(self, durable_seq: int | None, completed: bool | None = None) -> int:
        """Drop what ``durable_seq`` covers; returns how many entries were dropped."""
        if durable_seq is None:
            return 0
        if self.durable_seq is None or durable_seq > self.durable_seq:
            self.durable_seq = durable_seq
        dropped = 0
        done = bool(completed)
        while self._entries and self._covered(self._entries[0], durable_seq, done):
            self._entries.popleft()
            dropped += 1
        return dropped

    def pending(self, from_n: int | None = None) -> list[OutboxEntry]:
        """Every entry not yet acknowledged, in send order (what to resend); with
        ``from_n``, only stream messages numbered ``from_n`` or later."""
        if from_n is None:
            return list(self._entries)
        return [e for e in self._entries if e.n is None or e.n >= from_n]

    def discard(self, seq: int) -> int:
        """Forget every entry of step ``seq`` (the service refused it for good)."""
        before = len(self._entries)
        self._entries = collections.deque(e for e in self._entries if e.seq != seq)
        return before - len(self._entries)

    def only_completion_of(self, seq: int) -> bool:
        """True if all that is left is the act-only message completing step ``seq``."""
        return (
            len(self._entries) == 1
            and not self._entries[0].observes
            and (self._entries[0].seq == seq)
        )
