"""Property-based hostile input (issue 4): thousands of malformed messages, one daemon.

One real daemon (module scope, ``max_payload_bytes = 4096``) hosts ``alpha`` (M=5, N=3,
K=2, named channels), ``beta`` (naive-cartographer preset, M=3, N=2) and ``gamma``
(M=2, N=2, only for the bool probe). After some valid steps, hypothesis sends malformed
payloads to every key the daemon serves: step/reward puts (steps also in batches),
predict/info queries, every
admin op, unknown instances, malformed and wildcard keys. Each example checks that

- the daemon is alive;
- every put was answered by exactly the events it should cause (``rejected`` on the
  instance's events key, ``unknown_instance`` on the ghost's key and the service key,
  ``bad_key`` on the service key), and no other event (``internal`` = a daemon bug);
- every query got ``reply_err`` with the expected code (never a timeout, never ok).

The last test checks what the storm left: the same predictions and info (bar the
``rejected`` counter, which grew by exactly the number of bad steps and rewards sent to
that instance), the same instance list, exact ``bad_key``/``unknown_instance`` counters,
a valid step still learned, and the daemon's RSS growth bounded. Figures are printed::

    .venv/bin/python -m pytest tests/test_daemon_fuzz.py -q -s
"""

from __future__ import annotations

import dataclasses
import math
from collections import Counter
from pathlib import Path

import pytest
import zenoh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from support.daemon import Daemon, start_daemon
from support.fuzz import (
    KNOWN_CODES,
    MSGPACK_DEPTH,
    WILDCARD_PUT_KEYS,
    WILDCARD_QUERY_KEYS,
    EventLog,
    Put,
    Query,
    bad_admin,
    bad_chunk,
    bad_info,
    bad_predict,
    bad_reward,
    bad_step,
    deep_bytes,
    ghost_name,
    junk_bytes,
    with_raw_field,
)
from support.wire import admin, info, query, query_replies, wait_for_seq, wait_until

from protocol import codec, keys
from protocol.errors import InvalidError, TooLargeError
from protocol.messages import step_to_wire

MAX_PAYLOAD = 4096
MAX_FEATURES = 64
SERVICE = "fuzz"
#: name -> (M, N, K, config lines)
INSTANCES = {
    "alpha": (5, 3, 2, 'reward_names = ["r0", "r1"]'),
    "beta": (3, 2, 1, 'preset = "naive-cartographer"'),
    "gamma": (2, 2, 1, ""),
}
FUZZED = ("alpha", "beta")  # gamma is only for the bool probe
VALID_STEPS = 20
RSS_BOUND_MB = 25
SETTINGS = dict(
    deadline=None,
    database=None,
    suppress_health_check=[
        HealthCheck.too_slow,
        HealthCheck.data_too_large,
        HealthCheck.filter_too_much,
        HealthCheck.large_base_example,
    ],
)
BLOCK = zenoh.CongestionControl.BLOCK


