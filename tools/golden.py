"""Golden vectors of the wire protocol: ``protocol/golden/<name>.json``, one per message,
reply and event kind (SPEC section 14).

Usage::

    .venv/bin/python tools/golden.py           # (re)write protocol/golden/ from a real daemon
    .venv/bin/python tools/golden.py --check   # compare; exit 1 and name every difference

Message vectors are built by the builders of :mod:`protocol.messages` (``build`` in the
file says which, with which arguments) and encoded by :mod:`protocol.codec`. Reply and
event vectors are what a real daemon (``tests/support/daemon.py``, service id
``golden``) answered to those exact bytes, sent over raw Zenoh puts and queries in the
order of :func:`capture`; fields whose value varies from run to run (times, paths,
durability timing) are named in the file's ``volatile`` list and only their presence is
compared. The journal is made to fail for a moment with a real file size limit on the daemon
(``RLIMIT_FSIZE`` via prlimit) for the storage events. Only ``internal`` (a bug) is
built with :func:`protocol.messages.event_to_wire` exactly as the service builds it
(``daemon: false``).

JSON cannot tell 1.0 from 1, nor hold bytes, so ``decoded`` tags them:
``{"$f64": "<shortest round-trip decimal>"}`` is a float (every float in these vectors
is encoded as msgpack float 64, ``0xcb``) and ``{"$bin": "<hex>"}`` is msgpack bin.
Map keys keep the order of the bytes.
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

REPO_ROOT = Path(__file__).resolve().parents[1]
if str(REPO_ROOT) not in sys.path:
    sys.path.insert(0, str(REPO_ROOT))

import zenoh  # noqa: E402

from protocol import codec, messages  # noqa: E402
from protocol.errors import FncError, error_from_wire, error_to_wire  # noqa: E402

GOLDEN_DIR = REPO_ROOT / "protocol" / "golden"
SERVICE_ID = "golden"
NAME = "w"
PREFIX = "fnc"
#: The instance of the vectors and of the SPEC's worked example (section 14.2).
CREATE = {
    "name": NAME,
    "n_features": 2,
    "n_actions": 1,
    "reward_names": ["task"],
    "params": {
        "feature_memory": 0.5,
        "trace_memory": 0.5,
        "learning_rate": 0.5,
        "reward_boost": False,
    },
}
INT64_MAX = 2**63 - 1

_SNAP = [
    "last_snapshot.path",
    "last_snapshot.time",
    "last_snapshot.bytes",
    "last_snapshot.generation",
]
#: info replies (not admin ones) carry no server paths (SPEC 6).
_INFO_SNAP = [f for f in _SNAP if f != "last_snapshot.path"]
_DURABLE = ["durable_seq", "durable_completed"]


# ---------------------------------------------------------------------- tagged JSON
def to_tagged(obj: Any) -> Any:
    """A decoded msgpack object as JSON-safe data (floats and bytes tagged)."""
    if isinstance(obj, bool) or obj is None or isinstance(obj, (int, str)):
        return obj
    if isinstance(obj, float):
        return {"$f64": repr(obj)}
    if isinstance(obj, bytes):
        return {"$bin": obj.hex()}
    if isinstance(obj, dict):
        return {k: to_tagged(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_tagged(v) for v in obj]
    raise TypeError(f"cannot tag {type(obj).__name__}")


def from_tagged(obj: Any) -> Any:
    """The inverse of :func:`to_tagged`."""
    if isinstance(obj, dict):
        if len(obj) == 1 and "$f64" in obj:
            return float(obj["$f64"])
        if len(obj) == 1 and "$bin" in obj:
            return bytes.fromhex(obj["$bin"])
        return {k: from_tagged(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [from_tagged(v) for v in obj]
    return obj


# ---------------------------------------------------------------------- messages
def _msg(
    name: str,
    key: str,
    note: str,
    outcome: str,
    fn: str | None,
    *args: Any,
    literal: Any = None,
    **kwargs: Any,
) -> dict:
    """A message vector: built by ``protocol.messages.<fn>(*args, **kwargs)`` (or the
    ``literal`` map where no builder exists), encoded by ``protocol.codec``."""
    body = literal if fn is None else getattr(messages, fn)(*args, **kwargs)
    data = codec.encode(body)
    return {
        "name": name,
        "kind": "message",
        "key": key,
        "hex": data.hex(),
        "decoded": to_tagged(codec.decode(data)),
        "build": None
        if fn is None
        else {
            "fn": f"protocol.messages.{fn}",
            "args": to_tagged(list(args)),
            "kwargs": to_tagged(kwargs),
        },
        "note": note,
        "outcome": outcome,
        "daemon": True,
    }


def _k(topic: str, name: str = NAME) -> str:
    return f"{PREFIX}/{name}/{topic}"


def export_file() -> bytes:
    """The export (SPEC 8.1) of a fresh instance of :data:`CREATE`, built in process with
    the service's own code (``Instance.meta``, ``Cartographer.to_bytes``, the export
    encoder), so that no daemon is needed to make the import request."""
    from fnc_service.daemon import export
    from fnc_service.daemon.config import InstanceSpec
    from fnc_service.daemon.instance import Instance, build_model

    spec = InstanceSpec.model_validate(CREATE)
    inst = Instance(spec, build_model(spec))
    blob, meta = inst.export_state()
    return export.encode(blob, meta, name=NAME)


def message_vectors() -> dict[str, dict]:
    """Every request and message vector, by name (independent of any daemon)."""
    adm = f"{PREFIX}/@admin/{SERVICE_ID}"
    out = [
        _msg(
            "admin-create-request",
            f"{adm}/create",
            "create the instance of the worked example (SPEC 14.2): M=2, N=1, K=1",
            "reply admin-create-reply (the instance's info)",
            None,
            literal=CREATE,
        ),
        _msg(
            "step-observe",
            _k("step"),
            "observe step 0; no rewards (all nil), no actions",
            "seq 0, pending true, counters.steps 1",
            "step_to_wire",
            0,
            [1.0, 0.0],
        ),
        _msg(
            "step-complete",
            _k("step"),
            "complete step 0 (the actions taken)",
            "pending false, counters.actions 1",
            "step_to_wire",
            0,
            actions=[1],
        ),
        _msg(
            "step-full",
            _k("step"),
            "observe and complete step 1 in one message, with a reward on channel 0",
            "seq 1, pending false, counters.steps 2, actions 2",
            "step_to_wire",
            1,
            [0.0, 1.0],
            [1.0],
            [0],
        ),
        _msg(
            "predict-request",
            _k("predict"),
            "predict with the feature trace (eq 4)",
            "reply predict-reply",
            "predict_to_wire",
        ),
        _msg(
            "predict-request-nil",
            _k("predict"),
            "a msgpack nil payload means {} (as does an empty payload)",
            "reply identical to predict-reply",
            None,
            literal=None,
        ),
        _msg(
            "predict-request-what-if",
            _k("predict"),
            "a what-if feature vector (used "
            "as given, instead of the trace), min_seq and timeout_ms",
            "reply predict-reply-what-if",
            "predict_to_wire",
            [1.0, 0.0],
            1,
            True,
            timeout_ms=1000,
        ),
        _msg(
            "predict-request-no-outcomes",
            _k("predict"),
            "outcomes: false",
            "reply predict-reply-no-outcomes (outcomes nil)",
            "predict_to_wire",
            outcomes=False,
        ),
        _msg(
            "info-request",
            _k("info"),
            "info; an empty or nil payload is the same",
            "reply info-reply",
            None,
            literal={},
        ),
        _msg(
            "reward",
            _k("reward"),
            "a reward by channel name, with the current trace",
            "counters.feedback 1",
            "reward_to_wire",
            "task",
            0.5,
            "operator",
        ),
        _msg(
            "reward-at-seq",
            _k("reward"),
            "a reward by channel index for step 0: the trace right after step 0 was completed",
            "counters.feedback 2",
            "reward_to_wire",
            0,
            1.0,
            at_seq=0,
        ),
        _msg(
            "reward-stream",
            _k("reward"),
            "message 0 of feedback writer fb1",
            "counters.feedback 3; info {writer: fb1} says next 1",
            "reward_to_wire",
            0,
            0.0,
            writer="fb1",
            n=0,
        ),
        _msg(
            "info-request-writer",
            _k("info"),
            "info with a feedback writer's position",
            "reply info-reply-writer",
            None,
            literal={"writer": "fb1"},
        ),
        _msg(
            "step-stream",
            _k("step"),
            "message 0 of step writer agentA on a new step: takes the instance over",
            "event event-writer; info writer agentA, next_n 1",
            "step_to_wire",
            2,
            [0.5, 0.5],
            writer="agentA",
            n=0,
        ),
        _msg(
            "step-stream-gap",
            _k("step"),
            "message 2 of agentA while 1 is expected",
            "event event-gap-stream; nothing applied",
            "step_to_wire",
            3,
            [0.5, 0.5],
            writer="agentA",
            n=2,
        ),
        _msg(
            "step-stream-conflict",
            _k("step"),
            "message 5 of agentB while agentA holds the instance",
            "event event-conflict; nothing applied",
            "step_to_wire",
            3,
            [0.5, 0.5],
            writer="agentB",
            n=5,
        ),
        _msg(
            "step-invalid",
            _k("step"),
            "a sensor outside [0, 1]",
            "event event-rejected; nothing applied",
            "step_to_wire",
            3,
            [1.5, 0.0],
        ),
        _msg(
            "step-bin-string",
            _k("step"),
            "a string sent as msgpack bin (writer): refused, strings are msgpack str",
            "event event-rejected-bin; nothing applied",
            None,
            literal={"seq": 3, "sensors": [0.0, 1.0], "writer": b"agentA", "n": 1},
        ),
        _msg(
            "step-seq-over-int64",
            _k("step"),
            "seq 2^63 (msgpack uint 64): outside int64",
            "event event-rejected-seq (no seq echoed); nothing applied",
            "step_to_wire",
            2**63,
            [0.0, 1.0],
        ),
        _msg(
            "step-storage",
            _k("step"),
            "a raw step while the journal cannot grow (the "
            "daemon's file size limit is at the journal's size): refused, remembered as "
            "the hole; sent again once the journal works, it is applied",
            "event event-storage; info.hole {seq 3, sensors true, actions false}; resent: "
            "seq 3 (step 2 auto-completed), hole nil",
            "step_to_wire",
            3,
            [0.0, 1.0],
        ),
        _msg(
            "step-after-hole",
            _k("step"),
            "a newer step while the hole of step 3 is open",
            "event event-gap-hole (resend_from 3); nothing applied",
            "step_to_wire",
            4,
            [1.0, 0.0],
        ),
        _msg(
            "step-end",
            _k("step"),
            "observe step 4, the last of its episode (SPEC 3.3): "
            "no action follows; the traces restart from zero",
            "seq 4, pending false, counters.episodes 1",
            "step_to_wire",
            4,
            [1.0, 0.0],
            end=True,
        ),
        _msg(
            "step-seq-int64-max",
            _k("step"),
            "seq 2^63-1, the largest seq; a raw step (no writer) also ends agentA's hold",
            "seq 9223372036854775807, writer nil",
            "step_to_wire",
            INT64_MAX,
            [0.0, 1.0],
            actions=[1],
        ),
        _msg(
            "step-unknown-instance",
            _k("step", "nosuch"),
            "a step for an instance no service hosts",
            "event event-unknown-instance (on both event keys)",
            "step_to_wire",
            0,
            [1.0, 0.0],
        ),
        _msg(
            "step-wildcard-key",
            f"{PREFIX}/*/step",
            "a put on a wildcard key",
            "event event-bad-key on fnc/@events/golden",
            "step_to_wire",
            0,
            [1.0, 0.0],
        ),
        _msg(
            "step-batch",
            _k("step"),
            "a step batch (SPEC 3.4, revision 1.5): each message judged as if it came alone; "
            "here a duplicate (seq 5 <= 2^63-1) and an invalid one",
            "event event-rejected-batch (index 1); the duplicate counted",
            None,
            literal={
                "steps": [{"seq": 5, "sensors": [1.0, 0.0]}, {"seq": 6, "sensors": [1.5, 0.0]}]
            },
        ),
        _msg(
            "predict-request-invalid",
            _k("predict"),
            "a what-if vector outside [0, 1]",
            "reply_err error-reply",
            None,
            literal={"sensors": [2.0, 0.0]},
        ),
        _msg(
            "admin-list-request",
            f"{adm}/list",
            "list (an empty payload is the same)",
            "reply admin-list-reply",
            None,
            literal={},
        ),
        _msg(
            "admin-snapshot-request",
            f"{adm}/snapshot",
            "snapshot one instance ({} for all)",
            "reply admin-snapshot-reply",
            None,
            literal={"name": NAME},
        ),
        _msg(
            "admin-export-request",
            f"{adm}/export",
            "export the instance (SPEC 8.1)",
            "reply admin-export-reply (data: the export file's bytes)",
            None,
            literal={"name": NAME},
        ),
        _msg(
            "admin-checksum-request",
            f"{adm}/checksum",
            "the live model's sha256",
            "reply admin-checksum-reply (the sha256 of admin-export-reply's model)",
            None,
            literal={"name": NAME},
        ),
        _msg(
            "admin-import-request",
            f"{adm}/import",
            "import, as w2, the export of a fresh instance of admin-create-request (export_file())",
            "reply admin-import-reply (w2's info: seq nil, counters 0)",
            None,
            literal={"name": "w2", "data": export_file()},
        ),
        _msg(
            "admin-fork-request",
            f"{adm}/fork",
            "clone w into w3",
            "reply admin-fork-reply (w3's info: w's seq and counters)",
            None,
            literal={"name": NAME, "as": "w3"},
        ),
        _msg(
            "admin-receive-request",
            f"{adm}/receive",
            "from a service moving w4 here (this tool acts as service 'tool'): the one "
            "part of the export of a fresh instance of admin-create-request",
            "reply admin-receive-reply; w4 is created, not served yet (SPEC 8.3)",
            None,
            literal={
                "transfer": "t1",
                "name": "w4",
                "from": "tool",
                "part": 0,
                "parts": 1,
                "data": export_file(),
            },
        ),
        _msg(
            "admin-tail-request",
            f"{adm}/tail",
            "what the mover journalled after the export it sent: one record, the "
            "observation of step 0 (journal records are msgpack maps with 't')",
            "reply admin-tail-reply; w4 at seq 0, still not served",
            None,
            literal={
                "transfer": "t1",
                "name": "w4",
                "records": [codec.encode({"t": "step", "seq": 0, "sensors": [1.0, 0.0]})],
            },
        ),
        _msg(
            "admin-activate-request",
            f"{adm}/activate",
            "serve the instance received by transfer t1",
            "reply admin-activate-reply (w4's info); a storage event recovered: true on w4",
            None,
            literal={"transfer": "t1", "name": "w4"},
        ),
        _msg(
            "admin-move-request",
            f"{adm}/move",
            "move w4 to service 'peer' (this tool answers peer's receive and activate)",
            "reply admin-move-reply; w4 no longer served here",
            None,
            literal={"name": "w4", "to": "peer"},
        ),
        _msg(
            "admin-receive-follow-request",
            f"{adm}/receive",
            "from service 'tool', the primary of w5: its export (one part) for a follower's "
            "copy (SPEC 8.4); the records after it are numbered from 1",
            "reply admin-receive-reply; a copy of w5 is kept here, not served",
            None,
            literal={
                "transfer": "t2",
                "name": "w5",
                "from": "tool",
                "part": 0,
                "parts": 1,
                "data": export_file(),
                "follow": {"epoch": 0, "first": 1},
            },
        ),
        _msg(
            "admin-replicate-request",
            f"{adm}/replicate",
            "record 1 of w5, journalled by its primary after the export: the observation of step 0",
            "reply admin-replicate-reply: journalled, applied and fsynced here; next: the "
            "number of the record expected next",
            None,
            literal={
                "name": "w5",
                "from": "tool",
                "transfer": "t2",
                "first": 1,
                "records": [codec.encode({"t": "step", "seq": 0, "sensors": [1.0, 0.0]})],
            },
        ),
        _msg(
            "admin-promote-request",
            f"{adm}/promote",
            "serve the copy of w5 now (nobody serves w5)",
            "reply admin-promote-reply (w5's info, epoch 1); a storage event recovered: true on w5",
            None,
            literal={"name": "w5"},
        ),
        _msg(
            "admin-unfollow-request",
            f"{adm}/unfollow",
            "the primary 'tool' no longer wants the copy of w6 kept here (received as "
            "admin-receive-follow-request was, as w6)",
            "reply admin-unfollow-reply; the copy and its files are gone",
            None,
            literal={"name": "w6", "from": "tool"},
        ),
        _msg(
            "admin-follow-request",
            f"{adm}/follow",
            "make service 'peer' the follower of w (this tool answers peer's receive and "
            "replicate); by: nil would end it",
            "reply admin-follow-reply (w's info: follower.service 'peer')",
            None,
            literal={"name": NAME, "by": "peer"},
        ),
        _msg(
            "admin-delete-request",
            f"{adm}/delete",
            "delete the instance and its files",
            "reply admin-delete-reply",
            None,
            literal={"name": NAME},
        ),
    ]
    return {v["name"]: v for v in out}


# ---------------------------------------------------------------------- capture
class _Events:
    def __init__(self, session: zenoh.Session, key: str) -> None:
        self.items: list[tuple[str, bytes]] = []
        self._cond = threading.Condition()
        self._sub = session.declare_subscriber(key, self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        with self._cond:
            self.items.append((str(sample.key_expr), sample.payload.to_bytes()))
            self._cond.notify_all()

    def take(self, pred: Callable[[str, dict], bool], what: str, timeout: float = 10.0) -> bytes:
        """The first event (raw bytes) matching ``pred(key, decoded)``, removed."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while True:
                for i, (key, data) in enumerate(self.items):
                    if pred(key, codec.decode(data)):
                        del self.items[i]
                        return data
                left = deadline - time.monotonic()
                if left <= 0:
                    got = [(k, codec.decode(d)) for k, d in self.items]
                    raise AssertionError(f"no event {what}; got {got}")
                self._cond.wait(left)

    def close(self) -> None:
        self._sub.undeclare()


