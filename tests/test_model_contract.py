"""The learner's contract: bad input is rejected cleanly, reads are read-only, snapshots hold.

For every bad input the model raises an ``InvalidError`` subclass (also a ``ValueError``)
whose message names the field, what was expected and what was received, and its state is
exactly unchanged: ``to_bytes()`` is identical and it goes on to learn exactly like a twin
that never saw the bad call.  ``predict`` never changes state, inputs are never mutated or
aliased, the same inputs give the same outputs, and snapshot -> restore continues
bit-identically.  Broken blobs raise ``SnapshotError``.
"""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from model_oracle import random_trace

from fnc_service.model import Cartographer
from protocol.errors import InvalidError, SnapshotError

M, N, K = 4, 3, 2
RANGE_WORDS = ("[0, 1]", "0 and 1", "0..1", "[0,1]")
BINARY_WORDS = ("0 or 1", "0/1", "{0, 1}", "binary")


#: The paper's example settings (the model's defaults differ since the learning suite).
PAPER = {"trace_memory": 0.7, "learning_rate": 0.01, "reward_boost": False}


def _paper(**kw):
    return Cartographer(n_features=M, n_actions=N, n_rewards=K, **{**PAPER, **kw})


def _compat():
    return Cartographer.like_naive_cartographer(M, N, n_rewards=K, feature_decay_rate=0.5)


def _compat_sparse():
    params = {**_compat().params, "storage": "sparse"}
    return Cartographer(M, N, K, **params)


MAKERS = {
    "paper": _paper,
    "paper_exact": lambda: _paper(trace_floor=0.0),
    "paper_sparse": lambda: _paper(storage="sparse"),
    "compat": _compat,
    "compat_sparse": _compat_sparse,
}


def _trained(kind="paper", seed=0, steps=12, end="acted"):
    """A model with some history; ``end`` = "fresh", "observed" (act pending) or "acted"."""
    model = MAKERS[kind]()
    if end == "fresh":
        return model
    rng = np.random.default_rng(seed)
    trace = random_trace(rng, M, N, K, steps)
    for step in trace:
        model.observe(step["sensors"], step["rewards"])
        model.act(step["actions"])
    if end == "observed":
        model.observe([0.3, 1.0, 0.0, 0.1], [0.5, None])
    return model


def _continue(model, seed=5, steps=6, pending=False):
    """Valid steps after the point of interest; returns all predictions made on the way.

    ``pending``: the model has observed and not yet acted, so complete that step first.
    """
    rng = np.random.default_rng(seed)
    preds = []
    if pending:
        model.act([1] + [0] * (N - 1))
    for step in random_trace(rng, M, N, K, steps):
        model.observe(step["sensors"], step["rewards"])
        preds.append(model.predict())
        if step["whatif"] is not None:
            preds.append(model.predict(step["whatif"]))
        model.feedback(1, 0.25)
        model.act(step["actions"])
    return preds


def _assert_same_predictions(a, b, where=""):
    for name in ("outcomes", "rewards", "uncertainties"):
        x, y = np.asarray(getattr(a, name)), np.asarray(getattr(b, name))
        assert x.shape == y.shape and np.array_equal(x, y), f"{where}: {name} differs"


def _assert_rejected(call, model, twin, field, expected_words=(), got_words=(), pending=False):
    """``call(model)`` raises a well-formed InvalidError and leaves ``model`` as ``twin``."""
    before = model.to_bytes()
    with pytest.raises(InvalidError) as info:
        call(model)
    err = info.value
    assert isinstance(err, ValueError)
    msg = str(err)
    assert field in msg, f"message does not name the field {field!r}: {msg!r}"
    if expected_words:
        assert any(w in msg for w in expected_words), (
            f"message does not say what was expected ({expected_words}): {msg!r}"
        )
    if got_words:
        assert any(w in msg for w in got_words), (
            f"message does not show what was received ({got_words}): {msg!r}"
        )
    assert model.to_bytes() == before, "a rejected call changed the model"
    mine = _continue(model, pending=pending)
    theirs = _continue(twin, pending=pending)
    for i, (p, q) in enumerate(zip(mine, theirs, strict=True)):
        _assert_same_predictions(p, q, f"prediction {i} after the rejected call")
    assert model.to_bytes() == twin.to_bytes()


