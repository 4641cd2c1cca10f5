"""Admin operations racing each other on a real daemon: create, delete and snapshot.

Issue 8, item 1: an instance whose snapshot takes seconds was deleted from one session
while the snapshot ran; 0.5 s later its name was created again. The create answered ok
while the delete was still running, the delayed delete then removed the directory the new
instance used, and after a restart the instance was gone (and it never had a token).
Create and delete of one name must be serialized, a delete never touches a newer
instance's files, and liveliness tokens always match what is served.
"""

from __future__ import annotations

import random
import threading

import numpy as np
import zenoh
from support.wire import admin, info, step_publisher, wait_for_seq, wait_until

from protocol import codec, keys
from protocol.errors import ExistsError, FncError, NotFoundError
from protocol.messages import step_to_wire

BIG_M, BIG_N, BIG_STEPS = 2000, 4, 30  # ~130 MB of transitions: a snapshot takes seconds


def _tokens(session: zenoh.Session) -> set[str]:
    prefix = keys.live_instance("x")[: -len("x")]
    replies = session.liveliness().get(keys.live_all(), timeout=2.0)
    return {
        str(r.ok.key_expr)[len(prefix) :]
        for r in replies
        if r.ok is not None and str(r.ok.key_expr).startswith(prefix)
    }


def _stored(data_dir) -> set[str]:
    """Names whose directory holds a snapshot (what a restart would restore)."""
    return {
        d.name
        for d in data_dir.iterdir()
        if d.is_dir() and not d.name.startswith(".") and any(d.glob("snapshot-*.fncs"))
    }


def _in_thread(fn, out: dict, key: str) -> threading.Thread:
    def run() -> None:
        try:
            out[key] = fn()
        except Exception as exc:  # noqa: BLE001 - the test inspects what came back
            out[key] = exc

    t = threading.Thread(target=run, daemon=True)
    t.start()
    return t


def test_a_create_during_a_slow_delete_waits_and_the_delete_leaves_the_new_instance_alone(daemon):
    rng = np.random.default_rng(0)
    with (
        zenoh.open(daemon.client_config()) as s,
        zenoh.open(daemon.client_config()) as s2,
        zenoh.open(daemon.client_config()) as s3,
    ):
        admin(s, "test", "create", name="a", n_features=BIG_M, n_actions=BIG_N)
        pub = step_publisher(s, "a")
        for seq in range(BIG_STEPS):
            sensors = (rng.random(BIG_M) < 0.3).astype(float)
            pub.put(codec.encode(step_to_wire(seq, sensors, [1.0], [1, 0, 0, 0])))
        pub.undeclare()
        wait_for_seq(s, "a", BIG_STEPS - 1, timeout=30)

        out: dict = {}
        snap = _in_thread(
            lambda: admin(s2, "test", "snapshot", name="a", timeout=60), out, "snapshot"
        )
        threading.Event().wait(0.05)  # the snapshot is under way
        delete = _in_thread(
            lambda: admin(s3, "test", "delete", name="a", timeout=60), out, "delete"
        )
        # What an admin does when `fnc delete` times out; short, so that the snapshot
        # (~130 MB to encode, write and fsync) is still running on a quick machine.
        threading.Event().wait(0.1)
        # Otherwise this test would not test the race: the snapshot must be slower.
        assert delete.is_alive(), "the delete was over before the create was sent"
        try:
            created = admin(s, "test", "create", name="a", n_features=3, n_actions=2, timeout=60)
        except ExistsError as exc:  # refused clearly is allowed too
            created = exc
        if not isinstance(created, ExistsError):
            # The create returned; the new instance learns while the old one's delete
            # may (before the fix) still be pending.
            assert created["n_features"] == 3 and created["seq"] is None
            pub = step_publisher(s, "a")
            for seq in range(15):
                pub.put(codec.encode(step_to_wire(seq, [0.5, 0.25, 1.0], [1.0], [1, 0])))
            pub.undeclare()
            wait_for_seq(s, "a", 14)
            wait_until(lambda: info(s, "a")["durable_seq"] == 14, what="durable_seq 14")
        snap.join(60)
        delete.join(60)
        assert out["delete"] == {"service": "test", "name": "a", "deleted": True}
        assert not isinstance(out["snapshot"], Exception) or isinstance(
            out["snapshot"], FncError
        ), out["snapshot"]
        listed = {i["name"] for i in admin(s, "test", "list")["instances"]}
        expect = set() if isinstance(created, ExistsError) else {"a"}
        assert listed == expect
        assert _stored(daemon.data_dir) == expect, "the files match what is served"
        wait_until(lambda: _tokens(s) == expect, what=f"instance tokens {expect}")

    assert daemon.stop() == 0
    assert "snapshot of a failed" not in daemon.log()
    daemon.restart()
    with zenoh.open(daemon.client_config()) as s:
        if isinstance(created, ExistsError):
            try:
                info(s, "a")
                raise AssertionError("a refused create left an instance behind")
            except NotFoundError:
                pass
        else:
            got = info(s, "a")
            assert (got["n_features"], got["seq"], got["counters"]["steps"]) == (3, 14, 15)


def test_admin_ops_racing_on_a_few_names_keep_registry_files_and_tokens_in_step(daemon):
    names = ["r0", "r1", "r2"]
    errors: list[BaseException] = []
    ok_ops = {"create": 0, "delete": 0, "snapshot": 0}
    lock = threading.Lock()

    def worker(seed: int) -> None:
        rnd = random.Random(seed)
        with zenoh.open(daemon.client_config()) as s:
            for _ in range(120):
                name = rnd.choice(names)
                op = rnd.choice(["create", "create", "delete", "snapshot"])
                body = {"name": name}
                if op == "create":
                    # 700 features, 4 actions: a 24 MB dense model, snapshots take a while
                    body.update(n_features=rnd.choice([2, 700]), n_actions=4)
                try:
                    admin(s, "test", op, timeout=30, **body)
                    with lock:
                        ok_ops[op] += 1
                except (ExistsError, NotFoundError):
                    pass  # the expected outcomes of a race
                except BaseException as exc:  # noqa: BLE001
                    errors.append(exc)

    threads = [threading.Thread(target=worker, args=(i,)) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(300)
    assert not errors, errors
    assert ok_ops["create"] and ok_ops["delete"], ok_ops
    with zenoh.open(daemon.client_config()) as s:
        listed = {i["name"] for i in admin(s, "test", "list")["instances"]}
        assert _stored(daemon.data_dir) == listed
        wait_until(lambda: _tokens(s) == listed, what=f"instance tokens {listed}")
        dims = {n: info(s, n)["n_features"] for n in listed}
    assert daemon.stop() == 0
    log = daemon.log()
    assert "Traceback" not in log
    assert not [line for line in log.splitlines() if "snapshot of" in line and "failed" in line]
    daemon.restart()
    with zenoh.open(daemon.client_config()) as s:
        assert {i["name"] for i in admin(s, "test", "list")["instances"]} == listed
        assert {n: info(s, n)["n_features"] for n in listed} == dims
