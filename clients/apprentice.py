"""Apprentice report: would :class:`clients.Planner` take the actions an agent takes?

``fnc apprentice NAME`` (and :class:`Apprentice`) listens to an instance fed by an
existing policy and, for every step, asks what the recommended planner would have
chosen, so a user can tell when the planner is ready to take over (README, "Offline
evaluation and the apprentice report")::

    with Apprentice("robot1", planner=Planner(seed=0), window=100) as app:
        app.wait(500, timeout=60)             # 500 decisions compared
        app.report()                          # {"decisions", "agreed", "rate", "rate_window", ...}

How, with nothing on the wire that was not there (SPEC 2, 3, 5):

- A subscription to the instance's step key ``<prefix>/<name>/step``: every subscriber
  of a key gets the agent's puts (as ``fnc watch`` does), single messages and batches
  (SPEC 3.4: each message of a batch is taken as if it had come alone). The service forwards them to
  subscribers as droppable (README, Isolation): an apprentice that falls behind loses
  copies, never slows the agent. Messages are decoded and checked with
  :mod:`protocol.messages`; resends (a seq not above the last one seen) are ignored.
  What is compared is what was published on the key, as ``fnc watch`` shows it: a
  message the service refused (another writer's, say) is compared too.
- For each observation (``sensors``) of step ``seq``: a ``predict`` query with
  ``min_seq: seq`` (outcomes when the planner wants them), the prediction a planner of
  the agent querying after its observation sees; the planner is fed it and the step's
  sensors (``choose_index(prediction, sensors)``), once per step, as the agent's planner
  would be. On an instance whose ``feature_memory`` is 0 (the default: the feature trace
  is the step's sensors) the query is a what-if with the step's sensors, which is the
  same prediction bit for bit while the step is the newest, and still the prediction
  for that step's features when the agent has already moved on (the reply's ``seq`` is
  newer: counted as ``late``, compared with a model a few steps newer). With
  ``feature_memory`` > 0 a late reply is not compared.
- The action that arrives (the same message's ``actions``, or the completion
  ``{seq, actions}``; a newer observation first means the agent took no action, which
  is compared as "no action") is compared with the planner's choice: the rolling
  agreement rate over the last ``window`` decisions, and overall.

Nothing is put to the instance: only ``info`` (once, for its dimensions) and ``predict``
queries. The comparison is exact when the apprentice's query reaches the service before
the agent's action does (a policy that takes longer to act than one round trip, ~1 ms
on loopback); with an agent that sends observation and action in one message, or acts
faster than that, the prediction already includes the action (the uncertainty of the
action taken is lower), so the rate is approximate: the ``after_action`` count says how
many decisions were compared that way when the apprentice could tell (one message).
"""

from __future__ import annotations

import collections
import sys
import threading
import time
from typing import Any, Unpack

import zenoh

from protocol import codec, keys, messages
from protocol.errors import FncError, InvalidError

from .base import ClientBase
from .config import ConnectionKwargs, ConnectionOptions
from .exits import exit_code
from .planner_client import predict_query
from .transport import declare_callback, query_one

__all__ = ["Apprentice", "run_apprentice"]

#: Step messages waiting for the worker; older ones are dropped (counted) beyond it.
MAX_QUEUED = 10_000