NAN, INF = float("nan"), float("inf")

BAD_VECTORS = [
    # (id, make(n), expected words or None for "use the length", received words)
    ("too_short", lambda n: [0.5] * (n - 1), "len", ("{n_minus}",)),
    ("too_long", lambda n: [0.5] * (n + 1), "len", ("{n_plus}",)),
    ("empty", lambda n: [], "len", ("0",)),
    ("nan", lambda n: [NAN] + [0.0] * (n - 1), None, ("nan",)),
    ("inf", lambda n: [0.0] * (n - 1) + [INF], None, ("inf",)),
    ("minus_inf", lambda n: [-INF] + [0.0] * (n - 1), None, ("-inf",)),
    ("string_item", lambda n: ["a"] + [0.0] * (n - 1), (), ("'a'", '"a"', "str")),
    ("none_item", lambda n: [0.0, None] + [0.0] * (n - 2), (), ("None",)),
    ("nested", lambda n: [[0.0, 1.0]] * n, (), ("list", "shape", "[0.0, 1.0]", "nested")),
    ("whole_string", lambda n: "0,1,0,1", (), ("'0,1,0,1'", "str")),
    ("whole_none", lambda n: None, (), ("None",)),
    ("scalar", lambda n: 0.5, (), ("0.5", "float")),
    ("dict", lambda n: {"a": 1.0}, (), ("dict", "{'a': 1.0}")),
    ("matrix", lambda n: np.zeros((2, n)), (), ("shape", "(2,", "ndarray", "array")),
]

BAD_SENSORS = BAD_VECTORS + [
    ("negative", lambda n: [0.0, -0.1] + [0.0] * (n - 2), RANGE_WORDS, ("-0.1",)),
    ("above_one", lambda n: [1.5] + [0.0] * (n - 1), RANGE_WORDS, ("1.5",)),
    ("numpy_above_one", lambda n: np.full(n, 1.0000001), RANGE_WORDS, ("1.0000001",)),
]

BAD_ACTIONS = BAD_VECTORS + [
    ("half", lambda n: [0.5] + [0] * (n - 1), BINARY_WORDS, ("0.5",)),
    ("two", lambda n: [0, 2] + [0] * (n - 2), BINARY_WORDS, ("2",)),
    ("minus_one", lambda n: [-1] + [0] * (n - 1), BINARY_WORDS, ("-1",)),
]


def _words(spec_words, n, got_words):
    if spec_words == "len":
        return (str(n),), tuple(w.format(n_minus=n - 1, n_plus=n + 1) for w in got_words)
    return (spec_words or ()), got_words


@pytest.mark.parametrize("kind", ["paper", "compat_sparse"])
@pytest.mark.parametrize("case", BAD_SENSORS, ids=[c[0] for c in BAD_SENSORS])
def test_observe_with_bad_sensors_is_rejected_and_changes_nothing(kind, case):
    _, make, exp, got = case
    exp, got = _words(exp, M, got)
    bad = make(M)
    _assert_rejected(
        lambda m: m.observe(bad, [1.0, None]), _trained(kind), _trained(kind), "sensors", exp, got
    )


# predict(None) is the default (the feature trace), so it is no bad input there.
BAD_WHATIF = [c for c in BAD_SENSORS if c[0] != "whole_none"]


@pytest.mark.parametrize("case", BAD_WHATIF, ids=[c[0] for c in BAD_WHATIF])
def test_what_if_predict_with_bad_sensors_is_rejected(case):
    _, make, exp, got = case
    exp, got = _words(exp, M, got)
    bad = make(M)
    _assert_rejected(
        lambda m: m.predict(bad),
        _trained(end="observed"),
        _trained(end="observed"),
        "sensors",
        exp,
        got,
        pending=True,
    )


