"""Copying and moving models against the real daemon: admin ``export``/``import``/
``fork``/``checksum`` (SPEC 8.1), their refusals and races, ``fnc replay`` (offline,
read-only) and ``fnc load`` (JSON lines and .npz)."""

from __future__ import annotations

import hashlib
import json
import struct
import subprocess
import sys
import threading
import time
import zlib
from pathlib import Path

import numpy as np
import pytest
from support.daemon import REPO_ROOT, client_env, start_daemon

from clients import AdminClient, AgentClient, FeedbackClient
from clients.admin_cli import main as fnc_main
from fnc_service.daemon import export
from fnc_service.model import Cartographer
from protocol.errors import ExistsError, InvalidError, NotFoundError, TooLargeError

PARAMS = {"learning_rate": 0.2, "trace_memory": 0.6, "feature_memory": 0.3}


def steps_of(seed: int, count: int, m: int, n: int, k: int) -> list[tuple]:
    """Deterministic full steps (sensors, rewards with absences, actions)."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(count):
        s = np.where(rng.random(m) < 0.4, rng.random(m), 0.0)
        r = [None if rng.random() < 0.3 else float(rng.normal()) for _ in range(k)]
        a = (rng.random(n) < 0.4).astype(float)
        out.append((s, r, a))
    return out


def sha_after(steps: list[tuple], dims: tuple[int, int, int], counts: list[int]) -> dict:
    """sha256 of an in-process model's to_bytes() after the first c steps, per c."""
    m = Cartographer(n_features=dims[0], n_actions=dims[1], n_rewards=dims[2], **PARAMS)
    out, done = {}, 0
    for c in sorted(set(counts)):
        for s, r, a in steps[done:c]:
            m.observe(s, r)
            m.act(a)
        done = c
        out[c] = hashlib.sha256(m.to_bytes()).hexdigest()
    return out


def fnc(capsys, *args: str) -> tuple[int, str, str]:
    capsys.readouterr()
    try:
        code = fnc_main(list(args))
    except SystemExit as exc:
        code = exc.code
    out, err = capsys.readouterr()
    return code, out, err


def tree(path: Path) -> dict:
    """Every file under ``path``: size, mtime and content hash (to prove nothing changed)."""
    out = {}
    for p in sorted(path.rglob("*")):
        if p.is_file():
            st = p.stat()
            out[str(p.relative_to(path))] = (
                st.st_size,
                st.st_mtime_ns,
                hashlib.sha256(p.read_bytes()).hexdigest(),
            )
    return out


def instance_dirs(data: Path) -> set[str]:
    return {p.name for p in data.iterdir() if p.is_dir()}


