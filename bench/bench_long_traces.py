"""Long traces: the model against naive-cartographer 3.0.1 at 2,000, 10,000
and 50,000 steps, with the memory traffic each step needs against the machine's bandwidth.

Usage::

    .venv/bin/python bench/bench_long_traces.py                  # 2k/10k/50k, 3 rounds
    .venv/bin/python bench/bench_long_traces.py --steps 2000,10000 --repeat 2
    .venv/bin/python bench/bench_long_traces.py --quick          # 500/1000 steps, smoke
    .venv/bin/python bench/bench_long_traces.py --phases --repeat 2  # observe/predict/act apart
    .venv/bin/python bench/bench_long_traces.py --layout --steps 50000   # dense rows: order

The trace is ``bench_model.py``'s compat case (M=1000, N=10, K=2, 1% of the features
active each step, fuzzy values, one random action, 30% of rewards absent), seeded, run
to the longest checkpoint; each step is observe + predict + act, timed around those three
calls only. Three runs a round, each in its own fresh process, in this order:

* ``ref``: the reference library in ``.venv-ref`` (``tools/ref_env.py --ensure``),
  warmed up on a throw-away model so numba's compile time is excluded;
* ``compat``: ``Cartographer.like_naive_cartographer`` (the library's numbers);
* ``paper``: paper mode without a floor, ``Cartographer(1000, 10, 2, trace_floor=0.0)``
  (no thresholds: every non-zero X_ij takes part in every transition update, eq 7);
* ``light`` (only with ``--modes ...,light``): ``compat`` predicting with
  ``outcomes=False`` (rewards and uncertainties only, what a query with
  ``outcomes: false`` asks); not the library's work, so not a like-for-like ratio.

``--layout``: one run of ``compat`` to the longest checkpoint, then blocks of 500 more
steps with the sparse store's dense rows alternately scattered over the pool (shuffled)
and in row order (``SparseTransitions._relayout``), predict timed alone (thread CPU): what
the row order is worth to the outcome prediction, in one process, free of the drift of
the machine between runs.

and a memory-bandwidth probe before each round (numpy over 256 MiB: a read-only sum and a
copy, best of 5, in its own process). Figures are steps/s over the first N steps (as
``bench_model.py --steps N`` measures them) at each checkpoint N, from one run to the
longest; ratios are ours / the reference *of the same round*; over ``--repeat`` rounds the
median is printed with the spread (min-max). Both wall-clock and process-CPU ratios are
printed: on a shared, loaded machine the CPU one is the steadier.

Bytes per step (at each checkpoint, counted from the model's state, outside the timing):

* ``table``: the transition table's bytes the next step reads: the outcome rows predict
  streams (a dense row ``8 M`` bytes, a sparse one 10 per entry) plus, for eq (7), one
  64-byte cache line per updated entry of a dense row (read and written back: 128 bytes)
  and the whole of each updated sparse row. The table is far larger than the caches
  (~100 MB), so these come from memory.
* ``arrays``: the whole-array passes over X, occ and Q (8 bytes x M (N+2) each pass;
  ~1 MB a step, L2/L3-resident, not memory traffic).

``table / read bandwidth`` is the least time the step can take; ``% of limit`` is that
over the measured step time. For the reference library the same count is made from its
algorithm (it keeps every table dense: predict reads ``8 M`` bytes for each of the
``N+2`` rows of every feature with s > 0.1, and eq 7 touches the pairs with X > 0.1).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(HERE))

from bench_model import _inputs, _ref_python, make_trace  # noqa: E402

__all__ = ["main"]

LINE = 64  # bytes in a cache line
THRESHOLD = 0.1  # naive-cartographer's activity threshold


def _bandwidth() -> dict:
    """Read and copy bandwidth of this machine (GB/s), best and median of 5, 256 MiB."""
    import numpy as np

    src = np.ones(32 << 20)  # 256 MiB of float64
    dst = np.empty_like(src)
    dst[:] = 0.0  # touch every page first
    reads, copies = [], []
    for _ in range(5):
        t0 = time.perf_counter()
        src.sum()
        reads.append(src.nbytes / (time.perf_counter() - t0) / 1e9)
        t0 = time.perf_counter()
        np.copyto(dst, src)
        copies.append(2 * src.nbytes / (time.perf_counter() - t0) / 1e9)
    return {
        "read_best": max(reads),
        "read_median": statistics.median(reads),
        "copy_best": max(copies),
        "copy_median": statistics.median(copies),
    }


def _traffic_ours(model, s_next, outcomes: bool = True) -> dict:
    """Bytes the next step touches (see the module doc), from the model's state."""
    import numpy as np

    m, n2 = model.n_features, model._n2
    rows = m * n2
    t = model._t
    x = model._x
    sel = np.flatnonzero(x > model._params["transition_threshold"])
    n_c = int(np.count_nonzero(s_next > model._params["transition_threshold"]))
    feats = np.flatnonzero(s_next > model._params["outcome_threshold"])
    prow = (feats[:, None] * n2 + np.arange(n2)).ravel()
    if hasattr(t, "_slot"):

        def row_bytes(r, per_dense):
            dense = t._slot[r] >= 0
            return int(np.count_nonzero(dense)) * per_dense + int(t._length[r][~dense].sum()) * 10

        predict = row_bytes(prow, 8 * m) if outcomes else 0
        update = row_bytes(sel, 2 * LINE * n_c) if n_c else 0
    else:  # a dense store: every row dense
        predict = prow.size * 8 * m if outcomes else 0
        update = sel.size * 2 * LINE * n_c
    k = model.n_rewards
    arrays = 8 * rows * (4 + 1 + 2 + 2 * k)  # act (x, occ r/w), select, rewards (x, occ, q r/w)
    return {
        "predict": predict,
        "update": update,
        "table": predict + update,
        "arrays": arrays,
        "rows_updated": int(sel.size),
        "x_nonzero": int(np.count_nonzero(x)),
        "x_subnormal": int(np.count_nonzero((x > 0) & (x < np.finfo(float).tiny))),
        "entries": int(t.nnz),
    }