@pytest.mark.parametrize("kind", ["paper_sparse", "compat"])
@pytest.mark.parametrize("case", BAD_ACTIONS, ids=[c[0] for c in BAD_ACTIONS])
def test_act_with_bad_actions_is_rejected_and_changes_nothing(kind, case):
    _, make, exp, got = case
    exp, got = _words(exp, N, got)
    bad = make(N)
    _assert_rejected(
        lambda m: m.act(bad),
        _trained(kind, end="observed"),
        _trained(kind, end="observed"),
        "actions",
        exp,
        got,
        pending=True,
    )


BAD_REWARDS = [
    ("too_short", [1.0], (str(K),), ("1",)),
    ("too_long", [1.0, None, 2.0], (str(K),), ("3",)),
    ("empty", [], (str(K),), ("0",)),
    ("nan", [NAN, None], (), ("nan",)),
    ("inf", [None, INF], (), ("inf",)),
    ("string_item", [1.0, "2"], (), ("'2'", "str")),
    ("nested", [[1.0], None], (), ("[1.0]", "list")),
    ("whole_string", "1.0", (), ("'1.0'", "str")),
    ("whole_number", 1.0, (), ("1.0", "float")),
    ("dict", {"0": 1.0}, (), ("dict", "{'0': 1.0}")),
    ("int_beyond_float", [10**400, None], (), ("1000", "int")),  # float() overflows
]


@pytest.mark.parametrize("kind", ["paper", "paper_sparse", "compat"])
@pytest.mark.parametrize("case", BAD_REWARDS, ids=[c[0] for c in BAD_REWARDS])
def test_observe_with_bad_rewards_is_rejected_even_when_the_sensors_are_fine(kind, case):
    _, bad, exp, got = case
    _assert_rejected(
        lambda m: m.observe([0.2, 0.0, 1.0, 0.5], bad),
        _trained(kind),
        _trained(kind),
        "rewards",
        exp,
        got,
    )


BAD_FEEDBACK = [
    ("channel_negative", (-1, 1.0), "channel", ("-1",)),
    ("channel_too_big", (K, 1.0), "channel", (str(K),)),
    ("channel_float", (0.5, 1.0), "channel", ("0.5",)),
    ("channel_string", ("0", 1.0), "channel", ("'0'", "str")),
    ("channel_none", (None, 1.0), "channel", ("None",)),
    ("value_nan", (0, NAN), "value", ("nan",)),
    ("value_inf", (1, -INF), "value", ("-inf",)),
    ("value_string", (0, "1"), "value", ("'1'", "str")),
    ("value_none", (0, None), "value", ("None",)),
    ("value_list", (0, [1.0]), "value", ("[1.0]", "list")),
    ("value_int_beyond_float", (0, 10**400), "value", ("1000", "int")),
]


@pytest.mark.parametrize("case", BAD_FEEDBACK, ids=[c[0] for c in BAD_FEEDBACK])
def test_feedback_with_bad_arguments_is_rejected(case):
    _, args, field, got = case
    _assert_rejected(lambda m: m.feedback(*args), _trained(), _trained(), field, (), got)