# ---------------------------------------------------------------------- export / import
def test_export_import_recreates_the_instance_bit_for_bit(daemon, capsys, tmp_path):
    dims = (6, 3, 2)
    steps = steps_of(1, 200, *dims)
    with AdminClient(config=daemon.client_config()) as admin:
        admin.create(
            "src",
            n_features=6,
            n_actions=3,
            n_rewards=2,
            reward_names=["task", "human"],
            params=PARAMS,
        )
        with AgentClient("src", config=daemon.client_config()) as agent:
            for s, r, a in steps[:150]:
                agent.step(s, r, a)
            agent.observe(steps[150][0], steps[150][1])  # pending at the export
        data = admin.export("src")
        reply = admin.export_reply("src")
        assert reply["data"] == data  # nothing changed in between: the same bytes
        assert reply["seq"] == 150 and reply["format"] == export.EXPORT_VERSION
        blob, meta = export.decode(data)
        live = admin.checksum("src")
        assert reply["model_sha256"] == live["model_sha256"] == hashlib.sha256(blob).hexdigest()
        assert meta["name"] == "src" and meta["instance"]["spec"]["n_features"] == 6

        info = admin.import_("copy", data)
        src_info = admin.info("src")
        for field in (
            "n_features",
            "n_actions",
            "n_rewards",
            "reward_names",
            "params",
            "preset",
            "seq",
            "pending",
            "counters",
            "model_steps",
        ):
            assert info[field] == src_info[field], field
        assert info["name"] == "copy" and info["writer"] is None and info["next_n"] == 0
        assert info["durable_seq"] == 150  # snapshotted at once
        assert admin.checksum("copy")["model_sha256"] == live["model_sha256"]
        p1, p2 = admin.predict("src"), admin.predict("copy")
        assert np.array_equal(p1.outcomes, p2.outcomes) and np.array_equal(p1.rewards, p2.rewards)
        # Both go on identically: the same next steps give the same model.
        for name in ("src", "copy"):
            with AgentClient(name, config=daemon.client_config()) as agent:
                assert agent.next_seq == 151
                for s, r, a in steps[151:]:
                    agent.step(s, r, a)
        assert admin.checksum("src")["model_sha256"] == admin.checksum("copy")["model_sha256"]
        assert admin.checksum("src")["model_sha256"] != live["model_sha256"]

    # The same through the CLI, with a file.
    c = ["--connect", daemon.endpoint]
    path = tmp_path / "src.fncx"
    code, out, err = fnc(capsys, *c, "export", "src", "-o", str(path))
    assert code == 0, err
    assert "src: seq 199" in out and path.stat().st_size > 100
    code, out, err = fnc(capsys, *c, "--json", "import", "cli-copy", str(path))
    assert code == 0, err
    assert json.loads(out)["seq"] == 199
    code, out, err = fnc(capsys, *c, "checksum", "cli-copy")
    code2, out2, _ = fnc(capsys, *c, "checksum", "src")
    assert code == code2 == 0 and out.split()[-1] == out2.split()[-1]
    code, out, err = fnc(capsys, *c, "--json", "fork", "src", "--as", "cli-fork")
    assert code == 0, err
    assert json.loads(out)["name"] == "cli-fork"
    code, out, err = fnc(capsys, *c, "import", "cli-copy", str(path))
    assert code == 1 and "error (exists)" in err and "'cli-copy'" in err


def _variant(
    data: bytes, *, version: int | None = None, flip: int | None = None, fix_crc: bool = True
) -> bytes:
    b = bytearray(data)
    if version is not None:
        struct.pack_into("<H", b, 4, version)
    if flip is not None:
        b[flip] ^= 0x40
    if fix_crc:
        struct.pack_into("<I", b, len(b) - 4, zlib.crc32(bytes(b[:-4])))
    return bytes(b)


