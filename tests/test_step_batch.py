"""Step batches (SPEC 3.4, revision 1.5): ``{"steps": [step, ...]}`` on the step key.

Each message of a batch is judged and applied exactly as if it had come alone, in
order: the same model (checksum), counters and events as the same messages sent one by
one, through a real daemon; a malformed batch is refused whole and changes nothing; a
batch survives a restart (journal replay); ``AgentClient.step_batch`` sends recorded
steps that way.
"""

from __future__ import annotations

import time

import msgpack
import numpy as np
import pytest
import zenoh
from support.daemon import start_daemon
from support.tmpfs import small_tmpfs
from support.wire import Events, admin, info, step_publisher, wait_until

from clients import AdminClient, AgentClient
from clients.agent import BATCH_STEPS
from protocol import codec, keys
from protocol.errors import InvalidError
from protocol.messages import reward_to_wire, step_to_wire

M, N, K = 5, 3, 2


def _messages(seed: int, count: int) -> list[dict]:
    """A stream of step maps of writer ``w`` with every kind of verdict in it: full
    steps, observations completed later, episode ends, resends (duplicates), invalid
    messages (their stream number used up), a message that skips a number (a gap) and
    its resend."""
    rng = np.random.default_rng(seed)
    out: list[dict] = []
    seq = n = 0
    while len(out) < count:
        roll = rng.random()
        sensors = np.round(rng.random(M), 3).tolist()
        rewards = [None if rng.random() < 0.3 else float(np.round(rng.normal(), 3)), None]
        actions = [int(v) for v in rng.random(N) < 0.4]
        if roll < 0.5:
            msg = step_to_wire(seq, sensors, rewards, actions, writer="w", n=n)
        elif roll < 0.65:
            out.append(step_to_wire(seq, sensors, rewards, writer="w", n=n))
            n += 1
            msg = step_to_wire(seq, actions=actions, writer="w", n=n)
        elif roll < 0.72:
            msg = step_to_wire(seq, sensors, rewards, writer="w", n=n, end=True)
        elif roll < 0.8 and out:
            out.append(dict(out[int(rng.integers(len(out)))]))  # a resend: a duplicate
            continue
        elif roll < 0.88:
            bad = dict(step_to_wire(seq, sensors, None, actions, writer="w", n=n))
            bad["sensors"] = [*sensors[:-1], 1.5]
            out.append(bad)
            n += 1
            continue
        elif roll < 0.92:
            out.append(step_to_wire(seq + 1, sensors, writer="w", n=n + 1))  # skips n: gap
            continue
        else:
            msg = step_to_wire(seq, sensors, rewards, actions, writer="w", n=n)
            seq += int(rng.integers(1, 4))  # seqs may skip values
            msg["seq"] = seq
        out.append(msg)
        seq += 1
        n += 1
    return out


def _verdicts(events: list[dict]) -> list[tuple]:
    return [
        (e["kind"], e.get("code"), e.get("seq"), e.get("writer"), e.get("n"))
        for e in events
        if e["kind"] != "durable"
    ]


def _create(s: zenoh.Session, *names: str, params: dict | None = None) -> None:
    for name in names:
        admin(
            s,
            "test",
            "create",
            name=name,
            n_features=M,
            n_actions=N,
            n_rewards=K,
            params=params or {},
        )


def _same_state(s: zenoh.Session, a: str, b: str, fields=("writer", "next_n")) -> None:
    ia, ib = info(s, a), info(s, b)
    for field in ("seq", "pending", "counters", *fields):
        assert ia[field] == ib[field], field
    ca = admin(s, "test", "checksum", name=a)["model_sha256"]
    assert ca == admin(s, "test", "checksum", name=b)["model_sha256"]


