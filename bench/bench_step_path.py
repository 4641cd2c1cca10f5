"""The daemon's step path in one process, without Zenoh: what a single-step message costs.

Feeds M=16, N=4, K=2 step messages (msgpack, with a writer stream, as ``AgentClient``
sends them) through what the step subscriber does with each: ``codec.decode_map`` and
``Instance.apply_message`` with a real journal in a temporary directory. Prints the CPU
per step (min of ``--rounds`` rounds) and the pieces timed alone: decode, parse, check,
journal append, the model's observe + act, and the trace history.

::

    .venv/bin/python bench/bench_step_path.py
    .venv/bin/python bench/bench_step_path.py --root ../other-checkout   # another tree

Issue 14's target (<= 15 us of daemon CPU per step, whole process) is measured by
``bench/bench_service.py``; this script shows where the Python part of it goes.
"""

from __future__ import annotations

import argparse
import inspect
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

M, N, K = 16, 4, 2


def _timed(fn, items) -> float:
    t = time.process_time()
    for x in items:
        fn(x)
    return (time.process_time() - t) / len(items) * 1e6


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--root", default=str(Path(__file__).resolve().parents[1]))
    ap.add_argument("--steps", type=int, default=7_000, help="steps per round")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--batch", type=int, default=256, help="messages per step batch")
    args = ap.parse_args(argv)
    sys.path.insert(0, args.root)
    from fnc_service.daemon.config import InstanceSpec
    from fnc_service.daemon.instance import Instance
    from fnc_service.model import Cartographer
    from fnc_service.model.history import TraceHistory
    from fnc_service.storage.store import InstanceStore
    from protocol import codec, messages
    from protocol.messages import step_to_wire

    raw_ok = "raw" in inspect.signature(Instance.apply_message).parameters

    def per_step(fn, payloads: list[bytes], size: int) -> list[float]:
        """CPU us a step of ``fn`` on batches of ``size``, per round, after a warm-up."""
        warm = 5_000 // size
        for b in payloads[:warm]:
            fn(b)
        per = args.steps // size
        return [
            _timed(fn, payloads[warm + r * per : warm + (r + 1) * per]) / size
            for r in range(args.rounds)
        ]

    def batch_into(target, b: bytes) -> None:
        """A step batch as the service judges it message by message (SPEC 3.4)."""
        from fnc_service.daemon.service import BATCH_GROUP, _screen

        obj = codec.decode_map(b, max_bytes=1 << 22)
        items = messages.parse_batch(obj, 1 << 20)
        raws = codec.map_items_raw(b, messages.BATCH_FIELD)
        group = [(m, r, _screen(m, r)) for m, r in zip(items, raws, strict=True)]
        for i in range(0, len(group), BATCH_GROUP):
            target.apply_batch(group[i : i + BATCH_GROUP])

    total = 5_000 + args.steps * args.rounds
    rng = np.random.default_rng(0)
    sensors = rng.random((total, M)).round(3).tolist()
    wire = []
    for i in range(total):
        a = [0] * N
        a[i % N] = 1
        wire.append(step_to_wire(i, sensors[i], [float(i % 3), None], a, writer="w", n=i))
    msgs = [codec.encode(w) for w in wire]
    spec = InstanceSpec(name="a", n_features=M, n_actions=N, n_rewards=K)
    with tempfile.TemporaryDirectory(prefix="fnc-bench-") as tmp:
        inst = Instance.create(spec, store=InstanceStore(Path(tmp) / "a"))

        def one(b: bytes) -> None:
            obj = codec.decode_map(b, max_bytes=1 << 22)
            if raw_ok:
                inst.apply_message(obj, b)
            else:
                inst.apply_message(obj)

        for b in msgs[:5_000]:
            one(b)
        per_round = [
            _timed(one, msgs[5_000 + r * args.steps : 5_000 + (r + 1) * args.steps])
            for r in range(args.rounds)
        ]
        inst.store.close()
        batched = None
        if hasattr(Instance, "apply_batch"):  # step batches (SPEC 3.4) in groups
            binst = Instance.create(spec, store=InstanceStore(Path(tmp) / "batch"))
            size = args.batch
            payloads = [codec.batch_payload(msgs[i : i + size]) for i in range(0, total, size)]

            def batch(b: bytes) -> None:
                batch_into(binst, b)

            batched = per_step(batch, payloads, size)
            binst.store.close()
        lane = None
        if hasattr(Instance, "apply_plain_batch"):  # the fast lane of plain batches
            finst = Instance.create(spec, store=InstanceStore(Path(tmp) / "lane"))
            size = args.batch
            payloads = [codec.batch_payload(msgs[i : i + size]) for i in range(0, total, size)]

            def plain(b: bytes) -> None:
                if not finst.apply_plain_batch(b, 1 << 20):
                    batch_into(finst, b)  # the first batch: writer "w" takes the instance

            lane = per_step(plain, payloads, size)
            assert finst.fast_lane_steps > 0
            finst.store.close()
        sample = msgs[:5_000]
        steps = [messages.parse_step(codec.decode_map(b)) for b in sample]
        store = InstanceStore(Path(tmp) / "b")
        records = [{"t": "step", **w} for w in wire[:5_000]]
        pieces = {
            "decode_map": _timed(codec.decode_map, sample),
            "parse_step": _timed(messages.parse_step, [codec.decode_map(b) for b in sample]),
            "check_step": _timed(lambda s: messages.check_step(s, M, N, K), steps),
            "journal append": _timed(lambda r: store.append(r, completes=True), records),
        }
        store.close()
        model = Cartographer(n_features=M, n_actions=N, n_rewards=K)
        checked = [messages.check_step(s, M, N, K) for s in steps]

        def model_step(c) -> None:
            model.observe_valid(c.sensors, c.reward_values, c.reward_present)
            model.act_valid(c.actions)

        pieces["model observe + act"] = _timed(model_step, checked)
        p = model.params
        hist = TraceHistory(
            n_features=M, n_actions=N, gamma=p["trace_memory"], floor=p["trace_floor"]
        )
        hist.start(*model.trace())
        pieces["trace history"] = _timed(
            lambda c: hist.record(c.seq, model.feature_trace_ref(), c.actions, model.trace),
            checked,
        )
    print(
        f"step path of {args.root} (M={M} N={N} K={K}, journal on disk, no Zenoh): "
        f"{min(per_round):.1f} us a step (min of {args.rounds} x {args.steps:,}; all "
        f"{', '.join(f'{v:.1f}' for v in per_round)})"
    )
    if batched is not None:
        print(
            f"  in batches of {args.batch} (one journal write per group of up to 64): "
            f"{min(batched):.1f} us a step (all {', '.join(f'{v:.1f}' for v in batched)})"
        )
    if lane is not None:
        print(
            f"  on the fast lane, batches of {args.batch} (plain messages read whole): "
            f"{min(lane):.1f} us a step (all {', '.join(f'{v:.1f}' for v in lane)})"
        )
    for name, us in pieces.items():
        print(f"  {name:22s} {us:5.2f} us")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