def test_import_refusals_name_what_is_wrong_and_create_nothing(daemon):
    with AdminClient(config=daemon.client_config()) as admin:
        admin.create("src", n_features=4, n_actions=2, params=PARAMS)
        with AgentClient("src", config=daemon.client_config()) as agent:
            for s, r, a in steps_of(2, 20, 4, 2, 1):
                agent.step(s, r, a)
        good = admin.export("src")
        before_list = admin.list()
        before_dirs = instance_dirs(daemon.data_dir)
        header = struct.calcsize("<4sHHIQ")
        cases = [
            (_variant(good, version=2), "export format version 2", InvalidError),
            (_variant(good, flip=len(good) - 10, fix_crc=False), "checksum mismatch", InvalidError),
            # a damaged model whose crc was recomputed: the model's own checksum catches it
            (_variant(good, flip=len(good) - 10), "model_sha256", InvalidError),
            (b"not an export at all", "not an fnc export", InvalidError),
            (good[:-5], "truncated", InvalidError),
            (good[:header] + b"\x00" + good[header + 1 :], "", InvalidError),
        ]
        for data, words, cls in cases:
            with pytest.raises(cls) as err:
                admin.import_("newone", data)
            assert err.value.code == "invalid"
            assert "data:" in err.value.message and words in err.value.message, err.value.message
        with pytest.raises(ExistsError, match="'src' already exists"):
            admin.import_("src", good)
        # a meta whose spec disagrees with the model (crc and sha right): refused
        blob, meta = export.decode(good)
        meta["instance"]["spec"]["n_features"] = 5
        bad = export.encode(blob, meta["instance"], name="src")
        with pytest.raises(InvalidError, match="dimensions differ"):
            admin.import_("newone", bad)
        meta["instance"]["spec"]["n_features"] = 4
        meta["instance"]["counters"]["steps"] = -1
        with pytest.raises(InvalidError, match="meta.counters"):
            admin.import_("newone", export.encode(blob, meta["instance"], name="src"))
        meta["instance"]["counters"]["steps"] = 20
        # trace-history mutations an outside attack got through (the at_seq rewards of
        # the copy then differed from the source's): each refused, naming it
        history = meta["instance"]["trace_history"]
        seqs = np.frombuffer(history["blocks"][0][1], np.int64)

        def with_seqs(new: np.ndarray) -> dict:
            h = {**history, "blocks": [list(b) for b in history["blocks"]]}
            h["blocks"][0][1] = new.astype(np.int64).tobytes()
            return {**meta["instance"], "trace_history": h}

        mutations = [
            (with_seqs(seqs - seqs[0] - 1), "seqs not increasing from 0"),  # starts at -1
            (with_seqs(np.r_[seqs[:1], seqs[:-1]]), "seqs not increasing"),  # a repeat
            (with_seqs(seqs[::-1].copy()), "seqs not increasing"),
            ({**meta["instance"], "trace_history": {**history, "next": -1}}, "next/base"),
            ({**meta["instance"], "last_seq": int(seqs[-1]) - 1}, "after meta.last_seq"),
        ]
        for bad_meta, words in mutations:
            with pytest.raises(InvalidError, match=words):
                admin.import_("newone", export.encode(blob, bad_meta, name="src"))
        assert admin.list() == before_list
        assert instance_dirs(daemon.data_dir) == before_dirs
        # and the good one still imports
        assert admin.import_("newone", good)["counters"]["steps"] == 20


def test_payload_limit_refuses_big_exports_and_imports_and_replay_moves_them(tmp_path):
    conf = tmp_path / "small.toml"
    conf.write_text("[limits]\nmax_payload_bytes = 65536\n")
    small = start_daemon(tmp_path / "small", service_id="small", config_file=conf)
    big = start_daemon(tmp_path / "big", service_id="big")
    try:
        with AdminClient(config=small.client_config()) as admin:
            admin.create("wide", n_features=120, n_actions=4, params=PARAMS)  # dense T: 660 KB
            with AgentClient("wide", config=small.client_config()) as agent:
                for s, r, a in steps_of(3, 30, 120, 4, 1):
                    agent.step(s, r, a)
            live = admin.checksum("wide")["model_sha256"]
            with pytest.raises(TooLargeError) as err:
                admin.export("wide")
            msg = err.value.message
            assert "limits.max_payload_bytes" in msg and "65536" in msg and "fnc replay" in msg
            assert admin.info("wide")["seq"] == 29  # the daemon serves on
        # Offline: the export from its data directory, while the daemon runs.
        out = tmp_path / "wide.fncx"
        proc = subprocess.run(
            [
                sys.executable,
                "-m",
                "clients.admin_cli",
                "replay",
                str(small.data_dir / "wide"),
                "-o",
                str(out),
            ],
            capture_output=True,
            text=True,
            env=client_env(),
            cwd=str(REPO_ROOT),
            timeout=120,
        )
        assert proc.returncode == 0, proc.stderr
        assert live in proc.stdout
        data = out.read_bytes()
        assert len(data) > 65536 and export.decode(data)[1]["model_sha256"] == live
        with AdminClient(config=small.client_config()) as admin:
            with pytest.raises(TooLargeError, match="import: request bytes"):
                admin.import_("wide2", data)
            assert [i["name"] for i in admin.list()] == ["wide"]
        with AdminClient(config=big.client_config()) as admin:  # 4 MiB: it fits there
            assert admin.import_("wide", data)["seq"] == 29
            assert admin.checksum("wide")["model_sha256"] == live
    finally:
        for d in (small, big):
            if d.running:
                d.stop()


