"""InstanceWatch: what an instance is doing now, for people to look at (``fnc watch``, the
web console of ``fnc-feedback --web``).

::

    with InstanceWatch("robot1") as watch:      # NotFoundError / ConnectionError at once
        version = 0
        while True:
            version = watch.wait(version, timeout=1.0)
            state = watch.state()                # JSON-ready: steps, prediction, events

Where each part comes from (nothing here changes the wire protocol or the service):

- **steps** (seq, active features, action taken, rewards): a passive subscription to the
  instance's step key ``<prefix>/<name>/step`` (SPEC 3; every subscriber of a key gets
  the agents' puts), decoded and checked with :mod:`protocol.messages` against the
  instance's dimensions. They are what the agent *published*; whether the service
  applied each one shows in ``info`` and in the events (a refused step gets one). The
  callback only keeps the raw payloads of the newest messages (a bounded deque), so a
  step flood costs this process almost nothing: decoding happens when a view is built.
  The service forwards steps to such subscribers as droppable (README, Isolation): a
  watcher that falls behind loses copies, never slows the agent.
- **prediction** (per action the predicted reward and uncertainty, SPEC 5): a
  ``predict`` query with ``outcomes: false`` after new steps (at most 10 a second) and
  every ``poll`` seconds.
- **info** (dimensions, channel names, seq, ``durable_seq``, counters, storage error):
  an ``info`` query every second.
- **events** (SPEC 7): a subscription to ``<prefix>/<name>/events``; consecutive
  ``durable`` events are folded into one line.
- **reachable**: the last query succeeded. The instance's liveliness token
  (``<prefix>/@live/instance/<name>``, SPEC 10) going away marks it unreachable at once
  (a stopped daemon) until a query succeeds again; a frozen daemon shows when a query
  times out.
"""

from __future__ import annotations

import collections
import threading
import time
from typing import Any, Unpack

import zenoh

from protocol import codec, keys, messages, replies
from protocol.errors import FncError, NotFoundError
from protocol.messages import Event

from .base import ClientBase
from .config import ConnectionKwargs, ConnectionOptions
from .events import EventStream
from .planner_client import predict_query
from .transport import declare_callback, query_one

__all__ = ["InstanceWatch", "action_labels"]

#: At most this many features of a step are listed (the strongest first); the rest counted.
MAX_ACTIVE_SHOWN = 24
#: The raw step payloads kept for decoding hold at most this many bytes in all (a flood
#: of 4 MiB steps must not fill this process's memory).
MAX_RAW_BYTES = 16 * 1024 * 1024


def action_labels(n_actions: int) -> list[str]:
    """Column labels of a prediction: ``a0 .. a{N-1}``, then the two internal actions."""
    return [f"a{j}" for j in range(n_actions)] + ["nothing", "average"]


