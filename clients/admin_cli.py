"""``fnc``: the admin command line of fnc-service.

::

    fnc create robot1 --features 16 --actions 4 --rewards 1 --param learning_rate=0.1
    fnc create door -m 2 -n 2 --feature-names open,closed
    fnc plot robot1 -o plots/        # PNGs of what it learned (needs the `plot` extra)
    fnc list
    fnc info robot1
    fnc predict robot1 [--sensors 0,1,0.5,...] [--min-seq 10] [--no-outcomes]
    fnc snapshot [robot1]
    fnc delete robot1
    fnc list --json                  # machine-readable output (or `fnc --json list`)
    fnc --version
    fnc --connect tcp/10.0.0.5:7447 --service lab list

Exit codes: 0 success; 1 the service refused (the error code and message are printed);
2 bad command line; 3 no service reachable or no reply in time.
"""

from __future__ import annotations

import argparse
import datetime
import json
import sys
from collections.abc import Sequence
from typing import Any

import numpy as np

from protocol.errors import FncError

from .admin import AdminClient
from .config import add_connection_args, options_from_args
from .exits import EXIT_USAGE, exit_code
from .planner_client import Prediction
from .transport import DEFAULT_TIMEOUT

__all__ = ["main", "build_parser"]



def _param(text: str) -> tuple[str, Any]:
    key, sep, value = text.partition("=")
    if not sep or not key:
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE, got {text!r}")
    try:
        return key, json.loads(value)  # numbers, true/false, null, quoted strings
    except json.JSONDecodeError:
        return key, value  # a bare word is a string


