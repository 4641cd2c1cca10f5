"""The instance layer without Zenoh: step state machine, fast validation, replay identity."""

from __future__ import annotations

import math

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fnc_service.daemon.config import InstanceSpec
from fnc_service.daemon.instance import Instance
from fnc_service.model import Cartographer
from fnc_service.storage.store import InstanceStore
from protocol import codec, messages
from protocol.errors import InvalidError
from protocol.messages import _check_step, _check_step_fast, _parse_step, _parse_step_fast

M, N, K = 4, 2, 2

_odd = st.sampled_from(
    [
        0,
        1,
        0.5,
        -0.0,
        1.5,
        -1,
        math.nan,
        math.inf,
        -math.inf,
        True,
        False,
        "1",
        None,
        [0.1],
        2**70,
        1e-300,
    ]
)
_unit = st.floats(0, 1) | st.integers(0, 1)


def _vec(elem, n):
    return st.lists(elem, min_size=max(0, n - 1), max_size=n + 1)


@settings(max_examples=400, deadline=None)
@given(
    sensors=st.none() | _vec(_unit | _odd, M),
    rewards=st.none() | _vec(st.floats(allow_nan=True) | st.none() | _odd, K),
    actions=st.none() | _vec(st.integers(0, 1) | _odd, N),
)
def test_fast_validation_accepts_exactly_what_check_step_accepts(sensors, rewards, actions):
    step = messages.Step(3, sensors, rewards if sensors is not None else None, actions)
    try:
        ref = _check_step(step, M, N, K)
    except InvalidError:
        ref = None
    fast = _check_step_fast(step, M, N, K)
    if fast is None:
        return  # check_step decides (and names the error)
    assert ref is not None, "the fast path accepted what check_step refuses"
    for field in ("sensors", "actions"):
        a, b = getattr(fast, field), getattr(ref, field)
        assert (a is None) == (b is None)
        if a is not None:
            assert a.dtype == b.dtype and np.array_equal(a, b)
    assert fast.rewards == ref.rewards
    if fast.reward_values is not None:
        assert fast.reward_values.tobytes() == ref.reward_values.tobytes()
        assert np.array_equal(fast.reward_present, ref.reward_present)


def _inst(**kw) -> Instance:
    return Instance(
        InstanceSpec(name="a", n_features=M, n_actions=N, n_rewards=K),
        Cartographer(n_features=M, n_actions=N, n_rewards=K),
        **kw,
    )


def _step(seq, sensors=None, rewards=None, actions=None) -> messages.Step:
    return messages.parse_step(messages.step_to_wire(seq, sensors, rewards, actions))


def test_state_machine_of_observe_act_duplicates_and_completion():
    inst = _inst()
    with pytest.raises(InvalidError, match="no step observed"):
        inst.apply_step(_step(0, actions=[1, 0]))
    assert inst.apply_step(_step(5, [0.1] * M, [1.0, None])) == "applied"
    assert inst.pending and inst.last_seq == 5
    with pytest.raises(InvalidError, match="last observed is 5"):
        inst.apply_step(_step(6, actions=[1, 0]))
    assert inst.apply_step(_step(5, actions=[1, 0])) == "applied"
    assert not inst.pending
    assert inst.apply_step(_step(5, actions=[0, 1])) == "duplicate"  # already completed
    assert inst.apply_step(_step(4, [0.2] * M)) == "duplicate"
    assert inst.apply_step(_step(5, [0.2] * M)) == "duplicate"
    assert inst.apply_step(_step(9, [0.3] * M)) == "applied"  # seqs may skip
    assert inst.apply_step(_step(10, [0.4] * M, actions=[1, 1])) == "applied"  # auto-completes 9
    c = inst.counters
    assert (c["steps"], c["actions"], c["auto_completed"], c["duplicates"], c["rejected"]) == (
        3,
        2,
        1,
        3,
        2,
    )
    ref = Cartographer(n_features=M, n_actions=N, n_rewards=K)
    ref.observe([0.1] * M, [1.0, None])
    ref.act([1, 0])
    ref.observe([0.3] * M, None)
    ref.act([0, 0])
    ref.observe([0.4] * M, None)
    ref.act([1, 1])
    assert inst.model.to_bytes() == ref.to_bytes()