def _get(session: zenoh.Session, key: str, payload: bytes | None) -> tuple[bool, bytes]:
    replies = list(
        session.get(key, payload=payload, timeout=10.0, consolidation=zenoh.ConsolidationMode.NONE)
    )
    if len(replies) != 1:
        raise AssertionError(f"{key}: {len(replies)} replies, expected 1")
    r = replies[0]
    return (
        (True, r.ok.payload.to_bytes()) if r.ok is not None else (False, r.err.payload.to_bytes())
    )


def _wait_info(session: zenoh.Session, pred: Callable[[dict], bool], what: str) -> dict:
    deadline = time.monotonic() + 10.0
    while True:
        ok, data = _get(session, _k("info"), None)
        got = codec.decode(data)
        if ok and pred(got):
            return got
        if time.monotonic() > deadline:
            raise AssertionError(f"outcome not reached: {what}; info {got}")
        time.sleep(0.02)


def _reply(
    name: str, key: str, request: str, data: bytes, note: str, volatile: list[str] = ()
) -> dict:
    return {
        "name": name,
        "kind": "reply",
        "key": key,
        "request": request,
        "hex": data.hex(),
        "decoded": to_tagged(codec.decode(data)),
        "note": note,
        "volatile": list(volatile),
        "daemon": True,
    }


