"""``fnc``: the admin command line of fnc-service.

::

    fnc create robot1 --features 16 --actions 4 --rewards 1 --param learning_rate=0.1
    fnc create door -m 2 -n 2 --feature-names open,closed
    fnc plot robot1 -o plots/        # PNGs of what it learned (needs the `plot` extra)
    fnc list                         # every instance of every service, with its host
    fnc services                     # the services, their instances, model bytes, steps/s
    fnc move robot1 --to B           # to another service; its agents go on unchanged
    fnc drain A                      # move every instance of A away (before stopping A)
    fnc follow robot1 --by B         # B keeps a copy that takes over if robot1's host goes
    fnc promote robot1               # serve the copy now (an operator's failover)
    fnc info robot1
    fnc predict robot1 [--sensors 0,1,0.5,...] [--min-seq 10] [--no-outcomes]
    fnc snapshot [robot1]
    fnc delete robot1
    fnc watch robot1                 # live steps, rewards, predictions, events (Ctrl-C quits)
    fnc export robot1 -o robot1.fncx; fnc import copy robot1.fncx; fnc fork robot1 --as b
    fnc checksum robot1              # sha256 of the live model
    fnc replay var/robot1            # offline: rebuild from the data directory, print sha256
    fnc load robot1 run.jsonl        # recorded steps (JSON lines or .npz) at full speed
    fnc evaluate var/robot1 --grid learning_rate=0.01,0.05   # offline: other params scored
    fnc apprentice robot1            # live: would clients.Planner take the agent's actions?
    fnc list --json                  # machine-readable output (or `fnc --json list`)
    fnc --version
    fnc --connect tcp/10.0.0.5:7447 --service lab list

Exit codes: 0 success; 1 the service refused (the error code and message are printed),
or ``replay``/``load``/``evaluate`` found the data or the file unusable; 2 bad command
line or a local file that cannot be read or written; 3 no service reachable or no reply in time
(``fnc watch``: at its start; later outages are shown and watched through, Ctrl-C ends it
with 0).
"""

from __future__ import annotations

