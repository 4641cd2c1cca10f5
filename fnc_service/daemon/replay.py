"""``fnc replay DIR``: rebuild instances' models offline from their data directories.

The recovery is the daemon's own (:meth:`fnc_service.daemon.instance.Instance.restore`:
the newest valid snapshot, then the journal after it, torn tails and damaged files
handled as at a start), but it runs on a **private copy** of the instance's snapshot and
journal files in a temporary directory, so the directory read is never written: no
file is created, renamed, truncated or removed there, and no lock is taken. That is why
reading the directory of a running daemon is allowed: its files are copied newest
journal segment first, then the older segments, then the snapshots, so the copy is a
prefix of what the daemon wrote (a segment gets no record once a newer one has any),
and a file removed meanwhile by the daemon's pruning makes the copy start again. A
record the daemon was writing at that moment is cut off in the copy (a warning says
so), exactly as a crash at that moment would::

    results = replay(Path("var/robot1"))     # or a whole data directory: every instance
    results[0].model_sha256                  # == the live ``checksum`` of that state
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

from fnc_service.daemon import export
from fnc_service.storage.snapshots import classify
from protocol.errors import FncError, StorageError

__all__ = ["Replayed", "replay", "instance_dirs", "copy_instance_files", "main"]

#: Times a copy is started again when the daemon removes a file while it is copied.
COPY_ATTEMPTS = 8


@dataclass
class Replayed:
    """One instance rebuilt from its directory."""

    name: str
    directory: Path
    seq: int | None
    steps: int
    model_sha256: str
    model_bytes: int
    warnings: list[str] = field(default_factory=list)
    export: bytes | None = None  # the export file of this state, when asked for


def _ours(directory: Path) -> list[tuple[str, int, str]]:
    """``(kind, generation, file name)`` of the snapshots and segments in ``directory``."""
    out = []
    for name in os.listdir(directory):
        got = classify(name)
        if (
            got is not None
            and got[0] in ("snapshot", "segment")
            and (directory / name).is_file()
            and not (directory / name).is_symlink()
        ):
            out.append((got[0], got[1], name))
    return out


def instance_dirs(path: Path) -> list[Path]:
    """``path`` itself if it is an instance directory (it holds snapshot or journal files),
    else every instance directory under it (a daemon's data directory)."""
    path = Path(path)
    if not path.is_dir():
        raise StorageError(
            f"{path}: not a directory (give an instance's directory "
            "<data-dir>/<name>, or a data directory)"
        )
    try:
        if _ours(path):
            return [path]
        from fnc_service.storage.store import list_instances

        found = [path / n for n in list_instances(path)]
    except OSError as exc:
        raise StorageError(f"{path}: cannot read: {exc}") from exc
    if not found:
        raise StorageError(
            f"{path}: no instance data here (no snapshot-*.fncs or "
            "journal-*.fncj files, nor instance directories holding them)"
        )
    return found


def copy_instance_files(src: Path, dst: Path) -> int:
    """Copy ``src``'s snapshots and journal segments into the empty directory ``dst`` as
    a consistent prefix (module docstring); returns the bytes copied. Only reads ``src``."""
    for _attempt in range(COPY_ATTEMPTS):
        files = _ours(src)
        segments = sorted((f for f in files if f[0] == "segment"), key=lambda f: -f[1])
        snapshots = sorted((f for f in files if f[0] == "snapshot"), key=lambda f: -f[1])
        copied = 0
        try:
            for _kind, _gen, name in segments + snapshots:
                shutil.copyfile(src / name, dst / name)
                copied += (dst / name).stat().st_size
            return copied
        except FileNotFoundError:  # pruned by the daemon meanwhile: start again
            for entry in os.listdir(dst):
                os.unlink(dst / entry)
    raise StorageError(
        f"{src}: its files kept changing while they were copied "
        f"({COPY_ATTEMPTS} attempts); try again"
    )


def replay(
    path: Path,
    *,
    with_export: bool = False,
    tmp_dir: Path | None = None,
    feedback_window: int | None = None,
    feedback_window_bytes: int | None = None,
) -> list[Replayed]:
    """Rebuild every instance of ``path`` (see :func:`instance_dirs`), read-only.
    ``feedback_window*``: the daemon's ``[limits]`` of those names, if not the defaults
    (a reward with ``at_seq`` is replayed with the trace the daemon's window kept)."""
    from fnc_service.daemon.instance import Instance
    from fnc_service.model.history import DEFAULT_MAX_BYTES, DEFAULT_WINDOW
    from fnc_service.storage.store import InstanceStore

    window = {
        "feedback_window": DEFAULT_WINDOW if feedback_window is None else feedback_window,
        "feedback_window_bytes": DEFAULT_MAX_BYTES
        if feedback_window_bytes is None
        else feedback_window_bytes,
    }

    out = []
    for directory in instance_dirs(Path(path)):
        with tempfile.TemporaryDirectory(prefix="fnc-replay-", dir=tmp_dir) as tmp:
            work = Path(tmp) / directory.name
            work.mkdir()
            copy_instance_files(directory, work)
            store = InstanceStore(work, fsync="never")
            try:
                inst, warnings = Instance.restore(store, **window)
                blob = inst.model.to_bytes()
                data = export.encode(blob, inst.meta(), name=inst.name) if with_export else None
            finally:
                store.close()
        warnings = [w.replace(str(work), str(directory)) for w in warnings]
        out.append(
            Replayed(
                name=directory.name,
                directory=directory,
                seq=inst.last_seq,
                steps=int(inst.model.steps),
                model_sha256=export.model_sha256(blob),
                model_bytes=len(blob),
                warnings=warnings,
                export=data,
            )
        )
    return out


def build_parser(prog: str = "fnc-service replay") -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=prog,
        description=(
            "Rebuild the model of every instance in DIR (an instance's directory "
            "<data-dir>/<name>, or a whole data directory) from its snapshot and journal, "
            "with the daemon's own recovery run on a private copy: DIR is only read (no "
            "lock, no file written, so a running daemon's directory may be read), and print "
            "each model's sha256, which equals `fnc checksum NAME` of the live model at that "
            "state. No service is contacted. Exit codes: 0 done, 1 DIR holds nothing that "
            "can be replayed, 2 bad arguments or a file that cannot be read or written."
        ),
    )
    p.add_argument("dir", metavar="DIR")
    p.add_argument(
        "-o", "--output", metavar="FILE", help="also write the export of the (one) instance to FILE"
    )
    p.add_argument(
        "--config",
        metavar="FILE",
        help="the daemon's config file, for its [limits] feedback_window and "
        "feedback_window_bytes if they are not the defaults",
    )
    p.add_argument("--json", action="store_true", help="print JSON instead of text")
    return p