def _event(
    name: str, key: str, data: bytes, note: str, volatile: list[str] = (), daemon: bool = True
) -> dict:
    return {
        "name": name,
        "kind": "event",
        "key": key,
        "hex": data.hex(),
        "decoded": to_tagged(codec.decode(data)),
        "note": note,
        "volatile": list(volatile),
        "daemon": daemon,
    }


def _journal_bytes(data_dir: Path) -> int:
    return max(p.stat().st_size for p in (data_dir / NAME).glob("journal-*.fncj"))


def capture(session: zenoh.Session, pid: int, data_dir: Path) -> dict[str, dict]:
    """Send every message vector to the daemon serving ``session`` (process ``pid``,
    data directory ``data_dir``, service id ``golden``, no instance yet) as its exact
    bytes, check each documented outcome, and return every vector (messages, and the
    replies and events captured) by name. The journal is made to fail for a moment with
    a real file size limit on the daemon (``RLIMIT_FSIZE``, set with prlimit)."""
    msgs = message_vectors()
    raw = {n: bytes.fromhex(v["hex"]) for n, v in msgs.items()}
    out: dict[str, dict] = dict(msgs)
    pubs: dict[str, zenoh.Publisher] = {}

    def put(name: str) -> None:
        key = msgs[name]["key"]
        if "*" in key:
            session.put(key, raw[name])
            return
        if key not in pubs:
            pubs[key] = session.declare_publisher(
                key,
                congestion_control=zenoh.CongestionControl.BLOCK,
                reliability=zenoh.Reliability.RELIABLE,
            )
        pubs[key].put(raw[name])

    def ask(
        request: str, reply: str, note: str, volatile: list[str] = (), payload: bytes | None = None
    ) -> bytes:
        key = msgs[request]["key"]
        ok, data = _get(session, key, raw[request] if payload is None else payload)
        if not ok:
            raise AssertionError(f"{request}: error {codec.decode(data)}")
        out[reply] = _reply(reply, key, request, data, note, volatile)
        return data

    ask(
        "admin-create-request",
        "admin-create-reply",
        "the new instance's info map (service and protocol first)",
        [*_SNAP, *_DURABLE],
    )
    inst_events = _Events(session, _k("events"))
    svc_events = _Events(session, f"{PREFIX}/@events/{SERVICE_ID}")
    other_events = _Events(session, _k("events", "nosuch"))
    try:
        put("step-observe")
        _wait_info(
            session,
            lambda i: i["seq"] == 0 and i["pending"] and i["counters"]["steps"] == 1,
            "step 0 observed",
        )
        put("step-complete")
        _wait_info(
            session,
            lambda i: not i["pending"] and i["counters"]["actions"] == 1,
            "step 0 completed",
        )
        put("step-full")
        _wait_info(
            session,
            lambda i: (
                i["seq"] == 1
                and not i["pending"]
                and i["counters"]["steps"] == 2
                and i["counters"]["actions"] == 2
            ),
            "step 1 observed and completed",
        )
        default = ask(
            "predict-request", "predict-reply", "the worked example's prediction (SPEC 14.2)"
        )
        for payload in (b"\xc0", b""):
            ok, data = _get(session, msgs["predict-request-nil"]["key"], payload)
            if not ok or data != default:
                raise AssertionError(f"predict with payload {payload!r}: {data!r}")
        ask(
            "predict-request-what-if",
            "predict-reply-what-if",
            "the worked example's what-if prediction",
        )
        ask("predict-request-no-outcomes", "predict-reply-no-outcomes", "outcomes nil")
        ask(
            "info-request",
            "info-reply",
            "after the worked example's two steps",
            [*_INFO_SNAP, *_DURABLE],
        )
        put("reward")
        _wait_info(session, lambda i: i["counters"]["feedback"] == 1, "reward applied")
        put("reward-at-seq")
        _wait_info(session, lambda i: i["counters"]["feedback"] == 2, "reward applied")
        put("reward-stream")
        _wait_info(session, lambda i: i["counters"]["feedback"] == 3, "reward applied")
        ask(
            "predict-request",
            "predict-reply-after-rewards",
            "the worked example's prediction after its three rewards (SPEC 14.2)",
        )
        ask(
            "info-request-writer",
            "info-reply-writer",
            "with feedback_stream",
            [*_INFO_SNAP, *_DURABLE, "feedback_stream.durable"],
        )
        put("step-stream")
        data = inst_events.take(lambda k, e: e["kind"] == "writer", "writer")
        out["event-writer"] = _event(
            "event-writer", _k("events"), data, "a writer took the instance over (previous: nil)"
        )
        _wait_info(
            session,
            lambda i: i["writer"] == "agentA" and i["next_n"] == 1,
            "agentA holds the instance",
        )
        for name, kind, event, note in (
            ("step-stream-gap", "gap", "event-gap-stream", "resend from expected_n"),
            ("step-stream-conflict", "conflict", "event-conflict", "agentA holds it"),
            ("step-invalid", "rejected", "event-rejected", "reason names the field"),
            ("step-bin-string", "rejected", "event-rejected-bin", "bin is not str"),
            ("step-seq-over-int64", "rejected", "event-rejected-seq", "no seq echoed"),
        ):
            put(name)
            data = inst_events.take(lambda k, e, kind=kind: e["kind"] == kind, kind)
            out[event] = _event(event, _k("events"), data, note)
        unlimited = (resource.RLIM_INFINITY, resource.RLIM_INFINITY)
        resource.prlimit(
            pid, resource.RLIMIT_FSIZE, (_journal_bytes(data_dir), resource.RLIM_INFINITY)
        )
        try:
            put("step-storage")
            data = inst_events.take(lambda k, e: e["kind"] == "storage", "storage")
            out["event-storage"] = _event(
                "event-storage",
                _k("events"),
                data,
                "nothing applied; reason names the journal file",
                ["reason"],
            )
            _wait_info(
                session,
                lambda i: (
                    i["hole"] == {"seq": 3, "sensors": True, "actions": False, "end": False}
                    and i["storage_error"] is not None
                    and i["counters"]["rejected"] == 5
                ),
                "the hole of step 3 (a storage refusal is not counted)",
            )
            put("step-after-hole")
            data = inst_events.take(lambda k, e: e["kind"] == "gap", "gap")
            out["event-gap-hole"] = _event(
                "event-gap-hole", _k("events"), data, "resend from resend_from"
            )
        finally:
            resource.prlimit(pid, resource.RLIMIT_FSIZE, unlimited)
        data = inst_events.take(
            lambda k, e: e["kind"] == "storage" and e.get("recovered") is True, "recovered"
        )
        out["event-storage-recovered"] = _event(
            "event-storage-recovered", _k("events"), data, "no topic: resend from hole.seq"
        )
        put("step-storage")
        _wait_info(
            session,
            lambda i: (
                i["seq"] == 3
                and i["hole"] is None
                and i["counters"]["auto_completed"] == 1
                and i["counters"]["rejected"] == 6
            ),
            "step 3 applied after its resend",
        )
        put("step-end")
        _wait_info(
            session,
            lambda i: i["seq"] == 4 and not i["pending"] and i["counters"]["episodes"] == 1,
            "step 4 ended its episode",
        )
        put("step-seq-int64-max")
        _wait_info(
            session,
            lambda i: (
                i["seq"] == INT64_MAX
                and i["writer"] is None
                and i["counters"]["steps"] == 6
                and i["counters"]["rejected"] == 6
            ),
            "step 2^63-1 applied, 6 refusals counted",
        )
        put("step-unknown-instance")
        data = svc_events.take(lambda k, e: e["kind"] == "unknown_instance", "unknown")
        mine = other_events.take(lambda k, e: e["kind"] == "unknown_instance", "unknown")
        if mine != data:
            raise AssertionError("unknown_instance differs on the two event keys")
        out["event-unknown-instance"] = _event(
            "event-unknown-instance",
            f"{PREFIX}/@events/{SERVICE_ID}",
            data,
            "the same bytes are published on fnc/nosuch/events",
        )
        put("step-wildcard-key")
        data = svc_events.take(lambda k, e: e["kind"] == "bad_key", "bad_key")
        out["event-bad-key"] = _event(
            "event-bad-key", f"{PREFIX}/@events/{SERVICE_ID}", data, "key: the key put to"
        )
        put("step-batch")
        data = inst_events.take(lambda k, e: e.get("index") == 1, "batch message refused")
        out["event-rejected-batch"] = _event(
            "event-rejected-batch",
            _k("events"),
            data,
            "the refused message of a batch: index is its place in the batch",
        )
        _wait_info(
            session,
            lambda i: i["counters"]["duplicates"] >= 1 and i["counters"]["rejected"] == 7,
            "the batch's duplicate and refusal counted",
        )
        data = inst_events.take(lambda k, e: e["kind"] == "durable", "durable")
        out["event-durable"] = _event(
            "event-durable",
            _k("events"),
            data,
            "checked every 100 ms; values depend on timing",
            ["reason", "durable_seq", "durable_completed"],
        )
        ok, data = _get(
            session, msgs["predict-request-invalid"]["key"], raw["predict-request-invalid"]
        )
        if ok:
            raise AssertionError("an invalid predict was answered")
        out["error-reply"] = _reply(
            "error-reply",
            msgs["predict-request-invalid"]["key"],
            "predict-request-invalid",
            data,
            "the payload of a Zenoh reply_err",
        )
        out["error-reply"]["kind"] = "error"
        ask(
            "admin-list-request",
            "admin-list-reply",
            "every instance of the service; load.steps_per_s depends on timing",
            ["counters.events", "load.steps_per_s"],
        )
        ask(
            "admin-snapshot-request",
            "admin-snapshot-reply",
            "the snapshot written",
            ["snapshots.0.path", "snapshots.0.time", "snapshots.0.bytes", "snapshots.0.generation"],
        )
        ask(
            "admin-export-request",
            "admin-export-reply",
            "format: the export format version; data: the export file (SPEC 8.1)",
        )
        ask(
            "admin-checksum-request",
            "admin-checksum-reply",
            "the sha256 of the model bytes inside admin-export-reply's data",
        )
        ask(
            "admin-import-request",
            "admin-import-reply",
            "the new instance's info",
            [*_SNAP, *_DURABLE],
        )
        ask(
            "admin-fork-request",
            "admin-fork-reply",
            "the clone's info: w's state",
            [*_SNAP, *_DURABLE],
        )
        ask(
            "admin-receive-request",
            "admin-receive-reply",
            "the last part: the instance exists here, not served until activate",
        )
        if _live_instance(session, "w4"):
            raise AssertionError("w4 served before its activation")
        ask("admin-tail-request", "admin-tail-reply", "the records applied; w4's seq after them")
        ask(
            "admin-activate-request",
            "admin-activate-reply",
            "w4's info, now served",
            [*_SNAP, *_DURABLE],
        )
        _capture_move(session, ask)
        _capture_follower(session, ask, raw)
        _capture_follow(session, ask)
        ask("admin-delete-request", "admin-delete-reply", "deleted")
    finally:
        for p in pubs.values():
            p.undeclare()
        for ev in (inst_events, svc_events, other_events):
            ev.close()
    out.update(built_events())
    return out