@pytest.mark.parametrize("storage", ["dense", "sparse"])
def test_a_batch_is_judged_message_by_message_as_if_each_came_alone(tmp_path, storage):
    """Dense models are judged in groups with one journal write; sparse ones (whose
    budget check needs the model as it is) one message at a time. A reward waiting for
    a step of the stream (``at_seq``) is applied right after that step, as for single
    messages."""
    d = start_daemon(tmp_path / "data")
    try:
        with zenoh.open(d.client_config()) as s:
            _create(s, "one", "many", params={"storage": storage, "trace_memory": 0.5})
            msgs = _messages(1, 1500)
            raw = [codec.encode(m) for m in msgs]
            one, many = step_publisher(s, "one"), step_publisher(s, "many")
            rng = np.random.default_rng(2)
            late = next(m["seq"] for m in msgs[900:] if "actions" in m and "sensors" in m)
            for name in ("one", "many"):  # waits (up to max_wait_ms) for step `late`
                s.put(keys.reward(name), codec.encode(reward_to_wire(0, 5.0, at_seq=late)))
            time.sleep(0.3)  # both wait before the steps start (far ahead of step `late`)
            with Events(s, keys.events("one")) as ev1, Events(s, keys.events("many")) as ev2:
                for r in raw:
                    one.put(r)
                i = 0
                while i < len(raw):  # batches of 1 to 40 messages
                    size = int(rng.integers(1, 41))
                    many.put(codec.batch_payload(raw[i : i + size]))
                    i += size
                last = msgs[-1]
                for name in ("one", "many"):
                    wait_until(
                        lambda name=name: info(s, name)["next_n"] >= last["n"],
                        what=f"{name} caught up",
                    )
                wait_until(
                    lambda: info(s, "many")["counters"] == info(s, "one")["counters"],
                    what="same counters",
                )
                _same_state(s, "one", "many")
                got1, got2 = _verdicts(ev1.items), _verdicts(ev2.items)
            kinds = {v[0] for v in got1}
            assert {"rejected", "gap"} <= kinds, kinds  # the stream had them all
            assert got1 == got2
            counters = info(s, "one")["counters"]
            assert counters["feedback"] == 1  # the reward that waited for step `late`
            assert counters["duplicates"] > 0 and counters["episodes"] > 0
            assert counters["steps"] > 500
            # Each refused message of a batch says where it was in its batch.
            assert all(type(e.get("index")) is int for e in ev2.items if e["kind"] != "durable")
            assert not any("index" in e for e in ev1.items)

            # The journal replays batches to the same model.
            before = admin(s, "test", "checksum", name="many")["model_sha256"]
        d.restart()
        with zenoh.open(d.client_config()) as s:
            assert admin(s, "test", "checksum", name="many")["model_sha256"] == before
            _same_state(s, "one", "many")
    finally:
        d.stop()


def _raw_map(*pairs: tuple[str, object]) -> bytes:
    """A msgpack map written pair by pair (a key may repeat)."""
    out = bytes((0x80 | len(pairs),))
    for key, value in pairs:
        out += msgpack.packb(key) + msgpack.packb(value)
    return out


def test_malformed_batches_are_refused_whole_and_bad_messages_alone(tmp_path):
    config = tmp_path / "fnc.toml"
    config.write_text("[limits]\nmax_batch_steps = 8\n")
    d = start_daemon(tmp_path / "data", config_file=config)
    try:
        with zenoh.open(d.client_config()) as s:
            _create(s, "a")
            pub = step_publisher(s, "a")
            good = codec.encode(step_to_wire(0, [0.5] * M, [1.0, None], [1, 0, 0]))
            pub.put(good)
            wait_until(lambda: info(s, "a")["seq"] == 0, what="step 0")
            sha = admin(s, "test", "checksum", name="a")["model_sha256"]
            nxt = codec.encode(step_to_wire(1, [0.5] * M, [1.0, None], [1, 0, 0]))
            whole = {
                "a list": (codec.encode({"steps": {"seq": 1}}), "steps: expected a list"),
                "empty": (codec.encode({"steps": []}), "steps: expected 1 to 8 step messages"),
                "too many": (
                    codec.batch_payload([nxt] * 9),
                    "expected 1 to 8 step messages, got 9",
                ),
                "beside": (
                    codec.encode({"steps": [step_to_wire(1, [0.5] * M)], "seq": 1}),
                    "step batch: unknown field(s) ['seq']",
                ),
            }
            with Events(s, keys.events("a")) as ev:
                for what, (payload, reason) in whole.items():
                    pub.put(payload)
                    e = ev.wait_for(lambda e, reason=reason: reason in e["reason"], timeout=5)
                    assert e["kind"] == "rejected" and e["code"] == "invalid", what
                    assert "seq" not in e and "index" not in e, what
            assert admin(s, "test", "checksum", name="a")["model_sha256"] == sha
            assert info(s, "a")["seq"] == 0

            # Bad messages inside a good batch: refused alone, named by index; the others land.
            items = [
                codec.encode(7),  # not a map
                _raw_map(("seq", 1), ("seq", 2), ("sensors", [0.5] * M)),  # a repeated key
                codec.encode({"steps": [step_to_wire(1, [0.5] * M)]}),  # no nesting
                codec.encode(step_to_wire(1, [0.5] * M, [2e100, None])),  # reward bound
                nxt,
                codec.encode(step_to_wire(2, [0.25] * M, None, [0, 0, 1])),
            ]
            with Events(s, keys.events("a")) as ev:
                pub.put(codec.batch_payload(items))
                wait_until(lambda: info(s, "a")["seq"] == 2, what="the two good messages")
                wait_until(lambda: len(ev.of_kind("rejected")) == 4, what="4 refusals")
                refused = {e["index"]: e for e in ev.of_kind("rejected")}
            assert sorted(refused) == [0, 1, 2, 3]
            assert "payload: expected a msgpack map" in refused[0]["reason"]
            assert "'seq' appears more than once" in refused[1]["reason"]
            assert "unknown field(s) ['steps']" in refused[2]["reason"]
            assert "rewards[0]" in refused[3]["reason"] and refused[3]["seq"] == 1
            counters = info(s, "a")["counters"]
            assert counters["steps"] == 3 and counters["rejected"] == len(whole) + 4
            assert d.running
    finally:
        d.stop()


