"""``fnc evaluate``: score other params (and the planner) on a recorded stream, offline.

::

    fnc evaluate var/robot1 --grid learning_rate=0.01,0.05 --planner-replay
    fnc evaluate --data var robot1 --params '{"trace_memory": 0.7}'
    fnc evaluate run.jsonl --actions 4 --json        # a step log (fnc load's format)

SOURCE is an instance's directory ``<data-dir>/<name>`` (``--data DIR NAME``: the
instance NAME of data directory DIR), read only and with no service contacted, the
way ``fnc replay`` reads it (a running daemon's directory is fine; a torn last record is
cut off in a private copy and reported), or a step log: ``fnc load``'s JSON lines or
``.npz`` (:mod:`clients.load`; :class:`clients.steplog.StepLog` writes one). The engine
is :mod:`fnc_service.daemon.evaluate` (its docstring defines every figure): this is
the one client module that needs the fnc-service package, imported when the command
runs, because it replays the stream with the daemon's own code into in-process models.

Candidate 0 is the baseline (the instance's recorded params; a log's: the defaults),
then each ``--params`` object, then the cross product of the ``--grid`` values. Exit
codes: 0 done; 1 the data is unusable (no valid snapshot, a bad log line); 2 bad
arguments (unknown or out-of-range params), a path that does not exist or cannot be
read, an unknown instance.
"""

from __future__ import annotations

import argparse
import importlib.util
import itertools
import json
import math
import sys
from pathlib import Path
from typing import Any

from protocol import keys
from protocol.errors import FncError, InvalidError

from .exits import EXIT_REFUSED, EXIT_USAGE
from .load import ExperienceError

#: Most candidates one run evaluates (each replays the whole stream).
MAX_CANDIDATES = 1000

__all__ = ["add_parser_args", "candidates_from_args", "run", "table"]

DEFAULT_WINDOW = 1000


class UsageError(Exception):
    """Bad arguments or an unusable path: exit code 2."""


def add_parser_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "source",
        metavar="SOURCE",
        help="an instance directory <data-dir>/<name>, a step log (JSON lines or .npz), "
        "or with --data an instance name",
    )
    p.add_argument("--data", metavar="DIR", help="a data directory: SOURCE is an instance in it")
    p.add_argument(
        "--params",
        action="append",
        default=[],
        metavar="JSON",
        help="a candidate: a JSON object of params over the recorded ones, "
        "e.g. '{\"learning_rate\": 0.1}' (repeatable)",
    )
    p.add_argument(
        "--grid",
        action="append",
        default=[],
        metavar="KEY=V1,V2",
        help="candidates: every combination of the values given (repeatable: cross product)",
    )
    p.add_argument(
        "--planner-replay",
        action="store_true",
        help="also estimate the reward clients.Planner would have earned (replay method; "
        "valid on a log whose actions were chosen uniformly at random)",
    )
    p.add_argument("--seed", type=int, default=0, help="the planner's seed (default 0)")
    p.add_argument(
        "--window",
        type=int,
        default=DEFAULT_WINDOW,
        metavar="N",
        help=f"agreement over the last N decisions too (default {DEFAULT_WINDOW})",
    )
    p.add_argument("--actions", type=int, metavar="N", help="a log's N (default: from its actions)")
    p.add_argument(
        "--rewards", type=int, metavar="K", help="a log's K (default: from its rewards, else 1)"
    )
    p.add_argument("--format", choices=("jsonl", "npz"), help="a log's format (default: by suffix)")
    p.add_argument(
        "--config",
        metavar="FILE",
        dest="service_config",
        help="the daemon's config file, for its [limits] feedback_window and "
        "feedback_window_bytes if they are not the defaults",
    )


def _value(text: str) -> Any:
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text  # a bare word is a string ("max", "dense")