def _live_instance(session: zenoh.Session, name: str) -> bool:
    key = f"{PREFIX}/@live/instance/{name}"
    return any(r.ok is not None for r in session.liveliness().get(key, timeout=2.0))


def _capture_move(session: zenoh.Session, ask: Callable[..., bytes]) -> None:
    """``move`` of w4 to a service ``peer`` played by this tool: its liveliness token,
    and queryables for its ``receive`` (each part acknowledged) and ``activate``."""
    got: list[dict] = []

    def on_receive(query: zenoh.Query) -> None:
        body = codec.decode(query.payload.to_bytes())
        got.append(body)
        query.reply(query.key_expr, codec.encode({"service": "peer", "part": body["part"]}))

    def on_tail(query: zenoh.Query) -> None:
        query.reply(query.key_expr, codec.encode({"service": "peer", "name": "w4"}))

    def on_activate(query: zenoh.Query) -> None:
        query.reply(query.key_expr, codec.encode({"service": "peer", "name": "w4"}))

    token = session.liveliness().declare_token(f"{PREFIX}/@live/service/peer")
    queryables = [
        session.declare_queryable(f"{PREFIX}/@admin/peer/receive", on_receive),
        session.declare_queryable(f"{PREFIX}/@admin/peer/tail", on_tail),
        session.declare_queryable(f"{PREFIX}/@admin/peer/activate", on_activate),
    ]
    try:
        deadline = time.monotonic() + 10
        while True:  # the daemon must have seen peer's token: a move needs the target up
            probe = codec.encode({"name": "nosuch", "to": "peer"})  # not_found either way
            ok, data = _get(session, f"{PREFIX}/@admin/{SERVICE_ID}/move", probe)
            if b"is alive" not in data or time.monotonic() > deadline:
                break
            time.sleep(0.05)
        ask(
            "admin-move-request",
            "admin-move-reply",
            "the move done: bytes and parts of the export sent, tail records sent after "
            "the freeze, the times it took (transfer: while still serving; pause: frozen), "
            "and the target's activate reply",
            ["bytes", "transfer_ms", "pause_ms"],
        )
        if [b["part"] for b in got] != [0] or got[0]["name"] != "w4":
            raise AssertionError(f"move: peer received {[(b['name'], b['part']) for b in got]}")
        if _live_instance(session, "w4"):
            raise AssertionError("w4 still served after its move")
    finally:
        for q in queryables:
            q.undeclare()
        token.undeclare()


