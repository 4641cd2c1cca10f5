"""The wire builders of protocol.messages refuse half a stream id with a clear error."""

from __future__ import annotations

import numpy as np
import pytest

from protocol import messages
from protocol.errors import InvalidError


@pytest.mark.parametrize(
    "build",
    [
        lambda: messages.step_to_wire(3, [0.5], [1.0], writer="w1"),
        lambda: messages.reward_to_wire(0, 1.0, writer="w1"),
    ],
)
def test_a_writer_without_n_is_refused_naming_both(build):
    with pytest.raises(InvalidError, match="'writer' and 'n' go together"):
        build()


def test_a_writer_with_n_is_kept_and_parses_back():
    wire = messages.step_to_wire(3, [0.5], [1.0], writer="w1", n=7)
    assert (wire["writer"], wire["n"]) == ("w1", 7)
    step = messages.parse_step(wire)
    assert (step.seq, step.writer, step.n) == (3, "w1", 7)
    reward = messages.reward_to_wire(0, 1.0, writer="w1", n=2)
    assert (reward["writer"], reward["n"]) == ("w1", 2)


def test_the_fast_constructors_build_the_dataclasses_field_for_field():
    import dataclasses

    from protocol import messages as msg

    args = (7, [0.5, 1.0], [1.0, None], [0, 1], "w", 3, True)
    fast, slow = msg._new_step(*args), msg.Step(*args)
    assert fast == slow and type(fast) is msg.Step
    assert [f.name for f in dataclasses.fields(msg.Step)] == list(msg.Step.__slots__)
    checked = (slow, np.ones(2), np.zeros(2), np.ones(2, dtype=bool), np.zeros(2))
    fast_c, slow_c = msg._new_checked(*checked), msg.CheckedStep(*checked)
    for f in dataclasses.fields(msg.CheckedStep):
        assert getattr(fast_c, f.name) is getattr(slow_c, f.name), f.name
    with pytest.raises(dataclasses.FrozenInstanceError):
        fast.seq = 8  # type: ignore[misc]