class Apprentice(ClientBase):
    """Compares a planner's choices with the actions of the agent feeding ``name``."""

    def __init__(
        self,
        name: str,
        *,
        planner: Any = None,
        window: int = 100,
        connection: ConnectionOptions | None = None,
        **options: Unpack[ConnectionKwargs],
    ) -> None:
        super().__init__(connection=connection, **options)
        self.name = keys.validate_name(name)
        if isinstance(window, bool) or not isinstance(window, int) or window < 1:
            raise InvalidError(f"window: expected an integer >= 1, got {window!r}")
        if planner is None:
            from .planner import Planner

            planner = Planner(seed=0)
        self.planner = planner
        self.window = window
        self._cond = threading.Condition()
        self._queue: collections.deque[bytes] = collections.deque()
        self._recent: collections.deque[int] = collections.deque(maxlen=window)
        self.decisions = 0
        self.agreed = 0
        self.late = 0  # the prediction reflected a newer step (compared only with what-if)
        self.missed = 0  # no prediction (not_ready, timeout, error)
        self.after_action = 0  # compared with a prediction that includes the action
        self.dropped = 0  # messages dropped because the worker fell behind
        self.invalid = 0  # step messages that do not check against the instance
        self.last_seq: int | None = None
        self._open_choice: tuple[int, int] | None = None  # (seq, planner's choice)
        self._stop = threading.Event()
        self._sub: Any = None
        self._worker: threading.Thread | None = None
        try:
            self._session = self._open()
            info = query_one(self._session, keys.info(self.name, self.prefix), timeout=self.timeout)
            self.dims = (int(info["n_features"]), int(info["n_actions"]), int(info["n_rewards"]))
            params = info.get("params") or {}
            if info.get("preset") == "naive-cartographer":
                memory = 1.0 - float(params.get("feature_decay_rate", 1.0))
            else:
                memory = float(params.get("feature_memory", 0.0))
            #: The feature trace is the step's sensors: what-if queries give the step's view.
            self.what_if = memory == 0.0
            self._predict_key = keys.predict(self.name, self.prefix)
            self._worker = threading.Thread(
                target=self._run, name=f"fnc-apprentice-{self.name}", daemon=True
            )
            self._worker.start()
            self._sub = declare_callback(
                lambda: self._session.declare_subscriber(
                    keys.step(self.name, self.prefix), self._on_step
                )
            )
        except BaseException:
            self.close()
            raise

    # ----------------------------------------------------------------- intake
    def _on_step(self, sample: zenoh.Sample) -> None:
        payload = sample.payload.to_bytes()
        with self._cond:
            self._queue.append(payload)
            if len(self._queue) > MAX_QUEUED:
                self._queue.popleft()
                self.dropped += 1
            self._cond.notify_all()

    def _run(self) -> None:
        while True:
            with self._cond:
                self._cond.wait_for(lambda: self._queue or self._stop.is_set())
                if self._stop.is_set():
                    return
                payload = self._queue.popleft()
            try:
                obj = codec.decode(payload)
                entries = (
                    messages.parse_batch(obj)
                    if isinstance(obj, dict) and messages.BATCH_FIELD in obj
                    else [obj]
                )
            except (InvalidError, ValueError):
                with self._cond:
                    self.invalid += 1
                continue
            for entry in entries:  # a batch's messages, as if each came alone (SPEC 3.4)
                try:
                    step = messages.check_step(messages.parse_step(entry), *self.dims)
                except (InvalidError, ValueError):
                    with self._cond:
                        self.invalid += 1
                    continue
                self._handle(step)

    def _handle(self, step: messages.CheckedStep) -> None:
        seq = step.seq
        if step.sensors is None:  # a completion
            if self._open_choice is not None and self._open_choice[0] == seq:
                self._compare(self._open_choice[1], step.actions)
                self._open_choice = None
            return
        if self.last_seq is not None and seq <= self.last_seq:
            return  # a resend
        if self._open_choice is not None:  # the agent took no action on that step
            self._compare(self._open_choice[1], None)
            self._open_choice = None
        self.last_seq = seq
        choice = self._choose(step)
        if choice is None:
            return
        if step.actions is not None:
            with self._cond:
                self.after_action += 1
            self._compare(choice, step.actions)
        elif not step.end:  # an episode's last observation takes no action
            self._open_choice = (seq, choice)

    def _choose(self, step: messages.CheckedStep) -> int | None:
        wants = getattr(self.planner, "wants_outcomes", True)
        try:
            p = predict_query(
                self._session,
                self._predict_key,
                step.sensors if self.what_if else None,
                min_seq=step.seq,
                outcomes=bool(wants),
                timeout=self.timeout,
            )
        except (FncError, TimeoutError, ConnectionError):
            with self._cond:
                self.missed += 1
            return None
        if p.seq != step.seq:
            with self._cond:
                self.late += 1
            if not self.what_if:
                return None
        if getattr(self.planner, "wants_sensors", False):
            return int(self.planner.choose_index(p, step.sensors))
        return int(self.planner.choose_index(p))

    def _compare(self, choice: int, actions: Any) -> None:
        n = self.dims[1]
        if actions is None:
            taken = n
        else:
            ones = [j for j in range(n) if actions[j]]
            taken = ones[0] if len(ones) == 1 else (n if not ones else -1)
        agreed = int(choice == taken)
        if hasattr(self.planner, "taken"):  # its counts follow the agent's actions
            self.planner.taken(taken if taken >= 0 else None)
        with self._cond:
            self.decisions += 1
            self.agreed += agreed
            self._recent.append(agreed)
            self._cond.notify_all()

    # ----------------------------------------------------------------- reading
    def wait(self, decisions: int, timeout: float) -> bool:
        """Wait until ``decisions`` decisions were compared; False after ``timeout`` s."""
        with self._cond:
            return self._cond.wait_for(lambda: self.decisions >= decisions, timeout)

    def report(self) -> dict:
        """The figures so far (JSON-ready)."""
        with self._cond:
            window = len(self._recent)
            return {
                "name": self.name,
                "seq": self.last_seq,
                "decisions": self.decisions,
                "agreed": self.agreed,
                "rate": self.agreed / self.decisions if self.decisions else None,
                "window": window,
                "rate_window": sum(self._recent) / window if window else None,
                "late": self.late,
                "missed": self.missed,
                "after_action": self.after_action,
                "dropped": self.dropped,
                "invalid": self.invalid,
            }

    def _before_close(self) -> None:
        self._stop.set()
        with self._cond:
            self._cond.notify_all()
        self._release("_sub")
        if self._worker is not None and self._worker is not threading.current_thread():
            self._worker.join(timeout=5.0)


