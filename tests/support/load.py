"""The many-instances load scenario (issue 4 "Load"), shared by ``tests/test_load.py`` and
``bench/bench_load.py``.

Many instances with distinct dimensions and parameters are created through ``admin``;
agent **processes** each stream the steps of a slice of them (one BLOCK + RELIABLE
publisher per instance, messages interleaved across instances) while planner
**threads** (one Zenoh session each) query ``predict`` on random instances. Afterwards
every instance is checked against an in-process :class:`fnc_service.model.Cartographer`
fed exactly that instance's messages::

    plans = make_plans(200, seed=7)
    run = run_scenario(daemon, plans, steps=40, agents=4, planners=3)
    problems = verify(run)          # [] when nothing was lost, mixed or half-applied

Each instance's messages mix every form of the step protocol (full steps, observe then
act, observe only = auto-completed by the next observation, seq gaps) and resends of
earlier messages (duplicates), all drawn from the instance's own seed; the dimensions
(M, N, K) differ between instances (all distinct up to 200), so a step delivered to the
wrong instance would be rejected and one answered from the wrong instance would not
match. Every predict reply seen during the run must equal the reference model at one
state the instance really went through with that ``seq`` (never a mix, never half a
message).

Run as a script, this module is the agent process (``agent ENDPOINT FIRST LAST ...``).
"""

from __future__ import annotations

import json
import os
import random
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

if __package__ in (None, ""):  # run as the agent script: make the checkout importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from protocol import codec, keys  # noqa: E402
from protocol.messages import predict_to_wire  # noqa: E402
from support.daemon import REPO_ROOT, Daemon, client_config  # noqa: E402
from support.wire import admin, info, query  # noqa: E402

__all__ = [
    "Plan",
    "Expected",
    "Reply",
    "Run",
    "make_plans",
    "messages_for",
    "expected_for",
    "create_all",
    "run_scenario",
    "verify",
    "percentiles",
]

SERVICE_ID = "load"


# ---------------------------------------------------------------------- the plan
@dataclass(frozen=True)
class Plan:
    """One instance of the scenario: its name, dimensions, options and seed."""

    index: int
    name: str
    n_features: int
    n_actions: int
    n_rewards: int
    params: dict
    preset: str | None
    seed: int
    family: int  # the ``seed`` of make_plans: an agent process rebuilds the plans from it

    def create_request(self) -> dict:
        req: dict[str, Any] = {
            "name": self.name,
            "n_features": self.n_features,
            "n_actions": self.n_actions,
            "n_rewards": self.n_rewards,
            "params": dict(self.params),
        }
        if self.preset is not None:
            req["preset"] = self.preset
        return req

    def reference(self):
        """A fresh in-process model with this plan's options (built directly, not via
        the service's code)."""
        from fnc_service.model import Cartographer

        if self.preset == "naive-cartographer":
            return Cartographer.like_naive_cartographer(
                self.n_features, self.n_actions, self.n_rewards, **self.params
            )
        return Cartographer(
            n_features=self.n_features,
            n_actions=self.n_actions,
            n_rewards=self.n_rewards,
            **self.params,
        )