GOOD_CTOR = dict(n_features=3, n_actions=2, n_rewards=1)
BAD_CTOR = [
    ("n_features", 0),
    ("n_features", -1),
    ("n_features", 2.5),
    ("n_features", "4"),
    ("n_features", None),
    ("n_features", NAN),
    ("n_actions", -1),
    ("n_actions", 1.5),
    ("n_actions", "2"),
    ("n_actions", None),
    ("n_rewards", -1),
    ("n_rewards", 1.5),
    ("n_rewards", None),
    ("feature_memory", -0.1),
    ("feature_memory", 1.1),
    ("feature_memory", NAN),
    ("feature_memory", "0.5"),
    ("feature_memory", None),
    ("trace_memory", -0.1),
    ("trace_memory", 1.1),
    ("trace_memory", NAN),
    ("trace_memory", INF),
    ("trace_memory", "0.7"),
    ("learning_rate", -0.1),
    ("learning_rate", 1.5),
    ("learning_rate", NAN),
    ("learning_rate", INF),
    ("learning_rate", "x"),
    ("learning_rate", None),
    ("trace_floor", -0.1),
    ("trace_floor", 1.5),
    ("trace_floor", NAN),
    ("trace_floor", "0"),
    # the named compat options
    ("reward_boost", "yes"),
    ("reward_boost", 1.5),
    ("transition_threshold", -0.1),
    ("transition_threshold", NAN),
    ("outcome_threshold", 1.5),
    ("outcome_threshold", "0.1"),
    ("reward_aggregation", "median"),
    ("reward_aggregation", None),
    ("uncertainty_before_first_act", "never"),
    ("storage", "gpu"),
]


def _got_words(value):
    if isinstance(value, float) and math.isnan(value):
        return ("nan",)
    return (repr(value), str(value))


@pytest.mark.parametrize("field,value", BAD_CTOR, ids=[f"{f}={v!r}" for f, v in BAD_CTOR])
def test_constructor_rejects_bad_arguments_naming_them(field, value):
    with pytest.raises(InvalidError) as info:
        Cartographer(**{**GOOD_CTOR, field: value})
    msg = str(info.value)
    assert field in msg, msg
    assert any(w in msg for w in _got_words(value)), msg


BAD_PRESET = [
    ("n_sensors", 0),
    ("n_sensors", "3"),
    ("n_actions", -2),
    ("n_rewards", 0.5),
    ("feature_decay_rate", 1.5),
    ("feature_decay_rate", -0.1),
    ("feature_decay_rate", NAN),
    ("trace_decay_rate", NAN),
    ("trace_decay_rate", 2.0),
    ("reward_update_rate", -1.0),
    ("reward_update_rate", "0.01"),
]


@pytest.mark.parametrize("field,value", BAD_PRESET, ids=[f"{f}={v!r}" for f, v in BAD_PRESET])
def test_naive_preset_rejects_bad_arguments_naming_them(field, value):
    args = dict(n_sensors=3, n_actions=2)
    args[field] = value
    with pytest.raises(InvalidError) as info:
        Cartographer.like_naive_cartographer(**args)
    msg = str(info.value)
    # The message may use the preset's keyword or the option it maps to.
    mapped = {
        "n_sensors": "n_features",
        "feature_decay_rate": "feature_memory",
        "trace_decay_rate": "trace_memory",
        "reward_update_rate": "learning_rate",
    }
    assert field in msg or mapped.get(field, field) in msg, msg


def test_unknown_constructor_keyword_is_refused():
    with pytest.raises(TypeError):
        Cartographer(**GOOD_CTOR, trace_memroy=0.5)


# -- read-only, no mutation, no aliasing, determinism --------------------------------------


@pytest.mark.parametrize("kind", list(MAKERS))
@pytest.mark.parametrize("end", ["fresh", "observed", "acted"])
def test_predict_never_changes_the_state(kind, end):
    model = _trained(kind, end=end)
    blob = model.to_bytes()
    first = model.predict()
    model.predict([1.0, 0.0, 0.5, 0.1])
    model.predict(np.zeros(M))
    assert model.to_bytes() == blob
    _assert_same_predictions(first, model.predict(), "predict after what-ifs")
    # Writing into a returned array must not reach the model either.
    for name in ("outcomes", "rewards", "uncertainties"):
        arr = getattr(first, name)
        try:
            arr[...] = 123.0
        except (ValueError, TypeError):
            pass  # read-only arrays are fine too
    assert model.to_bytes() == blob
    _assert_same_predictions(model.predict(), _trained(kind, end=end).predict(), "after writes")