def _traffic_ref(model, s_next) -> dict:
    import numpy as np

    m, n2 = model.n_features, model.n_actions
    n_pairs = int(np.count_nonzero(model.s_a_activities > THRESHOLD))
    n_c = int(np.count_nonzero(s_next > THRESHOLD))
    predict = int(np.count_nonzero(s_next > THRESHOLD)) * n2 * 8 * m
    update = n_pairs * n_c * 2 * LINE
    return {
        "predict": predict,
        "update": update,
        "table": predict + update,
        "rows_updated": n_pairs,
    }


def _worker(impl: str, checkpoints: list[int]) -> dict:
    steps = max(checkpoints)
    trace = make_trace("compat", steps + 1)
    m, n, k = trace["m"], trace["n"], trace["k"]
    if impl == "ref":
        from cartographer.model import NaiveCartographer

        def build():
            return NaiveCartographer(n_sensors=m, n_actions=n, n_rewards=k)

        def step(model, sensors, rewards, actions):
            model.update_sensors_and_rewards(sensors, rewards)
            model.predict()
            model.update_actions(actions)

        traffic = _traffic_ref
    else:
        from fnc_service.model import Cartographer

        def build():
            if impl in ("compat", "light"):
                return Cartographer.like_naive_cartographer(m, n, n_rewards=k)
            return Cartographer(m, n, k, trace_floor=0.0)

        outcomes = impl != "light"

        def step(model, sensors, rewards, actions):
            model.observe(sensors, rewards)
            model.predict(outcomes=outcomes)
            model.act(actions)

        def traffic(model, s_next):
            return _traffic_ours(model, s_next, outcomes)

    warm = build()
    for t in range(3):
        step(warm, *_inputs(trace, t))
    del warm
    model = build()
    wall = cpu = 0.0
    points = []
    want = sorted(set(checkpoints))
    for t in range(steps):
        sensors, rewards, actions = _inputs(trace, t)
        c0, t0 = time.process_time(), time.perf_counter()
        step(model, sensors, rewards, actions)
        wall += time.perf_counter() - t0
        cpu += time.process_time() - c0
        if t + 1 == want[0]:
            want.pop(0)
            row = {"steps": t + 1, "wall": wall, "cpu": cpu}
            row.update(traffic(model, _inputs(trace, t + 1)[0]))
            points.append(row)
    out = {"impl": impl, "trace": trace["sha256"], "points": points}
    if impl != "ref":
        from fnc_service.model import kernels

        out["kernels"] = kernels.kernel_path()
    return out