def test_agent_step_batch_sends_recorded_steps_like_step(tmp_path):
    d = start_daemon(tmp_path / "data")
    try:
        rng = np.random.default_rng(3)
        t = 700
        sensors = rng.random((t, M))
        rewards = [[float(v), None] if rng.random() < 0.7 else [None, None] for v in rng.random(t)]
        actions = (rng.random((t, N)) < 0.4).astype(int)
        ends = rng.random(t) < 0.05
        with AdminClient(connect=d.endpoint) as adm:
            for name in ("loop", "batch"):
                adm.create(name, n_features=M, n_actions=N, n_rewards=K)
        with AgentClient("loop", connect=d.endpoint) as agent:
            for i in range(t):
                agent.step(sensors[i], rewards[i], actions[i], end=bool(ends[i]))
            agent.flush()
        # A small outbox: the batch client must send what waits for room, not hold it.
        with AgentClient("batch", outbox=50, connect=d.endpoint) as agent:
            with pytest.raises(InvalidError, match=r"row 3: sensors\[1\]"):
                bad = sensors.copy()
                bad[3, 1] = 1.5
                agent.step_batch(bad, rewards, actions, ends=ends)
            with pytest.raises(InvalidError, match="actions: expected 700 rows"):
                agent.step_batch(sensors, rewards, actions[:-1], ends=ends)
            assert agent.next_seq == 0 and agent.unacknowledged == 0  # nothing sent
            seqs = agent.step_batch(sensors[:400], rewards[:400], actions[:400], ends=ends[:400])
            seqs += agent.step_batch(sensors[400:], rewards[400:], actions[400:], ends=ends[400:])
            assert seqs == list(range(t))
            agent.flush()
        with zenoh.open(d.client_config()) as s:
            _same_state(s, "loop", "batch", fields=("next_n",))  # two writers
    finally:
        d.stop()


