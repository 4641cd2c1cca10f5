"""What survives an outage: plain BLOCK publisher vs Zenoh advanced pub/sub vs an outbox.

Bare Zenoh processes on 127.0.0.1 (no fnc daemon). A "daemon" process (router mode)
subscribes to one key and appends every sample it gets (seq, time) to a file with one
``os.write`` each, so a SIGKILLed process keeps what it received. A publisher process
(client mode) streams N numbered ~200 B msgpack steps at a steady rate. Scenarios:

* ``none``: no outage, unpaced (raw throughput and memory of each mechanism);
* ``link``: link cut. The publisher reaches the daemon through a relay router process
  (agent -> relay -> daemon, like an agent behind a site router); the relay is SIGKILLed
  and restarted on the same port ~2 s later. The daemon and its subscriber stay alive;
* ``restart``: the daemon is SIGKILLed and a new process restarted on the same port.

Mechanisms:

* ``plain``: ``declare_publisher(BLOCK, RELIABLE)`` + plain subscriber (baseline);
* ``advanced``: ``zenoh.ext`` advanced publisher (cache, miss detection heartbeat,
  publisher detection) + advanced subscriber (heartbeat recovery, history with late
  publisher detection, subscriber detection); misses it reports are counted;
* ``outbox``: plain BLOCK publisher that keeps unacknowledged seqs; when its matching
  status comes back it asks the daemon (query) for the last contiguous seq it *recorded*
  (a restarted daemon reads its file first, like a journal) and resends what follows.
  The daemon does not filter duplicates here, so they are counted as delivered.

"lost" is counted against everything all daemon processes of a run recorded::

    .venv/bin/python bench/bench_recovery.py [--quick] [--messages 10000] [--rate 1000] [--cache 0]
    .venv/bin/python bench/bench_recovery.py --quick --scenarios restart --mechs advanced --repeat 5

Outcomes vary from run to run (reconnect timing races), hence ``--repeat``.
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import shutil
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import msgpack
import numpy as np
import zenoh
import zenoh.ext as zx

__all__ = ["main"]

KEY = "bench/recovery/step"
LAST_KEY = "bench/recovery/last"
REC = struct.Struct("<Id")  # seq, receive wall time
MECHS = ("plain", "advanced", "outbox")
SCENARIOS = ("none", "link", "restart")
CHILD_DEADLINE = 180.0  # every child exits by itself after this, whatever happens


# ---------------------------------------------------------------------- configs
def _conf(mode: str, *, listen: int | None = None, connect: int | None = None) -> zenoh.Config:
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "false")
    conf.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{listen}"] if listen else []))
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{connect}"]))
        conf.insert_json5("connect/timeout_ms", "10000")
        # Reconnect quickly: ~0.45 s instead of ~3.5 s after a restart (docs/zenoh.md,
        # Reconnecting).
        conf.insert_json5("connect/retry", '{"period_init_ms": 200, "period_max_ms": 500}')
    return conf


def _watchdog(stop: threading.Event) -> None:
    # set from another thread: Event.set takes a lock, which a handler must not (it may
    # have interrupted that very lock, or a handler holding it for an earlier signal)
    signal.signal(signal.SIGTERM, lambda *_: threading.Thread(target=stop.set).start())
    timer = threading.Timer(CHILD_DEADLINE, lambda: os._exit(3))
    timer.daemon = True  # never what keeps a finished child alive
    timer.start()


def _wait(stop: threading.Event) -> None:
    while not stop.wait(0.2):
        pass


def _err(line: str) -> None:
    os.write(2, (line + "\n").encode())


# ---------------------------------------------------------------------- children
def role_daemon(a: argparse.Namespace) -> None:
    """The consumer: records every sample; outbox mode also answers its last seq."""
    stop = threading.Event()
    _watchdog(stop)
    zenoh.init_log_from_env_or("warn")
    seen: set[int] = set()
    if a.mech == "outbox" and os.path.exists(a.out):  # the "journal" a real daemon has
        raw = Path(a.out).read_bytes()
        seen.update(s for s, _ in REC.iter_unpack(raw[: len(raw) // REC.size * REC.size]))
    state = {"contig": -1}
    while state["contig"] + 1 in seen:
        state["contig"] += 1
    lock = threading.Lock()
    fd = os.open(a.out, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)

    def on_sample(sample: zenoh.Sample) -> None:
        seq = msgpack.unpackb(sample.payload.to_bytes())["seq"]
        os.write(fd, REC.pack(seq, time.time()))
        if a.mech == "outbox":
            with lock:
                seen.add(seq)
                while state["contig"] + 1 in seen:
                    state["contig"] += 1

    def on_last(query: zenoh.Query) -> None:
        with lock:
            last = state["contig"]
        query.reply(LAST_KEY, msgpack.packb(last))

    adv_keys: set[str] = set()

    def on_token(sample: zenoh.Sample) -> None:
        k = str(sample.key_expr)
        if k not in adv_keys:
            adv_keys.add(k)
            _err(f"ADVKEY {k}")

    keep = []
    with zenoh.open(_conf("router", listen=a.listen)) as s:
        if a.mech == "outbox":  # before the subscriber: matching implies it can answer
            keep.append(s.declare_queryable(LAST_KEY, on_last))
        if a.mech == "advanced":
            keep.append(s.liveliness().declare_subscriber(f"{KEY}/@adv/**", on_token, history=True))
            sub = zx.declare_advanced_subscriber(
                s,
                KEY,
                on_sample,
                history=zx.HistoryConfig(detect_late_publishers=True),
                recovery=zx.RecoveryConfig(heartbeat=True),
                subscriber_detection=True,
            )
            keep.append(sub.sample_miss_listener(lambda m: _err(f"MISS {m.nb} {m.source}")))
        else:
            sub = s.declare_subscriber(KEY, on_sample)
        keep.append(sub)
        print("READY", flush=True)
        _wait(stop)
    os.close(fd)


def role_relay(a: argparse.Namespace) -> None:
    """A router between the publisher and the daemon: killing it cuts the link."""
    stop = threading.Event()
    _watchdog(stop)
    zenoh.init_log_from_env_or("warn")
    with zenoh.open(_conf("router", listen=a.listen, connect=a.connect)):
        print("READY", flush=True)
        _wait(stop)


def _rss_mb() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def role_pub(a: argparse.Namespace) -> None:
    stop = threading.Event()
    _watchdog(stop)
    zenoh.init_log_from_env_or("warn")
    rng = np.random.default_rng(0)
    # A realistic step (16 sensors, 1 reward, 4 actions): ~200 B of msgpack.
    msgs = [
        msgpack.packb(
            {
                "seq": i,
                "sensors": rng.random(16).tolist(),
                "rewards": [float(rng.random())],
                "actions": (rng.random(4) < 0.5).astype(int).tolist(),
            }
        )
        for i in range(a.n)
    ]
    block, rel = zenoh.CongestionControl.BLOCK, zenoh.Reliability.RELIABLE
    stats: dict = {"bytes": len(msgs[0]), "resent": 0, "resends": 0, "acks": 0}
    conf = _conf("client", connect=a.connect)
    with zenoh.open(conf) as s, zenoh.open(conf) as qs:
        if a.mech == "advanced":
            pub = zx.declare_advanced_publisher(
                s,
                KEY,
                congestion_control=block,
                reliability=rel,
                cache=zx.CacheConfig(max_samples=a.cache),
                sample_miss_detection=zx.MissDetectionConfig(heartbeat=0.5),
                publisher_detection=True,
            )
        else:
            pub = s.declare_publisher(KEY, congestion_control=block, reliability=rel)
        # A put-less publisher on the same key only to watch the route (the advanced
        # publisher has no matching listener in the Python API).
        watch = s.declare_publisher(KEY)
        matching = threading.Event()
        lock = threading.RLock()  # one order: new puts and resends
        box: collections.deque[tuple[int, bytes]] = collections.deque()
        flags = {"need_resend": False}
        kick = threading.Event()

        def on_match(st: zenoh.MatchingStatus) -> None:
            if st.matching:
                matching.set()
                kick.set()
            else:
                matching.clear()
                with lock:
                    flags["need_resend"] = a.mech == "outbox"

        keep = [watch.declare_matching_listener(on_match)]
        if watch.matching_status.matching:
            matching.set()

        def ask_last() -> int | None:
            for r in qs.get(LAST_KEY, timeout=2.0):
                if r.ok is not None:
                    return int(msgpack.unpackb(r.ok.payload.to_bytes()))
            return None

        def ack_loop() -> None:  # acks every 0.2 s; resends after a reconnect
            while not stop.is_set():
                kick.wait(0.2)
                kick.clear()
                if not matching.is_set():
                    continue
                last = ask_last()
                if last is None:
                    continue
                stats["acks"] += 1
                with lock:
                    while box and box[0][0] <= last:
                        box.popleft()
                    stale = (
                        box
                        and not flags["need_resend"]
                        and done.is_set()
                        and time.monotonic() - flags.get("last_progress", 0) > 1.0
                    )
                    if flags["need_resend"] or stale:
                        for _, m in box:
                            pub.put(m)
                        stats["resent"] += len(box)
                        stats["resends"] += 1
                        flags["need_resend"] = False
                        flags["last_progress"] = time.monotonic()
                    if last != flags.get("last"):
                        flags["last"], flags["last_progress"] = last, time.monotonic()

        done = threading.Event()
        if a.mech == "outbox":
            acker = threading.Thread(target=ack_loop, daemon=True)
            acker.start()
        if not matching.wait(10):
            _err("no matching subscriber after 10 s")
        t0 = time.time()
        print(f"START {t0}", flush=True)
        for i, m in enumerate(msgs):
            if a.rate:
                ahead = t0 + i / a.rate - time.time()
                if ahead > 0:
                    time.sleep(ahead)
            if a.mech == "outbox":
                while len(box) >= a.outbox and not stop.is_set():
                    time.sleep(0.005)  # bounded outbox: the agent waits for acks
                with lock:
                    box.append((i, m))
                    if not flags["need_resend"]:
                        pub.put(m)
            else:
                pub.put(m)
        stats["send_s"] = time.time() - t0
        done.set()
        if a.mech == "outbox":  # flush: until the daemon has recorded everything
            end = time.monotonic() + 30
            while box and time.monotonic() < end and not stop.is_set():
                time.sleep(0.05)
            stats["unacked_at_end"] = len(box)
        stats["rss_mb"] = _rss_mb()
        print(f"SENT {json.dumps(stats)}", flush=True)
        _wait(stop)  # keep the cache alive until the orchestrator has its numbers
        del keep


# ---------------------------------------------------------------------- orchestrator
def _free_port() -> int:
    with socket.socket() as sk:
        sk.bind(("127.0.0.1", 0))
        return sk.getsockname()[1]


class Proc:
    """A child of this script; stdout lines are collected by a thread."""

    def __init__(self, log: Path, *args: str | int) -> None:
        self.log = open(log, "ab")
        self.p = subprocess.Popen(
            [sys.executable, __file__, *map(str, args)],
            stdout=subprocess.PIPE,
            stderr=self.log,
            stdin=subprocess.DEVNULL,
            text=True,
            env={**os.environ, "PYTHONUNBUFFERED": "1"},
        )
        self.lines: list[str] = []
        self._t = threading.Thread(target=self._read, daemon=True)
        self._t.start()

    def _read(self) -> None:
        assert self.p.stdout is not None
        for line in self.p.stdout:
            self.lines.append(line.strip())

    def wait_for(self, prefix: str, timeout: float) -> str:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            for ln in self.lines:
                if ln.startswith(prefix):
                    return ln
            if self.p.poll() is not None and not self._t.is_alive():
                break
            time.sleep(0.01)
        raise RuntimeError(f"{prefix!r} not seen from {self.p.args[2:4]} (see {self.log.name})")

    def kill(self) -> None:
        if self.p.poll() is None:
            self.p.kill()
        self.p.wait()
        self.log.close()

    def stop(self, timeout: float = 10) -> None:
        if self.p.poll() is None:
            self.p.send_signal(signal.SIGTERM)
            try:
                self.p.wait(timeout)
            except subprocess.TimeoutExpired:
                pass
        self.kill()


def _records(path: Path) -> list[tuple[int, float]]:
    if not path.exists():
        return []
    raw = path.read_bytes()
    return list(REC.iter_unpack(raw[: len(raw) // REC.size * REC.size]))


def run_one(scenario: str, mech: str, a: argparse.Namespace, tmp: Path, run: int) -> dict:
    d_port, r_port = _free_port(), _free_port()
    out = tmp / f"{run:02d}-{scenario}-{mech}.rec"
    log = tmp / f"{run:02d}-{scenario}-{mech}.log"
    procs: list[Proc] = []

    def start(*args: str | int) -> Proc:
        p = Proc(log, *args)
        procs.append(p)
        p.wait_for("READY", 20)
        return p

    def daemon() -> Proc:
        return start("--role", "daemon", "--mech", mech, "--listen", d_port, "--out", out)

    def relay() -> Proc:
        return start("--role", "relay", "--listen", r_port, "--connect", d_port)

    rate = 0 if scenario == "none" else a.rate
    outage = {}
    try:
        dmn = daemon()
        rly = relay() if scenario == "link" else None
        pub = Proc(
            log,
            "--role",
            "pub",
            "--mech",
            mech,
            "--connect",
            r_port if rly else d_port,
            "--n",
            a.messages,
            "--rate",
            rate,
            "--cache",
            a.cache or a.messages,
            "--outbox",
            a.outbox,
        )
        procs.append(pub)
        t0 = float(pub.wait_for("START", 30).split()[1])
        if scenario != "none":
            victim = rly if scenario == "link" else dmn
            time.sleep(max(0.0, t0 + a.cut_at * a.messages / rate - time.time()))
            victim.kill()  # SIGKILL and reap: nothing it records comes after "killed"
            outage["killed"] = time.time()
            time.sleep(a.outage)
            victim = relay() if scenario == "link" else daemon()
            outage["back"] = time.time()
        sent = json.loads(pub.wait_for("SENT", 120).split(" ", 1)[1])
        # Settle: until everything arrived or nothing new for --settle seconds.
        n_prev, t_prev = -1, time.monotonic()
        while time.monotonic() - t_prev < a.settle:
            recs = _records(out)
            if len({s for s, _ in recs}) >= a.messages:
                break
            if len(recs) != n_prev:
                n_prev, t_prev = len(recs), time.monotonic()
            time.sleep(0.1)
        time.sleep(0.3)  # late duplicates (history replays) still count
    finally:
        for p in reversed(procs):
            p.stop()
    recs = _records(out)
    first: dict[int, float] = {}
    for s, t in recs:
        first.setdefault(s, t)
    uniq = len(first)
    # First seq a consumer got after the cut: 0 means a history replay from the start,
    # the cut point means the gap was refilled, later means it was skipped.
    after = [s for s, t in recs if outage and t > outage["killed"]]
    first_after = after[0] if after else -1
    t_end = max(first.values()) if first else t0
    text = log.read_text(errors="replace")
    misses = sum(int(ln.split()[1]) for ln in text.splitlines() if ln.startswith("MISS "))
    warns = [ln for ln in text.splitlines() if " WARN " in ln or " ERROR " in ln]
    advkeys = sorted({ln.split()[1] for ln in text.splitlines() if ln.startswith("ADVKEY ")})
    return {
        "scenario": scenario,
        "mech": mech,
        "n": a.messages,
        "unique": uniq,
        "lost": a.messages - uniq,
        "dups": len(recs) - uniq,
        "rate": uniq / max(t_end - t0, 1e-9),
        "misses": misses,
        "warns": len(warns),
        "warn_sample": sorted({w.split(" ", 3)[-1][:140] for w in warns})[:4],
        "advkeys": advkeys,
        "rss_mb": sent.get("rss_mb"),
        "resent": sent.get("resent"),
        "bytes": sent.get("bytes"),
        "first_after": first_after,
        "outage_s": (outage["back"] - outage["killed"]) if outage else 0.0,
        "log": str(log),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--messages", type=int, default=10000, help="messages per run")
    ap.add_argument("--rate", type=int, default=1000, help="msgs/s in outage scenarios")
    ap.add_argument("--quick", action="store_true", help="5,000 messages, shorter settle")
    ap.add_argument(
        "--cache",
        type=int,
        default=0,
        help="advanced publisher cache max_samples (0: = --messages)",
    )
    ap.add_argument("--outbox", type=int, default=10000, help="outbox capacity")
    ap.add_argument(
        "--outage",
        type=float,
        default=1.5,
        help="s between SIGKILL and restart (router open adds ~0.5 s)",
    )
    ap.add_argument("--cut-at", type=float, default=0.3, help="fraction of the stream")
    ap.add_argument("--settle", type=float, default=4.0, help="s without progress = done")
    ap.add_argument("--scenarios", default=",".join(SCENARIOS))
    ap.add_argument("--mechs", default=",".join(MECHS))
    ap.add_argument("--repeat", type=int, default=1, help="runs of each combination")
    ap.add_argument("--keep-logs", action="store_true")
    # child roles
    ap.add_argument("--role", choices=("daemon", "relay", "pub"))
    ap.add_argument("--mech", choices=MECHS)
    ap.add_argument("--listen", type=int)
    ap.add_argument("--connect", type=int)
    ap.add_argument("--out")
    ap.add_argument("--n", type=int)
    a = ap.parse_args(argv)
    if a.role:
        {"daemon": role_daemon, "relay": role_relay, "pub": role_pub}[a.role](a)
        return 0
    if a.quick:
        a.messages, a.settle = min(a.messages, 5000), min(a.settle, 3.0)
    if a.messages < 1 or a.rate < 1:
        ap.error("--messages and --rate must be >= 1")
    unknown = set(a.scenarios.split(",")) - set(SCENARIOS) | set(a.mechs.split(",")) - set(MECHS)
    if unknown:
        ap.error(f"unknown scenario/mechanism {sorted(unknown)}; choose from {SCENARIOS}, {MECHS}")
    tmp = Path(tempfile.mkdtemp(prefix="bench-recovery-"))
    rows = []
    try:
        for sc in a.scenarios.split(","):
            for mech in [m for m in a.mechs.split(",") for _ in range(a.repeat)]:
                r = run_one(sc, mech, a, tmp, len(rows))
                rows.append(r)
                print(f"  {sc:8s} {mech:8s} lost {r['lost']:6d}  dups {r['dups']:6d}", flush=True)
    finally:
        if a.keep_logs:
            print(f"logs and records kept in {tmp}")
        else:
            shutil.rmtree(tmp, ignore_errors=True)
    print(
        f"\nN={a.messages} msgs of {rows[0]['bytes']} B; outage scenarios paced at "
        f"{a.rate}/s, cut at {a.cut_at:.0%} of the stream; advanced cache "
        f"max_samples={a.cache or a.messages}; outbox capacity {a.outbox}"
    )
    hdr = (
        f"{'scenario':8s} {'mechanism':9s} {'outage':>6s} {'unique':>6s} {'lost':>6s} "
        f"{'dups':>6s} {'1st-after':>9s} {'resent':>6s} {'msg/s':>8s} "
        f"{'misses':>6s} {'warn':>4s} {'pubRSS':>7s}"
    )
    print(hdr)
    print("-" * len(hdr))
    # 1st-after: the first seq any consumer recorded after the cut (0 = history replayed
    # from the start, cut point = gap refilled, later = gap skipped).
    for r in rows:
        print(
            f"{r['scenario']:8s} {r['mech']:9s} {r['outage_s']:5.1f}s {r['unique']:6d} "
            f"{r['lost']:6d} {r['dups']:6d} {r['first_after']:9d} {r['resent'] or 0:6d} "
            f"{r['rate']:8.0f} {r['misses']:6d} {r['warns']:4d} {r['rss_mb'] or 0:6.0f}M"
        )
    keys = sorted({k for r in rows for k in r["advkeys"]})
    if keys:
        print(f"\nliveliness tokens the advanced pub/sub declared (ACL must allow {KEY}/@adv/**):")
        for k in keys[:6]:
            print("  ", k)
    for r in rows:
        for w in r["warn_sample"]:
            print(f"log {r['scenario']}/{r['mech']}: {w}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