def _phases_worker(impl: str, checkpoints: list[int]) -> dict:
    """Our model on the trace with observe, predict and act timed apart (thread CPU
    time, so another process's load is not counted), summed over the windows between
    checkpoints: where a step's time goes as the table fills."""
    from fnc_service.model import Cartographer, kernels

    steps = max(checkpoints)
    trace = make_trace("compat", steps + 1)
    m, n, k = trace["m"], trace["n"], trace["k"]

    def build():
        if impl in ("compat", "light"):
            return Cartographer.like_naive_cartographer(m, n, n_rewards=k)
        return Cartographer(m, n, k, trace_floor=0.0)

    outcomes = impl != "light"
    warm = build()
    for t in range(3):
        sensors, rewards, actions = _inputs(trace, t)
        warm.observe(sensors, rewards)
        warm.predict(outcomes=outcomes)
        warm.act(actions)
    del warm
    model = build()
    clock = time.thread_time
    acc = [0.0, 0.0, 0.0]
    windows, lo = [], 0
    want = sorted(set(checkpoints))
    for t in range(steps):
        sensors, rewards, actions = _inputs(trace, t)
        t0 = clock()
        model.observe(sensors, rewards)
        t1 = clock()
        model.predict(outcomes=outcomes)
        t2 = clock()
        model.act(actions)
        t3 = clock()
        acc[0] += t1 - t0
        acc[1] += t2 - t1
        acc[2] += t3 - t2
        if t + 1 == want[0]:
            want.pop(0)
            windows.append(
                {"from": lo, "to": t + 1, "observe": acc[0], "predict": acc[1], "act": acc[2]}
            )
            acc, lo = [0.0, 0.0, 0.0], t + 1
    return {"impl": impl, "kernels": kernels.kernel_path(), "windows": windows}


def _layout_worker(impl: str, steps: int, blocks: int = 6, block: int = 500) -> dict:
    """Our model to ``steps``, then ``blocks`` blocks of ``block`` steps, the dense rows
    shuffled before the even blocks and put in row order before the odd ones; the
    relayouts the store would make by itself are held off meanwhile."""
    import numpy as np

    import fnc_service.model.transitions as tr
    from fnc_service.model import Cartographer, kernels

    trace = make_trace("compat", steps + blocks * block)
    m, n, k = trace["m"], trace["n"], trace["k"]
    model = (
        Cartographer.like_naive_cartographer(m, n, n_rewards=k)
        if impl == "compat"
        else Cartographer(m, n, k, trace_floor=0.0)
    )
    for t in range(steps):
        sensors, rewards, actions = _inputs(trace, t)
        model.observe(sensors, rewards)
        model.predict()
        model.act(actions)
    store = model._t
    tr.RELAYOUT_PAYBACK = 1 << 62
    rng = np.random.default_rng(0)
    out = {"impl": impl, "kernels": kernels.kernel_path(), "steps": steps, "blocks": []}
    t = steps
    for b in range(blocks):
        dense = np.flatnonzero(store._slot >= 0)
        if b % 2 == 0:  # scattered: a random pool row for each dense row
            perm = rng.permutation(dense.size)
            rows = store._pool[store._slot[dense]].copy()
            store._pool[perm] = rows
            store._slot[dense] = perm
            del rows
        else:
            store._relayout()
        spent = []
        for _ in range(block):
            sensors, rewards, actions = _inputs(trace, t)
            t += 1
            model.observe(sensors, rewards)
            c0 = time.thread_time()
            model.predict()
            spent.append(time.thread_time() - c0)
            model.act(actions)
        out["blocks"].append(
            {
                "order": "scattered" if b % 2 == 0 else "row order",
                "dense_rows": int(dense.size),
                "median_us": statistics.median(spent) * 1e6,
                "mean_us": statistics.fmean(spent) * 1e6,
            }
        )
    return out


def _print_phases(runs: list[dict]) -> None:
    print("thread CPU per step, us, in each window of steps (median over runs):")
    print(f"{'run':7s} {'steps':>13s} {'observe':>8s} {'predict':>8s} {'act':>8s} {'step':>8s}")
    for i in range(len(runs[0]["windows"])):
        ws = [r["windows"][i] for r in runs]
        per = {
            key: statistics.median(w[key] / (w["to"] - w["from"]) * 1e6 for w in ws)
            for key in ("observe", "predict", "act")
        }
        total = statistics.median(
            (w["observe"] + w["predict"] + w["act"]) / (w["to"] - w["from"]) * 1e6 for w in ws
        )
        span = f"{ws[0]['from']}-{ws[0]['to']}"
        print(
            f"{runs[0]['impl']:7s} {span:>13s} {per['observe']:>8.1f} {per['predict']:>8.1f} "
            f"{per['act']:>8.1f} {total:>8.1f}"
        )


