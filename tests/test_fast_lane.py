"""The fast lane of step batches (``fnc_service.daemon.fastlane``, SPEC 3.4).

A batch of plain messages is read whole by a compiled scanner and applied with one
journal write and one model call per history block; anything else goes to the general
path, which judges each message as if it came alone. These tests hold the two paths to
the same result: model bytes, counters, stream state, journal bytes, the traces kept for
late rewards and the records handed to a follower; they check that everything the lane
must leave alone changes nothing when offered to it, that byte-level mutations of a
plain batch never make the lane accept what the general path judges otherwise, and,
through a real daemon, that batches take the lane and survive a restart.
"""

from __future__ import annotations

import struct
import urllib.request
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zenoh
from support.daemon import free_port, start_daemon
from support.wire import Events, admin, info, step_publisher, wait_until

from fnc_service.daemon import fastlane
from fnc_service.daemon.config import InstanceSpec
from fnc_service.daemon.export import model_sha256
from fnc_service.daemon.instance import Instance
from fnc_service.daemon.service import BATCH_GROUP, _screen
from fnc_service.model import kernels
from fnc_service.storage.store import InstanceStore
from protocol import codec, keys, messages
from protocol.errors import InvalidError, StorageError


def test_the_fast_lane_has_its_compiled_scanner():
    # Every other test here would pass vacuously on the general path alone.
    assert kernels.wire_table() is not None


# ---------------------------------------------------------------- encodings
def _pack_number(v: float | int | None, style: int) -> bytes:
    """One number in one of the encodings a msgpack writer may choose."""
    if v is None:
        return b"\xc0"
    if isinstance(v, int):
        if style == 1 and 0 <= v < 256:
            return b"\xcc" + bytes((v,))
        if style == 2 and -(2**15) <= v < 2**15:
            return b"\xd1" + struct.pack(">h", v)
        if style == 3 and 0 <= v < 2**32:
            return b"\xce" + struct.pack(">I", v)
        return msgpack.packb(v)
    if style == 1 and float(np.float32(v)) == v:
        return b"\xca" + struct.pack(">f", v)
    if style == 2 and v == int(v) and abs(v) < 2**31:
        return msgpack.packb(int(v))  # an int where a float goes
    return b"\xcb" + struct.pack(">d", v)


def _pack_array(values: list, style: int) -> bytes:
    head = (
        bytes((0x90 | len(values),))
        if len(values) < 16 and style != 3
        else (b"\xdc" + struct.pack(">H", len(values)))
    )
    return head + b"".join(_pack_number(v, style) for v in values)


def _pack_message(msg: dict, rng: np.random.Generator) -> bytes:
    """``msg`` (a step map) in a random but valid encoding: key order, number and array
    encodings, the writer as fixstr or str8."""
    fields = list(msg.items())
    rng.shuffle(fields)
    out = bytes((0x80 | len(fields),))
    for key, value in fields:
        out += msgpack.packb(key)
        style = int(rng.integers(0, 4))
        if key in ("seq", "n"):
            out += _pack_number(value, style)
        elif key == "writer":
            raw = value.encode()
            out += (b"\xd9" + bytes((len(raw),)) if style == 1 else bytes((0xA0 | len(raw),))) + raw
        elif isinstance(value, list):
            out += _pack_array(value, style)
        else:
            out += msgpack.packb(value)
    assert msgpack.unpackb(out) == msg
    return out


def _plain_messages(
    rng: np.random.Generator, count: int, m: int, n: int, k: int, *, writer: str | None, seq0=0
) -> list[dict]:
    out = []
    seq = seq0
    for i in range(count):
        sensors = rng.random(m).round(int(rng.integers(1, 6)))
        sensors[rng.random(m) < 0.3] = 0.0
        if rng.random() < 0.2:
            sensors = (rng.random(m) < 0.5).astype(int)  # ints 0/1
        rewards = [None if rng.random() < 0.3 else round(float(rng.normal()), 3) for _ in range(k)]
        if k and rng.random() < 0.1:
            rewards[0] = int(rng.integers(-5, 5))
        actions = [int(v) for v in rng.random(n) < 0.4]
        msg: dict = {"seq": seq, "sensors": sensors.tolist(), "actions": actions}
        if rng.random() < 0.8:
            msg["rewards"] = rewards
        if writer is not None:
            msg["writer"], msg["n"] = writer, i
        out.append(msg)
        seq += int(rng.integers(1, 3))
    return out


def _batch(parts: list[bytes]) -> bytes:
    return codec.batch_payload(parts)


