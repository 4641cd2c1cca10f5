"""The agent's outbox of unacknowledged steps (pure bookkeeping for exactly-once)."""

from __future__ import annotations

import pytest

from clients.outbox import Outbox


def _fill(box: Outbox, entries):
    for seq, observes in entries:
        box.add(seq, observes, f"{seq}{'o' if observes else 'a'}".encode())


def test_ack_drops_observations_up_to_durable_seq_but_keeps_its_completion():
    box = Outbox(10)
    _fill(box, [(0, True), (0, False), (1, True), (1, False), (2, True)])
    assert box.ack(1) == 3  # observe 0, act 0, observe 1
    assert [e.payload for e in box.pending()] == [b"1a", b"2o"]
    assert box.ack(2) == 2
    assert len(box) == 0 and box.durable_seq == 2


def test_ack_of_none_or_an_older_seq_changes_nothing():
    box = Outbox(10)
    _fill(box, [(5, True), (5, False)])
    assert box.ack(None) == 0 and box.ack(3) == 0
    assert len(box) == 2


def test_a_full_outbox_refuses_more():
    box = Outbox(2)
    _fill(box, [(0, True), (1, True)])
    assert box.full
    with pytest.raises(OverflowError, match="full"):
        box.add(2, True, b"x")
    box.ack(0)
    box.add(2, True, b"x")


def test_seq_must_not_go_back():
    box = Outbox(4)
    box.add(3, True, b"")
    with pytest.raises(ValueError, match="seq 2 after 3"):
        box.add(2, True, b"")


def test_capacity_must_be_a_positive_integer():
    for bad in (0, -1, 1.5, True):
        with pytest.raises(ValueError, match="capacity"):
            Outbox(bad)  # type: ignore[arg-type]