def main(argv: list[str] | None = None, prog: str = "fnc-service replay") -> int:
    """``fnc-service replay`` (and ``fnc replay``, which runs it)."""
    from fnc_service.daemon.config import ConfigError, load_config

    args = build_parser(prog).parse_args(argv)
    window = {}
    try:
        if args.config is not None:
            limits = load_config(args.config).limits
            window = {
                "feedback_window": limits.feedback_window,
                "feedback_window_bytes": limits.feedback_window_bytes,
            }
    except ConfigError as exc:
        print(f"{prog}: {exc.message}", file=sys.stderr)
        return 2
    try:
        results = replay(Path(args.dir), with_export=args.output is not None, **window)
    except FncError as exc:  # StorageError, SnapshotError: nothing usable there
        print(f"{prog}: error ({exc.code}): {exc.message}", file=sys.stderr)
        return 1
    if args.output is not None:
        if len(results) != 1:
            print(
                f"{prog}: -o: {args.dir} holds {len(results)} instances; give one "
                "instance's directory to export it",
                file=sys.stderr,
            )
            return 2
        try:
            Path(args.output).write_bytes(results[0].export or b"")
        except OSError as exc:
            print(f"{prog}: {args.output}: cannot write: {exc.strerror or exc}", file=sys.stderr)
            return 2
    out = []
    for r in results:
        for w in r.warnings:
            print(f"{prog}: {r.name}: {w}", file=sys.stderr)
        out.append(
            {
                "name": r.name,
                "directory": str(r.directory),
                "seq": r.seq,
                "steps": r.steps,
                "model_sha256": r.model_sha256,
                "model_bytes": r.model_bytes,
            }
            | ({"file": args.output} if args.output else {})
        )
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        for r in out:
            print(
                f"{r['name']}: seq {r['seq']} steps {r['steps']} sha256 {r['model_sha256']}"
                + (f" -> {r['file']}" if r.get("file") else "")
            )
    return 0