def make_plans(n: int, *, seed: int = 0) -> list[Plan]:
    """``n`` plans; (M, N, K) = (4 + i % 20, 1 + i // 20 % 5, 1 + i // 100 % 2) is
    distinct for every i < 200; every 10th instance uses the naive-cartographer preset."""
    out = []
    for i in range(n):
        m, a, k = 4 + i % 20, 1 + (i // 20) % 5, 1 + (i // 100) % 2
        if i % 10 == 3:
            params = {
                "feature_decay_rate": 0.5 + 0.05 * (i % 7),
                "trace_decay_rate": 0.2 + 0.05 * (i % 5),
                "reward_update_rate": 0.01 * (1 + i % 4),
            }
            preset = "naive-cartographer"
        else:
            params = {
                "feature_memory": 0.3 * (i % 3 == 0),
                "trace_memory": 0.5 + 0.04 * (i % 10),
                "learning_rate": 0.01 + 0.003 * (i % 7),
            }
            if i % 4 == 1:
                params["trace_floor"] = 0.0
            preset = None
        out.append(Plan(i, f"load-{i:04d}", m, a, k, params, preset, seed * 100_003 + i, seed))
    return out


def messages_for(plan: Plan, steps: int) -> list[dict]:
    """The wire maps an agent sends for ``plan``: ``steps`` observed steps, in order,
    with resends (duplicates) mixed in. Deterministic in ``plan.seed``."""
    rng = np.random.default_rng(plan.seed)
    sent: list[dict] = []
    seq = int(rng.integers(0, 5))
    for _ in range(steps):
        seq += int(rng.integers(1, 3))  # gaps are legal: only the order matters
        s = rng.random(plan.n_features) * (rng.random(plan.n_features) < 0.6)
        rewards = [
            None if rng.random() < 0.3 else float(rng.normal()) for _ in range(plan.n_rewards)
        ]
        actions = [int(x) for x in rng.random(plan.n_actions) < 0.35]
        obs = {"seq": seq, "sensors": s.tolist(), "rewards": rewards}
        form = rng.random()
        if form < 0.6:
            sent.append({**obs, "actions": actions})  # one message
        elif form < 0.85:
            sent.append(obs)  # observe ...
            sent.append({"seq": seq, "actions": actions})  # ... then act
        else:
            sent.append(obs)  # auto-completed later
        if rng.random() < 0.06:
            sent.append(dict(sent[int(rng.integers(0, len(sent)))]))  # a resend
    return sent


@dataclass
class Expected:
    """What the service must report for one plan after all its messages."""

    counters: dict
    seq: int | None
    pending: bool


class _NoModel:
    def observe(self, *_: Any) -> None: ...
    def act(self, *_: Any) -> None: ...


def expected_for(
    plan: Plan, msgs: list[dict], *, visit=None, with_model: bool = True
) -> tuple[Any, Expected]:
    """Run the step protocol (protocol/SPEC.md section 3) on a reference model.

    ``visit(model, seq)`` is called at every state a reader could observe: the start and
    after each applied message. Returns (model, expected counters/seq/pending); with
    ``with_model=False`` only the counters are worked out (the model is a stand-in).
    """
    model = plan.reference() if with_model else _NoModel()
    c = dict.fromkeys(
        (
            "steps",
            "actions",
            "auto_completed",
            "duplicates",
            "rejected",
            "feedback",
            "feedback_duplicates",
            "episodes",
        ),
        0,
    )
    last: int | None = None
    pending = False
    if visit is not None:
        visit(model, None)
    for msg in msgs:
        seq = msg["seq"]
        if "sensors" in msg:
            if last is not None and seq <= last:
                c["duplicates"] += 1
                continue
            if pending:
                model.act([0] * plan.n_actions)
                c["auto_completed"] += 1
            model.observe(msg["sensors"], msg["rewards"])
            c["steps"] += 1
            last, pending = seq, True
            if "actions" in msg:
                model.act(msg["actions"])
                c["actions"] += 1
                pending = False
        else:
            if seq != last or not pending:
                c["duplicates"] += 1
                continue
            model.act(msg["actions"])
            c["actions"] += 1
            pending = False
        if visit is not None:
            visit(model, last)
    return model, Expected(c, last, pending)


# ---------------------------------------------------------------------- the run
@dataclass
class Reply:
    name: str
    seq: int | None
    rewards: list
    uncertainties: list
    outcomes: list | None


@dataclass
class Run:
    plans: list[Plan]
    steps: int
    latencies: list[float] = field(default_factory=list)  # under load (s)
    idle_latencies: list[float] = field(default_factory=list)  # before the stream
    replies: list[Reply] = field(default_factory=list)
    errors: list[str] = field(default_factory=list)
    sent: int = 0
    stream_seconds: float = 0.0
    infos: dict = field(default_factory=dict)
    final: dict = field(default_factory=dict)  # name -> (plain reply, what-if reply)
    list_counters: dict = field(default_factory=dict)


def create_all(session: zenoh.Session, plans: list[Plan], *, service_id: str = SERVICE_ID) -> None:
    for p in plans:
        admin(session, service_id, "create", timeout=10.0, **p.create_request())


class _Agent:
    """An agent subprocess streaming the steps of ``plans[first:last]``."""

    def __init__(
        self, endpoint: str, first: int, last: int, n_plans: int, steps: int, seed: int
    ) -> None:
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join(
            [str(REPO_ROOT), str(REPO_ROOT / "tests"), *filter(None, [env.get("PYTHONPATH")])]
        )
        env.setdefault("RUST_LOG", "warn")
        self.proc = subprocess.Popen(
            [
                sys.executable,
                str(Path(__file__).resolve()),
                "agent",
                endpoint,
                str(first),
                str(last),
                str(n_plans),
                str(steps),
                str(seed),
            ],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
            env=env,
        )

    def expect(self, word: str, timeout: float = 60.0) -> str:
        line = _readline(self.proc, timeout)
        if not line.startswith(word):
            raise RuntimeError(f"agent said {line!r}, expected {word!r}")
        return line

    def send(self, text: str) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.write(text)
        self.proc.stdin.flush()

    def close(self) -> None:
        try:
            if self.proc.stdin is not None:
                self.proc.stdin.close()
            self.proc.wait(timeout=20)
        except (subprocess.TimeoutExpired, OSError):
            self.proc.kill()
            self.proc.wait()
        if self.proc.stdout is not None:
            self.proc.stdout.close()


def _readline(proc: subprocess.Popen, timeout: float) -> str:
    box: list[str] = []
    t = threading.Thread(target=lambda: box.append(proc.stdout.readline()), daemon=True)
    t.start()
    t.join(timeout)
    if not box:
        proc.kill()
        raise TimeoutError(f"agent silent for {timeout} s")
    return box[0]


def _planner(
    endpoint: str,
    names: list[str],
    stop: threading.Event,
    run: Run,
    sink: list[float],
    seed: int,
    record: bool,
    interval: float,
) -> None:
    rnd = random.Random(seed)
    with_outcomes = codec.encode(predict_to_wire())
    without = codec.encode(predict_to_wire(outcomes=False))
    lat: list[float] = []
    got: list[Reply] = []
    with zenoh.open(client_config(endpoint)) as s:
        while not stop.is_set():
            name = rnd.choice(names)
            payload = without if rnd.random() < 0.25 else with_outcomes
            t = time.perf_counter()
            replies = list(s.get(keys.predict(name), payload=payload, timeout=10.0))
            lat.append(time.perf_counter() - t)
            if interval:
                stop.wait(interval)
            if not replies or replies[0].ok is None:
                why = replies[0].err.payload.to_bytes() if replies else b"no reply"
                run.errors.append(f"predict {name}: {why!r}")
                continue
            if record:
                body = codec.decode(replies[0].ok.payload.to_bytes())
                got.append(
                    Reply(
                        name, body["seq"], body["rewards"], body["uncertainties"], body["outcomes"]
                    )
                )
    sink.extend(lat)
    run.replies.extend(got)


def _planners(
    endpoint: str, run: Run, n: int, sink: list[float], *, record: bool, interval: float = 0.0
):
    stop = threading.Event()
    names = [p.name for p in run.plans]
    threads = [
        threading.Thread(
            target=_planner,
            name=f"planner-{i}",
            args=(endpoint, names, stop, run, sink, 1000 + i, record, interval),
        )
        for i in range(n)
    ]
    for t in threads:
        t.start()
    return stop, threads


def run_scenario(
    daemon: Daemon,
    plans: list[Plan],
    *,
    steps: int,
    agents: int = 4,
    planners: int = 3,
    idle_seconds: float = 0.0,
    record_replies: bool = True,
    timeout: float = 120.0,
    planner_interval: float = 0.0,
    min_stream_seconds: float = 0.0,
) -> Run:
    """Create every instance, stream while planners query, then collect the final state.

    ``min_stream_seconds`` paces the agents so the stream lasts at least that long,
    however fast the daemon ingests (so planners get answers mid-stream).
    """
    run = Run(plans, steps)
    with zenoh.open(daemon.client_config()) as s:
        create_all(s, plans, service_id=daemon.service_id)
        bounds = np.linspace(0, len(plans), agents + 1).astype(int)
        if plans != make_plans(len(plans), seed=plans[0].family):
            raise ValueError("plans must be make_plans(n, seed=...) as made (agents rebuild them)")
        procs = [
            _Agent(daemon.endpoint, int(a), int(b), len(plans), steps, plans[0].family)
            for a, b in zip(bounds[:-1], bounds[1:], strict=True)
            if b > a
        ]
        try:
            for a in procs:
                a.expect("ready")
            if idle_seconds > 0:
                stop, threads = _planners(
                    daemon.endpoint,
                    run,
                    planners,
                    run.idle_latencies,
                    record=False,
                    interval=planner_interval,
                )
                time.sleep(idle_seconds)
                stop.set()
                for t in threads:
                    t.join()
            stop, threads = _planners(
                daemon.endpoint,
                run,
                planners,
                run.latencies,
                record=record_replies,
                interval=planner_interval,
            )
            try:
                time.sleep(0.2)  # the planners are connected and querying
                t0 = time.perf_counter()
                for a in procs:
                    a.send(f"go {min_stream_seconds}\n")
                for a in procs:
                    run.sent += int(a.expect("sent").split()[1])
                _wait_all_seen(
                    s, daemon.service_id, plans, steps, deadline=time.monotonic() + timeout
                )
                run.stream_seconds = time.perf_counter() - t0
            finally:
                stop.set()
                for t in threads:
                    t.join()
        finally:
            for a in procs:
                a.close()
        _collect(s, daemon.service_id, run, timeout)
    return run


def _wait_all_seen(
    s: zenoh.Session, service_id: str, plans: list[Plan], steps: int, *, deadline: float
) -> None:
    """Until ``list`` shows every instance at its last seq (one query for all)."""
    want = {p.name: expected_for(p, messages_for(p, steps), with_model=False)[1].seq for p in plans}
    while True:
        try:
            listed = admin(s, service_id, "list", timeout=10.0)["instances"]
        except TimeoutError:  # a slow answer under load is measured by the planners
            listed = []
        got = {i["name"]: i["seq"] for i in listed}
        if all(got.get(n) == seq for n, seq in want.items()):
            return
        if time.monotonic() > deadline:
            behind = [n for n, seq in want.items() if got.get(n) != seq]
            raise TimeoutError(
                f"{len(behind)} instances never reached their last seq, e.g. {behind[:5]}"
            )
        time.sleep(0.05)


def _collect(s: zenoh.Session, service_id: str, run: Run, timeout: float) -> None:
    """``info`` of every instance (once the last completion-only messages are in too) and
    its final predictions, plain and for a what-if vector."""
    deadline = time.monotonic() + timeout
    for p in run.plans:
        exp = expected_for(p, messages_for(p, run.steps), with_model=False)[1]
        while True:
            got = info(s, p.name)
            if got["counters"] == exp.counters or time.monotonic() > deadline:
                break
            time.sleep(0.02)
        run.infos[p.name] = got
        what_if = np.random.default_rng(p.seed + 1).random(p.n_features).tolist()
        run.final[p.name] = (
            query(s, keys.predict(p.name), predict_to_wire()),
            query(s, keys.predict(p.name), predict_to_wire(what_if)),
        )
    run.list_counters = admin(s, service_id, "list")["counters"]


# ---------------------------------------------------------------------- checks
def _same(pred, body: dict, with_outcomes: bool, atol: float = 1e-12) -> bool:
    ok = np.allclose(pred.rewards, body["rewards"], rtol=0, atol=atol) and np.allclose(
        pred.uncertainties, body["uncertainties"], rtol=0, atol=atol
    )
    if with_outcomes:
        ok = (
            ok
            and body["outcomes"] is not None
            and np.allclose(pred.outcomes, body["outcomes"], rtol=0, atol=atol)
        )
    return bool(ok)


def verify(run: Run) -> list[str]:
    """Every discrepancy between the service and the reference models, as sentences."""
    problems = list(dict.fromkeys(run.errors))[:20]
    if run.list_counters.get("bad_key") or run.list_counters.get("unknown_instance"):
        problems.append(f"service counters: {run.list_counters}")
    by_name: dict[str, list[Reply]] = {}
    for r in run.replies:
        by_name.setdefault(r.name, []).append(r)
    for p in run.plans:
        replies = by_name.get(p.name, [])
        unmatched = {id(r): r for r in replies}
        by_seq: dict[int | None, list[Reply]] = {}
        for r in replies:
            by_seq.setdefault(r.seq, []).append(r)

        def visit(model, seq, by_seq=by_seq, unmatched=unmatched, n=p.n_actions):
            waiting = [r for r in by_seq.get(seq, []) if id(r) in unmatched]
            if not waiting:
                return
            pred = model.predict()
            for r in waiting:
                if len(r.rewards) == n + 2 and _same(pred, r.__dict__, r.outcomes is not None):
                    del unmatched[id(r)]

        model, exp = expected_for(p, messages_for(p, run.steps), visit=visit)
        if unmatched:
            r = next(iter(unmatched.values()))
            problems.append(
                f"{p.name}: {len(unmatched)} of {len(replies)} replies during the "
                f"run match no state of the reference (first: seq {r.seq})"
            )
        got = run.infos.get(p.name)
        if got is None:
            problems.append(f"{p.name}: no info")
            continue
        dims = (got["n_features"], got["n_actions"], got["n_rewards"])
        if dims != (p.n_features, p.n_actions, p.n_rewards):
            problems.append(f"{p.name}: dimensions {dims}")
        if got["counters"] != exp.counters:
            problems.append(f"{p.name}: counters {got['counters']}, expected {exp.counters}")
        if (got["seq"], got["pending"], got["model_steps"]) != (
            exp.seq,
            exp.pending,
            exp.counters["steps"],
        ):
            problems.append(
                f"{p.name}: seq/pending/model_steps {got['seq']}/{got['pending']}/"
                f"{got['model_steps']}, expected {exp.seq}/{exp.pending}/"
                f"{exp.counters['steps']}"
            )
        plain, what_if = run.final[p.name]
        if plain["seq"] != exp.seq or not _same(model.predict(), plain, True):
            problems.append(f"{p.name}: final prediction differs from the reference model")
        vec = np.random.default_rng(p.seed + 1).random(p.n_features)
        if not _same(model.predict(vec), what_if, True):
            problems.append(f"{p.name}: what-if prediction differs from the reference model")
    return problems


def percentiles(xs: list[float]) -> tuple[float, float]:
    """(p50, p99) in milliseconds."""
    if not xs:
        return float("nan"), float("nan")
    a = np.asarray(xs) * 1e3
    return float(np.percentile(a, 50)), float(np.percentile(a, 99))


# ---------------------------------------------------------------------- agent process
def _agent_main(endpoint: str, first: int, last: int, n_plans: int, steps: int, seed: int) -> None:
    plans = make_plans(n_plans, seed=seed)[first:last]
    encoded = [[codec.encode(m) for m in messages_for(p, steps)] for p in plans]
    with zenoh.open(client_config(endpoint)) as s:
        pubs = [
            s.declare_publisher(
                keys.step(p.name),
                congestion_control=zenoh.CongestionControl.BLOCK,
                reliability=zenoh.Reliability.RELIABLE,
            )
            for p in plans
        ]
        deadline = time.monotonic() + 20
        while not all(pub.matching_status.matching for pub in pubs):
            if time.monotonic() > deadline:
                print("error: publishers never matched", flush=True)
                return
            time.sleep(0.01)
        print("ready", flush=True)
        words = sys.stdin.readline().split()
        if not words or words[0] != "go":
            return
        min_seconds = float(words[1]) if len(words) > 1 else 0.0
        sent = 0
        rounds = max(len(e) for e in encoded)
        start = time.monotonic()
        # Interleaved across instances, each instance's own order kept.
        for i in range(rounds):
            for pub, msgs in zip(pubs, encoded, strict=True):
                if i < len(msgs):
                    pub.put(msgs[i])
                    sent += 1
            lag = start + min_seconds * (i + 1) / rounds - time.monotonic()
            if lag > 0:
                time.sleep(lag)
        print(f"sent {sent}", flush=True)
        sys.stdin.read()  # keep the session (and what it still queues) until told to stop


if __name__ == "__main__":
    if len(sys.argv) == 8 and sys.argv[1] == "agent":
        _agent_main(sys.argv[2], *(int(a) for a in sys.argv[3:]))
    else:
        print(json.dumps({"usage": "load.py agent ENDPOINT FIRST LAST N_PLANS STEPS SEED"}))
        sys.exit(2)
