"""A TCP proxy on 127.0.0.1 between a client and the daemon, to cut and heal links.

::

    with TcpProxy(daemon.port) as proxy:            # listens on proxy.endpoint
        client = AgentClient(..., connect=proxy.endpoint)
        proxy.cut()      # close every connection now and refuse new ones (a dead link)
        proxy.heal()     # accept and forward again (the client reconnects by itself)

Real sockets and threads; nothing of Zenoh is faked: the client's session sees its TCP
link die exactly as it would when a cable is pulled and the peer resets.
"""

from __future__ import annotations

import socket
import threading

from .daemon import free_port

__all__ = ["TcpProxy"]


class TcpProxy:
    """Forwards ``127.0.0.1:<port>`` to ``127.0.0.1:<target_port>``; see the module doc."""

    def __init__(self, target_port: int) -> None:
        self.target_port = target_port
        self.port = free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self._lock = threading.Lock()
        self._socks: set[socket.socket] = set()
        self._open = True
        self._closed = False
        self.cuts = 0
        self._listener = socket.create_server(("127.0.0.1", self.port))
        self._listener.settimeout(0.2)
        self._thread = threading.Thread(target=self._accept_loop, name="proxy", daemon=True)
        self._thread.start()

    def _accept_loop(self) -> None:
        while not self._closed:
            try:
                conn, _ = self._listener.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            with self._lock:
                refuse = not self._open or self._closed
            if refuse:
                _close(conn)
                continue
            try:
                upstream = socket.create_connection(("127.0.0.1", self.target_port), timeout=2)
            except OSError:
                _close(conn)
                continue
            for s in (conn, upstream):
                s.settimeout(None)
                s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            with self._lock:
                self._socks.update((conn, upstream))
            for a, b in ((conn, upstream), (upstream, conn)):
                threading.Thread(target=self._pump, args=(a, b), daemon=True).start()

    def _pump(self, src: socket.socket, dst: socket.socket) -> None:
        try:
            while True:
                data = src.recv(65536)
                if not data:
                    break
                dst.sendall(data)
        except OSError:
            pass
        finally:
            self._drop(src, dst)

    def _drop(self, *socks: socket.socket) -> None:
        with self._lock:
            for s in socks:
                self._socks.discard(s)
        for s in socks:
            _close(s)

    def cut(self) -> None:
        """Reset every forwarded connection and refuse new ones until :meth:`heal`."""
        with self._lock:
            self._open = False
            socks, self._socks = list(self._socks), set()
            self.cuts += 1
        for s in socks:
            _close(s, reset=True)

    def heal(self) -> None:
        with self._lock:
            self._open = True

    def close(self) -> None:
        self._closed = True
        self.cut()
        _close(self._listener)
        self._thread.join(timeout=5)

    def __enter__(self) -> TcpProxy:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _close(s: socket.socket, *, reset: bool = False) -> None:
    try:
        if reset:  # RST, as a dead peer's kernel would answer
            s.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, b"\x01\x00\x00\x00\x00\x00\x00\x00")
        s.shutdown(socket.SHUT_RDWR)
    except OSError:
        pass
    try:
        s.close()
    except OSError:
        pass