# ---------------------------------------------------------------- two paths
def general(inst: Instance, raw: bytes, max_steps: int = 1024) -> None:
    """What the service's step callback does with a payload off the fast lane
    (``Service._step`` and ``_step_batch``), minus its events."""
    try:
        obj = codec.decode_map(raw, max_bytes=1 << 24)
        if messages.BATCH_FIELD not in obj:
            inst.apply_one(obj, raw, None)
            return
        items = messages.parse_batch(obj, max_steps)
        raws = codec.map_items_raw(raw, messages.BATCH_FIELD)
    except InvalidError:
        inst.count("rejected")
        return
    group = [(m, r, _screen(m, r)) for m, r in zip(items, raws, strict=True)]
    index = 0
    while index < len(group):
        if inst.groups_batches():
            inst.apply_batch(group[index : index + BATCH_GROUP])
            index += BATCH_GROUP
        else:
            inst.apply_one(*group[index])
            index += 1


def fast_or_general(inst: Instance, raw: bytes, max_steps: int = 1024) -> int:
    taken = inst.apply_plain_batch(raw, max_steps)
    if not taken:
        general(inst, raw, max_steps)
    return taken


def _new(tmp: Path, name: str, m=16, n=4, k=2, **params) -> Instance:
    spec = InstanceSpec(name=name, n_features=m, n_actions=n, n_rewards=k, params=params)
    return Instance.create(spec, store=InstanceStore(tmp / name))


def _journal(inst: Instance) -> list[bytes]:
    assert inst.store is not None
    return [p.read_bytes() for p in sorted(Path(inst.store.directory).glob("*.fncj"))]


def _state(inst: Instance) -> tuple:
    with inst.lock:
        return (
            inst.model.to_bytes(),
            dict(inst.counters),
            inst.last_seq,
            inst.pending,
            inst.writer,
            inst.next_n,
            inst.hole,
            inst.storage_error,
            len(inst.history),
            inst.history.newest(),
        )


def _same(a: Instance, b: Instance, seqs: list[int]) -> None:
    assert _state(a) == _state(b)
    assert _journal(a) == _journal(b)
    for seq in seqs:
        if seq in b.history:
            ra, rb = a.history.trace_at(seq), b.history.trace_at(seq)
            assert np.array_equal(ra[0], rb[0]) and np.array_equal(ra[1], rb[1]), seq
        else:
            assert seq not in a.history


@pytest.mark.parametrize(
    "m,n,k,params,writer",
    [
        (16, 4, 2, {}, "agent-1"),
        (16, 4, 2, {}, None),
        (5, 2, 1, {"trace_floor": 0.0, "feature_memory": 0.0}, "w"),
        (12, 3, 3, {"reward_boost": True, "transition_threshold": 0.2}, "w.x_y"),
    ],
)
def test_the_fast_lane_leaves_exactly_what_the_general_path_leaves(
    tmp_path, m, n, k, params, writer
):
    rng = np.random.default_rng(m * 7 + k)
    fast, slow = (
        _new(tmp_path, "fast", m, n, k, **params),
        _new(tmp_path, "slow", m, n, k, **params),
    )
    fast.replica_export()  # a follower's tap: it must get the same records
    slow.replica_export()
    msgs = _plain_messages(rng, 2500, m, n, k, writer=writer)
    parts = [_pack_message(x, rng) for x in msgs]
    i = taken = 0
    while i < len(parts):
        size = int(rng.integers(1, 300))
        raw = _batch(parts[i : i + size])
        taken += fast_or_general(fast, raw)
        general(slow, raw)
        i += size
    # all but a writer's first batch (its message 0 takes the instance over) took the lane
    assert taken >= len(parts) - 300
    assert fast.fast_lane_steps == taken and slow.fast_lane_steps == 0
    assert fast.counters["steps"] == len(parts) and fast.counters["rejected"] == 0
    _same(fast, slow, [x["seq"] for x in msgs[::37]] + [msgs[-1]["seq"]])
    tap_fast, tap_slow = fast.replica_take(), slow.replica_take()
    assert tap_fast is not None and tap_fast[0] and tap_fast == tap_slow
    # The journal replays to the same instance.
    fast.store.close()
    again, warnings = Instance.restore(InstanceStore(tmp_path / "fast"))
    assert not warnings
    assert _state(again)[:6] == _state(slow)[:6]
    again.store.close()
    slow.store.close()


