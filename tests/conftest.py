"""Shared fixtures: a real daemon on a free loopback port, and client sessions to it.

``daemon``   a started ``fnc-service serve`` subprocess (function scope), always stopped
``zsession`` a client-mode Zenoh session connected to ``daemon``, always closed
"""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

from support.daemon import Daemon, release_ports, start_daemon  # noqa: E402


def pytest_sessionfinish(session, exitstatus):
    release_ports()  # the free ports this process claimed (each xdist worker its own)


@pytest.fixture
def daemon(tmp_path: Path):
    d: Daemon = start_daemon(tmp_path / "data", service_id="test")
    try:
        yield d
    finally:
        if d.running:
            try:
                code = d.stop()
            except TimeoutError:
                code = None  # already SIGKILLed by stop(); the test reports its own failure
            # A clean stop exits 0; anything else (an abort at exit is -6) is a failure.
            assert code in (0, None), f"fnc-service exited {code} on SIGTERM:\n{d.log()[-3000:]}"


@pytest.fixture
def zsession(daemon: Daemon):
    import zenoh

    session = zenoh.open(daemon.client_config())
    try:
        yield session
    finally:
        session.close()
