"""Bad input of every kind is rejected with an event or an error reply; no model changes."""

from __future__ import annotations

import math

import msgpack
import numpy as np
import pytest
from support.daemon import start_daemon
from support.wire import Events, admin, info, query, step_publisher, wait_for_seq, wait_until

from protocol import codec, keys
from protocol.errors import InvalidError, NotFoundError, TooLargeError
from protocol.messages import predict_to_wire, step_to_wire

M, N, K = 4, 2, 1
MAX_PAYLOAD = 4096


@pytest.fixture
def small_daemon(tmp_path):
    cfg = tmp_path / "svc.toml"
    cfg.write_text(f"""
[limits]
max_payload_bytes = {MAX_PAYLOAD}
max_features = 64
max_instances = 3

[[instances]]
name = "a"
n_features = {M}
n_actions = {N}
""")
    d = start_daemon(tmp_path / "data", config_file=cfg)
    try:
        yield d
    finally:
        if d.running:
            d.stop()


def _state(session) -> tuple[dict, dict]:
    i = info(session, "a")
    return i, query(session, keys.predict("a"))


def _deep(n: int) -> bytes:
    return b"\x91" * n + b"\x00"  # n nested one-element arrays


# (label, raw payload, words the event's reason must contain)
BAD_STEPS = [
    ("garbage bytes", b"\xc1\xff\x00garbage", "msgpack"),
    ("the byte msgpack never uses (its error said nothing)", b"\xc1", "FormatError"),
    ("not a map", codec.encode([1, 2, 3]), "map"),
    ("non-string key", msgpack.packb({1: 2}), "key"),
    ("missing seq", codec.encode({"sensors": [0.0] * M}), "seq"),
    ("negative seq", codec.encode({"seq": -1, "sensors": [0.0] * M}), "seq"),
    ("seq as text", codec.encode({"seq": "7", "sensors": [0.0] * M}), "seq"),
    ("bool seq", codec.encode({"seq": True, "sensors": [0.0] * M}), "seq"),
    ("unknown field", codec.encode({"seq": 50, "sensors": [0.0] * M, "x": 1}), "unknown"),
    ("short sensors", codec.encode({"seq": 50, "sensors": [0.0] * (M - 1)}), "sensors"),
    ("long sensors", codec.encode({"seq": 50, "sensors": [0.0] * (M + 1)}), "sensors"),
    ("sensor above 1", codec.encode({"seq": 50, "sensors": [0.0, 1.5, 0.0, 0.0]}), "sensors[1]"),
    ("NaN sensor", codec.encode({"seq": 50, "sensors": [math.nan, 0, 0, 0]}), "sensors[0]"),
    (
        "inf reward",
        codec.encode({"seq": 50, "sensors": [0.0] * M, "rewards": [math.inf]}),
        "rewards[0]",
    ),
    (
        "text reward",
        codec.encode({"seq": 50, "sensors": [0.0] * M, "rewards": ["1"]}),
        "rewards[0]",
    ),
    (
        "nested sensors (the reason names the first entry that is not a number)",
        codec.encode({"seq": 50, "sensors": [[0.0]] * M}),
        "sensors[0]: expected a number, got list [0.0]",
    ),
    (
        "sensors of empty lists",
        codec.encode({"seq": 50, "sensors": [[]] * M}),
        "sensors[0]: expected a number, got list []",
    ),
    (
        "action 0.5",
        codec.encode({"seq": 50, "sensors": [0.0] * M, "actions": [0.5, 0]}),
        "actions[0]",
    ),
    ("short actions", codec.encode({"seq": 50, "sensors": [0.0] * M, "actions": [1]}), "actions"),
    (
        "rewards without sensors",
        codec.encode({"seq": 50, "rewards": [1.0], "actions": [0, 1]}),
        "rewards",
    ),
    ("nothing to do", codec.encode({"seq": 50}), "neither"),
    ("act on an unobserved step", codec.encode({"seq": 50, "actions": [0, 1]}), "seq"),
    (
        "reward beyond 1e100 (two of them near the float limit made Q inf, then NaN)",
        codec.encode({"seq": 50, "sensors": [0.0] * M, "rewards": [1.7e308]}),
        "rewards[0]",
    ),
    (
        "a key twice (which value counts was the decoder's choice)",
        b"\x83"
        + codec.encode({"seq": 50, "sensors": [0.0] * M})[1:]
        + codec.encode("seq")
        + codec.encode(51),
        "'seq' appears more than once",
    ),
    (
        "many unknown keys (the reason names a few, not all)",
        codec.encode({"seq": 50, **{f"k{i:03d}": 0 for i in range(300)}}),
        "and 290 more",
    ),
    ("deep nesting", _deep(3000), "msgpack"),
    ("oversized", codec.encode({"seq": 50, "sensors": [0.5] * 2000}), "limit"),
]