import argparse
import datetime
import importlib.util
import json
import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path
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
    parser.add_argument(
        "--service",
        metavar="ID",
        help="talk to this service id only (create/import without it: the service with "
        "the fewest model bytes)",
    )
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
        p.add_argument(
            "--json",
            action="store_true",
            default=argparse.SUPPRESS,
            help="print JSON instead of text",
        )
        return p

    # argparse has no hook for options shared by every subcommand: wrap its method
    sub.add_parser = add_parser  # type: ignore[method-assign]

    p = sub.add_parser("create", help="create an instance")
    p.add_argument("name")
    p.add_argument("--features", "-m", type=int, required=True, help="M, sensor features")
    p.add_argument("--actions", "-n", type=int, required=True, help="N, actions")
    p.add_argument("--rewards", "-k", type=int, default=1, help="K, reward channels (default 1)")
    p.add_argument("--reward-names", help="comma-separated names of the K channels")
    p.add_argument(
        "--feature-names",
        help="comma-separated names of the M features (labels in info and `fnc plot`)",
    )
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
    sub.add_parser(
        "services", help="the services alive, with their load (instances, model bytes, steps/s)"
    )
    p = sub.add_parser(
        "move", help="move an instance to another service; its agents go on unchanged"
    )
    p.add_argument("name")
    p.add_argument("--to", required=True, metavar="SERVICE", help="the service to move it to")
    p = sub.add_parser(
        "drain", help="move every instance of a service to the others (before a planned stop)"
    )
    p.add_argument("service_id", metavar="SERVICE")
    p = sub.add_parser(
        "follow",
        help="keep a copy of an instance on another service, to take over if its host goes",
    )
    p.add_argument("name")
    who = p.add_mutually_exclusive_group(required=True)
    who.add_argument("--by", metavar="SERVICE", help="the service keeping the copy")
    who.add_argument("--none", action="store_true", help="no follower any more")
    p.add_argument(
        "--force",
        action="store_true",
        help="even if the earlier follower does not confirm dropping its copy",
    )
    p = sub.add_parser("promote", help="serve a followed copy now (an operator's failover)")
    p.add_argument("name")
    p.add_argument("--on", metavar="SERVICE", help="the service following it (if several)")
    p = sub.add_parser("info", help="dimensions, parameters, counters of an instance")
    p.add_argument("name")
    p = sub.add_parser("predict", help="predicted reward, uncertainty (and outcomes) per action")
    p.add_argument("name")
    p.add_argument("--sensors", type=_floats, help="what-if feature vector: comma-separated")
    p.add_argument("--min-seq", type=int, help="wait until this step has been observed")
    p.add_argument("--no-outcomes", action="store_true", help="leave out the outcome table")
    p = sub.add_parser(
        "plot",
        help="PNG heatmaps of Q and uncertainty per feature and "
        "action, the strongest transitions and the reward curve (needs "
        "matplotlib: the `plot` extra)",
    )
    p.add_argument("name")
    p.add_argument(
        "-o",
        "--output",
        default="plots",
        metavar="DIR",
        help="directory for the PNGs (default: plots)",
    )
    p.add_argument(
        "--window",
        type=float,
        default=3.0,
        metavar="SECONDS",
        help="watch the instance's step messages this long for the reward "
        "curve (default 3; 0: no curve)",
    )
    p.add_argument(
        "--max-features",
        type=int,
        default=64,
        metavar="M",
        help="query and draw at most the first M features (default 64)",
    )
    p = sub.add_parser("snapshot", help="write a snapshot of one instance, or of all")
    p.add_argument("name", nargs="?")
    p = sub.add_parser("delete", help="delete an instance")
    p.add_argument("name")
    p.add_argument(
        "--force",
        action="store_true",
        help="even if its follower does not confirm dropping its copy (SPEC 8.4)",
    )
    p = sub.add_parser(
        "watch", help="live view of an instance's steps, rewards and events (Ctrl-C quits)"
    )
    p.add_argument("name")
    p = sub.add_parser(
        "export",
        help="write an instance's export (model and state) to a file",
        description="Write the export of instance NAME (SPEC 8.1: its model, "
        "spec, counters and seq, checksummed) to FILE; `fnc import` makes an "
        "instance of it again. Over the service's limits.max_payload_bytes "
        "it is refused: use `fnc replay <data-dir>/NAME -o FILE` offline.",
    )
    p.add_argument("name")
    p.add_argument("-o", "--output", required=True, metavar="FILE", help="file to write")
    p = sub.add_parser("import", help="create an instance from an export file")
    p.add_argument("name", help="the new instance's name")
    p.add_argument("file", help="a file written by `fnc export` or `fnc replay -o`")
    p = sub.add_parser("fork", help="clone a live instance into a new name")
    p.add_argument("name")
    p.add_argument(
        "--as", dest="as_name", required=True, metavar="NEW", help="the new instance's name"
    )
    p = sub.add_parser("checksum", help="sha256 of the live model's to_bytes()")
    p.add_argument("name")
    p = sub.add_parser(
        "replay",
        help="rebuild models offline from a data directory; print checksums",
        description="Rebuild the model of every instance in DIR (an instance's directory "
        "<data-dir>/<name>, or a whole data directory) from its snapshot and journal, with "
        "the daemon's own recovery run on a private copy: DIR is only read (no lock, no "
        "file written, so a running daemon's directory may be read), and print each "
        "model's sha256, which equals `fnc checksum NAME` of the live model at that state. "
        "No service is contacted: this runs `fnc-service replay` (the fnc-service package).",
    )
    p.add_argument("dir", metavar="DIR")
    p.add_argument(
        "-o", "--output", metavar="FILE", help="also write the export of the (one) instance to FILE"
    )
    p.add_argument(
        "--config",
        metavar="FILE",
        dest="service_config",
        help="the daemon's config file, for its [limits] feedback_window and "
        "feedback_window_bytes if they are not the defaults",
    )
    p = sub.add_parser(
        "load",
        help="feed recorded experience (JSON lines or .npz) at full speed",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Send every step of FILE to instance NAME through one agent stream "
        "(exactly-once), then wait until all are durable; print steps/s.\n\n"
        "Formats:\n"
        "  JSON lines: one step per line, e.g.\n"
        '    {"sensors": [0.0, 1.0], "rewards": [0.5, null], "actions": [1, 0], '
        '"end": false}\n'
        "    sensors required (M numbers in [0, 1]); rewards: K numbers or null (absent);\n"
        "    actions: N of 0/1 (left out: completed with no action by the next step);\n"
        "    end: true on the last observation of an episode. Blank lines are skipped.\n"
        "  .npz (numpy.savez): sensors (T, M); optional actions (T, N), rewards (T, K)\n"
        "    with NaN = absent, ends (T,) bool.\n\n"
        "The whole file is checked first against the instance's dimensions; a bad step\n"
        "is reported with its line (or row) number and nothing is sent.",
    )
    p.add_argument("name")
    p.add_argument("file")
    p.add_argument(
        "--format",
        choices=("jsonl", "npz"),
        help="file format (default: npz for *.npz, else jsonl)",
    )
    p = sub.add_parser(
        "evaluate",
        help="offline: replay a journal or step log into models with other params; "
        "score their predictions (and clients.Planner)",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Replay a recorded stream (an instance's journal, read only, or a "
        "step log in `fnc load`'s format) into fresh in-process models, one per\n"
        "candidate (0: the recorded params; then each --params; then the --grid\n"
        "product), with the daemon's own replay code, and report per candidate:\n"
        "  mae/rmse[c]  reward prediction error of channel c: the prediction for the\n"
        "               action taken, made right after the step's observation, against\n"
        "               the reward that then rated the step\n"
        "  ll/step      log-likelihood of the next observation under the predicted\n"
        "               outcomes (Bernoulli, the fuzzy values as targets, p clipped to\n"
        "               [1e-6, 1-1e-6])\n"
        "  agree        how often clients.Planner(seed=) would have chosen the logged\n"
        "               action (overall, and over the last --window decisions)\n"
        "  replay       with --planner-replay: the Planner's reward by the replay method\n"
        "               of Li et al. 2011 (unbiased when the logged actions were chosen\n"
        "               uniformly at random, in a bandit)\n"
        "Needs the fnc-service package; no service is contacted. Exit codes: 0; 1 the\n"
        "data is unusable (no valid snapshot, a bad log line); 2 bad arguments or\n"
        "params, a path that does not exist, an unknown instance.",
    )
    from .evaluate import add_parser_args

    add_parser_args(p)
    p = sub.add_parser(
        "apprentice",
        help="live: how often clients.Planner would choose the action an instance's agent "
        "takes (listens only)",
        description="Listen to instance NAME's step stream and, for every observation, "
        "query predict (min_seq: the step's seq) as the agent's planner would, feed "
        "clients.Planner(seed=) with it, and compare its choice with the action that "
        "arrives; print the rolling agreement rate. Sends nothing to the instance "
        "(no puts): only predict and info queries. Ctrl-C ends it (exit 0). A rolling "
        "agreement near 100% means switching the agent to clients.Planner changes "
        "little (README: when to switch the planner on).",
    )
    p.add_argument("name")
    p.add_argument(
        "--window", type=int, default=100, metavar="N", help="rolling window (default 100)"
    )
    p.add_argument("--seed", type=int, default=0, help="the planner's seed (default 0)")
    p.add_argument(
        "--every",
        type=float,
        default=1.0,
        metavar="SECONDS",
        help="print a line this often (default 1)",
    )
    p.add_argument(
        "--steps", type=int, metavar="N", help="stop after N compared decisions (default: never)"
    )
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
            feature_names=None
            if args.feature_names is None
            else [s.strip() for s in args.feature_names.split(",")],
            params=dict(args.param) or None,
            preset=args.preset,
        )
    if args.command == "list":
        return admin.list() + [
            {**c, "state": f"following {c.get('primary')}"} for c in admin.following()
        ]
    if args.command == "follow":
        return admin.follow(args.name, None if args.none else args.by, force=args.force)
    if args.command == "promote":
        return admin.promote(args.name, args.on)
    if args.command == "services":
        return admin.services_load()
    if args.command == "move":
        return admin.move(args.name, args.to)
    if args.command == "drain":
        return admin.drain(args.service_id)
    if args.command == "info":
        return admin.info(args.name)
    if args.command == "predict":
        return admin.predict(
            args.name, args.sensors, min_seq=args.min_seq, outcomes=not args.no_outcomes
        )
    if args.command == "snapshot":
        return admin.snapshot(args.name)
    if args.command == "delete":
        return admin.delete(args.name, force=args.force)
    if args.command == "export":
        reply = admin.export_reply(args.name)
        _write_file(args.output, reply.pop("data"))
        return {**reply, "file": args.output}
    if args.command == "import":
        return admin.import_(args.name, _read_file(args.file))
    if args.command == "fork":
        return admin.fork(args.name, args.as_name)
    if args.command == "checksum":
        return admin.checksum(args.name)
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
                str(i.get("state") or "ready") + (f": {i['error']}" if i.get("error") else ""),
            )
            for i in result
        ]
        widths = [max(len(r[c]) for r in rows) for c in range(len(rows[0]))]
        return "\n".join(
            "  ".join(v.ljust(w) for v, w in zip(r, widths, strict=True)).rstrip() for r in rows
        )
    if command == "services":
        if not result:
            return "no services"
        table: list[tuple[str, ...]] = [
            ("SERVICE", "INSTANCES", "MODEL BYTES", "STEPS/S", "PROTOCOL")
        ]
        for e in result:
            load = e.get("load") or {}
            table.append(
                (
                    str(e.get("service")),
                    str(load.get("instances", e.get("instances"))),
                    str(load.get("model_bytes", "?")),
                    f"{load['steps_per_s']:.0f}" if "steps_per_s" in load else "?",
                    str(e.get("protocol")),
                )
            )
        widths = [max(len(r[c]) for r in table) for c in range(len(table[0]))]
        return "\n".join(
            "  ".join(v.ljust(w) for v, w in zip(r, widths, strict=True)).rstrip() for r in table
        )
    if command == "load":
        return (
            f"{result['name']}: {result['steps']} steps from {result['file']} (seq "
            f"{result['first_seq']}..{result['last_seq']}) in {result['seconds']:.2f} s, "
            f"{result['steps_per_s']:.0f} steps/s, all durable (sent in "
            f"{result['send_seconds']:.2f} s)"
        )
    if command == "move":
        return (
            f"{result['name']}: moved from {result['service']} to {result['to']} at seq "
            f"{result['seq']} ({result['bytes']} bytes in {result['parts']} parts; paused "
            f"{result['pause_ms']:.0f} ms)"
        )
    if command == "follow":
        f = result.get("follower")
        if f is None:
            return f"{result['name']}: no follower"
        return f"{result['name']}: followed by {f.get('service')} ({f.get('state', 'syncing')})"
    if command == "promote":
        return (
            f"{result['name']}: served by {result.get('service')} at generation "
            f"{result.get('generation')} (seq {result.get('seq')})"
        )
    if command == "drain":
        if not result:
            return "nothing to move"
        return "\n".join(_pretty("move", r) for r in result)
    if command == "export":
        return (
            f"{result['name']}: seq {result['seq']}, {result['bytes']} bytes -> "
            f"{result['file']} (model sha256 {result['model_sha256']})"
        )
    if command == "checksum":
        return f"{result['name']}: seq {result['seq']} sha256 {result['model_sha256']}"
    if command == "snapshot" and isinstance(result, list):
        if not result:
            return "nothing to snapshot (no instances, or no data directory)"
        return "\n".join(
            f"{s.get('name')}: snapshot FAILED ({s['error']}): {s.get('message')}"
            if s.get("error")
            else f"{s.get('name')}: snapshot at seq {s.get('seq')}"
            + (f" -> {s['path']}" if s.get("path") else "")
            for s in result
        )
    if isinstance(result, dict):
        return "\n".join(f"{k}: {json.dumps(_dates(v))}" for k, v in result.items())
    return json.dumps(result, indent=2)


