"""The web console (``fnc-feedback --web``) as a subprocess, and a real headless Chromium.

::

    with start_console(daemon.endpoint) as console:     # waits for the printed URL
        with chromium() as browser:
            page = browser.new_page()
            page.goto(console.url + "?name=pet")

The browser is Debian's ``chromium`` driven by Playwright (its own browser download is
not used). Neither is optional: without them the browser tests fail, naming what to
install, rather than skip.
"""

from __future__ import annotations

import contextlib
import re
import select
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterator, Sequence

import pytest

from .daemon import REPO_ROOT, client_env

__all__ = ["Console", "start_console", "chromium"]

_URL = re.compile(r"web console at (http://\S+/)")


class Console:
    """A running ``fnc-feedback --web`` process; ``url`` is the page's address."""

    def __init__(self, endpoint: str, args: Sequence[str] = (), timeout: float = 30.0) -> None:
        self.proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "clients.feedback_cli",
                "--connect",
                endpoint,
                "--web",
                "--port",
                "0",
                *args,
            ],
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            env=client_env(),
            cwd=str(REPO_ROOT),
            text=True,
        )
        self.output = ""
        deadline = time.monotonic() + timeout
        while (m := _URL.search(self.output)) is None:
            left = deadline - time.monotonic()
            ready, _, _ = select.select([self.proc.stdout], [], [], max(0.0, left))
            line = self.proc.stdout.readline() if ready else ""
            if not line:
                self.stop()
                raise AssertionError(
                    f"the console printed no URL; exit {self.proc.returncode}"
                    f"\nstdout:\n{self.output}\nstderr:\n{self.stderr}"
                )
            self.output += line
        self.url = m.group(1)
        self.stderr = ""

    def stop(self, timeout: float = 30.0) -> int:
        """SIGTERM and the exit code (SIGKILL after ``timeout``, then raise)."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        try:
            out, err = self.proc.communicate(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            out, err = self.proc.communicate()
            raise AssertionError(f"the console did not stop after SIGTERM:\n{err}") from None
        self.output += out or ""
        self.stderr = err or ""
        return self.proc.returncode

    def __enter__(self) -> Console:
        return self

    def __exit__(self, *exc: object) -> None:
        if self.proc.poll() is None:
            self.stop()


def start_console(endpoint: str, *args: str) -> Console:
    return Console(endpoint, args)


@contextlib.contextmanager
def chromium() -> Iterator:
    """A headless Chromium (the system's) under Playwright; fails, naming what is missing."""
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        pytest.fail(
            "Playwright is missing: `pip install -e '.[test]'` (or `make test`, which "
            "installs it); the browser tests are not optional"
        )
    exe = shutil.which("chromium")
    if exe is None:
        pytest.fail(
            "no `chromium` on PATH: `apt-get install -y chromium` (Debian's package; "
            "`make test` installs it); the browser tests are not optional"
        )
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=exe, args=["--no-sandbox"])
        try:
            yield browser
        finally:
            browser.close()