@pytest.mark.parametrize("kind", list(MAKERS))
@pytest.mark.parametrize("end", ["fresh", "observed", "acted"])
def test_predict_without_outcomes_gives_the_same_rewards_and_uncertainties(kind, end):
    model = _trained(kind, end=end)
    blob = model.to_bytes()
    for whatif in (None, [1.0, 0.0, 0.5, 0.1], np.zeros(M)):
        full = model.predict(whatif)
        light = model.predict(whatif, outcomes=False)
        assert light.outcomes is None and full.outcomes is not None
        for name in ("rewards", "uncertainties"):
            a, b = getattr(full, name), getattr(light, name)
            assert a.tobytes() == b.tobytes(), (name, whatif)
            assert not b.flags.writeable
    assert model.to_bytes() == blob


@pytest.mark.parametrize("bad", [0, 1, "no", None, np.bool_(False)])
def test_predict_outcomes_flag_must_be_a_bool(bad):
    model = _trained()
    blob = model.to_bytes()
    with pytest.raises(InvalidError, match="outcomes"):
        model.predict(outcomes=bad)
    assert model.to_bytes() == blob


def test_inputs_are_never_mutated_nor_aliased():
    rng = np.random.default_rng(3)
    model, twin = _trained(), _trained()
    for step in random_trace(rng, M, N, K, 10):
        sensors = np.array(step["sensors"])
        rewards = list(step["rewards"])
        actions = np.array(step["actions"], dtype=np.float64)
        whatif = np.array(step["whatif"] or [0.5] * M)
        kept = (sensors.copy(), copy.deepcopy(rewards), actions.copy(), whatif.copy())
        model.observe(sensors, rewards)
        model.predict(whatif)
        sensors[:] = 0.77  # must not reach the model's feature trace
        rewards[:] = [9.0] * K
        model.act(actions)
        actions[:] = 1.0
        twin.observe(kept[0], kept[1])
        twin.act(kept[2])
        assert model.to_bytes() == twin.to_bytes()
        whatif_after = whatif.copy()
        assert np.array_equal(whatif_after, kept[3])
    lst = [0.5, 0.0, 1.0, 0.1]
    rew = [1.0, None]
    act = [1, 0, 1]
    model.observe(lst, rew)
    model.act(act)
    assert lst == [0.5, 0.0, 1.0, 0.1] and rew == [1.0, None] and act == [1, 0, 1]


@pytest.mark.parametrize("kind", list(MAKERS))
def test_same_inputs_give_the_same_outputs(kind):
    a, b = _trained(kind, seed=9, steps=30), _trained(kind, seed=9, steps=30)
    assert a.to_bytes() == b.to_bytes()
    _assert_same_predictions(a.predict(), b.predict())
    pa = _continue(a)
    pb = _continue(b)
    for p, q in zip(pa, pb, strict=True):
        _assert_same_predictions(p, q)


def test_params_describe_the_model_and_rebuild_it():
    model = Cartographer.like_naive_cartographer(M, N, n_rewards=K, trace_decay_rate=0.4)
    params = model.params
    assert {"feature_memory", "trace_memory", "learning_rate", "trace_floor"} <= set(params)
    params["trace_memory"] = 0.0123  # a copy: editing it must not reach the model
    assert model.params["trace_memory"] == pytest.approx(0.6)
    rebuilt = Cartographer(n_features=M, n_actions=N, n_rewards=K, **model.params)
    assert rebuilt.params == model.params
    assert rebuilt.to_bytes() == model.to_bytes()
    assert isinstance(model.nbytes, int) and model.nbytes > 0
    assert model.steps == 0
    model.observe([0.0] * M, [None] * K)
    assert model.steps == 1


# -- snapshots ------------------------------------------------------------------------------


