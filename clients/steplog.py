"""StepLog: write an agent's steps to a file that ``fnc evaluate`` and ``fnc load`` read.

The format is ``fnc load``'s JSON lines (:mod:`clients.load`): one step per line,
``{"sensors": [...], "rewards": [... or null], "actions": [...], "end": false}``, in
the order the agent observed them; a rewards entry is the reward that arrived with
that observation (rating the previous step, as on the wire). Call it beside the
agent's own calls, with the same arguments::

    with AgentClient("robot1") as agent, StepLog("run.jsonl") as log:
        seq = agent.observe(sensors, [reward]); log.observe(sensors, [reward])
        action = planner.choose(agent.predict(min_seq=seq), sensors)
        agent.act(action); log.act(action)
        # or: agent.step(sensors, [reward], action); log.step(sensors, [reward], action)

A step is written when its action is known (``act``), when the next observation
arrives (then it had no action: ``actions`` is left out) or at ``close``. Values are
written as given (numbers, ``None`` for an absent reward); ``fnc evaluate`` and
``fnc load`` check every line against the instance's rules when they read the file.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["StepLog"]


def _plain(values: Any) -> list | None:
    if values is None:
        return None
    if np.isscalar(values):
        values = [values]
    out: list[Any] = []
    for v in np.asarray(values, dtype=object).ravel().tolist():
        if v is None:
            out.append(None)
        elif isinstance(v, bool | np.bool_):
            out.append(int(v))
        else:
            out.append(float(v) if isinstance(v, float | np.floating) else v)
    return out


class StepLog:
    """Appends steps to ``path`` (``mode="a"``) or starts it afresh (``"w"``, default)."""

    def __init__(self, path: str | Path, *, mode: str = "w") -> None:
        if mode not in ("w", "a"):
            raise ValueError(f"mode: expected 'w' or 'a', got {mode!r}")
        self.path = Path(path)
        self._file = self.path.open(mode, encoding="utf-8")
        self._pending: dict | None = None
        self.steps = 0

    def observe(self, sensors: Any, rewards: Any = None, *, end: bool = False) -> None:
        """Step observed (its action, if any, follows with :meth:`act`)."""
        self._write_pending()
        step: dict[str, Any] = {"sensors": _plain(sensors), "rewards": _plain(rewards)}
        if end:
            step["end"] = True
            self._write(step)  # nothing follows an episode's last observation
        else:
            self._pending = step

    def act(self, actions: Any) -> None:
        """The action of the step last observed."""
        if self._pending is None:
            raise RuntimeError("StepLog.act: no observed step waits for its action")
        self._pending["actions"] = [int(v) for v in np.asarray(actions).ravel().tolist()]
        self._write_pending()

    def step(self, sensors: Any, rewards: Any, actions: Any, *, end: bool = False) -> None:
        """Observation and action in one (as ``AgentClient.step``)."""
        self._write_pending()
        step: dict[str, Any] = {
            "sensors": _plain(sensors),
            "rewards": _plain(rewards),
            "actions": [int(v) for v in np.asarray(actions).ravel().tolist()],
        }
        if end:
            step["end"] = True
        self._write(step)

    def _write_pending(self) -> None:
        if self._pending is not None:
            step, self._pending = self._pending, None
            self._write(step)

    def _write(self, step: dict) -> None:
        if step.get("rewards") is None:
            step.pop("rewards", None)
        self._file.write(json.dumps(step) + "\n")
        self.steps += 1

    def flush(self) -> None:
        self._file.flush()

    def close(self) -> None:
        if not self._file.closed:
            self._write_pending()
            self._file.close()

    def __enter__(self) -> StepLog:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