def test_a_full_disk_mid_batch_leaves_a_hole_that_the_agent_fills(tmp_path):
    """The journal fails inside a batch: its first message that cannot be journalled is
    refused for storage, every later one is a gap naming it (SPEC 3.1), exactly as for
    single messages; the agent's outbox resends once the disk works again, and the model
    ends as if nothing had happened."""
    with small_tmpfs(tmp_path / "mnt", "512k") as mnt:
        d = start_daemon(tmp_path / "data", extra_args=["--data-dir", str(mnt / "data")])
        try:
            rng = np.random.default_rng(4)
            t = 600
            sensors, actions = rng.random((t, M)).round(3), (rng.random((t, N)) < 0.4).astype(int)
            rewards = [[float(v), None] for v in rng.random(t).round(3)]
            with AdminClient(connect=d.endpoint) as adm:
                for name in ("loop", "batch"):
                    adm.create(name, n_features=M, n_actions=N, n_rewards=K)
            with AgentClient("loop", connect=d.endpoint, outbox=0) as agent:
                for i in range(t):
                    agent.step(sensors[i], rewards[i], actions[i])
            with zenoh.open(d.client_config()) as s:
                wait_until(lambda: info(s, "loop")["seq"] == t - 1, what="loop applied")
                filler = mnt / "filler"
                with open(filler, "wb", buffering=0) as f:
                    try:
                        while True:
                            f.write(b"x" * 4096)
                    except OSError:
                        pass
                with (
                    Events(s, keys.events("batch")) as ev,
                    AgentClient("batch", connect=d.endpoint) as agent,
                ):
                    agent.step_batch(sensors, rewards, actions)
                    refused = ev.wait_for(lambda e: e["kind"] == "storage", timeout=10)
                    taken = info(s, "batch")["counters"]["steps"]
                    assert refused["seq"] == taken < t
                    assert refused["index"] == taken % BATCH_STEPS  # batches of 256 from 0
                    filler.unlink()
                    agent.flush(timeout=20)
                # Newer messages were gaps naming the hole, each with its place in its
                # batch (how many depends on when the agent saw the storage event).
                gaps = ev.of_kind("gap")
                assert gaps and [e["seq"] for e in gaps] == list(
                    range(taken + 1, taken + 1 + len(gaps))
                )
                assert all(e["index"] == e["seq"] % BATCH_STEPS for e in gaps)
                assert {e["expected_n"] for e in gaps} == {taken}
                ia, ib = info(s, "loop"), info(s, "batch")
                assert (ia["seq"], ia["pending"]) == (ib["seq"], ib["pending"]) == (t - 1, False)
                assert ib["counters"]["steps"] == t and ib["counters"]["rejected"] == len(gaps)
                sha = admin(s, "test", "checksum", name="loop")["model_sha256"]
                assert admin(s, "test", "checksum", name="batch")["model_sha256"] == sha
        finally:
            if d.running:
                d.stop()


def test_step_batch_sizes_its_batches_by_the_services_limits(tmp_path):
    """A service with ``max_batch_steps = 100`` and rows of 5,000 features (about 45 KB
    a message: 256 of them would pass the 4 MiB payload limit): every step lands."""
    config = tmp_path / "fnc.toml"
    config.write_text("[limits]\nmax_batch_steps = 100\n")
    d = start_daemon(tmp_path / "data", config_file=config)
    try:
        rng = np.random.default_rng(6)
        with AdminClient(connect=d.endpoint) as adm:
            adm.create("narrow", n_features=M, n_actions=N, n_rewards=K)
            adm.create("wide", n_features=5000, n_actions=2, n_rewards=1)
        with AgentClient("narrow", connect=d.endpoint) as agent:
            assert agent._batch_steps == 100
            agent.step_batch(rng.random((300, M)), None, (rng.random((300, N)) < 0.5).astype(int))
            agent.flush(timeout=20)
        with AgentClient("wide", connect=d.endpoint) as agent:
            wide = np.zeros((300, 5000))  # ~45 KB a message (a float is 9 bytes) but cheap
            wide[:, :8] = rng.random((300, 8))
            agent.step_batch(wide, None, np.eye(2, dtype=int)[[0, 1] * 150])
            agent.flush(timeout=60)
        with zenoh.open(d.client_config()) as s:
            for name in ("narrow", "wide"):
                got = info(s, name)
                assert got["counters"]["steps"] == 300 and got["counters"]["rejected"] == 0
            assert got["limits"] == {"max_payload_bytes": 4 << 20, "max_batch_steps": 100}
    finally:
        d.stop()


