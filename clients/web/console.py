"""Console: what stands behind the web page of ``fnc-feedback --web``.

::

    console = Console(opts)                 # ConnectionError if no service is reachable
    console.instances()                     # names from liveliness (AdminClient)
    console.state("robot1")                 # steps, prediction, events, this page's ratings
    status, body = console.rate({"name": "robot1", "id": "c1f3...", "value": 1,
                                 "channel": 0, "at_seq": 41})
    console.close()

One :class:`~clients.watch.InstanceWatch` and one :class:`~clients.FeedbackClient` per
instance a page picked (at most ``max_instances``). Ratings are exactly-once end to end:

- **page -> console**: every rating carries a client id chosen by the page; the console
  remembers the ids it has taken (the newest ``max_ratings``) and answers a repeated id
  with the first answer, sending nothing. So a page that lost the answer to a POST (the
  console took it, the link dropped) resends it safely until it gets an answer.
- **console -> service**: the FeedbackClient's outbox (SPEC 4 feedback streams): a
  rating taken while the service is unreachable waits there and is sent when it is back;
  resends are duplicates at the service, never applied twice.

A rating's ``status``: ``queued`` (taken, the service is unreachable), ``sent``, ``durable``
(the service reported it durable), or ``refused`` (with the service's ``reason``).
"""

from __future__ import annotations

import collections
import logging
import math
import re
import threading
import time
from typing import Any

from protocol import keys
from protocol.errors import FncError, InvalidError, NotFoundError
from protocol.messages import Event

from ..admin import AdminClient
from ..config import ConnectionOptions
from ..feedback import FeedbackClient
from ..watch import InstanceWatch

__all__ = ["Console", "RATING_FIELDS", "CLIENT_ID"]

log = logging.getLogger(__name__)

#: The fields of a rating POSTed by the page.
RATING_FIELDS = frozenset({"name", "id", "value", "channel", "at_seq"})
#: A rating's client id: what the page generates (a UUID fits).
CLIENT_ID = re.compile(r"[A-Za-z0-9_.-]{1,64}")


class _Feedback:
    """One instance's FeedbackClient and the refusals the service announced for it."""

    def __init__(self, client: FeedbackClient) -> None:
        self.client = client
        self.refused: dict[int, str] = {}  # stream number -> the service's reason
        client.events.add_callback(self._on_event)

    def _on_event(self, event: Event) -> None:
        extra = event.extra or {}
        if (
            event.kind in ("rejected", "conflict")
            and extra.get("topic") == "reward"
            and extra.get("writer") == self.client.writer
            and isinstance(extra.get("n"), int)
            and extra.get("code") != "too_large"
        ):  # too many waiting: resent later
            self.refused[extra["n"]] = event.reason