def candidates_from_args(params: list[str], grid: list[str]) -> list[dict]:
    """``[{}]`` (the baseline), then each ``--params`` object, then the ``--grid`` product."""
    out: list[dict] = [{}]
    for text in params:
        try:
            obj = json.loads(text)
        except json.JSONDecodeError as exc:
            raise UsageError(f"--params {text!r}: not JSON ({exc.msg})") from None
        if not isinstance(obj, dict):
            raise UsageError(f"--params {text!r}: expected a JSON object, got {type(obj).__name__}")
        out.append(obj)
    axes: list[tuple[str, list[Any]]] = []
    for text in grid:
        key, sep, values = text.partition("=")
        if not sep or not key or not values.strip():
            raise UsageError(f"--grid {text!r}: expected KEY=V1,V2,...")
        if key in (k for k, _ in axes):
            raise UsageError(f"--grid {key}: given twice; list all its values in one --grid")
        axes.append((key, [_value(v.strip()) for v in values.split(",") if v.strip()]))
    count = len(out) - 1 + (math.prod(len(v) for _, v in axes) if axes else 0)
    if count > MAX_CANDIDATES:
        raise UsageError(
            f"{count} candidates (--params and the --grid product): at most {MAX_CANDIDATES}; "
            "each replays the whole stream"
        )
    if axes:
        for combo in itertools.product(*(vals for _k, vals in axes)):
            out.append({k: v for (k, _vals), v in zip(axes, combo, strict=True)})
    return out


def _log_stream(engine: Any, path: Path, args: argparse.Namespace) -> Any:
    from .load import check_experience, read_experience

    steps = read_experience(path, args.format)  # ExperienceError naming the line
    first = steps[0]
    m = len(first.sensors)
    n = args.actions
    if n is None:
        n = next((len(s.actions) for s in steps if s.actions is not None), None)
        if n is None:
            raise UsageError(f"{path}: no step has actions; give --actions N")
    k = args.rewards
    if k is None:
        k = next((len(s.rewards) for s in steps if s.rewards is not None), 1)
    check_experience(steps, (m, n, k), path, consequence="nothing was evaluated")
    maps = [
        {
            "sensors": [float(v) for v in s.sensors],
            "rewards": None if s.rewards is None else list(s.rewards),
            "actions": None if s.actions is None else [int(v) for v in s.actions],
            "end": s.end,
        }
        for s in steps
    ]
    return engine.stream_from_steps(maps, n_features=m, n_actions=n, n_rewards=k, source=str(path))


def _source(engine: Any, args: argparse.Namespace) -> Any:
    if args.data is not None:
        try:
            keys.validate_name(args.source, "instance name")
        except InvalidError as exc:
            raise UsageError(f"--data {args.data}: {exc.message}") from None
        data = Path(args.data)
        if not data.is_dir():
            raise UsageError(f"--data {data}: no such directory")
        directory = data / args.source
        if not directory.is_dir():
            store = importlib.import_module("fnc_service.storage.store")
            try:
                names = store.list_instances(data)
            except OSError:
                names = []
            raise UsageError(
                f"--data {data}: no instance {args.source!r} (instances there: "
                f"{', '.join(names) if names else 'none'})"
            )
        return engine.read_journal(directory)
    path = Path(args.source)
    if not path.exists():
        raise UsageError(f"{path}: no such file or directory")
    if path.is_dir():
        return engine.read_journal(path)
    return _log_stream(engine, path, args)


def run(args: argparse.Namespace) -> tuple[Any, list[dict]]:
    """The stream and each candidate's summary; UsageError, FncError."""
    if importlib.util.find_spec("fnc_service") is None:
        raise UsageError(
            "needs the fnc-service package (it replays with the daemon's code), "
            "which this Python does not have"
        )
    # The one client import of fnc_service (README, Layout); by name, so that the type
    # check of the clients does not take in the daemon.
    engine = importlib.import_module("fnc_service.daemon.evaluate")

    from .planner import Planner

    if args.window < 1:
        raise UsageError(f"--window: expected N >= 1, got {args.window}")
    candidates = candidates_from_args(args.params, args.grid)
    window = {}
    if args.service_config is not None:
        config = importlib.import_module("fnc_service.daemon.config")
        try:
            limits = config.load_config(args.service_config).limits
        except config.ConfigError as exc:
            raise UsageError(f"--config: {exc.message}") from None
        window = {
            "feedback_window": limits.feedback_window,
            "feedback_window_bytes": limits.feedback_window_bytes,
        }
    stream = _source(engine, args)
    if not stream.records:
        raise ExperienceError(
            f"{stream.source}: no record to evaluate"
            + (f" ({'; '.join(stream.warnings)})" if stream.warnings else "")
        )
    seed = args.seed
    try:
        results = engine.evaluate(
            stream,
            candidates,
            planner=lambda: Planner(seed=seed),
            replay=args.planner_replay,
            window=args.window,
            **window,
        )
    except InvalidError as exc:
        raise UsageError(f"params: {exc.message}") from None
    return stream, [r.summary() for r in results]