def test_step_batch_checks_whole_arrays_as_the_row_by_row_check_does():
    """``AgentClient.step_batch`` checks the usual arguments as whole arrays; for every
    input it takes, the rows are those the row-by-row check gives, and it leaves every
    other input to that check (which names the bad row)."""
    from protocol import messages

    rng = np.random.default_rng(8)
    dims = (M, N, K)
    whole = AgentClient._batch_rows_whole
    for trial in range(60):
        t = int(rng.integers(1, 30))
        s = rng.random((t, M))
        acts: object = (rng.random((t, N)) < 0.5).astype([int, bool, float][trial % 3])
        rewards: object = [[float(v), None] if v < 0.7 else [None, None] for v in rng.random(t)]
        if trial % 4 == 1:
            rewards = rng.normal(size=(t, K)) * 1e3
        if trial % 5 == 2:
            rewards = None
        ends = list(rng.random(t) < 0.2) if trial % 2 else None
        rows = whole(s, rewards, acts, ends, dims)
        assert rows is not None and len(rows) == t
        for i, (sr, r, a, end) in enumerate(rows):
            want_r = None if rewards is None else list(np.asarray(rewards[i]).tolist())
            step = messages.Step(0, s[i], want_r, np.asarray(acts)[i], end=bool(ends and ends[i]))
            checked = messages.check_step(step, *dims)
            assert np.array_equal(sr, checked.sensors)
            assert np.array_equal(a, checked.actions) and a.dtype == np.float64
            assert r == (None if rewards is None else checked.rewards)
            assert end is bool(ends and ends[i])
    s = rng.random((3, M))
    good = np.zeros((3, N), int)
    for bad_a, bad_r, bad_e in (
        (np.full((3, N), 2), None, None),  # an action of 2
        (good[:2], None, None),  # too few rows
        ([[0] * N, None, [0] * N], None, None),  # a row left to be completed
        (good, [[1, None]] * 3, None),  # an int reward (the row check takes it)
        (good, [[float("nan"), None]] * 3, None),
        (good, np.full((3, K), np.inf), None),
        (good, [[1.0]] * 3, None),  # too few channels
        (good, None, [False, 1, False]),  # an end that is not a bool
    ):
        assert whole(s, bad_r, bad_a, bad_e, dims) is None


def test_an_entry_the_decoder_refuses_is_refused_alone_with_the_event_it_gets_alone(tmp_path):
    """Entries whose own bytes the decoder refuses (a key that is not a string, a
    string that is not UTF-8, a repeated key, not a map) do not sink their batch: each is
    refused alone with the very event it gets when put alone (plus ``index``; no ``seq``
    read from a message that did not decode), and the others are applied."""
    d = start_daemon(tmp_path / "data")
    try:

        def plain(seq: int) -> bytes:
            return codec.encode(step_to_wire(seq, [0.5] * M, [1.0, None], [1, 0, 0]))

        tail = codec.encode([0.5] * M)[0:] + b"\xa7actions" + codec.encode([1, 0, 0])
        odd = {
            "int key": b"\x84\xa3seq\x02\x05\x01\xa7sensors" + tail,
            "nil key": b"\x84\xa3seq\x02\xc0\x01\xa7sensors" + tail,
            "bad UTF-8 writer": b"\x85\xa3seq\x02\xa6writer\xa2\xff\xfe\xa1n\x00\xa7sensors" + tail,
            "bin key": b"\x83\xc4\x03seq\x02\xa7sensors" + tail,
            "repeated key": b"\x84\xa3seq\x02\xa3seq\x66\xa7sensors" + tail,
            "not a map": codec.encode(7),
        }
        with zenoh.open(d.client_config()) as s:
            for k, (what, entry) in enumerate(odd.items()):
                one, many = f"one{k}", f"many{k}"
                _create(s, one, many)
                msgs = [plain(0), plain(1), entry, plain(3), plain(4)]
                with Events(s, keys.events(one)) as e1, Events(s, keys.events(many)) as e2:
                    for m in msgs:
                        step_publisher(s, one).put(m)
                    step_publisher(s, many).put(codec.batch_payload(msgs))
                    for name in (one, many):
                        wait_until(lambda n=name: info(s, n)["seq"] == 4, what=what)
                    wait_until(lambda: e1.of_kind("rejected") and e2.of_kind("rejected"))
                    alone, in_batch = e1.of_kind("rejected"), e2.of_kind("rejected")
                assert len(alone) == len(in_batch) == 1, what
                assert in_batch[0].pop("index") == 2, what
                for e in (alone[0], in_batch[0]):
                    e.pop("_key")  # the instance's own events key
                assert in_batch[0] == alone[0], what
                _same_state(s, one, many)
                assert info(s, many)["counters"]["steps"] == 4, what
    finally:
        d.stop()
