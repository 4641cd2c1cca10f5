"""Speed of the daemon against bare Zenoh, measured in the same run (issue 3 "Speed").

Starts a real ``fnc-service serve`` subprocess and a *bare* Zenoh server (a router-mode
session in a subprocess with a plain counting subscriber and a plain queryable replying
a payload the size of a real predict reply), both on free 127.0.0.1 ports, and measures:

(a) ingestion of M=16, N=4, K=2 steps from one client (BLOCK + RELIABLE publisher,
    msgpack ``{seq, sensors, rewards, actions}``): steps/s as accepted by the daemon
    (its ``info`` counters, polled until every step is counted) and loss
    (sent - steps - duplicates - rejected), against the bare subscriber's msgs/s;
(b) predict round trips (sequential queries from one client session, interleaved in
    blocks between daemon and bare queryable so that load from elsewhere on the machine
    hits both alike): p50/p99 and their ratios;
(c) the same round trips while another client process floods steps (another instance
    on the daemon; the bare subscriber for the baseline).

::

    .venv/bin/python bench/bench_service.py                 # 30,000 steps, 3,000 queries
    .venv/bin/python bench/bench_service.py --quick         # a smoke run (~15 s)
    .venv/bin/python bench/bench_service.py --steps 50000 --queries 5000
    .venv/bin/python bench/bench_service.py --profile /tmp/ingest.txt   # py-spy on the
                                         # daemon during ingestion (py-spy must be on PATH
                                         # or in .venv/bin; not a project dependency)

Targets (issue 3): ingestion >= 20,000 steps/s with zero loss; predict p50 <= 2x and
p99 <= 3x the bare queryable's. The script prints figures and PASS/MISS; it never fails
a build (speed is not checked by timed tests).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import zenoh

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
sys.path.insert(0, str(ROOT))

from support.daemon import client_config, free_port, start_daemon  # noqa: E402
from support.wire import admin, info, step_publisher  # noqa: E402

from protocol import codec, keys  # noqa: E402
from protocol.messages import predict_to_wire, step_to_wire  # noqa: E402

__all__ = ["main", "make_steps", "percentiles"]

M, N, K = 16, 4, 2
SERVICE_ID = "bench"
#: Keys of the bare baseline: not protocol keys, just what a plain Zenoh app would use.
BARE_STEP, BARE_PREDICT, BARE_COUNT = "bare/step", "bare/predict", "bare/count"
TARGET_STEPS_PER_S = 20_000
TARGET_P50_RATIO, TARGET_P99_RATIO = 2.0, 3.0


# ---------------------------------------------------------------------- helpers
def make_steps(n: int, *, seed: int = 0, start: int = 0) -> list[bytes]:
    """``n`` encoded full steps (fuzzy sensors, one reward channel absent 30% of the time,
    one action of N taken), seq ``start`` .. ``start+n-1``."""
    rng = np.random.default_rng(seed)
    sensors = rng.random((n, M))
    rewards = rng.random((n, K))
    absent = rng.random((n, K)) < 0.3
    arms = rng.integers(0, N, n)
    out = []
    for i in range(n):
        r = [None if absent[i, k] else float(rewards[i, k]) for k in range(K)]
        a = np.zeros(N, dtype=int)
        a[arms[i]] = 1
        out.append(codec.encode(step_to_wire(start + i, sensors[i], r, a)))
    return out


def percentiles(xs: list[float]) -> tuple[float, float]:
    """(p50, p99) in microseconds."""
    a = np.asarray(xs) * 1e6
    return float(np.percentile(a, 50)), float(np.percentile(a, 99))


def _ok_payload(replies: list) -> bytes:
    if not replies or replies[0].ok is None:
        detail = replies[0].err.payload.to_bytes() if replies else b"no reply"
        raise RuntimeError(f"query failed: {detail!r}")
    return replies[0].ok.payload.to_bytes()


def _time_queries(
    session: zenoh.Session,
    key: str,
    payload: bytes | None,
    n: int,
    *,
    max_seconds: float = float("inf"),
) -> list[float]:
    out = []
    end = time.perf_counter() + max_seconds
    for _ in range(n):
        if time.perf_counter() > end:
            break
        t = time.perf_counter()
        replies = list(session.get(key, payload=payload, timeout=10.0))
        out.append(time.perf_counter() - t)
        _ok_payload(replies)
    return out


def _router_config(endpoint: str) -> zenoh.Config:
    conf = zenoh.Config()
    conf.insert_json5("mode", '"router"')
    conf.insert_json5("listen/endpoints", json.dumps([endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "false")
    return conf


class _Child:
    """A subprocess of this script that prints one ready line and runs until stdin closes."""

    def __init__(self, *args: str, env: dict[str, str] | None = None) -> None:
        extra = env or {}
        env = {**os.environ, **extra}
        env["PYTHONPATH"] = os.pathsep.join([str(ROOT), *filter(None, [env.get("PYTHONPATH")])])
        env.setdefault("RUST_LOG", "warn")
        self.proc = subprocess.Popen(
            [sys.executable, __file__, *args],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
            env=env,
        )
        line = self.proc.stdout.readline()  # type: ignore[union-attr]
        if not line.startswith("ready"):
            self.proc.kill()
            self.proc.wait()
            raise RuntimeError(f"child {args[0]} did not start: {line!r}")

    def finish(self, timeout: float = 30.0) -> str:
        """Close its stdin (= stop), return what it printed after the ready line."""
        try:
            out, _ = self.proc.communicate(input="", timeout=timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            out, _ = self.proc.communicate()
        return out


# ---------------------------------------------------------------------- child modes
def bare_server(endpoint: str, reply_bytes: int, work_us: float = 0.0) -> None:
    """The baseline: a plain router, a counting subscriber, a fixed-size reply queryable.

    With ``work_us`` the subscriber busy-waits that long per message (holding the GIL, as
    the daemon's step handling does): Zenoh with a consumer as slow as the daemon, which
    shows what BLOCK back-pressure alone does to queries during a flood.
    """
    reply = b"\x00" * reply_bytes
    count = [0]
    work = work_us / 1e6

    def on_sample(_sample: zenoh.Sample) -> None:
        if work:
            end = time.perf_counter() + work
            while time.perf_counter() < end:
                pass
        count[0] += 1  # one callback thread per subscriber: no lock needed

    def on_predict(query: zenoh.Query) -> None:
        query.reply(query.key_expr, reply)

    def on_count(query: zenoh.Query) -> None:
        query.reply(query.key_expr, codec.encode(count[0]))

    with zenoh.open(_router_config(endpoint)) as s:
        s.declare_subscriber(BARE_STEP, on_sample)
        s.declare_queryable(BARE_PREDICT, on_predict)
        s.declare_queryable(BARE_COUNT, on_count)
        print("ready", flush=True)
        sys.stdin.read()


def flood_client(endpoint: str, key: str, start: int) -> None:
    """Publish steps as fast as the receiver takes them until stdin closes; print the count."""
    stop = threading.Event()
    threading.Thread(target=lambda: (sys.stdin.read(), stop.set()), daemon=True).start()
    batch = 2_000
    with zenoh.open(client_config(endpoint)) as s:
        pub = s.declare_publisher(
            key,
            congestion_control=zenoh.CongestionControl.BLOCK,
            reliability=zenoh.Reliability.RELIABLE,
        )
        deadline = time.monotonic() + 10
        while not pub.matching_status.matching and time.monotonic() < deadline:
            time.sleep(0.01)
        print("ready", flush=True)
        sent, seq = 0, start
        while not stop.is_set():
            for m in make_steps(batch, seed=seq, start=seq):
                pub.put(m)
                sent += 1
                if stop.is_set():
                    break
            seq += batch
        print(sent, flush=True)


# ---------------------------------------------------------------------- phases
def _counted(session: zenoh.Session, name: str) -> tuple[int, int, int]:
    c = info(session, name)["counters"]
    return c["steps"], c["duplicates"], c["rejected"]


def _wait_counted(read, sent: int, *, quiet: float = 3.0) -> tuple[float, tuple]:
    """Poll ``read()`` until it accounts for ``sent`` messages or stops moving for
    ``quiet`` seconds; returns (time it was seen complete, last reading)."""
    last, last_change = None, time.perf_counter()
    while True:
        got = read()
        now = time.perf_counter()
        if sum(got) >= sent:
            return now, got
        if got != last:
            last, last_change = got, now
        elif now - last_change > quiet:
            return now, got
        time.sleep(0.005)


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of process ``pid`` (Linux /proc; NaN elsewhere)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return float("nan")
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def ingest_daemon(
    qs: zenoh.Session,
    ps: zenoh.Session,
    name: str,
    msgs: list[bytes],
    profile: str | None,
    pid: int,
) -> dict:
    pub = step_publisher(ps, name)
    _wait_matching(pub)
    spy = _start_profile(profile, pid)
    cpu0 = cpu_seconds(pid)
    t0 = time.perf_counter()
    for m in msgs:
        pub.put(m)
    t_sent = time.perf_counter() - t0
    t_done, (steps, dups, rej) = _wait_counted(lambda: _counted(qs, name), len(msgs))
    cpu = cpu_seconds(pid) - cpu0
    _stop_profile(spy, profile)
    pub.undeclare()
    return {
        "rate": steps / (t_done - t0),
        "sent_s": t_sent,
        "sent": len(msgs),
        "counted": steps,
        "cpu_us": cpu / max(steps, 1) * 1e6,
        "dups": dups,
        "rejected": rej,
        "loss": len(msgs) - steps - dups - rej,
    }


def ingest_bare(qs: zenoh.Session, ps: zenoh.Session, msgs: list[bytes], pid: int) -> dict:
    pub = ps.declare_publisher(
        BARE_STEP,
        congestion_control=zenoh.CongestionControl.BLOCK,
        reliability=zenoh.Reliability.RELIABLE,
    )
    _wait_matching(pub)

    def read() -> tuple[int]:
        return (codec.decode(_ok_payload(list(qs.get(BARE_COUNT, timeout=5.0)))),)

    base = read()[0]
    cpu0 = cpu_seconds(pid)
    t0 = time.perf_counter()
    for m in msgs:
        pub.put(m)
    t_sent = time.perf_counter() - t0
    t_done, (got,) = _wait_counted(lambda: (read()[0] - base,), len(msgs))
    cpu = cpu_seconds(pid) - cpu0
    pub.undeclare()
    return {
        "rate": got / (t_done - t0),
        "sent_s": t_sent,
        "sent": len(msgs),
        "counted": got,
        "cpu_us": cpu / max(got, 1) * 1e6,
        "dups": 0,
        "rejected": 0,
        "loss": len(msgs) - got,
    }


def _wait_matching(pub: zenoh.Publisher, timeout: float = 10.0) -> None:
    deadline = time.monotonic() + timeout
    while not pub.matching_status.matching:
        if time.monotonic() > deadline:
            raise TimeoutError("publisher never matched a subscriber")
        time.sleep(0.005)


def _start_profile(out: str | None, pid: int):
    if out is None:
        return None
    spy = shutil.which("py-spy") or str(ROOT / ".venv" / "bin" / "py-spy")
    if not Path(spy).exists():
        raise SystemExit("--profile needs py-spy (pip install py-spy into .venv)")
    fmt = (
        "speedscope" if out.endswith(".json") else ("flamegraph" if out.endswith(".svg") else "raw")
    )
    # FNC_PYSPY_ARGS replaces the default "--nonblocking" (e.g. "--native": Rust frames
    # too, at the price of pausing the daemon at each sample).
    extra = os.environ.get("FNC_PYSPY_ARGS", "--nonblocking").split()
    proc = subprocess.Popen(
        [
            spy,
            "record",
            "--pid",
            str(pid),
            "--threads",
            "--rate",
            "1000",
            "--format",
            fmt,
            "-o",
            out,
            *extra,
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    time.sleep(1.0)  # py-spy needs a moment to attach
    return proc


def _stop_profile(proc, out: str | None) -> None:
    if proc is None:
        return
    proc.send_signal(2)  # SIGINT: py-spy writes its output and exits
    try:
        _, err = proc.communicate(timeout=30)
    except subprocess.TimeoutExpired:
        proc.kill()
        _, err = proc.communicate()
    print(
        f"py-spy profile written to {out}"
        if Path(out).exists()  # type: ignore[arg-type]
        else f"py-spy failed: {err.strip()[-500:]}",
        file=sys.stderr,
    )


def queries_interleaved(
    ds: zenoh.Session, bs: zenoh.Session, name: str, n: int, block: int = 250
) -> tuple[list[float], list[float]]:
    """``n`` daemon and ``n`` bare round trips, alternating blocks of ``block``."""
    req = codec.encode(predict_to_wire())
    d: list[float] = []
    b: list[float] = []
    _time_queries(ds, keys.predict(name), req, 50)  # warm up both paths
    _time_queries(bs, BARE_PREDICT, req, 50)
    while len(d) < n:
        k = min(block, n - len(d))
        d += _time_queries(ds, keys.predict(name), req, k)
        b += _time_queries(bs, BARE_PREDICT, req, k)
    return d, b


def queries_under_flood(
    session: zenoh.Session,
    key: str,
    n: int,
    endpoint: str,
    flood_keys: list[str],
    read_count,
    *,
    max_seconds: float,
) -> tuple[list[float], int, float]:
    """Up to ``n`` round trips on ``key`` (at most ``max_seconds``) while one flood client
    process per entry of ``flood_keys`` publishes to it; returns (latencies, messages the
    receiver counted during the queries, their duration)."""
    req = codec.encode(predict_to_wire())
    flooders: list[_Child] = []
    try:
        for fk in flood_keys:
            flooders.append(_Child("--flood-client", endpoint, fk, "0"))
        time.sleep(0.3)  # let the flood fill the queues first
        c0, t0 = read_count(), time.perf_counter()
        lat = _time_queries(session, key, req, n, max_seconds=max_seconds)
        c1, t1 = read_count(), time.perf_counter()
    finally:
        for f in flooders:
            f.finish()
    return lat, c1 - c0, t1 - t0


# ---------------------------------------------------------------------- main
def _server_env(args: argparse.Namespace) -> dict[str, str] | None:
    """Environment additions for the servers (daemon and bare), not for the clients."""
    return {"ZENOH_RUNTIME": args.zenoh_runtime} if args.zenoh_runtime else None


def _verdict(ok: bool) -> str:
    return "PASS" if ok else "MISS"


def run(args: argparse.Namespace) -> int:
    steps, queries = args.steps, args.queries
    msgs = make_steps(steps, seed=1)
    with tempfile.TemporaryDirectory(prefix="fnc-bench-") as tmp:
        d = start_daemon(
            Path(tmp) / "data",
            service_id=SERVICE_ID,
            config_file=args.daemon_config,
            env=_server_env(args),
        )
        bare = slow = None
        try:
            with zenoh.open(d.client_config()) as dq, zenoh.open(d.client_config()) as dp:
                floods = [f"flood-{i}" for i in range(args.flooders)]
                for name in ("ingest", "query", *floods):
                    admin(
                        dq,
                        SERVICE_ID,
                        "create",
                        name=name,
                        n_features=M,
                        n_actions=N,
                        n_rewards=K,
                        **({"params": args.params} if args.params else {}),
                    )
                # A history, so that predict does real work and the reply has its real size.
                qpub = step_publisher(dp, "query")
                _wait_matching(qpub)
                for m in make_steps(2_000, seed=2):
                    qpub.put(m)
                _wait_counted(lambda: _counted(dq, "query"), 2_000)
                reply_bytes = len(
                    _ok_payload(
                        list(
                            dq.get(
                                keys.predict("query"),
                                payload=codec.encode(predict_to_wire()),
                                timeout=5,
                            )
                        )
                    )
                )

                bare_ep = f"tcp/127.0.0.1:{free_port()}"
                bare = _Child("--bare-server", bare_ep, str(reply_bytes), env=_server_env(args))
                with (
                    zenoh.open(client_config(bare_ep)) as bq,
                    zenoh.open(client_config(bare_ep)) as bp,
                ):
                    ing_b = ingest_bare(bq, bp, msgs, bare.proc.pid)
                    ing_d = ingest_daemon(dq, dp, "ingest", msgs, args.profile, d.proc.pid)
                    lat_d, lat_b = queries_interleaved(dq, bq, "query", queries)
                    nf = max(queries // 2, 200)

                    def bare_count() -> int:
                        return codec.decode(_ok_payload(list(bq.get(BARE_COUNT, timeout=5))))

                    fl_d, fc_d, ft_d = queries_under_flood(
                        dq,
                        keys.predict("query"),
                        nf,
                        d.endpoint,
                        [keys.step(f) for f in floods],
                        lambda: sum(_counted(dq, f)[0] for f in floods),
                        max_seconds=args.flood_seconds,
                    )
                    fl_b, fc_b, ft_b = queries_under_flood(
                        bq,
                        BARE_PREDICT,
                        nf,
                        bare_ep,
                        [BARE_STEP] * args.flooders,
                        bare_count,
                        max_seconds=args.flood_seconds,
                    )
                # The same, with a bare subscriber that takes as long per message as the
                # daemon did per step.
                work_us = 1e6 / ing_d["rate"]
                slow_ep = f"tcp/127.0.0.1:{free_port()}"
                slow = _Child(
                    "--bare-server",
                    slow_ep,
                    str(reply_bytes),
                    f"{work_us:.1f}",
                    env=_server_env(args),
                )
                with zenoh.open(client_config(slow_ep)) as sq:
                    _time_queries(sq, BARE_PREDICT, None, 50)

                    def slow_count() -> int:
                        return codec.decode(_ok_payload(list(sq.get(BARE_COUNT, timeout=5))))

                    fl_s, fc_s, ft_s = queries_under_flood(
                        sq,
                        BARE_PREDICT,
                        nf,
                        slow_ep,
                        [BARE_STEP] * args.flooders,
                        slow_count,
                        max_seconds=args.flood_seconds,
                    )
        finally:
            if bare is not None:
                bare.finish()
            if slow is not None:
                slow.finish()
            code = d.stop()
    if code != 0:
        print(f"warning: daemon exited with {code}", file=sys.stderr)

    p50d, p99d = percentiles(lat_d)
    p50b, p99b = percentiles(lat_b)
    f50d, f99d = percentiles(fl_d)
    f50b, f99b = percentiles(fl_b)
    f50s, f99s = percentiles(fl_s)
    rows = [
        (
            "ingest steps/s (1 client)",
            f"{ing_d['rate']:,.0f}",
            f"{ing_b['rate']:,.0f}",
            f"{ing_d['rate'] / ing_b['rate']:.2f}",
            f">= {TARGET_STEPS_PER_S:,}  {_verdict(ing_d['rate'] >= TARGET_STEPS_PER_S)}",
        ),
        (
            "ingest server CPU us/step",
            f"{ing_d['cpu_us']:.1f}",
            f"{ing_b['cpu_us']:.1f}",
            f"{ing_d['cpu_us'] / ing_b['cpu_us']:.1f}",
            "(user+system, whole process)",
        ),
        (
            "ingest loss (of sent)",
            f"{ing_d['loss']} of {ing_d['sent']:,}",
            f"{ing_b['loss']} of {ing_b['sent']:,}",
            "",
            f"0  {_verdict(ing_d['loss'] == 0)}",
        ),
        (
            "predict p50 (us)",
            f"{p50d:,.0f}",
            f"{p50b:,.0f}",
            f"{p50d / p50b:.2f}",
            f"<= {TARGET_P50_RATIO:g}x  {_verdict(p50d <= TARGET_P50_RATIO * p50b)}",
        ),
        (
            "predict p99 (us)",
            f"{p99d:,.0f}",
            f"{p99b:,.0f}",
            f"{p99d / p99b:.2f}",
            f"<= {TARGET_P99_RATIO:g}x  {_verdict(p99d <= TARGET_P99_RATIO * p99b)}",
        ),
        (
            "flood: predict p50 (us)",
            f"{f50d:,.0f}",
            f"{f50b:,.0f}",
            f"{f50d / f50b:.2f}",
            f"unloaded x{f50d / p50d:.2f} (bare x{f50b / p50b:.2f})",
        ),
        (
            "flood: predict p99 (us)",
            f"{f99d:,.0f}",
            f"{f99b:,.0f}",
            f"{f99d / f99b:.2f}",
            f"unloaded x{f99d / p99d:.2f} (bare x{f99b / p99b:.2f})",
        ),
        ("flood: steps/s taken", f"{fc_d / ft_d:,.0f}", f"{fc_b / ft_b:,.0f}", "", ""),
        (
            f"flood, bare sub {work_us:.0f} us/msg",
            "",
            f"p50 {f50s:,.0f}",
            "",
            f"p99 {f99s:,.0f} us, {fc_s / ft_s:,.0f} msgs/s: Zenoh with a consumer as slow as "
            "the daemon",
        ),
    ]
    print(
        f"\nfnc-service vs bare Zenoh  (M={M} N={N} K={K}; {steps:,} steps, "
        f"{queries:,} queries, {len(fl_d):,}/{len(fl_b):,} under a flood by "
        f"{args.flooders} client(s); "
        f"predict reply {reply_bytes:,} B; {os.cpu_count()} cores)"
    )
    print(
        f"ingest: daemon put {ing_d['sent']:,} in {ing_d['sent_s']:.2f} s, counted "
        f"{ing_d['counted']:,} steps, {ing_d['dups']} duplicates, {ing_d['rejected']} rejected; "
        f"bare counted {ing_b['counted']:,}"
    )
    widths = (28, 16, 16, 7, 0)
    head = ("", "daemon", "bare zenoh", "ratio", "target")
    print("  ".join(h.ljust(w) if w else h for h, w in zip(head, widths, strict=True)))
    for row in rows:
        print("  ".join(c.ljust(w) if w else c for c, w in zip(row, widths, strict=True)))
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, default=30_000, help="steps to ingest (default 30000)")
    ap.add_argument(
        "--queries",
        type=int,
        default=3_000,
        help="sequential predict queries per server (default 3000)",
    )
    ap.add_argument("--quick", action="store_true", help="5,000 steps and 600 queries")
    ap.add_argument(
        "--params",
        type=json.loads,
        metavar="JSON",
        help="instance params of the three instances, e.g. the defaults of an "
        'older release to compare with it: \'{"trace_memory": 0.7, '
        '"learning_rate": 0.01, "reward_boost": false}\'',
    )
    ap.add_argument(
        "--flood-seconds",
        type=float,
        default=10.0,
        help="longest time spent querying under each flood (default 10)",
    )
    ap.add_argument(
        "--flooders",
        type=int,
        default=1,
        help="flood client processes in (c) (default 1; the daemon gets one instance each)",
    )
    ap.add_argument(
        "--zenoh-runtime",
        metavar="RON",
        help="ZENOH_RUNTIME for the servers only, e.g. '(rx: (worker_threads: 8))'",
    )
    ap.add_argument("--daemon-config", metavar="TOML", help="service config for the daemon (TOML)")
    ap.add_argument(
        "--profile",
        metavar="OUT",
        help="record the daemon with py-spy during ingestion (.svg, .json or raw)",
    )
    ap.add_argument(
        "--bare-server", nargs="+", metavar="ENDPOINT REPLY_BYTES [WORK_US]", help=argparse.SUPPRESS
    )
    ap.add_argument(
        "--flood-client", nargs=3, metavar=("ENDPOINT", "KEY", "START"), help=argparse.SUPPRESS
    )
    args = ap.parse_args(argv)
    if args.bare_server:
        bare_server(
            args.bare_server[0],
            int(args.bare_server[1]),
            float(args.bare_server[2]) if len(args.bare_server) > 2 else 0.0,
        )
        return 0
    if args.flood_client:
        flood_client(args.flood_client[0], args.flood_client[1], int(args.flood_client[2]))
        return 0
    if args.quick:
        args.steps, args.queries, args.flood_seconds = 5_000, 600, min(args.flood_seconds, 4.0)
    return run(args)


if __name__ == "__main__":
    sys.exit(main())