def test_a_rejected_message_changes_nothing():
    inst = _inst()
    inst.apply_step(_step(0, [0.5] * M, [1.0, 2.0], [1, 0]))
    before = inst.model.to_bytes()
    for bad in (
        {"seq": 1, "sensors": [0.5] * M, "actions": [1, 2]},  # bad actions
        {"seq": 1, "sensors": [0.5] * (M + 1)},
        {"seq": 1, "sensors": [0.5] * M, "rewards": [math.nan, 0]},
    ):
        with pytest.raises(InvalidError):
            inst.apply_step(messages.parse_step(bad))
    assert inst.model.to_bytes() == before
    assert inst.last_seq == 0 and inst.counters["rejected"] == 3


def test_restore_replays_the_journal_bit_identically(tmp_path):
    rng = np.random.default_rng(0)
    spec = InstanceSpec(
        name="a", n_features=M, n_actions=N, n_rewards=K, reward_names=["task", "human"]
    )
    inst = Instance.create(spec, store=InstanceStore(tmp_path / "a"))
    for seq in range(300):
        s = rng.random(M).round(3)
        r = [float(rng.normal()), None]
        a = (rng.random(N) < 0.5).astype(int)
        if seq % 3 == 0:
            inst.apply_step(_step(seq, s, r))  # observe ...
            inst.apply_step(_step(seq, actions=a))  # ... then act
        elif seq % 3 == 1:
            inst.apply_step(_step(seq, s, r, a))
        else:
            inst.apply_step(_step(seq, s, r))  # completed by the next one
        if seq % 50 == 7:
            inst.feedback(messages.parse_reward({"channel": "human", "value": 2.0}))
        if seq == 150:
            inst.snapshot()  # replay starts after it
    blob, counters, meta = inst.model.to_bytes(), dict(inst.counters), inst.meta()
    inst.store.close()
    back, warnings = Instance.restore(InstanceStore(tmp_path / "a"))
    assert warnings == []
    assert back.model.to_bytes() == blob
    assert back.counters == counters
    assert (back.last_seq, back.pending) == (meta["last_seq"], meta["pending"])
    assert back.channel_names == ["task", "human"]
    back.store.close()


def _map16(obj: dict) -> bytes:
    """``obj`` encoded with a map16 header (legal msgpack some encoders write for small
    maps): not the fixmap the journal extends in place."""
    body = b"".join(msgpack.packb(k) + msgpack.packb(v) for k, v in obj.items())
    return b"\xde" + len(obj).to_bytes(2, "big") + body


