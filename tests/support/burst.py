"""Bursts of garbage connections to a listening port on 127.0.0.1 (tests and bench).

::

    socks = burst(port, 300, "junk")      # 300 sockets, each sent 256 random bytes
    try: ...                              # what a legitimate client sees meanwhile
    finally: close_all(socks)

Kinds (every socket stays open until ``close_all``):

- ``idle``: connect, send nothing;
- ``junk``: send ``JUNK``: not a TLS record (content type 255), and on plain TCP a
  Zenoh frame length (65535) beyond any batch, so both reject it at once (random
  bytes would not do on TCP: a length that fits makes Zenoh wait for the rest);
- ``partial``: send the first half of a real TLS ClientHello, then stall;
- ``tlsidle``: complete the TLS handshake (no client certificate, server not
  verified), then never start Zenoh's handshake. On a plain-TCP port (``tls=False``)
  this is ``idle``, which is already a stalled Zenoh handshake there.
"""

from __future__ import annotations

import socket
import ssl

__all__ = ["JUNK", "KINDS", "burst", "client_hello", "close_all"]

KINDS = ("idle", "junk", "partial", "tlsidle")
JUNK = b"\xff" * 256


def client_hello() -> bytes:
    """The first flight of a real TLS client (Python's ssl module)."""
    ctx = ssl.create_default_context()
    incoming, outgoing = ssl.MemoryBIO(), ssl.MemoryBIO()
    tls = ctx.wrap_bio(incoming, outgoing, server_hostname="localhost")
    try:
        tls.do_handshake()
    except ssl.SSLWantReadError:
        pass
    return outgoing.read()


def burst(port: int, k: int, kind: str, *, tls: bool = True) -> list[socket.socket]:
    """``k`` connections of ``kind`` to 127.0.0.1:``port``, opened back to back."""
    if kind not in KINDS:
        raise ValueError(f"unknown burst kind {kind!r}; one of {KINDS}")
    if kind == "tlsidle":
        return _tls_idle(port, k) if tls else burst(port, k, "idle")
    if kind == "partial":
        hello = client_hello()
        payload = hello[: len(hello) // 2]
    else:
        payload = JUNK if kind == "junk" else b""
    socks: list[socket.socket] = []
    try:
        # All connects first (non-blocking: the kernel completes them), then the bytes.
        for _ in range(k):
            s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            socks.append(s)
            s.setblocking(False)
            s.connect_ex(("127.0.0.1", port))
        for s in socks if payload else ():
            s.settimeout(2.0)
            s.sendall(payload)
    except BaseException:
        close_all(socks)
        raise
    return socks


def _tls_idle(port: int, k: int) -> list[socket.socket]:
    ctx = ssl.create_default_context()
    ctx.check_hostname = False
    ctx.verify_mode = ssl.CERT_NONE  # whoever floods does not check the server
    socks: list[socket.socket] = []
    try:
        for _ in range(k):
            raw = socket.create_connection(("127.0.0.1", port), timeout=5.0)
            socks.append(raw)
            socks[-1] = ctx.wrap_socket(raw, server_hostname="localhost")
    except BaseException:
        close_all(socks)
        raise
    return socks


def close_all(socks: list[socket.socket]) -> None:
    for s in socks:
        s.close()