def _spawn(python: str, args: list[str]) -> dict:
    cmd = [python, str(Path(__file__).resolve()), *args]
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    res = subprocess.run(cmd, capture_output=True, text=True, env=env)
    if res.returncode != 0:
        raise RuntimeError(f"{args} failed:\n{res.stderr[-3000:]}")
    return json.loads(res.stdout.strip().splitlines()[-1])


def _spread(values: list[float], spec: str) -> str:
    med = statistics.median(values)
    if len(values) == 1:
        return format(med, spec)
    return f"{format(med, spec)} ({format(min(values), spec)}-{format(max(values), spec)})"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--steps", default="2000,10000,50000", help="checkpoints, comma-separated")
    ap.add_argument("--repeat", type=int, default=3, help="rounds (each: bandwidth, ref, ours)")
    ap.add_argument("--modes", default="compat,paper", help="our runs: compat, paper")
    ap.add_argument("--quick", action="store_true", help="500,1000 steps, one round")
    ap.add_argument("--json", help="write every round's raw figures to this file as it ends")
    ap.add_argument("--from-json", help="print the tables of a file --json wrote, and exit")
    ap.add_argument(
        "--phases",
        action="store_true",
        help="only our runs, observe / predict / act timed apart (thread CPU), no library",
    )
    ap.add_argument(
        "--layout",
        action="store_true",
        help="only our runs: predict with the dense rows scattered vs in row order",
    )
    ap.add_argument(
        "--worker", choices=["ref", "compat", "paper", "light", "bandwidth"], help=argparse.SUPPRESS
    )
    args = ap.parse_args(argv)
    checkpoints = [500, 1000] if args.quick else [int(v) for v in args.steps.split(",")]
    if args.quick:
        args.repeat = 1
    if args.worker == "bandwidth":
        print(json.dumps(_bandwidth()))
        return 0
    if args.worker and args.layout:
        print(json.dumps(_layout_worker(args.worker, max(checkpoints))))
        return 0
    if args.worker:
        work = _phases_worker if args.phases else _worker
        print(json.dumps(work(args.worker, checkpoints)))
        return 0
    if args.layout:
        steps_arg = ["--steps", str(max(checkpoints)), "--layout"]
        for mode in [v for v in args.modes.split(",") if v]:
            for _ in range(args.repeat):
                run = _spawn(sys.executable, ["--worker", mode, *steps_arg])
                print(
                    f"{mode} at {run['steps']} steps ({run['kernels']}), predict thread CPU, "
                    "us (median / mean of each block of 500 steps):"
                )
                for blk in run["blocks"]:
                    print(
                        f"  {blk['order']:9s} {blk['dense_rows']:>6,d} dense rows: "
                        f"{blk['median_us']:6.1f} / {blk['mean_us']:6.1f}"
                    )
        return 0
    if args.from_json:
        rounds = json.loads(Path(args.from_json).read_text())
        names = [k for k in rounds[0] if k not in ("bw", "ref")]
        _report(rounds, [p["steps"] for p in rounds[0]["ref"]["points"]], names)
        return 0

    if args.phases:
        steps_arg = ["--steps", ",".join(map(str, checkpoints)), "--phases"]
        for mode in [v for v in args.modes.split(",") if v]:
            runs = [
                _spawn(sys.executable, ["--worker", mode, *steps_arg]) for _ in range(args.repeat)
            ]
            print(f"kernels: {runs[0]['kernels']}, {args.repeat} run(s)")
            _print_phases(runs)
        return 0

    ref_py = _ref_python()
    if ref_py is None:
        print(
            "bench_long_traces: .venv-ref is absent: run `python tools/ref_env.py --ensure`",
            file=sys.stderr,
        )
        return 1
    modes = [v for v in args.modes.split(",") if v]
    steps_arg = ["--steps", ",".join(map(str, checkpoints))]
    rounds = []
    for rnd in range(args.repeat):
        r = {"bw": _spawn(sys.executable, ["--worker", "bandwidth"])}
        r["ref"] = _spawn(str(ref_py), ["--worker", "ref", *steps_arg])
        for mode in modes:
            r[mode] = _spawn(sys.executable, ["--worker", mode, *steps_arg])
            if r[mode]["trace"] != r["ref"]["trace"]:
                raise RuntimeError("our trace differs from the reference's")
        rounds.append(r)
        if args.json:
            Path(args.json).write_text(json.dumps(rounds, indent=1))
        last = {name: r[name]["points"][-1] for name in ["ref", *modes]}
        print(
            f"round {rnd + 1}/{args.repeat}: read bandwidth {r['bw']['read_best']:.1f} GB/s, "
            + ", ".join(f"{name} {p['steps'] / p['wall']:,.0f}" for name, p in last.items())
            + f" steps/s over {max(checkpoints)} steps",
            flush=True,
        )

    _report(rounds, checkpoints, modes)
    return 0