class _FileError(Exception):
    """A local file that cannot be read or written (exit code 2, nothing sent)."""


def _read_file(path: str) -> bytes:
    try:
        with open(path, "rb") as f:
            return f.read()
    except OSError as exc:
        raise _FileError(f"{path}: cannot read: {exc.strerror or exc}") from exc


def _write_file(path: str, data: bytes) -> None:
    try:
        with open(path, "wb") as f:
            f.write(data)
    except OSError as exc:
        raise _FileError(f"{path}: cannot write: {exc.strerror or exc}") from exc


def _replay(args: argparse.Namespace) -> int:
    """``fnc replay`` is ``fnc-service replay`` (the clients import nothing of the service):
    run in this interpreter, its output and exit code passed through."""
    if importlib.util.find_spec("fnc_service") is None:
        print(
            "fnc replay: needs the fnc-service package (it runs `fnc-service replay`), "
            "which this Python does not have",
            file=sys.stderr,
        )
        return EXIT_USAGE
    cmd = [sys.executable, "-m", "fnc_service", "replay", args.dir]
    if args.output is not None:
        cmd += ["-o", args.output]
    if args.service_config is not None:
        cmd += ["--config", args.service_config]
    if args.json:
        cmd.append("--json")
    try:
        return subprocess.run(cmd, check=False).returncode
    except OSError as exc:
        print(f"fnc replay: cannot run {' '.join(cmd[:4])}: {exc}", file=sys.stderr)
        return EXIT_USAGE