@pytest.mark.parametrize("kind", list(MAKERS))
@pytest.mark.parametrize("end", ["fresh", "observed", "acted"])
def test_snapshot_restore_continues_bit_identically(kind, end):
    model = _trained(kind, seed=4, steps=20, end=end)
    blob = model.to_bytes()
    assert isinstance(blob, bytes)
    restored = Cartographer.from_bytes(blob)
    assert restored.to_bytes() == blob
    assert restored.params == model.params
    assert (restored.n_features, restored.n_actions, restored.n_rewards, restored.steps) == (
        model.n_features,
        model.n_actions,
        model.n_rewards,
        model.steps,
    )
    _assert_same_predictions(restored.predict(), model.predict(), "right after restore")
    pa = _continue(model, steps=15, pending=end == "observed")
    pb = _continue(restored, steps=15, pending=end == "observed")
    for i, (p, q) in enumerate(zip(pa, pb, strict=True)):
        _assert_same_predictions(p, q, f"prediction {i} after restore")
    assert model.to_bytes() == restored.to_bytes()


def _blob():
    return _trained("paper", seed=2, steps=6).to_bytes()


def test_every_flipped_byte_is_detected():
    blob = _blob()
    positions = (
        range(len(blob)) if len(blob) <= 4096 else np.linspace(0, len(blob) - 1, 4096).astype(int)
    )
    for pos in positions:
        bad = bytearray(blob)
        bad[pos] ^= 0x5A
        with pytest.raises(SnapshotError):
            Cartographer.from_bytes(bytes(bad))


def test_every_truncation_is_detected():
    blob = _blob()
    cuts = (
        range(len(blob)) if len(blob) <= 4096 else np.linspace(0, len(blob) - 1, 4096).astype(int)
    )
    for cut in cuts:
        with pytest.raises(SnapshotError):
            Cartographer.from_bytes(blob[:cut])


@pytest.mark.parametrize(
    "junk",
    [
        b"",
        b"\x00" * 64,
        b"PK\x03\x04" + b"\x00" * 60,
        b"\x80\x04\x95" + b"\x00" * 40,
    ],  # zip, pickle headers
    ids=["empty", "zeros", "zip", "pickle"],
)
def test_foreign_blobs_are_rejected(junk):
    with pytest.raises(SnapshotError):
        Cartographer.from_bytes(junk)


def test_trailing_garbage_is_rejected():
    with pytest.raises(SnapshotError):
        Cartographer.from_bytes(_blob() + b"\x00")


def test_wrong_magic_is_rejected():
    blob = bytearray(_blob())
    blob[0:4] = b"NOPE"
    with pytest.raises(SnapshotError) as info:
        Cartographer.from_bytes(bytes(blob))
    assert "magic" in str(info.value).lower() or "not a" in str(info.value).lower()


def _with_version(blob: bytes, version: int) -> bytes:
    """Rewrite the version field and re-seal the checksum, per the documented layout
    (``Cartographer.to_bytes``: 8-byte magic, u16 version, u32 header length, ..., u32
    CRC-32 of everything before it), so only the version is wrong."""
    import struct
    import zlib

    body = bytearray(blob[:-4])
    struct.pack_into("<H", body, 8, version)
    return bytes(body) + struct.pack("<I", zlib.crc32(bytes(body)))


def test_the_documented_snapshot_layout_is_the_real_one():
    from fnc_service.model import SNAPSHOT_VERSION

    blob = _blob()
    assert _with_version(blob, SNAPSHOT_VERSION) == blob


@pytest.mark.parametrize("version", [2, 999, 0xFFFF])
def test_future_version_is_rejected_with_a_clear_error(version):
    with pytest.raises(SnapshotError) as info:
        Cartographer.from_bytes(_with_version(_blob(), version))
    assert str(version) in str(info.value) and "version" in str(info.value)


@pytest.mark.parametrize("value", ["a string", None, 42, [1, 2]])
def test_from_bytes_refuses_non_bytes(value):
    with pytest.raises(InvalidError):
        Cartographer.from_bytes(value)


# -- properties (hypothesis) ----------------------------------------------------------------

unit = st.one_of(st.sampled_from([0.0, 0.1, 1.0]), st.floats(0.0, 1.0))
reward = st.one_of(st.none(), st.floats(-1e3, 1e3, allow_nan=False, allow_infinity=False))