class Console:
    """The page's view of the service (see the module docstring)."""

    def __init__(
        self,
        opts: ConnectionOptions,
        *,
        timeout: float = 5.0,
        source: str | None = "web",
        max_instances: int = 16,
        max_ratings: int = 10_000,
    ) -> None:
        self.opts = opts
        self.timeout = float(timeout)
        self.source = source
        self.max_instances = int(max_instances)
        self.max_ratings = int(max_ratings)
        self._lock = threading.Lock()  # guards the maps; a rating is taken under it
        self._open_lock = threading.Lock()  # opening a watch or a FeedbackClient
        self._watches: dict[str, InstanceWatch] = {}
        self._feedback: dict[str, _Feedback] = {}
        self._ratings: collections.OrderedDict[str, dict] = collections.OrderedDict()
        self.stopping = threading.Event()
        self._admin = AdminClient(connection=opts, timeout=min(self.timeout, 2.0))
        self._settler = threading.Thread(
            target=self._settle_loop, name="fnc-web-settle", daemon=True
        )
        self._settler.start()

    # ----------------------------------------------------------------- instances
    def instances(self) -> dict:
        """``{instances, reachable, problem}``: the names served now (liveliness)."""
        try:
            return {"instances": self._admin.live_instances(), "reachable": True, "problem": None}
        except (FncError, ConnectionError, TimeoutError) as exc:
            return {"instances": sorted(self._watches), "reachable": False, "problem": str(exc)}

    def watch(self, name: Any) -> InstanceWatch:
        """The instance's watch, started on first use. Raises ``InvalidError`` (a bad
        name, too many instances), ``NotFoundError``, ``ConnectionError``."""
        name = keys.validate_name(name)
        with self._lock:
            watch = self._watches.get(name)
        if watch is not None:
            return watch
        with self._open_lock:  # one opening at a time; the maps stay free meanwhile
            with self._lock:
                watch = self._watches.get(name)
                if watch is not None:
                    return watch
                if len(self._watches) >= self.max_instances:
                    raise InvalidError(
                        f"this console already watches {len(self._watches)} "
                        f"instances (its limit); restart it to watch others"
                    )
            if self.stopping.is_set():
                raise ConnectionError("the console is stopping")
            watch = InstanceWatch(name, connection=self.opts, timeout=min(self.timeout, 2.0))
            with self._lock:
                self._watches[name] = watch
            return watch

    def _open_feedback(self, name: str) -> None:
        """The instance's FeedbackClient, opened on first use (not under the maps' lock)."""
        with self._lock:
            if name in self._feedback:
                return
        with self._open_lock:
            with self._lock:
                if name in self._feedback:
                    return
            if self.stopping.is_set():
                raise ConnectionError("the console is stopping")
            client = FeedbackClient(
                name, source=self.source, connection=self.opts, timeout=self.timeout
            )
            with self._lock:
                self._feedback[name] = _Feedback(client)

    # ----------------------------------------------------------------- ratings
    def rate(self, body: Any) -> tuple[int, dict]:
        """Take one rating from the page: ``(HTTP status, answer)``. A repeated client id
        gets the first answer again (``duplicate: true``) and sends nothing."""
        try:
            rating = _check_rating(body)
        except InvalidError as exc:
            return 400, {"error": "invalid", "message": exc.message}
        with self._lock:
            old = self._ratings.get(rating["id"])
        if old is not None and old["name"] == rating["name"]:
            with self._lock:
                return 200, {**self._public(old), "duplicate": True}
        # What the rating needs, opened once (slow the first time: a Zenoh session and an
        # info query each), outside the lock that views need too.
        try:
            watch = self.watch(rating["name"])
            self._open_feedback(rating["name"])
        except NotFoundError as exc:
            return 404, {"error": "not_found", "message": exc.message}
        except InvalidError as exc:
            return 400, {"error": "invalid", "message": exc.message}
        except (FncError, ConnectionError, TimeoutError) as exc:
            return 503, {
                "error": "unreachable",
                "message": f"rating not taken: {exc}; the page keeps it and sends it again",
            }
        # One lock from the look for the id to the send: racing POSTs of one id send once.
        with self._lock:
            old = self._ratings.get(rating["id"])
            if old is not None:
                if old["name"] != rating["name"]:
                    return 409, {
                        "error": "conflict",
                        "message": f"id: {rating['id']!r} was used for a rating of "
                        f"{old['name']!r}; use a new id for a new rating",
                    }
                return 200, {**self._public(old), "duplicate": True}
            fb = self._feedback[rating["name"]]
            try:
                channel = _check_channel(rating["channel"], watch.reward_names())
                msg = fb.client.send(rating["value"], channel=channel, at_seq=rating["at_seq"])
            except InvalidError as exc:
                return 400, {"error": "invalid", "message": exc.message}
            except (FncError, ConnectionError, TimeoutError) as exc:
                return 503, {
                    "error": "unreachable",
                    "message": f"rating not taken: {exc}; the page keeps it and sends it again",
                }
            record = {
                **rating,
                "channel": channel,
                "n": msg.get("n"),
                "index": fb.client.sent - 1,
                "time": time.time(),
            }
            self._ratings[rating["id"]] = record
            while len(self._ratings) > self.max_ratings:
                self._ratings.popitem(last=False)
            return 200, {**self._public(record), "duplicate": False}

    def _public(self, record: dict) -> dict:
        """(lock held) a rating as the page sees it, with its current status."""
        out = {k: record[k] for k in ("id", "name", "value", "channel", "at_seq", "time")}
        fb = self._feedback.get(record["name"])
        if fb is None:
            return {**out, "status": "queued"}
        reason = fb.refused.get(record["n"]) if record["n"] is not None else None
        acked = fb.client.sent - fb.client.unacknowledged
        if reason is not None:
            out.update(status="refused", reason=reason)
        elif record["index"] < acked:
            out["status"] = "durable"
        else:
            out["status"] = "sent" if fb.client.connected else "queued"
        return out

    def ratings(self, name: str, limit: int = 50) -> list[dict]:
        """The newest ratings this console took for ``name``, newest first."""
        with self._lock:
            mine = [r for r in reversed(self._ratings.values()) if r["name"] == name]
            return [self._public(r) for r in mine[:limit]]

    def state(self, name: Any) -> dict:
        watch = self.watch(name)
        state = dict(watch.state())  # the watch's is shared by every view
        state["reward_names"] = watch.reward_names()
        state["ratings"] = self.ratings(watch.name)
        return state

    def _settle_loop(self) -> None:
        """Ask the service now and then what is durable (the outbox forgets those)."""
        while not self.stopping.wait(0.5):
            with self._lock:
                pending = [fb for fb in self._feedback.values() if fb.client.unacknowledged]
            for fb in pending:
                fb.client.rejections()  # refusals are tracked by stream number instead
                try:
                    fb.client.confirm(timeout=0.01)  # one look, no waiting
                except (FncError, TimeoutError, ConnectionError) as exc:
                    log.debug("not all ratings durable yet: %s", exc)
                except RuntimeError:  # closed meanwhile
                    return
                except Exception:  # noqa: BLE001 - keep settling; say what went wrong
                    log.exception("settling the ratings of %s failed", fb.client.name)

    # ----------------------------------------------------------------- closing
    def close(self) -> list[str]:
        """Stop everything; returns what could not be confirmed (one line per instance)."""
        self.stopping.set()
        self._settler.join(timeout=self.timeout + 2)
        problems: list[str] = []
        with self._lock:
            feedback, watches = list(self._feedback.values()), list(self._watches.values())
            self._feedback.clear()
            self._watches.clear()
        for fb in feedback:
            try:
                fb.client.close()
            except FncError as exc:  # DeliveryError, or a refusal not seen yet
                problems.append(str(exc))
            except (TimeoutError, ConnectionError) as exc:
                problems.append(f"{fb.client.name}: {exc}")
        for watch in watches:
            watch.close()
        self._admin.close()
        return problems