def test_steps_journalled_as_received_replay_like_encoded_ones(tmp_path):
    """The step intake journals a message's own bytes: every encoding a client may use
    (nil fields, float32 values, a stream, episode ends, a map16 header, a repeated key)
    restores to the model the in-memory instance has, and to the model of an instance
    that journals the parsed step instead."""
    rng = np.random.default_rng(3)
    spec = InstanceSpec(name="a", n_features=M, n_actions=N, n_rewards=K)
    raw_inst = Instance.create(spec, store=InstanceStore(tmp_path / "raw"))
    ref_inst = Instance.create(spec, store=InstanceStore(tmp_path / "ref"))
    for seq in range(200):
        s = rng.random(M).round(3).tolist()
        wire = {"seq": seq, "sensors": s, "rewards": [float(rng.normal()), None]}
        wire["actions"] = [int(v) for v in rng.random(N) < 0.5]
        wire["writer"], wire["n"] = "w1", seq
        kind = seq % 6
        if kind == 1:
            wire["rewards"] = None  # nil: the field left out
        if kind == 2:
            wire["end"] = seq % 4 == 0
        if kind == 3:
            raw = msgpack.packb(wire, use_single_float=True)  # float32 on the wire
        elif kind == 4:
            raw = _map16(wire)
        elif kind == 5:
            head = bytes((0x80 | (len(wire) + 1),))  # "n" twice: the last one counts
            raw = head + msgpack.packb(wire)[1:] + msgpack.packb("n") + msgpack.packb(seq)
        else:
            raw = msgpack.packb(wire)
        obj = codec.decode_map(raw)
        assert raw_inst.apply_message(obj, raw) in ("applied", "takeover")
        ref_inst.apply_step(messages.parse_step(obj))
    assert raw_inst.model.to_bytes() == ref_inst.model.to_bytes()
    blob, counters = raw_inst.model.to_bytes(), dict(raw_inst.counters)
    for inst in (raw_inst, ref_inst):
        inst.store.close()
    for name in ("raw", "ref"):
        back, warnings = Instance.restore(InstanceStore(tmp_path / name))
        assert warnings == []
        assert back.model.to_bytes() == blob and back.counters == counters, name
        assert (back.writer, back.next_n) == ("w1", 200)
        back.store.close()
    journal = b"".join(f.read_bytes() for f in sorted((tmp_path / "raw").glob("journal-*")))
    assert msgpack.packb(wire)[1:] in journal  # the last message, verbatim after "t"


@pytest.mark.parametrize(
    "field, value",
    [
        ("last_seq", -1),
        ("last_seq", "7"),
        ("pending", 1),
        ("counters", {"steps": -2}),
        ("counters", [1]),
        ("version", 99),
        ("spec", {"name": "../x"}),
    ],
)
def test_restore_validates_every_meta_field(tmp_path, field, value):
    from protocol.errors import SnapshotError

    inst = Instance.create(
        InstanceSpec(name="a", n_features=M, n_actions=N, n_rewards=K),
        store=InstanceStore(tmp_path / "a"),
    )
    inst.apply_step(_step(0, [0.5] * M, [1.0, None]))
    meta = {**inst.meta(), field: value}
    inst.store.save_snapshot(inst.model.to_bytes(), seq=0, meta=meta)
    inst.store.close()
    with pytest.raises(SnapshotError, match=field):
        Instance.restore(InstanceStore(tmp_path / "a"))


@settings(max_examples=300, deadline=None)
@given(
    obj=st.dictionaries(
        st.sampled_from(["seq", "sensors", "rewards", "actions", "end", "extra"]),
        st.none()
        | st.integers(-2, 2**64)
        | st.booleans()
        | st.floats()
        | st.text(max_size=2)
        | st.lists(st.floats(0, 1) | st.integers(0, 1) | st.none(), min_size=1, max_size=4),
    )
)
def test_the_fast_path_accepts_only_what_parse_and_check_step_accept(obj):
    raw = _parse_step_fast(obj)
    fast = None if raw is None else _check_step_fast(raw, 3, 2, 1)
    if fast is None:
        return  # the full parse / check decide
    parsed = _parse_step(obj)  # must not raise
    assert parsed == raw
    ref = _check_step(parsed, 3, 2, 1)  # must not raise
    assert raw.seq == ref.seq == fast.seq and raw.end == ref.end
    assert fast.rewards == ref.rewards
    for field in ("sensors", "actions"):
        a, b = getattr(fast, field), getattr(ref, field)
        assert (a is None) == (b is None)
        assert a is None or np.array_equal(a, b)


def test_the_fast_path_takes_the_usual_messages():
    for obj in (
        {"seq": 3, "sensors": [0.5, 1, 0], "rewards": [None], "actions": [1, 0]},
        {"seq": 4, "sensors": [0.0, 0.25, 1.0]},
        {"seq": 4, "actions": [0, 1.0]},
        {"seq": 5, "sensors": [0.0, 0.25, 1.0], "end": True},
    ):
        raw = _parse_step_fast(obj)
        assert raw is not None and _check_step_fast(raw, 3, 2, 1) is not None, obj
