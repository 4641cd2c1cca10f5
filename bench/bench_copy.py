"""Speed of ``fnc load`` and of the copy ops, each against a baseline of the same run.

Starts a real daemon (``tests/support/daemon.py``) and measures, on M=16, N=4, K=2:

(a) ``fnc load``'s path (``clients.load``: read the file, check every step, send through
    one AgentClient, wait until all are durable) from a JSON lines file and from an
    ``.npz`` file, against the baseline of the same steps sent from memory by an
    AgentClient loop (``step`` per step, then ``flush``), each on a fresh instance;
(b) ``export``, ``import``, ``fork`` and ``checksum`` round trips of the loaded
    instance, against an ``info`` round trip of the same instance (the cheapest query);
(c) ``fnc replay`` of its data directory (offline), against reading the same files.

::

    .venv/bin/python bench/bench_copy.py                # 20,000 steps
    .venv/bin/python bench/bench_copy.py --steps 2000   # a smoke run

Prints figures; asserts nothing about speed.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
sys.path.insert(0, str(ROOT))

from support.daemon import start_daemon  # noqa: E402

from clients import AdminClient, AgentClient  # noqa: E402
from clients.load import check_experience, load, read_experience  # noqa: E402
from fnc_service.daemon.replay import replay  # noqa: E402

M, N, K = 16, 4, 2


def make_rows(steps: int, seed: int = 0) -> list[dict]:
    rng = np.random.default_rng(seed)
    rows = []
    for t in range(steps):
        s = np.where(rng.random(M) < 0.25, rng.random(M), 0.0)
        r = [None if rng.random() < 0.3 else float(rng.normal()) for _ in range(K)]
        a = (rng.random(N) < 0.3).astype(int)
        rows.append(
            {"sensors": s.tolist(), "rewards": r, "actions": a.tolist(), "end": t % 200 == 199}
        )
    return rows


def timed(fn, repeat: int = 1) -> float:
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, default=20_000)
    ap.add_argument("--repeat", type=int, default=2)
    args = ap.parse_args(argv)
    rows = make_rows(args.steps)
    with tempfile.TemporaryDirectory(prefix="fnc-bench-copy-") as tmp:
        tmp = Path(tmp)
        jsonl, npz = tmp / "run.jsonl", tmp / "run.npz"
        jsonl.write_text("\n".join(json.dumps(r) for r in rows) + "\n")
        np.savez(
            npz,
            sensors=np.array([r["sensors"] for r in rows]),
            actions=np.array([r["actions"] for r in rows]),
            rewards=np.array([[np.nan if v is None else v for v in r["rewards"]] for r in rows]),
            ends=np.array([r["end"] for r in rows]),
        )
        d = start_daemon(tmp / "data", service_id="bench")
        try:
            conf = d.client_config()
            with AdminClient(config=conf, timeout=60) as admin:
                made: dict[str, int] = {}

                def new_instance(kind: str) -> str:
                    made[kind] = made.get(kind, -1) + 1
                    name = f"{kind}{made[kind]}"
                    admin.create(name, n_features=M, n_actions=N, n_rewards=K)
                    return name

                def baseline() -> None:
                    with AgentClient(new_instance("base"), config=conf) as agent:
                        for r in rows:
                            agent.step(r["sensors"], r["rewards"], r["actions"], end=r["end"])
                        agent.flush(timeout=120)

                def from_file(kind: str, path: Path) -> dict:
                    with AgentClient(new_instance(kind), config=conf) as agent:
                        steps = read_experience(path)
                        check_experience(steps, agent.dims, path)
                        return load(agent, steps, timeout=120)

                # Interleaved, best of --repeat each, every run on a fresh instance (the
                # machine's other load hits all three alike).
                t_base = t_json = t_npz = float("inf")
                for _ in range(args.repeat):
                    t_base = min(t_base, timed(baseline))
                    t_json = min(t_json, timed(lambda: from_file("jsonl", jsonl)))
                    t_npz = min(t_npz, timed(lambda: from_file("npz", npz)))
                print(
                    f"load, {args.steps} steps (M={M}, N={N}, K={K}), until all durable, "
                    f"best of {args.repeat}:"
                )
                print(
                    f"  AgentClient loop from memory (baseline): {args.steps / t_base:8.0f} "
                    f"steps/s ({t_base:.2f} s)"
                )
                for label, t in (("fnc load, JSON lines", t_json), ("fnc load, .npz", t_npz)):
                    print(
                        f"  {label:39s} {args.steps / t:8.0f} steps/s ({t:.2f} s), "
                        f"{t / t_base:.2f}x the baseline's time"
                    )
                names = [i["name"] for i in admin.list()]
                sums = {admin.checksum(n)["model_sha256"] for n in names}
                print(f"  all {len(names)} loaded models equal: {len(sums) == 1}")

                t_info = timed(lambda: admin.info("jsonl0"), repeat=20)
                data = admin.export("jsonl0")
                counter = iter(range(10**6))
                ops = {
                    "checksum": lambda: admin.checksum("jsonl0"),
                    "export": lambda: admin.export("jsonl0"),
                    "import": lambda: admin.import_(f"imp{next(counter)}", data),
                    "fork": lambda: admin.fork("jsonl0", f"fork{next(counter)}"),
                }
                print(
                    f"admin ops on that instance (export {len(data)} bytes), best of 5; "
                    f"info round trip (baseline) {t_info * 1000:.2f} ms:"
                )
                for op, fn in ops.items():
                    t = timed(fn, repeat=5)
                    print(f"  {op:8s} {t * 1000:8.2f} ms ({t / t_info:.1f}x info)")
            directory = d.data_dir / "jsonl0"
            t_read = timed(lambda: [p.read_bytes() for p in directory.iterdir()], repeat=3)
            t_replay = timed(lambda: replay(directory), repeat=3)
            size = sum(p.stat().st_size for p in directory.iterdir())
            print(
                f"fnc replay of its directory ({size} bytes): {t_replay * 1000:.0f} ms; "
                f"reading its files (baseline) {t_read * 1000:.1f} ms"
            )
        finally:
            if d.running:
                d.stop()
    return 0


if __name__ == "__main__":
    sys.exit(main())