def _load(args: argparse.Namespace, opts: Any) -> dict:
    from .agent import AgentClient
    from .load import check_experience, load, read_experience

    steps = read_experience(Path(args.file), args.format)  # before any connection
    with AgentClient(args.name, timeout=args.timeout, **opts.kwargs()) as agent:
        check_experience(steps, agent.dims, args.file)
        stats = load(agent, steps, timeout=max(args.timeout, 60.0))
    return {"name": args.name, "file": args.file, **stats}


def _plot(args: argparse.Namespace) -> int:
    from .plot import FILES, PlotExtraMissing, collect, render, require_matplotlib

    try:
        require_matplotlib()  # first: no queries if it is missing
    except PlotExtraMissing as exc:
        print(f"fnc plot: {exc}", file=sys.stderr)
        return EXIT_USAGE
    try:
        opts = options_from_args(args)
        data = collect(
            args.name,
            window=args.window,
            max_features=args.max_features,
            timeout=args.timeout,
            **opts.kwargs(),
        )
    except (ConnectionError, TimeoutError, FncError) as exc:
        return exit_code(exc, "fnc plot")
    try:
        paths = render(data, args.output)
    except OSError as exc:
        print(f"fnc plot: cannot write {args.output}: {exc.strerror or exc}", file=sys.stderr)
        return EXIT_USAGE
    if args.json:
        print(
            json.dumps(
                {
                    "files": [str(p) for p in paths],
                    "seq": data.seq,
                    "features": len(data.features),
                    "steps": len(data.steps),
                },
                indent=2,
            )
        )
    else:
        for path, fname in zip(paths, FILES, strict=True):
            print(f"{fname:16} {path}")
        print(
            f"{len(data.features)} of {data.n_features} features, seq {data.seq}, "
            f"{len(data.steps)} steps watched in {data.window:g} s"
        )
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command == "plot":
        return _plot(args)
    if args.command == "evaluate":  # offline: no session
        from .evaluate import main as evaluate_main

        return evaluate_main(args)
    try:
        if args.command == "replay":  # offline: no session
            return _replay(args)
        if args.command == "apprentice":
            from .apprentice import run_apprentice

            try:
                return run_apprentice(options_from_args(args), args)
            except KeyboardInterrupt:
                return 0
        opts = options_from_args(args)
        if args.command == "watch":
            from .watch_cli import run_watch

            try:
                return run_watch(opts, args.name, timeout=args.timeout, as_json=args.json)
            except KeyboardInterrupt:
                return 0
        if args.command == "load":
            result = _load(args, opts)
        else:
            with AdminClient(service=args.service, timeout=args.timeout, **opts.kwargs()) as admin:
                result = _run(admin, args)
                for sid in admin.unanswered:
                    print(
                        f"fnc {args.command}: service {sid!r} did not answer within "
                        f"{args.timeout:g} s: its part is missing (frozen or just gone?)",
                        file=sys.stderr,
                    )
    except _FileError as exc:
        print(f"fnc {args.command}: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except (ConnectionError, TimeoutError, FncError) as exc:  # UnreachableError included
        return exit_code(exc, f"fnc {args.command}")
    if args.json:
        print(json.dumps(_jsonable(result), indent=2))
    else:
        print(_pretty(args.command, result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