@st.composite
def worlds(draw):
    m = draw(st.integers(1, 5))
    n = draw(st.integers(1, 3))
    k = draw(st.integers(1, 3))
    compat = draw(st.booleans())
    if compat:
        model = Cartographer.like_naive_cartographer(
            m,
            n,
            n_rewards=k,
            feature_decay_rate=draw(st.floats(0.0, 1.0)),
            trace_decay_rate=draw(st.floats(0.0, 1.0)),
            reward_update_rate=draw(st.floats(0.0, 1.0)),
        )
    else:
        model = Cartographer(
            n_features=m,
            n_actions=n,
            n_rewards=k,
            feature_memory=draw(st.floats(0.0, 1.0)),
            trace_memory=draw(st.floats(0.0, 1.0)),
            learning_rate=draw(st.floats(0.0, 1.0)),
            trace_floor=draw(st.sampled_from([0.0, 1e-3, 0.05])),
        )
    steps = draw(
        st.lists(
            st.tuples(
                st.lists(unit, min_size=m, max_size=m),
                st.lists(reward, min_size=k, max_size=k),
                st.lists(st.sampled_from([0, 1]), min_size=n, max_size=n),
                st.one_of(st.none(), st.lists(unit, min_size=m, max_size=m)),
                st.one_of(st.none(), st.tuples(st.integers(0, k - 1), st.floats(-10, 10))),
            ),
            min_size=1,
            max_size=12,
        )
    )
    return model, steps


def _check_ranges(p, n2, m):
    o, r, u = (np.asarray(p.outcomes), np.asarray(p.rewards), np.asarray(p.uncertainties))
    assert o.shape == (n2, m) and r.shape == (n2,) and u.shape == (n2,)
    assert np.all((o >= 0.0) & (o <= 1.0)), o
    assert np.all((u >= 0.0) & (u <= 1.0)), u
    assert np.all(np.isfinite(r)), r


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(worlds())
def test_predictions_stay_in_range_and_predict_is_read_only(world):
    model, steps = world
    n2, m = model.n_actions + 2, model.n_features
    for sensors, rewards, actions, whatif, fb in steps:
        model.observe(sensors, rewards)
        blob = model.to_bytes()
        _check_ranges(model.predict(), n2, m)
        if whatif is not None:
            _check_ranges(model.predict(whatif), n2, m)
        assert model.to_bytes() == blob
        if fb is not None:
            model.feedback(*fb)
        model.act(actions)
        _check_ranges(model.predict(), n2, m)
    restored = Cartographer.from_bytes(model.to_bytes())
    _assert_same_predictions(restored.predict(), model.predict())


@settings(max_examples=60, deadline=None)
@given(st.integers(0, M - 1), st.sampled_from([NAN, INF, -INF, -1e-9, 1.0 + 1e-9, 7.0, -3.0]))
def test_any_single_bad_sensor_value_is_rejected_without_a_trace(index, bad):
    model = _trained()
    blob = model.to_bytes()
    sensors = [0.5] * M
    sensors[index] = bad
    with pytest.raises(InvalidError) as info:
        model.observe(sensors, [1.0, 1.0])
    assert "sensors" in str(info.value)
    assert model.to_bytes() == blob


# -- blobs that pass the checksum but lie ------------------------------------------------
#
# A CRC catches accidents, not a crafted or buggy writer: every field must still be
# validated on load (issue 4: "loading validates every field").  These re-seal tampered
# blobs following the layout documented in ``Cartographer.to_bytes`` (magic, u16 version,
# u32 header length, msgpack header listing [name, dtype, shape, nbytes] per array, the
# raw arrays in that order, u32 CRC-32).