def _fmt(v: Any, spec: str = ".4g") -> str:
    return "-" if v is None else format(v, spec)


def table(stream: Any, summaries: list[dict]) -> str:
    """The text report: one row per candidate."""
    channels = list(summaries[0]["reward_error"]) if summaries else []
    head = ["#", "candidate"]
    for c in channels:
        head += [f"mae[{c}]", f"rmse[{c}]"]
    head += ["ll/step", "agree", "agree(last)"]
    replay = any("planner_replay" in s for s in summaries)
    if replay:
        head += ["replay r/step", "matched"]
    rows = [head]
    for i, s in enumerate(summaries):
        row = [str(i), s["label"]]
        for c in channels:
            e = s["reward_error"][c]
            row += [_fmt(e["mae"]), _fmt(e["rmse"])]
        row.append(_fmt(s["log_likelihood"]["per_step"], ".3f"))
        a = s.get("agreement")
        row += [_fmt(a and a["rate"], ".3f"), _fmt(a and a["rate_window"], ".3f")]
        if replay:
            r = s.get("planner_replay")
            row.append(_fmt(r and r["reward_per_step"], ".4f"))
            row.append("-" if not r else f"{r['matched']}/{r['events']}")
        rows.append(row)
    widths = [max(len(r[c]) for r in rows) for c in range(len(head))]
    lines = [
        f"{stream.source}: {len(stream.records)} records"
        + ("" if stream.complete else " (from the oldest snapshot kept)"),
    ]
    lines += ["  ".join(v.ljust(w) for v, w in zip(r, widths, strict=True)).rstrip() for r in rows]
    if summaries:
        s0 = summaries[0]
        multi = s0["multi_action_steps"]
        absent = {c: e["absent"] for c, e in s0["reward_error"].items() if e["absent"]}
        lines.append(
            f"{s0['decisions']} decisions; rewards compared per channel: "
            + ", ".join(f"{c} {e['n']}" for c, e in s0["reward_error"].items())
            + (f"; absent: {', '.join(f'{c} {n}' for c, n in absent.items())}" if absent else "")
            + (f"; {multi} multi-action steps skipped" if multi else "")
        )
        if s0.get("agreement"):
            lines.append(
                f"agree: how often clients.Planner would have chosen the logged action "
                f"(last: the last {s0['agreement']['window']} decisions)"
            )
        if replay and s0.get("planner_replay"):
            r0 = s0["planner_replay"]
            lines.append(
                f"replay: mean reward on the steps where the Planner's choice matched the "
                f"logged action (Li et al. 2011; unbiased if the log's actions were uniformly "
                f"random); the logged policy earned {r0['logged_reward_per_step']:.4f}/step"
            )
    return "\n".join(lines)


def main(args: argparse.Namespace) -> int:
    """``fnc evaluate``, from the parsed arguments."""
    try:
        stream, summaries = run(args)
    except UsageError as exc:
        print(f"fnc evaluate: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except FncError as exc:  # StorageError (a path), SnapshotError, ExperienceError
        code = EXIT_USAGE if exc.code == "storage" else EXIT_REFUSED
        print(f"fnc evaluate: error ({exc.code}): {exc.message}", file=sys.stderr)
        return code
    for w in stream.warnings:
        print(f"fnc evaluate: {stream.source}: {w}", file=sys.stderr)
    for s in summaries:
        for w in s.get("warnings", []):
            print(f"fnc evaluate: candidate {s['label']}: {w}", file=sys.stderr)
    if args.json:
        print(
            json.dumps(
                {
                    "source": stream.source,
                    "records": len(stream.records),
                    "complete": stream.complete,
                    "warnings": stream.warnings,
                    "candidates": summaries,
                },
                indent=2,
            )
        )
    else:
        print(table(stream, summaries))
    return 0