def _report(rounds: list[dict], checkpoints: list[int], modes: list[str]) -> None:
    bw = [r["bw"]["read_best"] for r in rounds]
    cp = [r["bw"]["copy_best"] for r in rounds]
    print()
    kern = rounds[0][modes[0]]["kernels"] if modes else "-"
    print(
        f"read bandwidth (numpy sum of 256 MiB, best of 5 per round): {_spread(bw, '.1f')} "
        f"GB/s; copy (read + write): {_spread(cp, '.1f')} GB/s; kernels: {kern}"
    )
    print(
        f"{len(rounds)} round(s); figures: median (min-max) over rounds; ratio = ours / ref of "
        "the same round"
    )
    head = (
        f"{'run':7s} {'steps':>6s} {'steps/s (wall)':>22s} {'ratio wall':>18s} "
        f"{'ratio CPU':>18s} {'table KB/step':>13s} {'limit us':>8s} {'% of limit':>10s}"
    )
    print(head)
    print("-" * len(head))
    for i, n in enumerate(checkpoints):
        for name in ["ref", *modes]:
            pts = [r[name]["points"][i] for r in rounds]
            refs = [r["ref"]["points"][i] for r in rounds]
            rate = [p["steps"] / p["wall"] for p in pts]
            if name == "ref":
                rw = rc = "-"
            else:
                rw = (
                    _spread(
                        [
                            p["steps"] / p["wall"] / (q["steps"] / q["wall"])
                            for p, q in zip(pts, refs, strict=True)
                        ],
                        ".1f",
                    )
                    + "x"
                )
                rc = (
                    _spread(
                        [
                            p["steps"] / p["cpu"] / (q["steps"] / q["cpu"])
                            for p, q in zip(pts, refs, strict=True)
                        ],
                        ".1f",
                    )
                    + "x"
                )
            table = statistics.median(p["table"] for p in pts)
            # least time the table traffic takes at this round's read bandwidth, over the
            # CPU time of one step (the step time least inflated by other load)
            limit = [
                p["table"] / (r["bw"]["read_best"] * 1e9) * 1e6
                for p, r in zip(pts, rounds, strict=True)
            ]
            frac = [
                lim / (p["cpu"] / p["steps"] * 1e6) * 100 for lim, p in zip(limit, pts, strict=True)
            ]
            print(
                f"{name:7s} {n:>6d} {_spread(rate, ',.0f'):>22s} {rw:>18s} {rc:>18s} "
                f"{table / 1024:>13,.0f} {statistics.median(limit):>8.0f} "
                f"{_spread(frac, '.0f'):>10s}"
            )
    print()
    print(
        "details at each checkpoint (median over rounds): predict / update = table bytes of "
        "the outcome rows and of eq 7; rows = pairs updated by eq 7; X>0 and subnormal X = "
        "trace entries"
    )
    for i, n in enumerate(checkpoints):
        for name in ["ref", *modes]:
            pts = [r[name]["points"][i] for r in rounds]
            med = {
                key: statistics.median(p[key] for p in pts)
                for key in pts[0]
                if isinstance(pts[0][key], int | float)
            }
            extra = ""
            if "x_nonzero" in med:
                extra = (
                    f", X>0 {med['x_nonzero']:,.0f}, subnormal X {med['x_subnormal']:,.0f}, "
                    f"entries {med['entries']:,.0f}, arrays {med['arrays'] / 1024:,.0f} KB"
                )
            print(
                f"  {name:7s} {n:>6d}: predict {med['predict'] / 1024:,.0f} KB, update "
                f"{med['update'] / 1024:,.0f} KB, rows {med['rows_updated']:,.0f}{extra}"
            )


if __name__ == "__main__":
    sys.exit(main())