def _one(seq: int, **over) -> dict:
    msg = {"seq": seq, "sensors": [0.5] * 16, "rewards": [1.0, None], "actions": [1, 0, 0, 0]}
    msg.update(over)
    return {k: v for k, v in msg.items() if v is not _DROP}


_DROP = object()


def _map(*pairs) -> bytes:
    out = bytes((0x80 | len(pairs),))
    for key, value in pairs:
        out += msgpack.packb(key) + msgpack.packb(value)
    return out


def _plain(seq: int, **over) -> bytes:
    return msgpack.packb(_one(seq, **over))


# Batches the fast lane must leave to the general path, for an instance whose last seq
# is 9, written by writer "w" with next_n 10.
_W = {"writer": "w"}
_LEFT = {
    "a bool sensor": [_plain(10, sensors=[True] + [0.5] * 15, n=10, **_W)],
    "a -0.0 sensor": [_plain(10, sensors=[-0.0] + [0.5] * 15, n=10, **_W)],
    "an end": [_plain(10, end=True, n=10, **_W)],
    "end false": [_plain(10, end=False, n=10, **_W)],
    "an unknown field": [_plain(10, extra=1, n=10, **_W)],
    "a key twice": [
        _map(("seq", 10), ("seq", 11), ("sensors", [0.5] * 16), ("actions", [1, 0, 0, 0]))
    ],
    "a sensor above 1": [_plain(10, sensors=[1.5] + [0.5] * 15, n=10, **_W)],
    "a NaN sensor": [_plain(10, sensors=[float("nan")] + [0.5] * 15, n=10, **_W)],
    "an infinite reward": [_plain(10, rewards=[float("inf"), None], n=10, **_W)],
    "a reward past 1e100": [_plain(10, rewards=[1e101, None], n=10, **_W)],
    "a 64-bit int reward": [_plain(10, rewards=[2**40, None], n=10, **_W)],
    "an action of 2": [_plain(10, actions=[2, 0, 0, 0], n=10, **_W)],
    "a bool action": [_plain(10, actions=[True, 0, 0, 0], n=10, **_W)],
    "too few sensors": [_plain(10, sensors=[0.5] * 15, n=10, **_W)],
    "too many rewards": [_plain(10, rewards=[1.0, None, 2.0], n=10, **_W)],
    "no actions": [_plain(10, actions=_DROP, n=10, **_W)],
    "no sensors": [_plain(9, sensors=_DROP, rewards=_DROP, n=10, **_W)],
    "a float seq": [_plain(10.0, n=10, **_W)],  # type: ignore[arg-type]
    "a seq past int64": [_plain(2**64 - 1, n=10, **_W)],
    "a negative seq": [_plain(-1, n=10, **_W)],
    "a seq already seen": [_plain(9, n=10, **_W)],
    "seqs out of order": [_plain(12, n=10, **_W), _plain(11, n=11, **_W)],
    "a repeated seq": [_plain(10, n=10, **_W), _plain(10, n=11, **_W)],
    "a stream gap": [_plain(10, n=11, **_W)],
    "a stream resend": [_plain(10, n=9, **_W)],
    "numbers out of order": [_plain(10, n=10, **_W), _plain(11, n=12, **_W)],
    "another writer": [_plain(10, writer="v", n=0)],
    "a writer without n": [_plain(10, **_W)],
    "n without a writer": [_plain(10, n=10)],
    "a bad writer id": [_plain(10, writer="w!", n=10)],
    "two writers": [_plain(10, n=10, **_W), _plain(11, writer="v", n=11)],
    "writer then none": [_plain(10, n=10, **_W), _plain(11)],
    "a string sensor": [_plain(10, sensors=["0.5"] + [0.5] * 15, n=10, **_W)],
    "a list instead of a message": [msgpack.packb([1, 2, 3])],
}


def _left_payloads() -> dict[str, bytes]:
    out = {name: _batch(parts) for name, parts in _LEFT.items()}
    good = _batch([_plain(10, n=10, **_W), _plain(11, n=11, **_W)])
    out["a byte after the list"] = good + b"\x00"
    out["a truncated batch"] = good[:-3]
    out["more messages than max_steps"] = _batch([_plain(10 + i, n=10 + i, **_W) for i in range(9)])
    out["a batch of none"] = _batch([])
    out["another map key"] = msgpack.packb({"steps": [], "x": 1})
    return out