def _capture_follower(
    session: zenoh.Session, ask: Callable[..., bytes], raw: dict[str, bytes]
) -> None:
    """The daemon as a follower (SPEC 8.4) of instances of a primary 'tool' played here."""
    ask(
        "admin-receive-follow-request",
        "admin-receive-follow-reply",
        "the copy of w5 exists here, not served",
    )
    if _live_instance(session, "w5"):
        raise AssertionError("a followed copy is served")
    ask("admin-replicate-request", "admin-replicate-reply", "seq of the copy; next record")
    ask(
        "admin-promote-request",
        "admin-promote-reply",
        "w5's info, now served at epoch 1",
        [*_SNAP, *_DURABLE],
    )
    # A second copy, w6, to drop (the same export, as w6).
    body = codec.decode(raw["admin-receive-follow-request"])
    ok, data = _get(
        session,
        f"{PREFIX}/@admin/{SERVICE_ID}/receive",
        codec.encode({**body, "name": "w6", "transfer": "t3"}),
    )
    if not ok:
        raise AssertionError(f"receive of w6 refused: {codec.decode(data)}")
    ask("admin-unfollow-request", "admin-unfollow-reply", "dropped: true")


def _capture_follow(session: zenoh.Session, ask: Callable[..., bytes]) -> None:
    """``follow`` of w by a service ``peer`` played here: its token, and queryables for
    its ``receive`` and ``replicate`` (and ``unfollow``, sent when w is deleted)."""
    got: list[str] = []

    def on(op: str) -> Callable[[zenoh.Query], None]:
        def answer(query: zenoh.Query) -> None:
            body = codec.decode(query.payload.to_bytes())
            got.append(op)
            reply = {"service": "peer", "name": body.get("name"), "seq": None, "next": 1}
            query.reply(query.key_expr, codec.encode(reply))

        return answer

    token = session.liveliness().declare_token(f"{PREFIX}/@live/service/peer")
    queryables = [
        session.declare_queryable(f"{PREFIX}/@admin/peer/{op}", on(op))
        for op in ("receive", "replicate", "unfollow")
    ]
    try:
        ask(
            "admin-follow-request",
            "admin-follow-reply",
            "w's info; follower: the follower's id and how its copy is doing (state "
            "syncing, then following; acked_seq: the last step it acknowledged)",
            [*_SNAP, *_DURABLE, "follower.state", "follower.acked_seq"],
        )
        deadline = time.monotonic() + 10
        while "receive" not in got and time.monotonic() < deadline:
            time.sleep(0.02)
        if "receive" not in got:
            raise AssertionError("follow: peer received no sync")
        # End it (peer confirms the unfollow), so w can be deleted without peer.
        ok, data = _get(
            session,
            f"{PREFIX}/@admin/{SERVICE_ID}/follow",
            codec.encode({"name": NAME, "by": None}),
        )
        if not ok or "unfollow" not in got:
            raise AssertionError(f"follow by nil: {codec.decode(data)}, peer got {got}")
    finally:
        for q in queryables:
            q.undeclare()
        token.undeclare()


