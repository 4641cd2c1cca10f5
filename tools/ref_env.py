"""Create ``.venv-ref``: a Python 3.12 venv holding the reference library ``naive-cartographer``.

The reference library (PyPI ``naive-cartographer==3.0.1``) requires Python >= 3.12, while the
project runs on >= 3.11, so it lives in a venv of its own and is driven as a subprocess
(``tools/ref_bridge.py``) by the compatibility tests and the benchmark.

Usage::

    python tools/ref_env.py --ensure   # create/update .venv-ref if possible; exit 0 either way
    python tools/ref_env.py --where    # print the reference python path, exit 1 if absent
    python tools/ref_env.py --status   # one line saying whether the venv is usable

``--ensure`` is idempotent: a stamp file records the installed requirement and the
interpreter, so a second run does nothing.  Where no Python 3.12 can be found (``python3.12``
on PATH or ``$(pyenv root)/versions/3.12.*``) or pip cannot reach PyPI, it prints why and
exits 0: the tests that need the library then skip, naming this reason.
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

__all__ = [
    "REQUIREMENT",
    "REF_VENV",
    "find_python312",
    "ref_python",
    "ensure",
    "status",
]

REQUIREMENT = "naive-cartographer==3.0.1"
ROOT = Path(__file__).resolve().parent.parent
REF_VENV = ROOT / ".venv-ref"
STAMP = REF_VENV / ".ref-installed.json"


def _runs_312(candidate: str) -> bool:
    # pyenv installs shims that exist on PATH but fail when the version is not selected,
    # so "found" must mean "ran and reported 3.12".
    try:
        out = subprocess.run(
            [candidate, "-c", "import sys; print(sys.version_info[:2] == (3, 12))"],
            capture_output=True,
            text=True,
            timeout=30,
        )
    except (OSError, subprocess.TimeoutExpired):
        return False
    return out.returncode == 0 and out.stdout.strip() == "True"


def find_python312() -> tuple[str | None, list[str]]:
    """A working Python 3.12 interpreter, and the list of places tried (for messages)."""
    tried: list[str] = []
    on_path = shutil.which("python3.12")
    if on_path:
        tried.append(on_path)
        if _runs_312(on_path):
            return on_path, tried
    roots = []
    if os.environ.get("PYENV_ROOT"):
        roots.append(os.environ["PYENV_ROOT"])
    pyenv = shutil.which("pyenv")
    if pyenv:
        try:
            out = subprocess.run([pyenv, "root"], capture_output=True, text=True, timeout=30)
            if out.returncode == 0 and out.stdout.strip():
                roots.append(out.stdout.strip())
        except (OSError, subprocess.TimeoutExpired):
            pass
    roots.append(str(Path.home() / ".pyenv"))
    for root in dict.fromkeys(roots):
        for cand in sorted(
            glob.glob(os.path.join(root, "versions", "3.12.*", "bin", "python")), reverse=True
        ):
            tried.append(cand)
            if _runs_312(cand):
                return cand, tried
    return None, tried


def ref_python() -> Path | None:
    """The .venv-ref interpreter if the venv is complete (stamp present), else None."""
    py = REF_VENV / "bin" / "python"
    if STAMP.exists() and py.exists():
        try:
            stamp = json.loads(STAMP.read_text())
        except (OSError, ValueError):
            return None
        if stamp.get("requirement") == REQUIREMENT:
            return py
    return None


def status() -> str:
    py = ref_python()
    if py is not None:
        return f"reference venv ready: {py} ({REQUIREMENT})"
    return f"reference venv absent: run `python tools/ref_env.py --ensure` to create {REF_VENV}"


def ensure() -> tuple[bool, str]:
    """Create or complete .venv-ref. Returns (usable, message)."""
    if ref_python() is not None:
        return True, f"nothing to do: {REF_VENV} already has {REQUIREMENT}"
    base, tried = find_python312()
    if base is None:
        return False, (
            f"no Python 3.12 found (tried: {', '.join(tried) or 'python3.12 on PATH, pyenv'}); "
            f"{REQUIREMENT} needs Python >= 3.12, so compatibility tests will skip"
        )
    steps = []
    py = REF_VENV / "bin" / "python"
    if not py.exists():
        res = subprocess.run([base, "-m", "venv", str(REF_VENV)], capture_output=True, text=True)
        if res.returncode != 0:
            return False, f"`{base} -m venv {REF_VENV}` failed: {res.stderr.strip()[-500:]}"
        steps.append(f"created {REF_VENV} with {base}")
    res = subprocess.run(
        [str(py), "-m", "pip", "install", "-q", REQUIREMENT, "msgpack>=1.0"],
        capture_output=True,
        text=True,
    )
    if res.returncode != 0:
        return False, (
            f"pip install {REQUIREMENT} into {REF_VENV} failed (no PyPI access?): "
            f"{(res.stderr or res.stdout).strip()[-800:]}"
        )
    check = subprocess.run(
        [str(py), "-c", "import cartographer.model, msgpack; print('ok')"],
        capture_output=True,
        text=True,
    )
    if check.returncode != 0 or check.stdout.strip() != "ok":
        return False, f"{REQUIREMENT} installed but does not import: {check.stderr.strip()[-500:]}"
    steps.append(f"installed {REQUIREMENT} and msgpack")
    STAMP.write_text(json.dumps({"requirement": REQUIREMENT, "base_python": base}))
    return True, "; ".join(steps)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    group = parser.add_mutually_exclusive_group(required=True)
    group.add_argument("--ensure", action="store_true", help="create .venv-ref if possible")
    group.add_argument("--where", action="store_true", help="print the reference python")
    group.add_argument("--status", action="store_true", help="say whether .venv-ref is usable")
    args = parser.parse_args(argv)
    if args.ensure:
        ok, message = ensure()
        print(f"ref_env: {message}")
        return 0
    if args.where:
        py = ref_python()
        if py is None:
            print(status(), file=sys.stderr)
            return 1
        print(py)
        return 0
    print(status())
    return 0


if __name__ == "__main__":
    sys.exit(main())