# ---------------------------------------------------------------------- races
def test_fork_and_export_during_a_flood_are_at_step_boundaries(daemon):
    dims = (8, 3, 1)
    # The flood goes on until six forks and exports are done (however slow a fork's
    # first snapshot is on a loaded machine), within this many steps.
    steps = steps_of(4, 60000, *dims)
    sent = [0]
    done = threading.Event()
    results: list[tuple[str, int, str]] = []  # (kind, seq, sha)
    # (a long timeout: a fork's first snapshot fsyncs, slow on a loaded machine)
    with AdminClient(config=daemon.client_config(), timeout=30) as admin:
        admin.create("live", n_features=8, n_actions=3, params=PARAMS)
        agent = AgentClient("live", config=daemon.client_config())
        errors: list[BaseException] = []

        def flood() -> None:
            try:
                for s, r, a in steps:
                    if done.is_set() and sent[0] >= 1000:
                        break
                    agent.step(s, r, a)
                    sent[0] += 1
                agent.flush(timeout=60)
            except BaseException as exc:  # noqa: BLE001 - reported below
                errors.append(exc)

        t = threading.Thread(target=flood)
        t.start()
        i = 0
        while t.is_alive() and i < 6:
            time.sleep(0.05)
            if i % 2 == 0:
                info = admin.fork("live", f"f{i}")
                results.append(("fork", info["seq"], admin.checksum(f"f{i}")["model_sha256"]))
            else:
                reply = admin.export_reply("live")
                blob, _meta = export.decode(reply["data"])
                assert hashlib.sha256(blob).hexdigest() == reply["model_sha256"]
                results.append(("export", reply["seq"], reply["model_sha256"]))
            i += 1
        done.set()
        t.join(120)
        agent.close()
        assert not errors, errors
        final = admin.checksum("live")
    steps = steps[: sent[0]]
    seqs = [seq for _k, seq, _s in results]
    assert len(results) >= 4 and len({s for s in seqs if s is not None}) >= 3, results
    assert any(0 < s < len(steps) - 1 for s in seqs if s is not None), results  # mid-flood
    want = sha_after(steps, dims, [0 if s is None else s + 1 for s in seqs] + [len(steps)])
    for kind, seq, sha in results:
        assert sha == want[0 if seq is None else seq + 1], (kind, seq)
    assert final["model_sha256"] == want[len(steps)]


def test_delete_during_exports_and_forks(daemon):
    with AdminClient(config=daemon.client_config()) as admin:
        admin.create("doomed", n_features=200, n_actions=4, params=PARAMS)  # ~1.9 MB dense
        outcomes: list[str] = []
        stop = threading.Event()

        def exporter() -> None:
            with AdminClient(config=daemon.client_config(), timeout=20) as mine:
                while not stop.is_set():
                    try:
                        blob, _ = export.decode(mine.export("doomed"))
                        outcomes.append("ok" if len(blob) > 1000 else "short")
                    except NotFoundError:
                        outcomes.append("not_found")
                        return

        threads = [threading.Thread(target=exporter) for _ in range(2)]
        for t in threads:
            t.start()
        time.sleep(0.6)
        admin.delete("doomed")
        for t in threads:
            t.join(30)
        stop.set()
        assert "ok" in outcomes and outcomes.count("not_found") == 2, outcomes
        assert "short" not in outcomes
        with pytest.raises(NotFoundError):
            admin.fork("doomed", "ghost")
        assert admin.list() == []
        assert instance_dirs(daemon.data_dir) == set()