def built_events() -> dict[str, dict]:
    """Event kinds a daemon does not produce on demand (a bug), built as the service
    builds them (``Service._step``)."""
    items = [
        (
            "event-internal",
            f"{PREFIX}/@events/{SERVICE_ID}",
            messages.event_to_wire("internal", "KeyError: 'x'", topic="step"),
            "a bug; the message was not applied",
        ),
    ]
    return {
        name: _event(name, key, codec.encode(body), note, daemon=False)
        for name, key, body, note in items
    }


# ---------------------------------------------------------------------- compare
def _masked(obj: Any, paths: list[str]) -> Any:
    """``obj`` with every volatile path replaced by a marker (the path must exist)."""
    obj = json.loads(json.dumps(to_tagged(obj)))
    for path in paths:
        parts = path.split(".")
        node = obj
        for p in parts[:-1]:
            node = node[int(p)] if isinstance(node, list) else node[p]
        last = parts[-1]
        if isinstance(node, list):
            node[int(last)] = "<volatile>"
        else:
            if last not in node:
                raise KeyError(f"volatile field {path!r} missing")
            node[last] = "<volatile>"
    return obj


def differences(want: dict, got: dict) -> list[str]:
    """What differs between two vector sets (volatile fields: presence only)."""
    out = []
    for name in sorted(set(want) | set(got)):
        if name not in got or name not in want:
            out.append(f"{name}: only in {'the files' if name in want else 'the capture'}")
            continue
        w, g = want[name], got[name]
        vol = w.get("volatile", [])
        try:
            wd = _masked(codec.decode(bytes.fromhex(w["hex"])), vol)
            gd = _masked(codec.decode(bytes.fromhex(g["hex"])), vol)
        except (KeyError, IndexError, FncError) as exc:
            out.append(f"{name}: {exc}")
            continue
        # Encoding the masked forms compares values, types and key order together.
        if codec.encode(from_tagged(wd)) != codec.encode(from_tagged(gd)):
            out.append(f"{name}: expected {json.dumps(wd)}\n  got {json.dumps(gd)}")
        elif not vol and w["hex"] != g["hex"]:
            out.append(f"{name}: bytes differ: {w['hex']} != {g['hex']}")
        for field in ("key", "kind", "volatile", "daemon"):
            if w.get(field) != g.get(field):
                out.append(f"{name}: {field} {w.get(field)!r} != {g.get(field)!r}")
    return out


