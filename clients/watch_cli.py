"""``fnc watch NAME``: a live terminal view of an instance's steps, rewards and events.

::

    fnc watch robot1             # a refreshing view on a terminal; plain lines in a pipe
    fnc watch robot1 --json      # one JSON object per line: step, prediction, event, status

On a terminal the view redraws (at most 5 times a second): reachability, the predicted
reward and uncertainty per action, the last steps, the last events. Written to a pipe
or file it prints one line per completed step, per event, per change of reachability,
and the prediction at most once a second when it changed. Ctrl-C (or SIGTERM) ends it
with exit code 0; 1 if the service refused (``not_found``: no such instance), 3 if no
service is reachable when it starts. A service that goes away later is reported
(``service unreachable: ...``) and watched through until it is back.
"""

from __future__ import annotations

import json
import shutil
import signal
import sys
import time
from typing import IO, Any

from .config import ConnectionOptions
from .watch import InstanceWatch

__all__ = ["run_watch", "step_line"]


def _num(v: Any) -> str:
    return "-" if v is None else f"{v:.4g}"


def step_line(step: dict, reward_names: list[str]) -> str:
    """``step 41  active f1=0.5 f3=1  action a0  rewards task=0.5 human=-``."""
    if step["active"] is None:
        active = "(completion only)"
    else:
        active = " ".join(f"f{i}={v:.3g}" for i, v in step["active"]) or "(none)"
        if step["n_active"] > len(step["active"]):
            active += f" (+{step['n_active'] - len(step['active'])} more)"
    taken = ", ".join(step["taken"]) if step["taken"] else "(waiting)"
    rewards = (
        ""
        if step["rewards"] is None
        else "  rewards "
        + " ".join(
            f"{reward_names[k] if k < len(reward_names) else k}={_num(r)}"
            for k, r in enumerate(step["rewards"])
        )
    )
    end = "  (episode ends)" if step.get("end") else ""
    return f"step {step['seq']}  active {active}  action {taken}{rewards}{end}"


def _prediction_line(pred: dict) -> str:
    cols = "  ".join(
        f"{label} {r:+.4g}±{u:.3g}"
        for label, r, u in zip(pred["labels"], pred["rewards"], pred["uncertainties"], strict=True)
    )
    seq = "no step yet" if pred["seq"] is None else f"after step {pred['seq']}"
    return f"predict ({seq}): {cols}"


def _event_line(event: dict) -> str:
    if event["kind"] == "durable":
        return f"event durable: up to step {event.get('durable_seq')}"
    return f"event {event['kind']}: {event['reason']}"


class _Lines:
    """Plain lines (or JSON lines) for a pipe: each thing once, in order."""

    def __init__(self, out: IO[str], as_json: bool) -> None:
        self.out, self.as_json = out, as_json
        self.last_seq: int | None = None
        self.last_event = 0
        self.reachable: bool | None = None
        self.pred: dict | None = None
        self.pred_time = 0.0

    def emit(self, kind: str, text: str, obj: Any) -> None:
        self.out.write((json.dumps({kind: obj}) if self.as_json else text) + "\n")

    def update(self, state: dict, names: list[str]) -> None:
        if state["reachable"] != self.reachable:
            if state["reachable"]:
                text = "service reachable" if self.reachable is None else "service reachable again"
            else:
                text = f"service unreachable: {state['problem']}"
            self.emit(
                "status", text, {"reachable": state["reachable"], "problem": state["problem"]}
            )
            self.reachable = state["reachable"]
        steps = state["steps"]
        newest = steps[0]["seq"] if steps else None
        for step in reversed(steps):  # oldest first
            if self.last_seq is not None and step["seq"] <= self.last_seq:
                continue
            if step["taken"] is None and step["seq"] == newest:
                break  # shown once its action is known (or a newer step completes it)
            self.emit("step", step_line(step, names), step)
            self.last_seq = step["seq"]
        for event in state["events"]:
            if event["id"] > self.last_event:
                self.emit("event", _event_line(event), event)
                self.last_event = event["id"]
        pred = state["prediction"]
        now = time.monotonic()
        if pred is not None and pred != self.pred and now - self.pred_time >= 1.0:
            self.emit("prediction", _prediction_line(pred), pred)
            self.pred, self.pred_time = pred, now
        self.out.flush()


def _screen(state: dict, names: list[str], width: int, height: int) -> str:
    """The refreshing view: one screenful."""
    info = state["info"]
    lines = [
        f"fnc watch {state['name']}  service {info.get('service')}  "
        f"M={info.get('n_features')} N={info.get('n_actions')} K={info.get('n_rewards')}"
        f"  seq {info.get('seq')}  durable {info.get('durable_seq')}   (Ctrl-C quits)"
    ]
    if not state["reachable"]:
        lines.append(f"!! SERVICE UNREACHABLE: {state['problem']}")
    elif state["problem"]:
        lines.append(f"!! {state['problem']}")
    pred = state["prediction"]
    if pred is not None:
        seq = "no step yet" if pred["seq"] is None else f"after step {pred['seq']}"
        lines += ["", f"predicted reward ± uncertainty ({seq})"]
        scale = max([abs(r) for r in pred["rewards"]] + [1e-12])
        for label, r, u in zip(pred["labels"], pred["rewards"], pred["uncertainties"], strict=True):
            bar = "#" * int(round(20 * abs(r) / scale))
            lines.append(f"  {label:>8} {r:+11.4g} ± {u:<9.3g} {'-' if r < 0 else '+'}{bar}")
    events = state["events"][-5:]
    room = max(3, height - len(lines) - len(events) - 5)
    lines += ["", "last steps"]
    lines += ["  " + step_line(s, names) for s in state["steps"][:room]] or ["  (none yet)"]
    lines += ["", "events"]
    lines += ["  " + _event_line(e) for e in events] or ["  (none yet)"]
    return "\n".join(line[:width] for line in lines)


def run_watch(
    opts: ConnectionOptions,
    name: str,
    *,
    timeout: float,
    as_json: bool,
    out: IO[str] | None = None,
    tty: bool | None = None,
) -> int:
    """The command's body; raises what opening the watch raises (the caller maps it to an
    exit code), returns 0 after Ctrl-C or SIGTERM."""
    out = sys.stdout if out is None else out
    tty = (out.isatty() and not as_json) if tty is None else tty

    def _stop(*_: object) -> None:
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, _stop)
    try:
        with InstanceWatch(name, connection=opts, timeout=min(timeout, 2.0)) as watch:
            names = watch.reward_names()
            if not tty and not as_json:
                m, n, k = watch.dims()
                out.write(f"watching {name!r} (M={m} N={n} K={k}); Ctrl-C stops\n")
            lines = _Lines(out, as_json)
            version = -1
            try:
                while True:
                    version = watch.wait(version, timeout=1.0)
                    state = watch.state()
                    names = state["info"].get("reward_names") or names
                    if tty:
                        size = shutil.get_terminal_size()
                        out.write("\x1b[H\x1b[2J" + _screen(state, names, size.columns, size.lines))
                        out.flush()
                    else:
                        lines.update(state, names)
                    time.sleep(0.2 if tty else 0.05)
            except KeyboardInterrupt:
                if tty:
                    out.write("\n")
            except BrokenPipeError:  # `fnc watch x | head`: the reader is gone
                pass
    finally:
        signal.signal(signal.SIGTERM, previous)
    return 0
