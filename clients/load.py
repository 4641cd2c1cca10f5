"""``fnc load NAME FILE``: feed recorded experience to an instance at full speed.

Two file formats (README, "Copying and moving models"; ``fnc load --help``):

- **JSON lines** (any name but ``*.npz``): one step per line, a JSON object
  ``{"sensors": [M numbers in [0, 1]], "rewards": [K numbers or null],
  "actions": [N of 0/1], "end": true|false}``; only ``sensors`` is required (no
  ``rewards``: all absent; no ``actions``: the step is completed with no action by the
  next one, as on the wire; ``end``: the last observation of its episode, SPEC 3.3).
  Blank lines are skipped; any other key is an error.
- **NumPy** ``.npz`` (``numpy.savez``): arrays ``sensors`` (T, M), optional ``actions``
  (T, N) of 0/1, optional ``rewards`` (T, K) with NaN for an absent reward, optional
  ``ends`` (T,) of bool. Any other array is an error.

The whole file is read and every step checked with the service's own rules
(:func:`protocol.messages.check_step`, against the instance's dimensions from ``info``)
before anything is sent: a bad step is reported with its line (JSON lines) or row (npz)
number and nothing is sent. Then the steps go out through one
:class:`~clients.agent.AgentClient` (exactly-once, numbered after the instance's last
seq; in step batches, SPEC 3.4, to a service of revision 1.5 or later) and the client
waits until the service has made every one durable::

    steps = read_experience(Path("run.jsonl"))   # ExperienceError naming the line
    check_experience(steps, (M, N, K), "run.jsonl")
    stats = load(agent, steps)                   # {steps, seconds, steps_per_s, ...}
"""

from __future__ import annotations

import json
import math
import time
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from protocol import messages
from protocol.errors import InvalidError

__all__ = ["ExperienceError", "Recorded", "read_experience", "check_experience", "load"]

_KEYS = ("sensors", "rewards", "actions", "end")
_CHUNK = 4096  # steps handed to AgentClient.step_batch at a time
_ARRAYS = ("sensors", "actions", "rewards", "ends")


class ExperienceError(InvalidError):
    """A recorded-experience file that cannot be loaded; the message names the file and
    the line (or row) and what is wrong there."""


@dataclass(frozen=True)
class Recorded:
    """One recorded step: ``where`` is ``"line N"`` or ``"row N"`` (1-based)."""

    where: str
    sensors: Any
    rewards: list | None
    actions: Any
    end: bool


def read_experience(path: Path, fmt: str | None = None) -> list[Recorded]:
    """Every step of ``path`` (``fmt``: ``"jsonl"`` or ``"npz"``; default by suffix)."""
    path = Path(path)
    fmt = fmt or ("npz" if path.suffix.lower() == ".npz" else "jsonl")
    if fmt == "npz":
        return _read_npz(path)
    if fmt == "jsonl":
        return _read_jsonl(path)
    raise ExperienceError(f"{path}: format {fmt!r}: expected 'jsonl' or 'npz'")


def _read_jsonl(path: Path) -> list[Recorded]:
    out = []
    try:
        handle = path.open("r", encoding="utf-8")
    except OSError as exc:
        raise ExperienceError(f"{path}: cannot read: {exc.strerror or exc}") from exc
    with handle:
        try:
            for number, line in enumerate(handle, 1):
                if not line.strip():
                    continue
                out.append(_json_step(path, number, line))
        except UnicodeDecodeError as exc:
            raise ExperienceError(
                f"{path}: not UTF-8 text ({exc}); a .npz file must end "
                "in .npz (or give --format npz)"
            ) from exc
    if not out:
        raise ExperienceError(f"{path}: no steps (empty file)")
    return out


class _RepeatedKey(Exception):
    pass