def load(directory: Path = GOLDEN_DIR) -> dict[str, dict]:
    return {
        p.stem: json.loads(p.read_text(encoding="utf-8")) for p in sorted(directory.glob("*.json"))
    }


def rebuild(vector: dict) -> bytes:
    """The vector's bytes from the project's builders: ``build`` for messages, the
    builder of its kind for predict replies, events and errors, else the codec alone."""
    decoded = from_tagged(vector["decoded"])
    build = vector.get("build")
    if build:
        fn = getattr(messages, build["fn"].rsplit(".", 1)[1])
        return codec.encode(fn(*from_tagged(build["args"]), **from_tagged(build["kwargs"])))
    if vector["kind"] == "event":
        rest = {k: v for k, v in decoded.items() if k not in ("kind", "reason", "seq")}
        return codec.encode(
            messages.event_to_wire(decoded["kind"], decoded["reason"], decoded.get("seq"), **rest)
        )
    if vector["kind"] == "error":
        return codec.encode(
            error_to_wire(
                error_from_wire(decoded), service=decoded.get("service"), op=decoded.get("op")
            )
        )
    if vector["name"].startswith("predict-reply"):
        return codec.encode(
            messages.prediction_to_wire(
                decoded["seq"], decoded["rewards"], decoded["uncertainties"], decoded["outcomes"]
            )
        )
    return codec.encode(decoded)