def test_every_kind_of_bad_step_is_rejected_with_an_event_and_changes_nothing(small_daemon):
    import zenoh

    with zenoh.open(small_daemon.client_config()) as s:
        pub = step_publisher(s, "a")
        rng = np.random.default_rng(0)
        for seq in range(10):
            pub.put(codec.encode(step_to_wire(seq, rng.random(M), [1.0], [seq % 2, 1])))
        wait_for_seq(s, "a", 9)
        info_before, pred_before = _state(s)
        with Events(s, keys.events("a")) as ev:
            for _label, raw, _ in BAD_STEPS:
                pub.put(raw)
            wait_until(
                lambda: len(ev.of_kind("rejected")) >= len(BAD_STEPS),
                timeout=10,
                what="one event per bad step",
            )
            events = ev.of_kind("rejected")
        assert len(events) == len(BAD_STEPS)
        # Events arrive in publication order: each names what was wrong with its message.
        for (label, _, words), event in zip(BAD_STEPS, events, strict=True):
            assert words in event["reason"], (label, event)
            assert event["topic"] == "step"
            assert event["code"] in ("invalid", "too_large")
        info_after, pred_after = _state(s)
        assert pred_after == pred_before
        assert info_after["seq"] == info_before["seq"] == 9
        assert info_after["model_steps"] == info_before["model_steps"]
        assert info_after["counters"]["rejected"] == len(BAD_STEPS)
        assert info_after["counters"]["steps"] == 10


def test_wildcard_and_unknown_instance_keys_are_refused(small_daemon):
    import zenoh

    with zenoh.open(small_daemon.client_config()) as s:
        good = codec.encode(step_to_wire(0, [0.5] * M, [1.0], [1, 0]))
        with (
            Events(s, keys.service_events("test")) as svc_ev,
            Events(s, keys.events("ghost")) as ghost_ev,
        ):
            for key in ("fnc/*/step", "fnc/**/step", "fnc/a*/step"):
                try:
                    s.put(key, good)
                except zenoh.ZError:
                    continue  # Zenoh itself refused an illegal key: nothing was sent
            s.put(keys.step("ghost"), good)
            s.put(keys.reward("ghost"), codec.encode({"channel": 0, "value": 1.0}))
            svc_ev.wait_for(lambda e: e["kind"] == "bad_key" and "*" in e["key"])
            ghost_ev.wait_for(lambda e: e["kind"] == "unknown_instance" and e["topic"] == "step")
            ghost_ev.wait_for(lambda e: e["kind"] == "unknown_instance" and e["topic"] == "reward")
            svc_ev.wait_for(lambda e: e["kind"] == "unknown_instance" and "ghost" in e["reason"])
        i = info(s, "a")
        assert i["seq"] is None and i["counters"]["steps"] == 0
        with pytest.raises(InvalidError, match="key"):
            query(s, "fnc/*/predict")
        with pytest.raises(InvalidError, match="key"):
            query(s, "fnc/*/info")
        with pytest.raises(NotFoundError, match="ghost"):
            query(s, keys.predict("ghost"))


