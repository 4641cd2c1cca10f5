"""How long does a burst of garbage connections keep legitimate TLS clients out?

Starts the real daemon with the ``deploy/secure`` router config (certificates and
passwords generated here, free ports on 127.0.0.1), opens ``K`` garbage connections to
its first TLS endpoint back to back, then opens a real client session (``zenoh.open``
with the shipped ``client-agent.json5``) again and again until admission is back to
normal, and prints per run:

- ``burst ms``: how long opening the ``K`` connections took;
- ``first ok s``: burst start -> first session opened after it;
- ``kept out s``: the longest span without a session opening (what a reconnecting
  agent waits at worst; stalls that start late, when idle handshakes time out after
  Zenoh's 10 s TLS handshake timeout, count);
- the open latency (p50, max) of the sessions opened meanwhile, and the failed opens;
- ``held max ms``: the slowest of the liveliness queries for the daemon's token
  (answered by its router) that a session opened before the burst sends every
  100 ms meanwhile, and how many got no reply (``held lost``).

Kinds (``tests/support/burst.py``; every socket stays open until the run ends):
``idle`` (connect, send nothing), ``junk`` (256 bytes 0xff, refused at once by TLS and,
on plain TCP, by Zenoh), ``partial`` (half a real TLS ClientHello, then stall),
``tlsidle`` (complete TLS, then never start Zenoh's handshake; ``idle`` on plain TCP).

Configs: ``tcp`` (the daemon on plain TCP with Zenoh's defaults: the baseline),
``defaults`` (the shipped files with the settings they add for this reset to Zenoh's
defaults: one TLS listener, accept_timeout, accept_pending, the client's open_timeout),
``shipped`` (the files as they are), ``spread`` (shipped, the burst split evenly over
every TLS listener: what remains)::

    .venv/bin/python bench/bench_tls_burst.py [--k 50 300] [--kinds idle junk ...]
        [--configs tcp defaults shipped spread] [--cap 60]

Loopback only; each run has its own daemon and temporary directory, both removed at
the end of the run. The whole default matrix takes about 15 minutes.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

from support.burst import KINDS, burst, close_all  # noqa: E402
from support.daemon import client_config, start_daemon  # noqa: E402
from support.secure import SecureSetup, openssl_available, start_secure_daemon  # noqa: E402

from protocol import keys  # noqa: E402

CONFIGS = ("tcp", "defaults", "shipped", "spread")
SERVICE_ID = "burst"
#: what deploy/secure sets for bursts; "defaults" puts Zenoh's own values back
ROUTER_KEYS = ("transport/unicast/accept_timeout", "transport/unicast/accept_pending")
CLIENT_KEYS = ("transport/unicast/open_timeout",)
_ZENOH_DEFAULTS = zenoh.Config()


def _reset(conf: zenoh.Config, keys: tuple[str, ...]) -> None:
    for key in keys:
        conf.insert_json5(key, _ZENOH_DEFAULTS.get_json(key))


@dataclass
class Run:
    config: str
    kind: str
    k: int
    burst_s: float = 0.0
    first_ok: float | None = None
    kept_out: float = 0.0
    opens: list[float] = field(default_factory=list)
    failed: int = 0
    capped: bool = False
    held: list[float] = field(default_factory=list)
    held_lost: int = 0

    def row(self) -> str:
        ok = sorted(self.opens)
        p50 = f"{ok[len(ok) // 2] * 1e3:8.0f}" if ok else "       -"
        worst = f"{ok[-1] * 1e3:8.0f}" if ok else "       -"
        first = "-" if self.first_ok is None else f"{self.first_ok:.2f}"
        kept = f"{self.kept_out:.2f}" + ("+" if self.capped else " ")
        held = f"{max(self.held) * 1e3:12.0f}" if self.held else "           -"
        return (
            f"{self.config:9} {self.kind:8} {self.k:4d} {self.burst_s * 1e3:8.1f} "
            f"{first:>10} {kept:>11} {len(ok):5d} {p50} {worst} {self.failed:6d} "
            f"{held} {self.held_lost:9d}"
        )


HEADER = (
    f"{'config':9} {'kind':8} {'K':>4} {'burst ms':>8} {'first ok s':>10} "
    f"{'kept out s':>11} {'opens':>5} {'p50 ms':>8} {'max ms':>8} {'failed':>6} "
    f"{'held max ms':>12} {'held lost':>9}"
)


def hold(session: zenoh.Session, run: Run, stop: threading.Event) -> None:
    """Ask the daemon for its liveliness tokens every 100 ms on an established session."""
    key = keys.live_service(SERVICE_ID)
    while not stop.is_set():
        start = time.perf_counter()
        replies = list(session.liveliness().get(key, timeout=10.0))
        if any(r.ok is not None for r in replies):
            run.held.append(time.perf_counter() - start)
        else:
            run.held_lost += 1
        stop.wait(0.1)


def probe(
    open_session: Callable[[], zenoh.Session],
    run: Run,
    *,
    t0: float,
    quiet_after: float,
    cap: float,
) -> None:
    """Open sessions back to back from ``t0`` until ``quiet_after`` s have passed and
    three opens in a row took under a second, or ``cap`` s have passed."""
    last_ok = t0
    good_streak = 0
    while True:
        start = time.perf_counter()
        if start - t0 > cap:
            run.capped = True
            run.kept_out = max(run.kept_out, start - last_ok)
            return
        try:
            session = open_session()
        except zenoh.ZError:
            run.failed += 1
            good_streak = 0
            continue
        end = time.perf_counter()
        session.close()
        run.opens.append(end - start)
        if run.first_ok is None:
            run.first_ok = end - t0
        run.kept_out = max(run.kept_out, end - last_ok)
        last_ok = end
        good_streak = good_streak + 1 if end - start < 1.0 else 0
        if end - t0 > quiet_after and good_streak >= 3:
            return
        time.sleep(0.05)


@contextmanager
def target(config: str, root: Path) -> Iterator[tuple[list[int], Callable[[], zenoh.Session]]]:
    """A running daemon of ``config``: (the ports to burst, a function opening a session)."""
    if config == "tcp":
        daemon = start_daemon(root / "data", service_id=SERVICE_ID)
        try:
            yield [daemon.port], lambda: zenoh.open(client_config(daemon.endpoint))
        finally:
            daemon.stop()
        return
    setup = SecureSetup.create(root / "secure", router_file="router.json5")
    if config == "defaults":
        conf = zenoh.Config.from_file(str(setup.router_config))
        conf.insert_json5("listen/endpoints", json.dumps([f"tls/127.0.0.1:{setup.port}"]))
        _reset(conf, ROUTER_KEYS)
        setup.router_config.write_text(str(conf))

    def open_session() -> zenoh.Session:
        if config != "defaults":
            return zenoh.open(setup.client("agent"))
        conf = setup.client("agent", endpoint=setup.endpoint)
        _reset(conf, CLIENT_KEYS)
        return zenoh.open(conf)

    daemon = start_secure_daemon(setup, root / "data", service_id=SERVICE_ID)
    try:
        ports = list(setup.ports.values()) if config == "spread" else [setup.port]
        yield ports, open_session
    finally:
        daemon.stop()


def one(config: str, kind: str, k: int, *, cap: float, quiet_after: float) -> Run:
    run = Run(config, kind, k)
    with tempfile.TemporaryDirectory() as tmp, target(config, Path(tmp)) as (ports, open_s):
        held = open_s()  # the daemon admits sessions before the burst; this one stays
        stop = threading.Event()
        holder = threading.Thread(target=hold, args=(held, run, stop))
        socks: list = []
        try:
            holder.start()
            t0 = time.perf_counter()
            for i, port in enumerate(ports):  # K split evenly over the ports
                share = k // len(ports) + (1 if i < k % len(ports) else 0)
                socks += burst(port, share, kind, tls=config != "tcp")
            run.burst_s = time.perf_counter() - t0
            probe(open_s, run, t0=t0, quiet_after=quiet_after, cap=cap)
        finally:
            stop.set()
            if holder.is_alive():
                holder.join()
            held.close()
            close_all(socks)
    return run


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--k", type=int, nargs="+", default=[50, 300])
    ap.add_argument("--kinds", nargs="+", choices=KINDS, default=list(KINDS))
    ap.add_argument("--configs", nargs="+", choices=CONFIGS, default=list(CONFIGS))
    ap.add_argument("--cap", type=float, default=60.0, help="longest probe window of a run, s")
    ap.add_argument(
        "--quiet-after",
        type=float,
        default=12.0,
        help="probe at least this long (idle TLS handshakes time out after 10 s)",
    )
    args = ap.parse_args()
    if not openssl_available():
        sys.exit("the openssl CLI is needed to generate the certificates")
    print(HEADER, flush=True)
    for k in args.k:
        for kind in args.kinds:
            for config in args.configs:
                print(
                    one(config, kind, k, cap=args.cap, quiet_after=args.quiet_after).row(),
                    flush=True,
                )


if __name__ == "__main__":
    main()