def _unpack(blob):
    import struct

    import msgpack

    magic, version, hlen = struct.unpack_from("<8sHI", blob, 0)
    header = msgpack.unpackb(blob[14 : 14 + hlen], raw=False)
    arrays, off = {}, 14 + hlen
    for name, dtype, shape, nbytes in header["arrays"]:
        arrays[name] = (
            np.frombuffer(blob, dtype=dtype, count=nbytes // np.dtype(dtype).itemsize, offset=off)
            .reshape(shape)
            .copy()
        )
        off += nbytes
    return magic, version, header, arrays


def _pack(magic, version, header, arrays):
    import struct
    import zlib

    import msgpack

    header = dict(header)
    header["arrays"] = [[n, a.dtype.str, list(a.shape), int(a.nbytes)] for n, a in arrays.items()]
    hb = msgpack.packb(header, use_bin_type=True)
    body = (
        struct.pack("<8sHI", magic, version, len(hb))
        + hb
        + b"".join(np.ascontiguousarray(a).tobytes() for a in arrays.values())
    )
    return body + struct.pack("<I", zlib.crc32(body))


def _tampered(edit):
    magic, version, header, arrays = _unpack(_trained("paper", seed=3, steps=8).to_bytes())
    edit(header, arrays)
    return _pack(magic, version, header, arrays)


def test_the_tamper_helpers_round_trip():
    blob = _trained("paper", seed=3, steps=8).to_bytes()
    assert _pack(*_unpack(blob)) == blob


def _set(d, key, value):
    d[key] = value


def _poke(name, index, value):
    def edit(header, arrays):
        arrays[name].flat[index] = value

    return edit


TAMPERS = {
    "dims_larger_than_the_arrays": lambda h, a: _set(h, "dims", [M + 1, N, K]),
    "dims_absurdly_large": lambda h, a: _set(h, "dims", [10**9, 1000, 1]),
    "dims_negative": lambda h, a: _set(h, "dims", [-M, N, K]),
    "params_out_of_range": lambda h, a: _set(h, "params", {**h["params"], "trace_memory": 2.0}),
    "params_unknown_key": lambda h, a: _set(h, "params", {**h["params"], "bogus": 1}),
    "steps_negative": lambda h, a: _set(h, "steps", -1),
    "steps_not_a_number": lambda h, a: _set(h, "steps", "many"),
    "array_missing": lambda h, a: a.pop("occ"),
    "occ_nan": _poke("occ", 0, np.nan),
    "occ_negative": _poke("occ", 1, -1.0),
    "q_inf": _poke("q", 0, np.inf),
    "feature_trace_above_one": _poke("f", 0, 1.5),
    "trace_index_out_of_range": _poke("xa", -1, 10**6),
    "transition_value_nan": _poke("t_vals", 0, np.nan),
    "transition_column_out_of_range": _poke("t_cols", 0, M + 5),
}


@pytest.mark.parametrize("name", list(TAMPERS))
def test_a_resealed_blob_with_a_bad_field_is_rejected(name):
    blob = _tampered(TAMPERS[name])
    with pytest.raises(SnapshotError):
        Cartographer.from_bytes(blob)


# -- memory ---------------------------------------------------------------------------------


def test_memory_grows_with_co_activations_not_with_m_squared():
    # M = 20,000, N = 4: a dense M x (N+2) x M array would be 19 GB.  A few one-hot steps
    # must cost O(M (N+2)) for the per-pair arrays plus what was actually co-activated.
    import tracemalloc

    m, n = 20_000, 4
    tracemalloc.start()
    try:
        model = Cartographer(m, n, 2)
        rng = np.random.default_rng(1)
        for _ in range(30):
            s = np.zeros(m)
            s[rng.choice(m, size=5, replace=False)] = 1.0
            model.observe(s, [1.0, None])
            model.predict()
            model.act([1, 0, 0, 0])
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    per_pair = m * (n + 2) * 8  # one float64 per feature-action pair
    assert model.nbytes < 16 * per_pair, model.nbytes  # ~7 today; dense would be ~20,000
    assert peak < 40 * per_pair, f"peak {peak / 2**20:.0f} MB while learning"
    blob = model.to_bytes()
    assert len(blob) < 16 * per_pair