@pytest.mark.parametrize("case", sorted(_left_payloads()))
def test_what_the_fast_lane_leaves_alone_changes_nothing_there(tmp_path, case):
    inst = _new(tmp_path, "a")
    general(inst, _batch([_plain(s, n=s, **_W) for s in range(10)]))
    assert (inst.last_seq, inst.writer, inst.next_n) == (9, "w", 10)
    before, journal = _state(inst), _journal(inst)
    assert inst.apply_plain_batch(_left_payloads()[case], 8) == 0
    assert _state(inst) == before and _journal(inst) == journal
    inst.store.close()


def test_an_instance_that_is_not_in_its_plain_state_is_left_to_the_general_path(tmp_path):
    plain = _batch([_plain(20, n=20, **_W), _plain(21, n=21, **_W)])
    # an observation waiting for its actions: the next one completes it first
    inst = _new(tmp_path, "pending")
    general(inst, _batch([_plain(s, n=s, **_W) for s in range(19)]))
    general(inst, _batch([_plain(19, n=19, actions=_DROP, **_W)]))
    before = _state(inst)
    assert inst.pending and inst.apply_plain_batch(plain, 1024) == 0 and _state(inst) == before
    inst.store.close()
    # a sparse model (its budget check needs the model of each step)
    sparse = _new(tmp_path, "sparse", storage="sparse")
    general(sparse, _batch([_plain(s, n=s, **_W) for s in range(20)]))
    assert sparse.apply_plain_batch(plain, 1024) == 0
    sparse.store.close()
    # a journal that cannot be written: nothing applied, the storage error kept
    broken = _new(tmp_path, "broken")
    general(broken, _batch([_plain(s, n=s, **_W) for s in range(20)]))
    before = _state(broken)[:7]

    def refuse(*args, **kwargs):
        raise StorageError("disk full (test)")

    broken.store.append_steps_framed = refuse  # type: ignore[method-assign]
    assert broken.apply_plain_batch(plain, 1024) == 0
    assert _state(broken)[:7] == before and broken.storage_error == "disk full (test)"
    assert broken.apply_plain_batch(plain, 1024) == 0  # and none while it lasts
    broken.store.close()


def test_byte_mutations_of_a_plain_batch_never_get_past_the_general_paths_judgement(tmp_path):
    """Each trial mutates a few bytes of a plain batch. Where the fast lane takes the
    result, a twin judged on the general path must end in the same state; where it
    does not, nothing may have changed."""
    rng = np.random.default_rng(11)
    fast, slow = _new(tmp_path, "fast"), _new(tmp_path, "slow")
    seq = 0
    taken = 0
    for trial in range(400):
        msgs = _plain_messages(rng, int(rng.integers(1, 6)), 16, 4, 2, writer=None, seq0=seq)
        seq = msgs[-1]["seq"] + 1
        raw = bytearray(_batch([_pack_message(x, rng) for x in msgs]))
        for _ in range(int(rng.integers(1, 4))):
            at = int(rng.integers(0, len(raw)))
            raw[at] = int(rng.integers(0, 256)) if rng.random() < 0.7 else raw[at] ^ 1
        payload = bytes(raw)
        before = _state(fast)
        got = fast.apply_plain_batch(payload, 1024)
        if got:
            taken += 1
            general(slow, payload)
        else:
            assert _state(fast) == before, trial
            general(fast, payload)
            general(slow, payload)
        assert _state(fast) == _state(slow), trial
    assert _journal(fast) == _journal(slow)
    assert 0 < taken < 400  # mutations both inside numbers (still plain) and in structure
    fast.store.close()
    slow.store.close()


def test_scanning_is_all_or_nothing_for_every_cut_of_a_batch():
    parts = [_plain(s, writer="w", n=s) for s in range(5)]
    raw = _batch(parts)
    assert fastlane.scan(raw, 16, 4, 2, 1024) is not None
    for cut in range(len(raw)):
        assert fastlane.scan(raw[:cut], 16, 4, 2, 1024) is None, cut
    assert fastlane.scan(raw, 16, 4, 3, 1024) is None  # other dimensions
    assert fastlane.scan(raw, 16, 4, 2, 4) is None  # over max_steps


# ---------------------------------------------------------------- the daemon
def _scrape(port: int) -> str:
    with urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=5) as r:
        return r.read().decode()