def test_two_imports_of_one_name_exactly_one_wins(daemon):
    with AdminClient(config=daemon.client_config()) as admin:
        admin.create("src", n_features=50, n_actions=4, params=PARAMS)
        data = admin.export("src")
    for round_ in range(5):
        name = f"dup{round_}"
        got: list[str] = []
        barrier = threading.Barrier(2)

        def importer(name=name, got=got, barrier=barrier) -> None:
            with AdminClient(config=daemon.client_config(), timeout=20) as mine:
                barrier.wait()
                try:
                    mine.import_(name, data)
                    got.append("ok")
                except ExistsError:
                    got.append("exists")

        threads = [threading.Thread(target=importer) for _ in range(2)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(30)
        assert sorted(got) == ["exists", "ok"], got
    with AdminClient(config=daemon.client_config()) as admin:
        assert [i["name"] for i in admin.list()] == ["dup0", "dup1", "dup2", "dup3", "dup4", "src"]


# ---------------------------------------------------------------------- replay
def _replay_cli(path: Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "clients.admin_cli", "--json", "replay", str(path)],
        capture_output=True,
        text=True,
        env=client_env(),
        cwd=str(REPO_ROOT),
        timeout=120,
    )


def test_replay_equals_the_live_model_and_never_writes(tmp_path):
    conf = tmp_path / "conf.toml"
    conf.write_text("[snapshot]\nevery_steps = 200\nevery_seconds = 0\n")
    d = start_daemon(tmp_path / "data", service_id="rp", config_file=conf)
    dims = (5, 2, 2)
    steps = steps_of(5, 300, *dims)
    try:
        with AdminClient(config=d.client_config()) as admin:
            admin.create("ep", n_features=5, n_actions=2, n_rewards=2, params=PARAMS)
            with (
                AgentClient("ep", config=d.client_config()) as agent,
                FeedbackClient("ep", config=d.client_config()) as fb,
            ):

                def send(part: range) -> None:
                    for t in part:
                        s, r, a = steps[t]
                        if t % 37 == 36:
                            agent.observe(s, r, end=True)  # an episode ends, no action
                        elif t % 11 == 5:
                            agent.observe(s, r)  # completed by the next step
                        else:
                            seq = agent.step(s, r, a)
                            if t % 7 == 0:
                                fb.send(0.5, channel=1, at_seq=seq)  # rates that step
                            if t % 13 == 0:
                                fb.send(-1.0, channel=0)  # the current trace
                    fb.confirm(timeout=30)
                    agent.flush(timeout=30)

                send(range(250))
                deadline = time.monotonic() + 20
                while admin.info("ep")["last_snapshot"]["seq"] is None:  # the periodic one
                    assert time.monotonic() < deadline
                    time.sleep(0.1)
                snapped = admin.info("ep")["last_snapshot"]["seq"]
                send(range(250, 300))  # < 200 changes more: journalled after the snapshot
                # a step inside the snapshot (not an episode's last, which has no trace)
                fb.send(
                    0.25,
                    channel=0,
                    at_seq=next(t for t in range(snapped - 3, 0, -1) if t % 37 != 36),
                )
                fb.confirm(timeout=30)
            info = admin.info("ep")
            assert info["counters"]["episodes"] >= 7 and info["counters"]["feedback"] > 40
            assert info["counters"]["auto_completed"] > 10
            assert info["last_snapshot"]["seq"] == snapped < info["seq"] == 299
            assert info["counters"]["rejected"] == 0
            live = admin.checksum("ep")
        # While the daemon runs: the instance's directory, and the whole data directory
        # (once its snapshotter is through with what the stream made due).
        before = tree(d.data_dir)
        for _ in range(20):
            time.sleep(0.6)
            now, before = before, tree(d.data_dir)
            if now == before:
                break
        for path in (d.data_dir / "ep", d.data_dir):
            proc = _replay_cli(path)
            assert proc.returncode == 0, proc.stderr
            [got] = json.loads(proc.stdout)
            assert got["model_sha256"] == live["model_sha256"] and got["seq"] == live["seq"]
        assert tree(d.data_dir) == before
        # After a crash, with a torn journal tail and a leftover temp file: still read-only,
        # and the same model the restarted daemon recovers.
        d.kill()
        seg = max((d.data_dir / "ep").glob("journal-*.fncj"))
        with open(seg, "ab") as f:
            f.write(b"\x30\x00\x00\x00torn")
        (d.data_dir / "ep" / "snapshot-9999999999.fncs.tmp").write_bytes(b"half")
        before = tree(d.data_dir)
        proc = _replay_cli(d.data_dir / "ep")
        assert proc.returncode == 0, proc.stderr
        assert json.loads(proc.stdout)[0]["model_sha256"] == live["model_sha256"]
        assert "torn tail" in proc.stderr  # the recovery's warning, about DIR's own file
        assert tree(d.data_dir) == before
        d.restart()
        with AdminClient(config=d.client_config()) as admin:
            assert admin.checksum("ep")["model_sha256"] == live["model_sha256"]
    finally:
        if d.running:
            d.stop()


