"""Drive the reference library ``naive-cartographer`` from another Python, over a pipe.

Runs INSIDE ``.venv-ref`` (Python 3.12, see ``tools/ref_env.py``); the project's tests run
on >= 3.11 and talk to it as a subprocess.  It only *calls* the library
(``cartographer.model.NaiveCartographer``); none of the library's code lives here.

Protocol: a stream of msgpack maps on stdin, one msgpack reply per command on stdout.

======================================================  =========================================
command                                                 reply
======================================================  =========================================
``{op: "new", n_sensors, n_actions, n_rewards,``        ``{ok: true}``
``feature_decay_rate, trace_decay_rate,``
``reward_update_rate}``
``{op: "observe", sensors: [M], rewards}``              ``{ok: true}``
(``rewards`` is passed as given: a number or nil for
K = 1, a list for K > 1, as the library expects)
``{op: "predict", sensors?: [M]}``                      ``{ok: true, outcomes: [[M]] * (N+2),``
                                                        ``rewards: [N+2], uncertainties: [N+2]}``
``{op: "act", actions: [N]}``                           ``{ok: true}``
``{op: "quit"}``                                        ``{ok: true}``, then exit 0
======================================================  =========================================

Any failure replies ``{ok: false, error: "<type>: <message>"}`` and the bridge keeps going.
Floats travel as msgpack float64, so values cross the pipe bit-exactly.
"""

from __future__ import annotations

import sys
import traceback

import msgpack
import numpy as np
from cartographer.model import NaiveCartographer

__all__ = ["main"]


def _handle(state: dict, cmd: dict) -> dict:
    op = cmd.get("op")
    if op == "new":
        state["model"] = NaiveCartographer(
            n_sensors=int(cmd["n_sensors"]),
            n_actions=int(cmd["n_actions"]),
            n_rewards=int(cmd.get("n_rewards", 1)),
            feature_decay_rate=float(cmd.get("feature_decay_rate", 1.0)),
            trace_decay_rate=float(cmd.get("trace_decay_rate", 0.3)),
            reward_update_rate=float(cmd.get("reward_update_rate", 0.01)),
        )
        return {"ok": True}
    if op == "quit":
        return {"ok": True}
    model = state.get("model")
    if model is None:
        raise RuntimeError("no model: send {op: 'new', ...} first")
    if op == "observe":
        sensors = np.asarray(cmd["sensors"], dtype=np.float64)
        model.update_sensors_and_rewards(sensors, cmd.get("rewards"))
        return {"ok": True}
    if op == "act":
        model.update_actions(np.asarray(cmd["actions"], dtype=np.float64))
        return {"ok": True}
    if op == "predict":
        sensors = cmd.get("sensors")
        if sensors is not None:
            sensors = np.asarray(sensors, dtype=np.float64)
        outcomes, rewards, uncertainties = model.predict(sensors)
        return {
            "ok": True,
            "outcomes": np.asarray(outcomes, dtype=np.float64).tolist(),
            "rewards": np.asarray(rewards, dtype=np.float64).tolist(),
            "uncertainties": np.asarray(uncertainties, dtype=np.float64).tolist(),
        }
    raise ValueError(f"unknown op {op!r}")


def main() -> int:
    state: dict = {}
    out = sys.stdout.buffer
    unpacker = msgpack.Unpacker(raw=False)
    while True:
        chunk = sys.stdin.buffer.read1(65536)
        if not chunk:
            return 0
        unpacker.feed(chunk)
        for cmd in unpacker:
            try:
                reply = _handle(state, cmd if isinstance(cmd, dict) else {})
            except Exception as exc:  # the caller wants to see every failure as data
                reply = {
                    "ok": False,
                    "error": f"{type(exc).__name__}: {exc}",
                    "trace": traceback.format_exc(limit=3),
                }
            out.write(msgpack.packb(reply, use_bin_type=True))
            out.flush()
            if isinstance(cmd, dict) and cmd.get("op") == "quit":
                return 0


if __name__ == "__main__":
    sys.exit(main())
