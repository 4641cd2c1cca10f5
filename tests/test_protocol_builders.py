"""The wire builders of protocol.messages refuse half a stream id with a clear error."""

from __future__ import annotations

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
