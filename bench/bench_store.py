"""Append throughput of :class:`fnc_service.storage.store.InstanceStore` per fsync policy.

    .venv/bin/python bench/bench_store.py [--n 50000] [--dir PATH]

Prints appends/s and microseconds per append for a step-sized record (M=16 sensors,
N=4 actions, K=1 reward) under each policy, plus the cost of a snapshot save and of
recovery. The daemon's budget is ~50 us per step at 20k steps/s. ``--dir`` picks the
file system to measure (default: a temp dir under the current directory, so a real disk
rather than a tmpfs /tmp).
"""

from __future__ import annotations

import argparse
import random
import shutil
import tempfile
import time
from pathlib import Path

from fnc_service.storage.store import InstanceStore


def step_record(seq: int, rng: random.Random) -> dict:
    return {
        "kind": "step",
        "seq": seq,
        "sensors": [rng.random() for _ in range(16)],
        "rewards": [rng.random()],
        "actions": [rng.randint(0, 1) for _ in range(4)],
    }


def bench_policy(root: Path, policy: str, n: int) -> None:
    rng = random.Random(1)
    records = [step_record(i, rng) for i in range(n)]
    store = InstanceStore(root / policy, fsync=policy)
    store.recover()
    t0 = time.perf_counter()
    for record in records:
        store.append(record)
    elapsed = time.perf_counter() - t0
    store.flush()
    durable = store.durable_seq
    store.close()
    t2 = time.perf_counter()
    replay = InstanceStore(root / policy)
    rec = replay.recover()
    recover = time.perf_counter() - t2
    # A snapshot the way the daemon takes one: cut() under its lock, the write outside.
    t1 = time.perf_counter()
    cut = replay.cut()
    t_cut = time.perf_counter() - t1
    info = replay.save_snapshot(b"\0" * 200_000, seq=n - 1, meta={}, cut=cut)
    snap = time.perf_counter() - t1
    t3 = time.perf_counter()
    replay.cut()  # the second cut finds its segment made in advance
    t_cut2 = time.perf_counter() - t3
    replay.close()
    print(
        f"{policy:>8}: {n / elapsed:>10,.0f} appends/s  {elapsed / n * 1e6:6.2f} us/append"
        f"  durable_seq={durable}  recover({len(rec.records)} records)={recover * 1e3:.0f} ms"
        f"  snapshot(200 kB)={snap * 1e3:.1f} ms  cut={t_cut * 1e6:.0f}/{t_cut2 * 1e6:.0f} us"
        f" [{info['bytes']} B]"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=50_000, help="appends per policy")
    parser.add_argument("--dir", type=Path, default=None, help="directory to measure in")
    parser.add_argument("--always-n", type=int, default=500, help="appends for 'always'")
    args = parser.parse_args()
    root = Path(tempfile.mkdtemp(prefix="bench-store-", dir=args.dir or Path.cwd()))
    try:
        print(f"record: step M=16 N=4 K=1; dir {root}")
        bench_policy(root, "never", args.n)
        bench_policy(root, "interval", args.n)
        bench_policy(root, "always", args.always_n)
    finally:
        shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    main()
