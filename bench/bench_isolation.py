"""One client hurting everyone? Other clients' figures beside a hostile or heavy one.

Three scenarios, each on the real daemon (``python -m fnc_service serve``), each printing
the figure without and then with the offender, in the same run:

``stuck``   a separate process sends ``--stuck-queries`` predicts for a large reply
            (M=4000, N=30, outcomes on) and is then SIGSTOPped (it stops reading its
            socket); meanwhile a second client predicts on a tiny instance (p50/p99).
``heavy``   one client streams all-ones steps into a large instance (M=``--heavy-m``,
            N=1: a step adds up to 2*M^2 transitions) while a second client predicts on a
            tiny instance (p50/p99); reports the heavy instance's model_bytes and how
            many of its steps the memory budget (``--budget``) refused.
``subscriber`` a separate process subscribes to ``fnc/**`` and is SIGSTOPped while one
            session floods ``fnc/x/step`` with ~3 KB BLOCK puts; meanwhile another session
            steps instance y (``--y-steps``, one every 0.5 s) and a third polls y's info:
            how long until each y step is applied, and the flood's rate. Run once with
            the daemon's ``fnc-forward-drop`` rule replaced by one that matches nothing
            (the behaviour before it) and once as shipped, in the same run.
``parked``  step intake (M=16, N=4) before and after one session sends ``--parks``
            predicts waiting for a far ``min_seq``; then what another client's ``min_seq``
            predict on that instance gets.

::

    .venv/bin/python bench/bench_isolation.py [--scenario stuck|heavy|subscriber|parked|all]

Run it on an older checkout (copy this file and tests/support/hostile.py into it) for
the figures before a change: the daemon runs the code of the tree the script sits in.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import zenoh

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

from support.daemon import start_daemon  # noqa: E402
from support.hostile import (  # noqa: E402
    StepFlood,
    release,
    start_stuck_querier,
    start_stuck_subscriber,
)
from support.wire import admin, info, step_publisher  # noqa: E402

from protocol import codec, keys  # noqa: E402
from protocol.messages import step_to_wire  # noqa: E402


def pcts(xs: list[float]) -> tuple[float, float]:
    a = np.array(xs) * 1e3
    return float(np.percentile(a, 50)), float(np.percentile(a, 99))


def fmt(xs: list[float]) -> str:
    p50, p99 = pcts(xs)
    return f"p50 {p50:8.2f} ms  p99 {p99:8.2f} ms  max {max(xs) * 1e3:8.1f} ms  (n={len(xs)})"


def ask(
    session: zenoh.Session, name: str, n: int, *, pause: float = 0.005, timeout: float = 60.0
) -> list[float]:
    """n predict round trips (outcomes off) on ``name``; seconds each."""
    out = []
    payload = codec.encode({"outcomes": False})
    for _ in range(n):
        t = time.perf_counter()
        replies = list(session.get(keys.predict(name), payload=payload, timeout=timeout))
        out.append(time.perf_counter() - t)
        if not replies or replies[0].ok is None:
            raise RuntimeError(f"predict on {name} failed: {replies!r}")
        time.sleep(pause)
    return out


def stuck(queries: int, stuck_queries: int, config: str) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        cfg = Path(tmp) / "svc.toml"
        cfg.write_text(config)
        with (
            start_daemon(Path(tmp) / "data", config_file=cfg) as d,
            zenoh.open(d.client_config()) as s,
        ):
            admin(s, "test", "create", name="tiny", n_features=4, n_actions=2)
            admin(s, "test", "create", name="big", n_features=4000, n_actions=30)
            base = ask(s, "tiny", queries)
            print(f"stuck: victim predict, no hostile client   {fmt(base)}", flush=True)
            proc = start_stuck_querier(
                d.endpoint, keys.predict("big"), stuck_queries, codec.encode({"outcomes": True})
            )
            try:
                t0 = time.monotonic()
                hurt = ask(s, "tiny", queries)
                print(
                    f"stuck: victim predict, hostile SIGSTOPped  {fmt(hurt)}  "
                    f"({time.monotonic() - t0:.1f} s)",
                    flush=True,
                )
            finally:
                release(proc)


def heavy(queries: int, m: int, steps: int, budget: int) -> None:
    config = (
        f"[snapshot]\nevery_steps = 0\nevery_seconds = 0\n[limits]\nmax_model_bytes = {budget}\n"
    )
    with tempfile.TemporaryDirectory() as tmp:
        cfg = Path(tmp) / "svc.toml"
        cfg.write_text(config)
        with (
            start_daemon(Path(tmp) / "data", config_file=cfg) as d,
            zenoh.open(d.client_config()) as s,
            zenoh.open(d.client_config()) as hs,
        ):
            admin(s, "test", "create", name="tiny", n_features=4, n_actions=2)
            admin(s, "test", "create", name="heavy", n_features=m, n_actions=1)
            base = ask(s, "tiny", queries)
            print(f"heavy: victim predict, heavy instance idle   {fmt(base)}", flush=True)
            done = threading.Event()
            took: dict[str, float] = {}

            def feed() -> None:
                pub = step_publisher(hs, "heavy")
                ones = [1.0] * m
                t = time.perf_counter()
                for seq in range(steps):
                    pub.put(codec.encode(step_to_wire(seq, ones, [1.0], [1.0])))
                deadline = time.monotonic() + 600
                while time.monotonic() < deadline:
                    got = info(hs, "heavy")
                    c = got["counters"]
                    if c["steps"] + c["rejected"] >= steps:
                        break
                    time.sleep(0.05)
                took["s"] = time.perf_counter() - t
                done.set()

            feeder = threading.Thread(target=feed)
            feeder.start()
            hurt: list[float] = []
            while not done.is_set():
                hurt += ask(s, "tiny", 1)
            feeder.join()
            got = info(s, "heavy")
            print(f"heavy: victim predict, heavy instance steps  {fmt(hurt)}", flush=True)
            print(
                f"heavy: M={m} N=1, {steps} all-ones steps in {took['s']:.1f} s: "
                f"applied {got['counters']['steps']}, refused {got['counters']['rejected']}, "
                f"model_bytes {got['model_bytes'] / 1e6:.0f} MB (budget {budget / 1e6:.0f} MB)",
                flush=True,
            )


#: The daemon's embedded Zenoh defaults (fnc_service/zconfig.py) as a file, with the
#: ``fnc-forward-drop`` rule replaced by one on a key nobody uses: the daemon before it.
_WITHOUT_FORWARD_DROP = """{
  mode: "router",
  scouting: { multicast: { enabled: false } },
  transport: { link: { tx: { queue: { congestion_control: {
    block: { wait_before_close: 30000000 } } } } } },
  qos: { network: [ { id: "fnc-forward-drop", messages: ["put"], flows: ["egress"],
    key_exprs: ["bench/unused/**"], overwrite: { congestion_control: "drop" } } ] },
}
"""


def _y_steps(
    s: zenoh.Session, planner: zenoh.Session, first: int, count: int, limit: float
) -> list[float]:
    """Seconds until each of ``count`` y steps is seen by ``planner``'s info (``limit``
    if never: then the rest are skipped and counted as ``limit`` too)."""
    pub = step_publisher(s, "y")
    out: list[float] = []
    for seq in range(first, first + count):
        t = time.monotonic()
        pub.put(codec.encode(step_to_wire(seq, [0.5, 0.5], [1.0], [1.0])))
        while time.monotonic() - t < limit:
            replies = list(planner.get(keys.info("y"), timeout=min(5.0, limit)))
            if (
                replies
                and replies[0].ok is not None
                and codec.decode(replies[0].ok.payload.to_bytes())["seq"] == seq
            ):
                break
            time.sleep(0.01)
        out.append(min(time.monotonic() - t, limit))
        if out[-1] >= limit:
            return out + [limit] * (first + count - seq - 1)
        time.sleep(0.5)
    return out


def _x_taken(session: zenoh.Session) -> int | None:
    """Flood puts the daemon took on x (applied, duplicate or refused); None: no info."""
    replies = list(session.get(keys.info("x"), timeout=5.0))
    if not replies or replies[0].ok is None:
        return None
    c = codec.decode(replies[0].ok.payload.to_bytes())["counters"]
    return c["steps"] + c["duplicates"] + c["rejected"]


def subscriber(y_steps: int, limit: float) -> None:
    for label, zconf in (
        ("rule replaced (before)", _WITHOUT_FORWARD_DROP),
        ("as shipped (after)", None),
    ):
        _subscriber_run(label, zconf, y_steps, limit)


def _subscriber_run(label: str, zconf: str | None, y_steps: int, limit: float) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        cfg = Path(tmp) / "svc.toml"
        cfg.write_text("[snapshot]\nevery_steps = 0\nevery_seconds = 0\n")
        zpath = None
        if zconf is not None:
            zpath = Path(tmp) / "zenoh.json5"
            zpath.write_text(zconf)
        with (
            start_daemon(Path(tmp) / "data", config_file=cfg, zenoh_config=zpath) as d,
            zenoh.open(d.client_config()) as s,
            zenoh.open(d.client_config()) as flooder,
            zenoh.open(d.client_config()) as planner,
        ):
            admin(s, "test", "create", name="x", n_features=2, n_actions=1)
            admin(s, "test", "create", name="y", n_features=2, n_actions=1)
            flood = StepFlood(flooder, "x").start()
            time.sleep(1.0)
            n0, t0 = flood.sent, time.monotonic()
            base = _y_steps(s, planner, 0, y_steps, limit)
            rate = (flood.sent - n0) / (time.monotonic() - t0)
            print(
                f"subscriber [{label}]: flood only       y applied after "
                f"p50 {np.median(base) * 1e3:8.1f} ms  max {max(base) * 1e3:8.1f} ms  "
                f"flood {rate:7,.0f} puts/s sent, daemon took {_x_taken(s)} in all",
                flush=True,
            )
            proc = start_stuck_subscriber(d.endpoint, f"{keys.DEFAULT_PREFIX}/**")
            try:
                time.sleep(2.0)
                n0, t0 = flood.sent, time.monotonic()
                hurt = _y_steps(s, planner, y_steps, y_steps, limit)
                rate = (flood.sent - n0) / (time.monotonic() - t0)
                late = sum(x >= limit for x in hurt)
                print(
                    f"subscriber [{label}]: + fnc/** SIGSTOPped y applied after "
                    f"p50 {np.median(hurt) * 1e3:8.1f} ms  max {max(hurt) * 1e3:8.1f} ms  "
                    f"flood {rate:7,.0f} puts/s sent, daemon took {_x_taken(s)} in all "
                    f"({late} of {y_steps} y steps not within {limit:.0f} s)",
                    flush=True,
                )
            finally:
                flood.stop(60)
                release(proc)


def _intake(session: zenoh.Session, name: str, first: int, count: int) -> float:
    """Steps/s for ``count`` M=16, N=4 steps from seq ``first``, until all are observed."""
    pub = step_publisher(session, name)
    rng = np.random.default_rng(first)
    msgs = [
        codec.encode(step_to_wire(first + i, rng.random(16).round(3), [1.0], [1.0, 0.0, 0.0, 1.0]))
        for i in range(count)
    ]
    t = time.perf_counter()
    for m in msgs:
        pub.put(m)
    while info(session, name)["seq"] != first + count - 1:
        time.sleep(0.01)
    return count / (time.perf_counter() - t)


def parked(steps: int, parks: int) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        cfg = Path(tmp) / "svc.toml"
        cfg.write_text(
            "[snapshot]\nevery_steps = 0\nevery_seconds = 0\n[limits]\nmax_wait_ms = 60000\n"
        )
        with (
            start_daemon(Path(tmp) / "data", config_file=cfg) as d,
            zenoh.open(d.client_config()) as s,
            zenoh.open(d.client_config()) as hs,
        ):
            admin(s, "test", "create", name="a", n_features=16, n_actions=4)
            base = _intake(s, "a", 0, steps)
            print(f"parked: intake, nothing parked            {base:9,.0f} steps/s", flush=True)
            t = time.perf_counter()
            handlers = [
                hs.get(
                    keys.predict("a"),
                    timeout=120,
                    payload=codec.encode(
                        {"min_seq": 10**9 + i, "outcomes": False, "timeout_ms": 60_000}
                    ),
                )
                for i in range(parks)
            ]
            sent = time.perf_counter() - t
            time.sleep(0.5)
            hurt = _intake(s, "a", steps, steps)
            print(
                f"parked: intake, {parks:,} min_seq predicts sent in {sent:.2f} s "
                f"{hurt:9,.0f} steps/s",
                flush=True,
            )
            other = list(
                s.get(
                    keys.predict("a"),
                    timeout=5,
                    payload=codec.encode({"min_seq": 10**9, "outcomes": False, "timeout_ms": 100}),
                )
            )
            err = (
                codec.decode(other[0].err.payload.to_bytes())
                if other and other[0].err is not None
                else None
            )
            print(f"parked: another client's min_seq predict: {err}", flush=True)
            del handlers


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--scenario", choices=("stuck", "heavy", "subscriber", "parked", "all"), default="all"
    )
    ap.add_argument("--queries", type=int, default=300)
    ap.add_argument("--stuck-queries", type=int, default=400)
    ap.add_argument("--heavy-m", type=int, default=4000)
    ap.add_argument("--heavy-steps", type=int, default=12)
    ap.add_argument(
        "--budget",
        type=int,
        default=1_000_000_000,
        help="limits.max_model_bytes in the heavy scenario",
    )
    ap.add_argument("--intake-steps", type=int, default=20_000)
    ap.add_argument("--parks", type=int, default=10_000)
    ap.add_argument("--y-steps", type=int, default=8)
    ap.add_argument(
        "--y-limit",
        type=float,
        default=20.0,
        help="seconds to wait for one y step in the subscriber scenario",
    )
    args = ap.parse_args()
    print(f"machine: nproc={os.cpu_count()}", flush=True)
    if args.scenario in ("stuck", "all"):
        stuck(args.queries, args.stuck_queries, "[snapshot]\nevery_steps = 0\nevery_seconds = 0\n")
    if args.scenario in ("heavy", "all"):
        heavy(args.queries, args.heavy_m, args.heavy_steps, args.budget)
    if args.scenario in ("subscriber", "all"):
        subscriber(args.y_steps, args.y_limit)
    if args.scenario in ("parked", "all"):
        parked(args.intake_steps, args.parks)


if __name__ == "__main__":
    main()