def test_replay_refuses_what_is_not_instance_data(tmp_path, capfd):
    (tmp_path / "empty").mkdir()
    (tmp_path / "empty" / "notes.txt").write_text("not ours")
    code, _, err = fnc(capfd, "replay", str(tmp_path / "empty"))
    assert code == 1 and "no instance data" in err
    code, _, err = fnc(capfd, "replay", str(tmp_path / "nope"))
    assert code == 1 and "not a directory" in err
    # a directory whose only snapshot is damaged: nothing usable, said so, left as it is
    inst = tmp_path / "data" / "x"
    inst.mkdir(parents=True)
    (inst / "snapshot-0000000001.fncs").write_bytes(b"FNCS" + bytes(40))
    before = tree(tmp_path / "data")
    code, _, err = fnc(capfd, "replay", str(inst))
    assert code == 1 and "no usable snapshot" in err, err
    assert tree(tmp_path / "data") == before
    code, _, err = fnc(capfd, "replay", str(inst), "-o", str(tmp_path / "x.fncx"))
    assert code == 1 and not (tmp_path / "x.fncx").exists()


# ---------------------------------------------------------------------- load
def _expected_load(rows: list[dict], dims: tuple[int, int, int]) -> str:
    """An in-process Cartographer fed the rows as the service applies them (SPEC 3)."""
    m = Cartographer(n_features=dims[0], n_actions=dims[1], n_rewards=dims[2], **PARAMS)
    pending = False
    for row in rows:
        if pending:
            m.act(np.zeros(dims[1]))
        m.observe(row["sensors"], row.get("rewards"))
        pending = True
        if row.get("actions") is not None:
            m.act(row["actions"])
            pending = False
        if row.get("end"):
            m.end_episode()
            pending = False
    return hashlib.sha256(m.to_bytes()).hexdigest()


def _rows(seed: int, count: int, dims: tuple[int, int, int]) -> list[dict]:
    rows = []
    for t, (s, r, a) in enumerate(steps_of(seed, count, *dims)):
        row: dict = {"sensors": s.tolist(), "rewards": r}
        if t % 9 != 4:
            row["actions"] = a.astype(int).tolist()
        if t % 25 == 24:
            row["end"] = True
        rows.append(row)
    return rows