def _check_rating(body: Any) -> dict:
    """The fields of a rating, checked; ``InvalidError`` names what is wrong."""
    if not isinstance(body, dict):
        raise InvalidError(f"rating: expected a JSON object, got {type(body).__name__}")
    extra = set(body) - RATING_FIELDS
    if extra:
        raise InvalidError(
            f"rating: unknown field(s) {sorted(extra)}; allowed: {sorted(RATING_FIELDS)}"
        )
    missing = {"name", "id", "value"} - set(body)
    if missing:
        raise InvalidError(f"rating: missing field(s) {sorted(missing)}")
    rid = body["id"]
    if not isinstance(rid, str) or not CLIENT_ID.fullmatch(rid):
        raise InvalidError(f"id: expected 1-64 characters of [A-Za-z0-9_.-], got {rid!r}")
    name = keys.validate_name(body["name"])
    value = body["value"]
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise InvalidError(f"value: expected a finite number, got {value!r}")
    at_seq = body.get("at_seq")
    if at_seq is not None and (
        isinstance(at_seq, bool) or not isinstance(at_seq, int) or not 0 <= at_seq <= 2**63 - 1
    ):
        raise InvalidError(f"at_seq: expected an integer in [0, 2^63-1] or null, got {at_seq!r}")
    channel = body.get("channel", 0)
    if isinstance(channel, bool) or not isinstance(channel, (int, str)):
        raise InvalidError(f"channel: expected a channel index or name, got {channel!r}")
    return {"id": rid, "name": name, "value": float(value), "channel": channel, "at_seq": at_seq}


def _check_channel(channel: int | str, names: list[str]) -> int:
    """The channel's index; ``InvalidError`` for one the instance does not have."""
    if isinstance(channel, int):
        if 0 <= channel < len(names):
            return channel
        raise InvalidError(
            f"channel: unknown channel {channel}; this instance has channels "
            f"0..{len(names) - 1} ({', '.join(names)})"
        )
    if channel in names:
        return names.index(channel)
    raise InvalidError(
        f"channel: unknown channel {channel!r}; this instance has "
        f"{', '.join(repr(n) for n in names)}"
    )