def _rss_kb(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise AssertionError("no VmRSS")


class Storm:
    """The daemon, two sessions, the event log and the ledger of what was sent."""

    def __init__(self, d: Daemon) -> None:
        self.d = d
        self.tx = zenoh.open(d.client_config())  # puts
        self.rx = zenoh.open(d.client_config())  # queries and event subscribers
        self.events = EventLog(self.rx, SERVICE)
        self.expected: Counter = Counter()  # (where, kind, topic, code) -> events
        self.rejected: Counter = Counter()  # instance -> bad steps/rewards sent
        self.bad_key = 0
        self.unknown = 0
        self.puts = 0
        self.queries = 0
        self.replies = Counter()  # error code -> replies seen
        self.baseline: dict = {}
        self.rss_warm_kb = 0
        self.ran: set[str] = set()  # property tests that ran
        self.rss_trace: list[tuple[str, int]] = []  # (test, MB) after each test

    # -------------------------------------------------------------- sending
    def put(self, key: str, payload: bytes) -> bool:
        try:
            self.tx.put(key, payload, congestion_control=BLOCK)
        except zenoh.ZError:
            return False  # Zenoh refused the key itself: nothing was sent
        self.puts += 1
        return True

    def put_instance(self, name: str, topic: str, p: Put) -> None:
        key = keys.step(name) if topic == "step" else keys.reward(name)
        assert self.put(key, p.payload)
        self.rejected[name] += 1
        self.expected[(name, "rejected", topic, "too_large" if p.too_large else "invalid")] += 1

    def put_ghost(self, name: str, topic: str, payload: bytes) -> None:
        assert self.put(keys.step(name) if topic == "step" else keys.reward(name), payload)
        self.unknown += 1
        self.expected[(name, "unknown_instance", topic, "not_found")] += 1
        self.expected[("@service", "unknown_instance", topic, "not_found")] += 1

    def put_bad_key(self, key: str, payload: bytes, reached: int, topic: str) -> None:
        """A put on a key that is no concrete instance key: one ``bad_key`` event per
        intake subscriber it reaches (Zenoh may refuse the key itself: then none)."""
        if self.put(key, payload):
            self.bad_key += reached
            self.expected[("@service", "bad_key", topic, None)] += reached

    def ask(self, key: str, q: Query) -> None:
        """One query that must be refused with one of ``q.codes`` by every reply."""
        try:
            replies = query_replies(self.rx, key, q.payload, timeout=10.0)
        except zenoh.ZError:
            return  # an illegal selector: Zenoh refused it locally
        self.queries += 1
        assert replies, f"no reply (timeout) on {key} for {q.label}: {q.payload[:80]!r}"
        for r in replies:
            assert r.ok is None, (
                f"{key} accepted {q.label} {q.payload[:120]!r}: {r.ok.payload.to_bytes()[:200]!r}"
            )
            body = codec.decode(r.err.payload.to_bytes())
            code = body.get("error") if isinstance(body, dict) else None
            self.replies[code] += 1
            assert code in KNOWN_CODES and code in q.codes, (
                f"{key} {q.label} {q.payload[:120]!r}: got {body!r}, expected {set(q.codes)}"
            )
            assert isinstance(body.get("message"), str) and body["message"]

    # -------------------------------------------------------------- checking
    def settle(self) -> None:
        """Every expected event arrived, and nothing else; the daemon is alive."""
        assert self.d.running, f"daemon died; log:\n{self.d.log()[-3000:]}"
        got = self.events.wait_for(self.expected)
        if got != self.expected:
            missing, extra = dict(self.expected - got), dict(got - self.expected)
            recent = self.events.samples[-5:]
            self._resync(got)
            raise AssertionError(
                f"events differ from what was sent: missing {missing}, extra {extra}; "
                f"recent {recent}; log tail:\n{self.d.log()[-2000:]}"
            )
        assert not self.events.malformed, self.events.malformed[:3]

    def _resync(self, got: Counter) -> None:
        """After a failure, make the ledger match what happened, so that one daemon bug
        fails the test that found it rather than every later one too (the last test
        still checks that no ``internal`` event was ever published)."""
        self.expected = Counter(got)
        for name in INSTANCES:
            self.rejected[name] = (
                info(self.rx, name)["counters"]["rejected"] - self.baseline[name][2]["rejected"]
            )

    def state(self, name: str) -> tuple[dict, dict, dict]:
        i = info(self.rx, name)
        counters = dict(i.pop("counters"))
        rejected = counters.pop("rejected")
        m = i["n_features"]
        return (
            {"info": i, "counters": counters},
            {
                "predict": query(self.rx, keys.predict(name)),
                "what_if": query(
                    self.rx, keys.predict(name), {"sensors": [0.25] * m, "outcomes": True}
                ),
            },
            {"rejected": rejected},
        )

    def close(self) -> None:
        self.events.close()
        self.rx.close()
        self.tx.close()


def _write_config(path: Path) -> None:
    blocks = "\n".join(
        f"""
[[instances]]
name = "{name}"
n_features = {m}
n_actions = {n}
n_rewards = {k}
{extra}
"""
        for name, (m, n, k, extra) in INSTANCES.items()
    )
    path.write_text(f"""
[snapshot]
every_steps = 0
every_seconds = 0

[limits]
max_payload_bytes = {MAX_PAYLOAD}
max_features = {MAX_FEATURES}
max_instances = 8
{blocks}""")


def _feed_valid_steps(s: Storm) -> None:
    for name, (m, n, k, _) in INSTANCES.items():
        pub = s.tx.declare_publisher(
            keys.step(name), congestion_control=BLOCK, reliability=zenoh.Reliability.RELIABLE
        )
        for seq in range(VALID_STEPS):
            sensors = [((seq * 7 + j * 3) % 11) / 10 for j in range(m)]
            rewards = [float((seq + c) % 3 - 1) for c in range(k)]
            actions = [int((seq + j) % n == 0) for j in range(n)]
            pub.put(codec.encode(step_to_wire(seq, sensors, rewards, actions)))
        s.tx.put(
            keys.reward(name), codec.encode({"channel": 0, "value": 0.5}), congestion_control=BLOCK
        )
        wait_for_seq(s.rx, name, VALID_STEPS - 1)
        pub.undeclare()

    def settled() -> bool:
        for name in INSTANCES:
            i = info(s.rx, name)
            if not (
                i["durable_seq"] == VALID_STEPS - 1
                and i["durable_completed"]
                and i["counters"]["feedback"] == 1
                and not i["pending"]
            ):
                return False
        return True

    wait_until(settled, timeout=15, what="valid steps durable")


def _warm_up(s: Storm) -> None:
    """A fixed mixed batch, so that the RSS baseline includes every code path's caches."""
    for name in FUZZED:
        for p in (
            b"\xc1garbage",
            deep_bytes(2000),
            b"\x00" * (MAX_PAYLOAD + 1),
            codec.encode([1, 2]),
            codec.encode({"seq": -1, "sensors": [0.5]}),
        ):
            big = len(p) > MAX_PAYLOAD
            for _ in range(20):
                s.put_instance(name, "step", Put(p, "warm-up", too_large=big))
                s.put_instance(name, "reward", Put(p, "warm-up", too_large=big))
        m = INSTANCES[name][0]
        for _ in range(20):
            s.ask(keys.predict(name), Query(b"\xc1", "warm-up"))
            s.ask(keys.info(name), Query(codec.encode({"x": 1}), "warm-up"))
            s.ask(
                keys.predict(name),
                Query(b"\x00" * (4 * MAX_PAYLOAD), "warm-up", frozenset({"too_large"})),
            )
            s.ask(keys.predict(name), Query(deep_bytes(3000), "warm-up"))
            s.ask(keys.predict(name), Query(codec.encode({"sensors": [0.5] * 300}), "warm-up"))
            for body in (
                {"sensors": [2.0] * m},
                {"sensors": [0.5] * (m + 1)},
                {"sensors": [[0.5]] * m},
                {"min_seq": -1},
                {"outcomes": 1},
            ):
                s.ask(keys.predict(name), Query(codec.encode(body), "warm-up"))
    for op in keys.ADMIN_OPS:
        for _ in range(10):
            s.ask(keys.admin(SERVICE, op), Query(codec.encode({"zz": 1}), "warm-up"))
    s.settle()


@pytest.fixture(scope="module")
def storm(tmp_path_factory):
    base = tmp_path_factory.mktemp("fuzz")
    cfg = base / "svc.toml"
    _write_config(cfg)
    d = start_daemon(base / "data", service_id=SERVICE, config_file=cfg)
    s = None
    try:
        s = Storm(d)
        _feed_valid_steps(s)
        s.baseline = {name: s.state(name) for name in INSTANCES}
        s.baseline_list = admin(s.rx, SERVICE, "list")
        _warm_up(s)
        s.rss_warm_kb = _rss_kb(d.proc.pid)
        yield s
    finally:
        if s is not None:
            s.close()
        if d.running:
            d.stop()


@pytest.fixture(autouse=True)
def _rss_trace(storm: Storm, request):
    """The daemon's RSS after each test: growth that levels off is caches, not a leak."""
    yield
    if storm.d.running:
        storm.rss_trace.append(
            (request.node.name.removeprefix("test_")[:24], _rss_kb(storm.d.proc.pid) // 1024)
        )


def _instance(data: st.DataObject) -> tuple[str, int, int, int]:
    name = data.draw(st.sampled_from(FUZZED), label="instance")
    m, n, k, _ = INSTANCES[name]
    return name, m, n, k


@settings(max_examples=300, **SETTINGS)
@given(st.data())
def test_malformed_steps_are_rejected_with_an_event_each(storm: Storm, data) -> None:
    storm.ran.add("steps")
    name, m, n, k = _instance(data)
    batch = data.draw(
        st.lists(
            bad_step(m, n, k, max_payload=MAX_PAYLOAD, last_seq=VALID_STEPS - 1),
            min_size=1,
            max_size=8,
        )
    )
    for p in batch:
        storm.put_instance(name, "step", p)
    storm.settle()


@settings(max_examples=150, **SETTINGS)
@given(st.data())
def test_malformed_steps_in_a_batch_are_rejected_with_an_event_each(storm: Storm, data) -> None:
    """A step batch (SPEC 3.4) of malformed messages: one event per message when the
    batch itself is well formed, else one for the whole batch; nothing applied."""
    storm.ran.add("batches")
    name, m, n, k = _instance(data)
    puts = data.draw(
        st.lists(
            bad_step(m, n, k, max_payload=MAX_PAYLOAD, last_seq=VALID_STEPS - 1).filter(
                lambda p: p.label == "field"
            ),
            min_size=1,
            max_size=8,
        )
    )
    payload = codec.batch_payload([p.payload for p in puts])
    assert storm.put(keys.step(name), payload)
    try:
        codec.decode_map(payload, max_bytes=MAX_PAYLOAD)
    except TooLargeError:
        storm.rejected[name] += 1
        storm.expected[(name, "rejected", "step", "too_large")] += 1
    except InvalidError:  # e.g. nesting that msgpack accepts alone, but not one level deeper
        storm.rejected[name] += 1
        storm.expected[(name, "rejected", "step", "invalid")] += 1
    else:
        storm.rejected[name] += len(puts)
        storm.expected[(name, "rejected", "step", "invalid")] += len(puts)
    storm.settle()


@settings(max_examples=150, **SETTINGS)
@given(st.data())
def test_malformed_feedback_is_rejected_with_an_event_each(storm: Storm, data) -> None:
    storm.ran.add("feedback")
    name, m, n, k = _instance(data)
    names = ["r0", "r1"] if name == "alpha" else ["0"]
    batch = data.draw(
        st.lists(bad_reward(k, names, max_payload=MAX_PAYLOAD), min_size=1, max_size=8)
    )
    for p in batch:
        storm.put_instance(name, "reward", p)
    storm.settle()


@settings(max_examples=200, **SETTINGS)
@given(st.data())
def test_malformed_predict_and_info_queries_get_error_replies(storm: Storm, data) -> None:
    storm.ran.add("queries")
    name, m, n, k = _instance(data)
    for q in data.draw(st.lists(bad_predict(m, max_payload=MAX_PAYLOAD), min_size=1, max_size=5)):
        storm.ask(keys.predict(name), q)
    for q in data.draw(st.lists(bad_info(max_payload=MAX_PAYLOAD), min_size=1, max_size=3)):
        storm.ask(keys.info(name), q)
    assert storm.d.running


@settings(max_examples=150, **SETTINGS)
@given(st.data())
def test_malformed_admin_requests_change_nothing(storm: Storm, data) -> None:
    storm.ran.add("admin")
    for op in data.draw(st.lists(st.sampled_from(keys.ADMIN_OPS), min_size=1, max_size=6)):
        q = data.draw(
            bad_admin(
                op, real_names=list(INSTANCES), max_payload=MAX_PAYLOAD, max_features=MAX_FEATURES
            )
        )
        # The service's own key, or a wildcard one: refused as such whatever the payload
        # (SPEC 8: an admin op runs only for its concrete key).
        key = data.draw(st.sampled_from([keys.admin(SERVICE, op), keys.admin_any(op)]))
        if key != keys.admin(SERVICE, op):
            q = dataclasses.replace(q, codes=frozenset({"invalid"}))
        storm.ask(key, q)
    assert storm.d.running


@settings(max_examples=150, **SETTINGS)
@given(st.data())
def test_unknown_instances_and_wildcard_keys_are_refused(storm: Storm, data) -> None:
    storm.ran.add("keys")
    payload = st.one_of(
        junk_bytes,
        st.just(codec.encode(step_to_wire(10**6, [0.5] * 5, [1.0, None], [1, 0, 0]))),
        st.just(codec.encode({"channel": 0, "value": 1.0})),
    )
    for kind in data.draw(st.lists(st.integers(0, 4), min_size=1, max_size=6)):
        body = data.draw(payload)
        topic = data.draw(st.sampled_from(["step", "reward"]))
        if kind == 0:  # an instance nobody hosts
            storm.put_ghost(data.draw(ghost_name), topic, body)
        elif kind == 1:  # a wildcard key: refused, one event per intake subscriber reached
            key = data.draw(st.sampled_from(sorted(WILDCARD_PUT_KEYS)))
            t = "reward" if key.endswith("reward") else "step"
            storm.put_bad_key(key, body, WILDCARD_PUT_KEYS[key], t)
        elif kind == 2:  # a chunk that is no instance name
            storm.put_bad_key(f"fnc/{data.draw(bad_chunk)}/{topic}", body, 1, topic)
        elif kind == 3:  # queries on unknown instances and malformed names
            t = data.draw(st.sampled_from(["predict", "info"]))
            ghost = data.draw(ghost_name)
            storm.ask(f"fnc/{ghost}/{t}", Query(b"", "ghost", frozenset({"not_found"})))
            storm.ask(f"fnc/{data.draw(bad_chunk)}/{t}", Query(b"", "bad chunk"))
        else:  # wildcard queries
            key = data.draw(st.sampled_from(WILDCARD_QUERY_KEYS))
            storm.ask(key, Query(data.draw(st.sampled_from([b"", codec.encode({})])), "wildcard"))
    storm.settle()


@pytest.mark.parametrize("depth", [100, 990, MSGPACK_DEPTH - 2])
def test_nesting_msgpack_accepts_is_invalid_not_internal(storm: Storm, depth: int) -> None:
    """Nesting under msgpack's limit decodes; each field holding it must be refused as
    ``invalid`` (an event per put), not fail inside the daemon."""
    nested = deep_bytes(depth)
    for field_ in ("sensors", "actions"):
        storm.put_instance("beta", "step", Put(with_raw_field({"seq": 5}, field_, nested), field_))
    storm.put_instance(
        "beta",
        "step",
        Put(with_raw_field({"seq": 5, "sensors": [0.5] * 3}, "rewards", nested), "rewards"),
    )
    storm.put_instance(
        "beta", "reward", Put(with_raw_field({"channel": 0}, "value", nested), "value")
    )
    try:
        storm.ask(keys.predict("beta"), Query(with_raw_field({}, "sensors", nested), "sensors"))
    finally:
        storm.settle()


def test_bools_in_number_lists_are_read_as_one_and_zero(storm: Storm) -> None:
    """SPEC section 1: inside ``sensors``, ``rewards`` and ``actions``, msgpack true/false
    are read as 1/0 (scalars such as ``value: true`` and ``seq: true`` are refused, see the
    property tests). Probed on ``gamma`` only, so the fuzzed instances' checks stay intact."""
    s = storm
    before = s.state("gamma")[0]["counters"]
    probes = [
        {"seq": 100, "sensors": [True, False]},
        {"seq": 101, "sensors": [0.5, 0.5], "rewards": [True]},
        {"seq": 102, "sensors": [0.5, 0.5], "actions": [True, False]},
    ]
    for body in probes:
        assert s.put(keys.step("gamma"), codec.encode(body))

    def handled() -> tuple[int, int]:
        i = info(s.rx, "gamma")["counters"]
        return i["steps"] - before["steps"], i["rejected"] - s.baseline["gamma"][2]["rejected"]

    wait_until(lambda: sum(handled()) == len(probes), timeout=10, what="probes handled")
    accepted, rejected = handled()
    # Keep the ledger true to what happened, whatever this test concludes.
    s.rejected["gamma"] += rejected
    s.expected[("gamma", "rejected", "step", "invalid")] += rejected
    s.settle()
    assert (accepted, rejected) == (len(probes), 0)


def test_the_storm_left_the_daemon_intact(storm: Storm) -> None:
    s = storm
    s.settle()
    assert s.d.running
    for name in INSTANCES:
        cfg, pred, rej = s.state(name)
        b_cfg, b_pred, b_rej = s.baseline[name]
        if name != "gamma":  # gamma may have learned bools (see the probe above)
            assert cfg == b_cfg, name
            assert pred == b_pred, name
        assert rej["rejected"] - b_rej["rejected"] == s.rejected[name], name
    listing = admin(s.rx, SERVICE, "list")
    assert [i for i in listing["instances"] if i["name"] != "gamma"] == [
        i for i in s.baseline_list["instances"] if i["name"] != "gamma"
    ]
    assert [i["name"] for i in listing["instances"]] == list(INSTANCES)
    before, after = s.baseline_list["counters"], listing["counters"]
    assert after["bad_key"] - before["bad_key"] == s.bad_key
    assert after["unknown_instance"] - before["unknown_instance"] == s.unknown
    # Positive control: a valid step after the storm is accepted and learned.
    m, n, k, _ = INSTANCES["alpha"]
    s.put(
        keys.step("alpha"),
        codec.encode(step_to_wire(VALID_STEPS, [1.0] * m, [1.0, None], [1, 0, 0])),
    )
    i = wait_for_seq(s.rx, "alpha", VALID_STEPS)
    assert i["counters"]["steps"] == VALID_STEPS + 1
    assert query(s.rx, keys.predict("alpha")) != s.baseline["alpha"][1]["predict"]
    rss_end = _rss_kb(s.d.proc.pid)
    growth_mb = (rss_end - s.rss_warm_kb) / 1024
    events = sum(s.events.relevant().values())
    print(
        f"\nfuzz: {s.puts} puts + {s.queries} queries sent; {events} events seen "
        f"(expected {sum(s.expected.values())}); error replies {dict(s.replies)}; "
        f"rejected per instance {dict(s.rejected)}; daemon RSS after warm-up "
        f"{s.rss_warm_kb / 1024:.1f} MB, at the end {rss_end / 1024:.1f} MB "
        f"(growth {growth_mb:+.1f} MB, bound {RSS_BOUND_MB} MB); MB after each test "
        f"{s.rss_trace}"
    )
    internal = {k: v for k, v in s.events.relevant().items() if k[1] == "internal"}
    assert not internal, f"the daemon reported bugs (internal events): {internal}"
    assert not s.replies.get("internal"), f"{s.replies['internal']} internal error replies"
    if s.ran >= {"steps", "batches", "feedback", "queries", "admin", "keys"}:  # the whole file ran
        assert s.puts + s.queries >= 3000
    assert growth_mb < RSS_BOUND_MB
    assert math.isfinite(growth_mb)