def test_load_jsonl_and_npz_equal_an_in_process_model(daemon, capsys, tmp_path):
    dims = (6, 3, 2)
    c = ["--connect", daemon.endpoint]
    rows = _rows(6, 600, dims)
    jsonl = tmp_path / "run.jsonl"
    jsonl.write_text("\n".join(json.dumps(r) for r in rows[:300]) + "\n\n")
    with AdminClient(config=daemon.client_config()) as admin:
        for name in ("j", "z"):
            admin.create(name, n_features=6, n_actions=3, n_rewards=2, params=PARAMS)
        code, out, err = fnc(capsys, *c, "load", "j", str(jsonl))
        assert code == 0, err
        assert "300 steps" in out and "steps/s" in out
        assert admin.checksum("j")["model_sha256"] == _expected_load(rows[:300], dims)
        # Appending a second file goes on from the instance's last seq.
        z = tmp_path / "run.npz"
        rest = rows[300:]
        for r in rest:  # npz needs actions on every row: complete them all here
            r.setdefault("actions", [0, 0, 0])
        np.savez(
            z,
            sensors=np.array([r["sensors"] for r in rest]),
            actions=np.array([r["actions"] for r in rest]),
            rewards=np.array([[np.nan if v is None else v for v in r["rewards"]] for r in rest]),
            ends=np.array([bool(r.get("end")) for r in rest]),
        )
        code, out, err = fnc(capsys, *c, "--json", "load", "j", str(z))
        assert code == 0, err
        stats = json.loads(out)
        assert (stats["first_seq"], stats["last_seq"], stats["steps"]) == (300, 599, 300)
        assert admin.checksum("j")["model_sha256"] == _expected_load(rows, dims)
        assert admin.info("j")["counters"]["episodes"] == 24


def test_load_refuses_a_bad_file_and_sends_nothing(daemon, capsys, tmp_path):
    c = ["--connect", daemon.endpoint]
    rows = _rows(7, 10, (4, 2, 1))
    with AdminClient(config=daemon.client_config()) as admin:
        admin.create("x", n_features=4, n_actions=2, params=PARAMS)
        bad_value = [json.dumps(r) for r in rows]
        bad_value[6] = json.dumps({**rows[6], "sensors": [0.1, 1.5, 0, 0]})
        cases = {
            "line 7": bad_value,
            "line 3: unknown key": [json.dumps(r) for r in rows[:2]] + ['{"sensor": [1]}'],
            "line 2: not JSON": [json.dumps(rows[0]), "{oops"],
            "line 4": [json.dumps(r) for r in rows[:3]] + [json.dumps({"sensors": [1, 0]})],
        }
        for words, lines in cases.items():
            path = tmp_path / "bad.jsonl"
            path.write_text("\n".join(lines) + "\n")
            code, _, err = fnc(capsys, *c, "load", "x", str(path))
            assert code == 1 and words in err, (words, err)
        z = tmp_path / "bad.npz"
        np.savez(z, sensors=np.zeros((5, 4)), actions=np.full((5, 2), 2.0))
        code, _, err = fnc(capsys, *c, "load", "x", str(z))
        assert code == 1 and "row 0" in err and "actions" in err
        np.savez(z, sensors=np.zeros((5, 4)), ends=np.zeros(4, bool))
        code, _, err = fnc(capsys, *c, "load", "x", str(z))
        assert code == 1 and "ends: expected shape (5,)" in err
        info = admin.info("x")
        assert info["seq"] is None and info["counters"]["steps"] == 0
        assert info["counters"]["rejected"] == 0


def test_load_help_documents_both_formats():
    proc = subprocess.run(
        [sys.executable, "-m", "clients.admin_cli", "load", "--help"],
        capture_output=True,
        text=True,
        env=client_env(),
        cwd=str(REPO_ROOT),
        timeout=60,
    )
    assert proc.returncode == 0
    assert "JSON lines" in proc.stdout and ".npz" in proc.stdout and "NaN" in proc.stdout


def test_the_client_side_imports_nothing_of_the_service():
    """``fnc replay`` runs ``fnc-service replay``; ``fnc load`` and the copy ops are pure
    clients (README "Layout": clients/ never imports fnc_service/)."""
    code = (
        "import sys, clients, clients.admin_cli, clients.load; "
        "bad = sorted(m for m in sys.modules if m.split('.')[0] == 'fnc_service'); "
        "assert not bad, bad"
    )
    proc = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        env=client_env(),
        cwd=str(REPO_ROOT),
        timeout=60,
    )
    assert proc.returncode == 0, proc.stderr