class InstanceWatch(ClientBase):
    """Watches one instance over its own Zenoh session (see the module docstring)."""

    def __init__(
        self,
        name: str,
        *,
        steps: int = 30,
        events: int = 100,
        poll: float = 0.5,
        connection: ConnectionOptions | None = None,
        **options: Unpack[ConnectionKwargs],
    ) -> None:
        super().__init__(connection=connection, **options)
        self.name = keys.validate_name(name)
        self.poll = float(poll)
        self.max_steps = int(steps)
        self._cond = threading.Condition()
        self._version = 0
        # (arrival number, payload) of the newest step messages, and what decoding them
        # gave (each payload is decoded once, however many views ask).
        self._raw: collections.deque[tuple[int, bytes]] = collections.deque()
        self._raw_bytes = 0
        self._decoded: dict[int, messages.CheckedStep | None] = {}
        self._state_cache: tuple[int, dict] | None = None
        self._steps_lock = threading.Lock()  # one decoder at a time (the cache)
        self.step_messages = 0  # step puts seen (the deque keeps the newest)
        self._events: collections.deque[dict] = collections.deque(maxlen=int(events))
        self._event_id = 0
        self._poll_ok = False
        self._problem: str | None = None
        self._down_since: float | None = None
        self._info: dict | None = None
        self._prediction: dict | None = None
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._poller: threading.Thread | None = None
        self._subs: list[Any] = []
        try:
            self._session = self._open()
            self._key_info = keys.info(self.name, self.prefix)
            self._key_predict = keys.predict(self.name, self.prefix)
            # The first info says at once whether the instance exists (NotFoundError)
            # and whether anything serves it (UnreachableError).
            self._set_info(query_one(self._session, self._key_info, timeout=self.timeout))
            self._poll_ok = True
            session = self._session
            self._subs.append(
                declare_callback(
                    lambda: session.declare_subscriber(
                        keys.step(self.name, self.prefix), self._on_step
                    )
                )
            )
            self._subs.append(
                declare_callback(
                    lambda: session.liveliness().declare_subscriber(
                        keys.live_instance(self.name, self.prefix), self._on_token, history=True
                    )
                )
            )
            self.events = EventStream(
                self._session, self.name, prefix=self.prefix, callback=self._on_event, maxlen=16
            )
            self._poll_predict()
            self._poller = threading.Thread(
                target=self._run, name=f"fnc-watch-{self.name}", daemon=True
            )
            self._poller.start()
        except BaseException:
            self.close()
            raise

    # ----------------------------------------------------------------- Zenoh callbacks
    def _on_step(self, sample: zenoh.Sample) -> None:
        payload = sample.payload.to_bytes()
        with self._cond:
            self.step_messages += 1
            self._raw.append((self.step_messages, payload))
            self._raw_bytes += len(payload)
            while len(self._raw) > 4 * self.max_steps or (
                self._raw_bytes > MAX_RAW_BYTES and len(self._raw) > 1
            ):
                self._raw_bytes -= len(self._raw.popleft()[1])
            self._bump()
        self._wake.set()

    def _on_token(self, sample: zenoh.Sample) -> None:
        # A hint, never the last word (liveliness events can be missed or doubled): a
        # token that goes marks the instance down at once, and the next query decides.
        if sample.kind == zenoh.SampleKind.DELETE:
            with self._cond:
                self._poll_ok = False
                self._mark_down(
                    "the instance's liveliness token went away (the service "
                    "stopped, or the link to it is down)"
                )
                self._bump()
        self._wake.set()  # poll now: on the way back, clear the banner at once

    def _on_event(self, event: Event) -> None:
        record: dict[str, Any] = {"kind": event.kind, "reason": event.reason, "time": time.time()}
        if event.seq is not None:
            record["seq"] = event.seq
        for k, v in (event.extra or {}).items():
            if isinstance(v, (str, int, float, bool)) or v is None:
                record[k] = v
        with self._cond:
            last = self._events[-1] if self._events else None
            if event.kind == "durable" and last is not None and last["kind"] == "durable":
                record["id"] = last["id"]  # folded: the newest durability replaces the line
                record["count"] = last.get("count", 1) + 1
                self._events[-1] = record
            else:
                self._event_id += 1
                record["id"] = self._event_id
                self._events.append(record)
            self._bump()

    # ----------------------------------------------------------------- polling
    def _run(self) -> None:
        last_info = time.monotonic()
        while not self._stop.is_set():
            woke = self._wake.wait(self.poll)
            if self._stop.is_set():
                return
            self._wake.clear()
            started = time.monotonic()
            # info once a second, twice while steps come (its seq and counters move)
            if started - last_info >= (0.5 if woke else 1.0) or not self._poll_ok:
                last_info = started
                self._poll_info()
            self._poll_predict()
            if woke:  # new steps: at most 10 predicts a second
                self._stop.wait(max(0.0, started + 0.1 - time.monotonic()))

    def _poll_info(self) -> None:
        try:
            info = query_one(self._session, self._key_info, timeout=self.timeout)
            replies.protocol_from_reply(info)
        except (FncError, TimeoutError, ConnectionError, zenoh.ZError) as exc:
            self._failed(exc)
            return
        with self._cond:
            self._set_info(info)
            self._bump()

    def _poll_predict(self) -> None:
        try:
            p = predict_query(
                self._session, self._key_predict, outcomes=False, timeout=self.timeout
            )
        except (FncError, TimeoutError, ConnectionError, zenoh.ZError) as exc:
            self._failed(exc)
            return
        prediction = {
            "seq": p.seq,
            "labels": action_labels(p.n_actions),
            "rewards": p.rewards.tolist(),
            "uncertainties": p.uncertainties.tolist(),
        }
        with self._cond:
            changed = prediction != self._prediction or not self._poll_ok
            self._prediction = prediction
            if not self._poll_ok or self._problem:
                self._poll_ok, self._problem, self._down_since = True, None, None
            if changed:
                self._bump()

    def _failed(self, exc: BaseException) -> None:
        with self._cond:
            self._poll_ok = False
            if isinstance(exc, NotFoundError):
                self._problem = f"instance {self.name!r} not found: {exc.message}"
                self._down_since = None
            else:
                self._mark_down(
                    str(exc) if not isinstance(exc, FncError) else f"{exc.code}: {exc.message}"
                )
            self._bump()

    def _mark_down(self, why: str) -> None:
        """(lock held)"""
        if self._down_since is None:
            self._down_since = time.time()
        self._problem = why

    def _set_info(self, info: dict) -> None:
        replies.dims_from_info(info)  # checks the protocol revision and the dimensions
        self._info = info

    def _bump(self) -> None:
        """(lock held) something changed: wake whoever waits in :meth:`wait`."""
        self._version += 1
        self._cond.notify_all()

    # ----------------------------------------------------------------- reading
    @property
    def reachable(self) -> bool:
        with self._cond:
            return self._poll_ok

    @property
    def version(self) -> int:
        with self._cond:
            return self._version

    def wait(self, version: int, timeout: float | None = None) -> int:
        """Wait until something changed since ``version`` (a step, an event, a new
        prediction or info, reachability), at most ``timeout`` s; returns the new version."""
        with self._cond:
            self._cond.wait_for(lambda: self._version != version or self._closed, timeout)
            return self._version

    def dims(self) -> tuple[int, int, int]:
        with self._cond:
            assert self._info is not None  # set in __init__
            return replies.dims_from_info(self._info)

    def reward_names(self) -> list[str]:
        with self._cond:
            info = self._info or {}
            names = info.get("reward_names")
            k = info.get("n_rewards")
        if isinstance(names, list) and all(isinstance(n, str) for n in names):
            return list(names)
        return [str(i) for i in range(k if isinstance(k, int) else 0)]

    def steps(self) -> list[dict]:
        """The newest steps seen, newest first: ``{seq, active, n_active, rewards, actions,
        taken, end}``; ``actions``/``taken`` are None while the step waits for its actions,
        ``end`` says it ends its episode."""
        with self._steps_lock:
            return self._steps()

    def _steps(self) -> list[dict]:
        with self._cond:
            raw = list(self._raw)
            info = self._info
        if info is None:
            return []
        m, n, k = replies.dims_from_info(info)
        decoded: dict[int, messages.CheckedStep | None] = {}
        for number, payload in raw:
            if number in self._decoded:
                decoded[number] = self._decoded[number]
                continue
            try:
                decoded[number] = messages.check_step(
                    messages.parse_step(codec.decode_map(payload)), m, n, k
                )
            except FncError:
                decoded[number] = None  # the service refuses it too, and says so in an event
        self._decoded = decoded  # only the payloads still kept
        by_seq: dict[int, dict] = {}
        for number, _ in raw:
            step = decoded[number]
            if step is None:
                continue
            entry = by_seq.setdefault(
                step.seq,
                {
                    "seq": step.seq,
                    "active": None,
                    "n_active": None,
                    "rewards": None,
                    "actions": None,
                    "taken": None,
                    "end": False,
                },
            )
            if step.sensors is not None:
                nz = step.sensors.nonzero()[0]
                order = nz[(-step.sensors[nz]).argsort(kind="stable")][:MAX_ACTIVE_SHOWN]
                entry["active"] = [[int(i), float(step.sensors[i])] for i in sorted(order)]
                entry["n_active"] = int(nz.size)
                entry["rewards"] = step.rewards
                entry["end"] = step.end  # the last observation of its episode (SPEC 3.3)
            if step.actions is not None:
                acts = step.actions.tolist()
                entry["actions"] = [int(a) for a in acts]
                entry["taken"] = [f"a{j}" for j, a in enumerate(acts) if a] or ["nothing"]
        ordered = sorted(by_seq.values(), key=lambda e: e["seq"], reverse=True)
        return ordered[: self.max_steps]

    def events_list(self) -> list[dict]:
        with self._cond:
            return [dict(e) for e in self._events]

    def state(self) -> dict:
        """Everything a view shows, JSON-ready (built once per version, then shared:
        treat it as read-only)."""
        with self._cond:
            version = self._version
            if self._state_cache is not None and self._state_cache[0] == version:
                return self._state_cache[1]
        steps = self.steps()
        with self._cond:
            info = self._info or {}
            down = not self._poll_ok
            state = {
                "name": self.name,
                "reachable": not down,
                "problem": self._problem,
                "down_since": self._down_since,
                "info": {
                    key: info.get(key)
                    for key in (
                        "service",
                        "n_features",
                        "n_actions",
                        "n_rewards",
                        "reward_names",
                        "seq",
                        "pending",
                        "durable_seq",
                        "durable_completed",
                        "counters",
                        "storage_error",
                        "writer",
                        "hole",
                    )
                },
                "steps": steps,
                "step_messages": self.step_messages,
                "prediction": self._prediction,
                "events": [dict(e) for e in self._events],
                "version": version,
            }
            self._state_cache = (version, state)
            return state

    # ----------------------------------------------------------------- closing
    def _before_close(self) -> None:
        self._stop.set()
        self._wake.set()
        with self._cond:
            self._cond.notify_all()
        if self._poller is not None and self._poller is not threading.current_thread():
            self._poller.join(timeout=self.timeout + 1)
        self._release("events")
        for sub in self._subs:
            try:
                sub.undeclare()
            except zenoh.ZError:
                pass