def test_plain_batches_take_the_fast_lane_in_the_daemon_and_survive_a_restart(tmp_path):
    port = free_port()
    d = start_daemon(tmp_path / "data", extra_args=["--metrics", f"127.0.0.1:{port}"])
    try:
        rng = np.random.default_rng(5)
        msgs = _plain_messages(rng, 3000, 16, 4, 2, writer="agent")
        parts = [msgpack.packb(x) for x in msgs]
        with zenoh.open(d.client_config()) as s:
            for name in ("one", "batched"):
                admin(s, "test", "create", name=name, n_features=16, n_actions=4, n_rewards=2)
            one, batched = step_publisher(s, "one"), step_publisher(s, "batched")
            for p in parts:
                one.put(p)
            for i in range(0, len(parts), 256):
                batched.put(_batch(parts[i : i + 256]))
            for name in ("one", "batched"):
                wait_until(lambda n=name: info(s, n)["seq"] == msgs[-1]["seq"], what=name)
            a, b = info(s, "one"), info(s, "batched")
            for field in ("seq", "pending", "counters", "writer", "next_n"):
                assert a[field] == b[field], field
            sums = {
                n: admin(s, "test", "checksum", name=n)["model_sha256"] for n in ("one", "batched")
            }
            # both as the message-by-message path leaves them, one message at a time
            twin = _new(tmp_path, "twin")
            for p in parts:
                general(twin, p)
            assert sums["one"] == sums["batched"] == model_sha256(twin.model.to_bytes())
            twin.store.close()
            text = _scrape(port)
            lane = {
                line.split("{")[1].split("}")[0]: float(line.rsplit(" ", 1)[1])
                for line in text.splitlines()
                if line.startswith("fnc_fast_lane_steps_total{")
            }
            # the first batch took the instance over for writer "agent": general path
            assert lane['instance="batched"'] == len(parts) - 256
            # Single messages that queue up behind each other are judged together on the
            # lane too (a flood from one client always outruns the message-by-message
            # path); they left the same state as the batches, checked above.
            assert 0 < lane['instance="one"'] <= len(parts) - 1
        d.restart()
        with zenoh.open(d.client_config()) as s:
            after = admin(s, "test", "checksum", name="batched")["model_sha256"]
            assert after == sums["batched"]
            assert info(s, "batched")["next_n"] == len(parts)
    finally:
        d.stop()


def test_a_bad_message_in_a_batch_is_still_named_alone(tmp_path):
    d = start_daemon(tmp_path / "data")
    try:
        with zenoh.open(d.client_config()) as s:
            admin(s, "test", "create", name="a", n_features=16, n_actions=4, n_rewards=2)
            pub = step_publisher(s, "a")
            pub.put(_batch([_plain(i) for i in range(10)]))  # plain, no writer
            wait_until(lambda: info(s, "a")["seq"] == 9, what="first batch")
            with Events(s, keys.events("a")) as ev:
                bad = [_plain(10), _plain(11, sensors=[2.0] * 16), _plain(12)]
                pub.put(_batch(bad))
                got = ev.wait_for(lambda e: e["kind"] == "rejected")
            assert got["seq"] == 11 and got["index"] == 1 and "sensors" in got["reason"]
            wait_until(lambda: info(s, "a")["seq"] == 12, what="the rest applied")
            assert info(s, "a")["counters"]["rejected"] == 1
    finally:
        d.stop()


def test_a_copy_catches_up_on_the_fast_lane_with_the_same_result(tmp_path):
    """A follower (or a move's target) journals and applies the records the primary
    journalled (``Instance.catch_up``); a list of records that are all plain step
    records takes the fast lane there too, and leaves what the record-by-record replay
    leaves (a twin whose lane is shut); a list with any other record is replayed."""
    rng = np.random.default_rng(21)
    primary = _new(tmp_path, "primary")
    fast, replayed = _new(tmp_path, "copy"), _new(tmp_path, "replayed")
    replayed.apply_plain_batch = lambda raw, max_steps: 0  # type: ignore[method-assign]
    primary.replica_export()
    msgs = _plain_messages(rng, 1500, 16, 4, 2, writer="w")
    parts = [msgpack.packb(x) for x in msgs]
    for i in range(0, len(parts), 200):
        fast_or_general(primary, _batch(parts[i : i + 200]))
        if i == 600:  # a reward among the step records: that list is replayed
            primary.feedback(messages.parse_reward({"channel": 0, "value": 1.0}))
        taken = primary.replica_take()
        assert taken is not None
        for copy in (fast, replayed):
            copy.catch_up(taken[0])
    assert fast.fast_lane_steps >= len(parts) - 400 and replayed.fast_lane_steps == 0
    assert _state(fast) == _state(replayed)
    assert _state(fast)[:6] == _state(primary)[:6]
    assert _journal(fast) == _journal(replayed)
    for c in (primary, fast, replayed):
        c.store.close()
