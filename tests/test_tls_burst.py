"""A burst of garbage connections does not keep a legitimate TLS client out for long.

The real daemon runs with the shipped ``deploy/secure`` router file (ports, paths and
passwords changed only, see ``support.secure``); the client is the shipped
``client-agent.json5``. 300 garbage connections hit the router's first TLS endpoint
(the one clients try first), and a legitimate client must then open a session within
a loose bound of the burst's start. Before the shipped settings, the same bursts kept
every new client out for about 30 s (junk) and 12 s (stalled Zenoh handshakes, never
under Zenoh's 10 s accept_timeout); with them, about 3 s and 3-4 s
(``bench/bench_tls_burst.py`` prints the figures). The bounds are loose on purpose: the
machine is shared, and this checks admission, not its speed.
"""

from __future__ import annotations

import time
from pathlib import Path

import pytest
import zenoh
from support.burst import burst, close_all
from support.secure import SecureSetup, openssl_available, start_secure_daemon

pytestmark = pytest.mark.skipif(
    not openssl_available(), reason="the openssl CLI is needed to generate test certificates"
)

K = 300
# s from the burst's start until a legitimate session is open. The stalled-handshake
# bound stays under Zenoh's 10 s accept_timeout, which is how long such a burst kept
# clients out without the shipped settings; 7.4 s was seen at load 5.5 on the 2-core VM.
BOUND_FAILED_TLS = 5.0
BOUND_STALLED_ZENOH = 9.0


def _seconds_until_admitted(setup: SecureSetup, t0: float, bound: float) -> float:
    """Open the agent's session again and again until one opens; its time since ``t0``.

    Gives up once ``bound`` has passed (after the attempt under way, which the client's
    own open_timeout ends), so a config that keeps clients out fails in bounded time.
    """
    errors: list[str] = []
    while True:
        try:
            session = zenoh.open(setup.client("agent"))
        except zenoh.ZError as exc:
            errors.append(str(exc).split("\n")[0][:120])
        else:
            elapsed = time.perf_counter() - t0
            session.close()
            return elapsed
        elapsed = time.perf_counter() - t0
        if elapsed > bound:
            pytest.fail(
                f"no session {elapsed:.1f} s after a burst of {K} garbage connections "
                f"({len(errors)} failed opens, last: {errors[-1]})"
            )


def _kept_out(tmp_path: Path, router_file: str, kind: str, bound: float) -> float:
    setup = SecureSetup.create(tmp_path, router_file=router_file)
    daemon = start_secure_daemon(setup, tmp_path / "data")
    try:
        zenoh.open(setup.client("agent")).close()  # control: admitted before the burst
        t0 = time.perf_counter()
        socks = burst(setup.port, K, kind)
        try:
            assert len(socks) == K
            return _seconds_until_admitted(setup, t0, bound)
        finally:
            close_all(socks)
    finally:
        daemon.stop()


@pytest.mark.parametrize("router_file", ["router.json5", "router-mtls.json5"])
def test_a_burst_of_failed_tls_handshakes_does_not_keep_a_client_out(
    tmp_path: Path, router_file: str
) -> None:
    # Junk bytes fail the TLS handshake at once; each failure pauses that listener's
    # accept loop (Zenoh's TLS link, 100 ms), so 300 pause it for about 30 s.
    assert _kept_out(tmp_path, router_file, "junk", BOUND_FAILED_TLS) < BOUND_FAILED_TLS


def test_a_burst_of_stalled_zenoh_handshakes_does_not_keep_a_client_out(
    tmp_path: Path,
) -> None:
    # Connections that complete TLS (no certificate is needed without mTLS) and then
    # say nothing hold the router's pending-handshake slots until accept_timeout.
    bound = BOUND_STALLED_ZENOH
    assert _kept_out(tmp_path, "router.json5", "tlsidle", bound) < bound