def _floats(text: str) -> list[float]:
    try:
        return [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected comma-separated numbers, got {text!r}"
        ) from None


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="fnc", description="Administer fnc-service instances.")
    add_connection_args(parser)
    parser.add_argument("--service", metavar="ID", help="talk to this service id only")
    parser.add_argument("--json", action="store_true", help="print JSON instead of text")
    parser.add_argument(
        "--timeout", type=float, default=DEFAULT_TIMEOUT, help="seconds to wait for replies"
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    _add = sub.add_parser

    def add_parser(*args: Any, **kwargs: Any) -> argparse.ArgumentParser:
        p = _add(*args, **kwargs)
        # Also after the subcommand (`fnc list --json`); SUPPRESS keeps a --json given
        # before it.
        p.add_argument("--json", action="store_true", default=argparse.SUPPRESS,
                       help="print JSON instead of text")
        return p

    # argparse has no hook for options shared by every subcommand: wrap its method
    sub.add_parser = add_parser  # type: ignore[method-assign]

    p = sub.add_parser("create", help="create an instance")
    p.add_argument("name")
    p.add_argument("--features", "-m", type=int, required=True, help="M, sensor features")
    p.add_argument("--actions", "-n", type=int, required=True, help="N, actions")
    p.add_argument("--rewards", "-k", type=int, default=1, help="K, reward channels (default 1)")
    p.add_argument("--reward-names", help="comma-separated names of the K channels")
    p.add_argument("--feature-names", help="comma-separated names of the M features "
                   "(labels in info and `fnc plot`)")
    p.add_argument(
        "--param",
        type=_param,
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="a Cartographer keyword option (repeatable), e.g. learning_rate=0.1",
    )
    p.add_argument("--preset", help='e.g. "naive-cartographer" (then --param takes its keywords)')

    sub.add_parser("list", help="list the instances of every service")
    p = sub.add_parser("info", help="dimensions, parameters, counters of an instance")
    p.add_argument("name")
    p = sub.add_parser("predict", help="predicted reward, uncertainty (and outcomes) per action")
    p.add_argument("name")
    p.add_argument("--sensors", type=_floats, help="what-if feature vector: comma-separated")
    p.add_argument("--min-seq", type=int, help="wait until this step has been observed")
    p.add_argument("--no-outcomes", action="store_true", help="leave out the outcome table")
    p = sub.add_parser("plot", help="PNG heatmaps of Q and uncertainty per feature and "
                       "action, the strongest transitions and the reward curve (needs "
                       "matplotlib: the `plot` extra)")
    p.add_argument("name")
    p.add_argument("-o", "--output", default="plots", metavar="DIR",
                   help="directory for the PNGs (default: plots)")
    p.add_argument("--window", type=float, default=3.0, metavar="SECONDS",
                   help="watch the instance's step messages this long for the reward "
                        "curve (default 3; 0: no curve)")
    p.add_argument("--max-features", type=int, default=64, metavar="M",
                   help="query and draw at most the first M features (default 64)")
    p = sub.add_parser("snapshot", help="write a snapshot of one instance, or of all")
    p.add_argument("name", nargs="?")
    p = sub.add_parser("delete", help="delete an instance")
    p.add_argument("name")
    return parser


def _run(admin: AdminClient, args: argparse.Namespace) -> Any:
    if args.command == "create":
        names = (
            None
            if args.reward_names is None
            else [s.strip() for s in args.reward_names.split(",") if s.strip()]
        )
        return admin.create(
            args.name,
            n_features=args.features,
            n_actions=args.actions,
            n_rewards=args.rewards,
            reward_names=names,
            feature_names=None if args.feature_names is None
            else [s.strip() for s in args.feature_names.split(",")],
            params=dict(args.param) or None,
            preset=args.preset,
        )
    if args.command == "list":
        return admin.list()
    if args.command == "info":
        return admin.info(args.name)
    if args.command == "predict":
        return admin.predict(
            args.name, args.sensors, min_seq=args.min_seq, outcomes=not args.no_outcomes
        )
    if args.command == "snapshot":
        return admin.snapshot(args.name)
    if args.command == "delete":
        return admin.delete(args.name)
    raise AssertionError(f"unhandled command {args.command!r}")  # argparse restricts choices


def _jsonable(result: Any) -> Any:
    if isinstance(result, Prediction):
        return {
            "seq": result.seq,
            "rewards": result.rewards.tolist(),
            "uncertainties": result.uncertainties.tolist(),
            "outcomes": None if result.outcomes is None else result.outcomes.tolist(),
        }
    return result


def _action_labels(n: int) -> list[str]:
    return [f"a{j}" for j in range(n)] + ["nothing", "average"]


def _dates(value: Any) -> Any:
    """Every ``time`` field (seconds since the epoch) as an ISO 8601 UTC date."""
    if isinstance(value, dict):
        return {k: _iso(v) if k == "time" else _dates(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_dates(v) for v in value]
    return value


def _iso(t: Any) -> Any:
    if isinstance(t, bool) or not isinstance(t, (int, float)):
        return t
    when = datetime.datetime.fromtimestamp(t, datetime.UTC)
    return when.isoformat(timespec="milliseconds").replace("+00:00", "Z")


def _pretty(command: str, result: Any) -> str:
    if isinstance(result, Prediction):
        lines = [f"seq {result.seq}", f"{'action':>8}  {'reward':>12}  {'uncertainty':>12}"]
        for label, r, u in zip(
            _action_labels(result.n_actions), result.rewards, result.uncertainties, strict=True
        ):
            lines.append(f"{label:>8}  {r:12.6g}  {u:12.6g}")
        if result.outcomes is not None:
            with np.printoptions(precision=4, suppress=True, linewidth=100, threshold=200):
                lines.append("outcomes (rows: actions, columns: features):")
                lines.append(str(result.outcomes))
        return "\n".join(lines)
    if command == "list":
        if not result:
            return "no instances"
        rows = [("NAME", "SERVICE", "M", "N", "K", "SEQ", "STATE")] + [
            (
                str(i.get("name")),
                str(i.get("service")),
                str(i.get("n_features")),
                str(i.get("n_actions")),
                str(i.get("n_rewards")),
                str(i.get("seq")),
                # A failed instance (its recovery at start failed) says why.
                str(i.get("state") or "ready")
                + (f": {i['error']}" if i.get("error") else ""),
            )
            for i in result
        ]
        widths = [max(len(r[c]) for r in rows) for c in range(len(rows[0]))]
        return "\n".join(
            "  ".join(v.ljust(w) for v, w in zip(r, widths, strict=True)).rstrip() for r in rows
        )
    if command == "snapshot" and isinstance(result, list):
        if not result:
            return "nothing to snapshot (no instances, or no data directory)"
        return "\n".join(
            f"{s.get('name')}: snapshot FAILED ({s['error']}): {s.get('message')}"
            if s.get("error") else
            f"{s.get('name')}: snapshot at seq {s.get('seq')}"
            + (f" -> {s['path']}" if s.get("path") else "")
            for s in result
        )
    if isinstance(result, dict):
        return "\n".join(f"{k}: {json.dumps(_dates(v))}" for k, v in result.items())
    return json.dumps(result, indent=2)


def _plot(args: argparse.Namespace) -> int:
    from .plot import FILES, PlotExtraMissing, collect, render, require_matplotlib

    try:
        require_matplotlib()  # first: no queries if it is missing
    except PlotExtraMissing as exc:
        print(f"fnc plot: {exc}", file=sys.stderr)
        return EXIT_USAGE
    try:
        opts = options_from_args(args)
        data = collect(args.name, window=args.window, max_features=args.max_features,
                       timeout=args.timeout, **opts.kwargs())
    except (ConnectionError, TimeoutError, FncError) as exc:
        return exit_code(exc, "fnc plot")
    try:
        paths = render(data, args.output)
    except OSError as exc:
        print(f"fnc plot: cannot write {args.output}: {exc.strerror or exc}", file=sys.stderr)
        return EXIT_USAGE
    if args.json:
        print(json.dumps({"files": [str(p) for p in paths], "seq": data.seq,
                          "features": len(data.features), "steps": len(data.steps)}, indent=2))
    else:
        for path, fname in zip(paths, FILES, strict=True):
            print(f"{fname:16} {path}")
        print(f"{len(data.features)} of {data.n_features} features, seq {data.seq}, "
              f"{len(data.steps)} steps watched in {data.window:g} s")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command == "plot":
        return _plot(args)
    try:
        opts = options_from_args(args)
        with AdminClient(service=args.service, timeout=args.timeout, **opts.kwargs()) as admin:
            result = _run(admin, args)
    except (ConnectionError, TimeoutError, FncError) as exc:  # UnreachableError included
        return exit_code(exc, f"fnc {args.command}")
    if args.json:
        print(json.dumps(_jsonable(result), indent=2))
    else:
        print(_pretty(args.command, result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