def run_daemon_capture() -> dict[str, dict]:
    """Start a real daemon in a temporary directory, :func:`capture`, stop it."""
    sys.path.insert(0, str(REPO_ROOT / "tests"))
    from support.daemon import start_daemon

    with tempfile.TemporaryDirectory(prefix="fnc-golden-") as tmp:
        d = start_daemon(Path(tmp) / "data", service_id=SERVICE_ID)
        try:
            with zenoh.open(d.client_config()) as session:
                return capture(session, d.proc.pid, d.data_dir)
        finally:
            if d.running:
                d.stop()


def write(vectors: dict[str, dict], directory: Path = GOLDEN_DIR) -> None:
    directory.mkdir(parents=True, exist_ok=True)
    for old in directory.glob("*.json"):
        if old.stem not in vectors:
            old.unlink()
    for name, v in vectors.items():
        (directory / f"{name}.json").write_text(
            json.dumps(v, indent=1, ensure_ascii=False) + "\n", encoding="utf-8"
        )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--check", action="store_true", help="compare, write nothing")
    args = ap.parse_args(argv)
    got = run_daemon_capture()
    if args.check:
        diffs = differences(load(), got)
        for d in diffs:
            print(d)
        print(f"{len(got)} vectors, {len(diffs)} differences")
        return 1 if diffs else 0
    write(got)
    print(f"wrote {len(got)} vectors to {GOLDEN_DIR.relative_to(REPO_ROOT)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