def _line(r: dict) -> str:
    def pct(v: float | None) -> str:
        return "-" if v is None else f"{100 * v:.1f}%"

    extra = [
        f"{r[k]} {k.replace('_', ' ')}"
        for k in ("late", "missed", "after_action", "dropped", "invalid")
        if r[k]
    ]
    return (
        f"{r['name']}: seq {r['seq']}: agreement {pct(r['rate_window'])} over the last "
        f"{r['window']} ({pct(r['rate'])} of {r['decisions']} decisions)"
        + (f"; {', '.join(extra)}" if extra else "")
    )


def run_apprentice(opts: Any, args: Any) -> int:
    """``fnc apprentice NAME``: a line (or a JSON object with ``--json``) every
    ``--every`` seconds until Ctrl-C, or until ``--steps`` decisions were compared."""
    import json

    from .planner import Planner

    if args.window < 1 or args.every <= 0 or (args.steps is not None and args.steps < 1):
        print(
            "fnc apprentice: --window and --steps take an integer >= 1, --every seconds > 0",
            file=sys.stderr,
        )
        return 2
    try:
        app = Apprentice(
            args.name,
            planner=Planner(seed=args.seed),
            window=args.window,
            timeout=args.timeout,
            **opts.kwargs(),
        )
    except (ConnectionError, TimeoutError, FncError) as exc:
        return exit_code(exc, "fnc apprentice")
    with app:
        while True:
            done = args.steps is not None and app.wait(args.steps, args.every)
            if not done and args.steps is None:
                time.sleep(args.every)
            r = app.report()
            print(json.dumps(r) if args.json else _line(r), flush=True)
            if done:
                return 0