def _no_repeats(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    out = dict(pairs)
    if len(out) != len(pairs):
        seen: set[str] = set()
        for key, _ in pairs:
            if key in seen:
                raise _RepeatedKey(key)
            seen.add(key)
    return out


def _json_step(path: Path, number: int, line: str) -> Recorded:
    where = f"line {number}"
    try:
        obj = json.loads(line, object_pairs_hook=_no_repeats)
    except json.JSONDecodeError as exc:
        raise ExperienceError(
            f"{path}: {where}: not JSON ({exc.msg} at column {exc.colno})"
        ) from None
    except _RepeatedKey as exc:  # as the wire refuses it (SPEC 1)
        raise ExperienceError(f"{path}: {where}: key {exc.args[0]!r} appears twice") from None
    if not isinstance(obj, dict):
        raise ExperienceError(
            f"{path}: {where}: expected a JSON object "
            f'{{"sensors": [...], ...}}, got {type(obj).__name__}'
        )
    unknown = sorted(set(obj) - set(_KEYS))
    if unknown:
        raise ExperienceError(
            f"{path}: {where}: unknown key(s) {unknown}; a step has {', '.join(_KEYS)}"
        )
    if obj.get("sensors") is None:
        raise ExperienceError(
            f"{path}: {where}: missing 'sensors' (every line is one observed step)"
        )
    end = obj.get("end", False)
    if type(end) is not bool:
        raise ExperienceError(f"{path}: {where}: end: expected true or false, got {end!r}")
    for key in ("sensors", "rewards", "actions"):
        if obj.get(key) is not None and not isinstance(obj[key], list):
            raise ExperienceError(
                f"{path}: {where}: {key}: expected a list, got {type(obj[key]).__name__}"
            )
    return Recorded(where, obj["sensors"], obj.get("rewards"), obj.get("actions"), end)


def _read_npz(path: Path) -> list[Recorded]:
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {k: data[k] for k in data.files}
    except (OSError, ValueError, zipfile.BadZipFile) as exc:
        raise ExperienceError(f"{path}: not a readable .npz file ({exc})") from exc
    unknown = sorted(set(arrays) - set(_ARRAYS))
    if unknown:
        raise ExperienceError(
            f"{path}: unknown array(s) {unknown}; expected sensors (T, M), "
            "and optionally actions (T, N), rewards (T, K), ends (T,)"
        )
    if "sensors" not in arrays:
        raise ExperienceError(f"{path}: missing array 'sensors' (T, M)")
    sensors = arrays["sensors"]
    if sensors.ndim != 2 or sensors.shape[0] == 0:
        raise ExperienceError(
            f"{path}: sensors: expected a 2-d array (T, M) with T >= 1, got shape {sensors.shape}"
        )
    steps = sensors.shape[0]
    for name, ndim in (("actions", 2), ("rewards", 2), ("ends", 1)):
        a = arrays.get(name)
        if a is not None and (a.ndim != ndim or a.shape[0] != steps):
            want = f"({steps},)" if ndim == 1 else f"({steps}, ...)"
            raise ExperienceError(
                f"{path}: {name}: expected shape {want} (one row per "
                f"step of sensors), got {a.shape}"
            )
    for name in ("sensors", "actions", "rewards"):
        a = arrays.get(name)
        if a is not None and a.dtype.kind not in "biuf":
            raise ExperienceError(f"{path}: {name}: expected numbers, got dtype {a.dtype}")
    ends = arrays.get("ends")
    if ends is not None and ends.dtype.kind != "b":
        raise ExperienceError(f"{path}: ends: expected a bool array, got dtype {ends.dtype}")
    actions, rewards = arrays.get("actions"), arrays.get("rewards")
    out = []
    for t in range(steps):
        r = None
        if rewards is not None:
            r = [None if math.isnan(v) else v for v in rewards[t].astype(np.float64).tolist()]
        out.append(
            Recorded(
                f"row {t}",
                sensors[t],
                r,
                None if actions is None else actions[t],
                bool(ends[t]) if ends is not None else False,
            )
        )
    return out


def check_experience(
    steps: list[Recorded],
    dims: tuple[int, int, int],
    path: Any,
    *,
    consequence: str = "nothing was sent",
) -> None:
    """Check every step against an instance of dimensions ``dims`` (M, N, K) with the
    service's rules; ExperienceError naming the first bad line or row (and
    ``consequence``)."""
    for step in steps:
        try:
            messages.check_step(
                messages.Step(0, step.sensors, step.rewards, step.actions, end=step.end), *dims
            )
        except InvalidError as exc:
            raise ExperienceError(
                f"{path}: {step.where}: {exc.message} (instance "
                f"dimensions M={dims[0]}, N={dims[1]}, K={dims[2]}); {consequence}"
            ) from None


def load(agent: Any, steps: list[Recorded], *, timeout: float = 60.0) -> dict:
    """Send every step through ``agent`` (an AgentClient), then wait until all are
    durable; returns ``{steps, first_seq, last_seq, send_seconds, seconds, steps_per_s}``."""
    started = time.perf_counter()
    first = last = None
    for i in range(0, len(steps), _CHUNK):  # step batches (SPEC 3.4) where the service has them
        chunk = steps[i : i + _CHUNK]
        seqs = agent.step_batch(
            [st.sensors for st in chunk],
            [st.rewards for st in chunk],
            [st.actions for st in chunk],
            ends=[bool(st.end) for st in chunk],
        )
        first = seqs[0] if first is None else first
        last = seqs[-1]
    sent = time.perf_counter()
    agent.flush(timeout=timeout)
    done = time.perf_counter()
    seconds = done - started
    return {
        "steps": len(steps),
        "first_seq": first,
        "last_seq": last,
        "send_seconds": sent - started,
        "seconds": seconds,
        "steps_per_s": len(steps) / seconds if seconds > 0 else float("inf"),
    }