def test_bad_feedback_is_rejected_and_changes_nothing(small_daemon):
    import zenoh

    with zenoh.open(small_daemon.client_config()) as s:
        pub = step_publisher(s, "a")
        pub.put(codec.encode(step_to_wire(0, [1.0, 0, 0, 0], [1.0], [1, 0])))
        wait_for_seq(s, "a", 0)
        _, before = _state(s)
        bad = [
            {"channel": 0, "value": math.nan},
            {"channel": 0, "value": "1"},
            {"channel": 5, "value": 1.0},
            {"channel": "nope", "value": 1.0},
            {"channel": -1, "value": 1.0},
            {"value": 1.0},
            {"channel": 0, "value": 1.0, "source": 7},
            {"channel": 0, "value": 1.0, "extra": 1},
            {"channel": 0, "value": -1.7e308},  # beyond +-1e100 (SPEC 1)
        ]
        with Events(s, keys.events("a")) as ev:
            for body in bad:
                s.put(keys.reward("a"), codec.encode(body))
            s.put(keys.reward("a"), b"\x00\x01\x02garbage")
            wait_until(
                lambda: len(ev.of_kind("rejected")) >= len(bad) + 1,
                timeout=10,
                what="one event per bad reward",
            )
        i, after = _state(s)
        assert after == before
        assert i["counters"]["feedback"] == 0
        assert i["counters"]["rejected"] == len(bad) + 1


def test_bad_queries_get_typed_error_replies(small_daemon):
    import zenoh

    with zenoh.open(small_daemon.client_config()) as s:
        with pytest.raises(InvalidError, match="sensors"):
            query(s, keys.predict("a"), predict_to_wire([0.5] * (M + 1)))
        with pytest.raises(InvalidError, match=r"sensors\[2\]"):
            query(s, keys.predict("a"), {"sensors": [0, 0, math.nan, 0]})
        with pytest.raises(InvalidError, match="outcomes"):
            query(s, keys.predict("a"), {"outcomes": "yes"})
        with pytest.raises(InvalidError, match="unknown"):
            query(s, keys.predict("a"), {"what": 1})
        with pytest.raises(InvalidError, match="msgpack"):
            query(s, keys.predict("a"), raw=b"\xc1")
        with pytest.raises(TooLargeError):
            query(s, keys.predict("a"), raw=codec.encode({"sensors": [0.0] * 5000}))
        with pytest.raises(TooLargeError, match="n_features"):
            admin(s, "test", "create", name="big", n_features=65, n_actions=2)
        admin(s, "test", "create", name="b", n_features=2, n_actions=2)
        admin(s, "test", "create", name="c", n_features=2, n_actions=2)
        with pytest.raises(TooLargeError, match="instances"):
            admin(s, "test", "create", name="d", n_features=2, n_actions=2)
        with pytest.raises(InvalidError, match="reward_names"):
            admin(s, "test", "delete", name="b")  # frees a slot
            admin(
                s,
                "test",
                "create",
                name="d",
                n_features=2,
                n_actions=2,
                n_rewards=2,
                reward_names=["x"],
            )
        with pytest.raises(InvalidError, match="preset"):
            admin(s, "test", "create", name="d", n_features=2, n_actions=2, preset="other")
        # The daemon is still up and serving.
        assert info(s, "a")["name"] == "a"


def test_a_dense_create_too_large_to_allocate_is_refused_before_allocating(daemon):
    """Found by an outside attack: the size was checked after the arrays were made, so
    a dense model of 18.8 TiB (within max_features and max_actions) was an ``internal``
    MemoryError, and one that fits in memory cost it before the refusal."""
    import zenoh

    with zenoh.open(daemon.client_config()) as s:
        for m, n, extra in [(100_000, 256, {}), (2_000, 8, {"max_model_bytes": 10**6})]:
            with pytest.raises(TooLargeError, match="model bytes"):
                admin(
                    s,
                    "test",
                    "create",
                    name="huge",
                    n_features=m,
                    n_actions=n,
                    params={"storage": "dense"},
                    **extra,
                )
        assert admin(s, "test", "list")["instances"] == []
    assert "MemoryError" not in daemon.log()
    assert "instance created" not in daemon.log()
