"""The one way every client and CLI builds its Zenoh configuration.

Layers, lowest first:

1. an optional Zenoh JSON5 file (``zenoh_config=`` or the ``ZENOH_CONFIG`` environment
   variable) for transport details: TLS, credentials, timeouts, ...;
2. client defaults, applied only where that file leaves a setting unset: ``mode:
   "client"``, multicast scouting off, fast reconnect (``connect.retry`` 200-500 ms),
   and a 30 s ``wait_before_close`` so a briefly stalled daemon does not make a
   BLOCK publisher drop its link (docs/zenoh.md, BLOCK stalls);
3. the endpoints to connect to: ``connect=`` (a string or a list), else ``FNC_CONNECT``
   (comma-separated), else the file's ``connect.endpoints``, else ``tcp/127.0.0.1:7447``.

Usage::

    conf = client_config(connect="tcp/127.0.0.1:7447")
    parser = argparse.ArgumentParser(); add_connection_args(parser)
    opts = options_from_args(parser.parse_args())   # .kwargs() for any client, .config()
"""

from __future__ import annotations

import argparse
import json
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import zenoh

from protocol import keys
from protocol.errors import InvalidError

__all__ = [
    "DEFAULT_CONNECT",
    "CONNECT_ENV",
    "CONFIG_ENV",
    "ConnectionOptions",
    "client_config",
    "add_connection_args",
    "options_from_args",
]

DEFAULT_CONNECT = "tcp/127.0.0.1:7447"
CONNECT_ENV = "FNC_CONNECT"
CONFIG_ENV = "ZENOH_CONFIG"

# Zenoh's own default for wait_before_close (microseconds); anything else was chosen by a file.
_ZENOH_DEFAULT_WAIT_BEFORE_CLOSE = 5_000_000
_CLIENT_WAIT_BEFORE_CLOSE = 30_000_000
_WAIT_KEY = "transport/link/tx/queue/congestion_control/block/wait_before_close"


def _endpoint_list(connect: str | Sequence[str] | None) -> list[str] | None:
    if connect is None:
        return None
    items = [connect] if isinstance(connect, str) else list(connect)
    out: list[str] = []
    for item in items:
        if not isinstance(item, str):
            raise InvalidError(f"connect: expected endpoint strings, got {item!r}")
        out.extend(part.strip() for part in item.split(",") if part.strip())
    return out or None


def _insert(conf: zenoh.Config, key: str, value: object) -> None:
    try:
        conf.insert_json5(key, json.dumps(value))
    except zenoh.ZError as exc:
        raise InvalidError(f"zenoh config {key}={value!r} rejected: {exc}") from exc


def client_config(
    *,
    connect: str | Sequence[str] | None = None,
    zenoh_config: str | os.PathLike[str] | None = None,
    env: Mapping[str, str] | None = None,
) -> zenoh.Config:
    """Build a client-mode :class:`zenoh.Config` (see the module docstring for the layers).

    Raises :class:`~protocol.errors.InvalidError` naming the bad file or endpoint.
    """
    env = os.environ if env is None else env
    path = zenoh_config if zenoh_config is not None else env.get(CONFIG_ENV) or None
    if path is not None:
        try:
            conf = zenoh.Config.from_file(os.fspath(path))
        except zenoh.ZError as exc:
            raise InvalidError(f"zenoh config file {os.fspath(path)!r}: {exc}") from exc
    else:
        conf = zenoh.Config()
    if json.loads(conf.get_json("mode")) is None:
        _insert(conf, "mode", "client")
    if json.loads(conf.get_json("scouting/multicast/enabled")) is None:
        _insert(conf, "scouting/multicast/enabled", False)
    if json.loads(conf.get_json("connect/retry")) is None:
        _insert(conf, "connect/retry", {"period_init_ms": 200, "period_max_ms": 500})
    if json.loads(conf.get_json(_WAIT_KEY)) == _ZENOH_DEFAULT_WAIT_BEFORE_CLOSE:
        _insert(conf, _WAIT_KEY, _CLIENT_WAIT_BEFORE_CLOSE)
    endpoints = _endpoint_list(connect) or _endpoint_list(env.get(CONNECT_ENV) or None)
    if endpoints is None and not json.loads(conf.get_json("connect/endpoints")):
        endpoints = [DEFAULT_CONNECT]
    if endpoints is not None:
        _insert(conf, "connect/endpoints", endpoints)
    return conf


@dataclass(frozen=True, slots=True)
class ConnectionOptions:
    """What :func:`add_connection_args` parsed: pass as ``**opts.kwargs()`` to any client."""

    connect: list[str] | None
    zenoh_config: str | None
    prefix: str

    def kwargs(self) -> dict:
        return {"connect": self.connect, "zenoh_config": self.zenoh_config, "prefix": self.prefix}

    def config(self) -> zenoh.Config:
        return client_config(connect=self.connect, zenoh_config=self.zenoh_config)


def _version() -> str:
    """The installed distribution's version (the checkout's when run from one)."""
    from importlib import metadata

    try:
        return metadata.version("fnc-service")
    except metadata.PackageNotFoundError:
        return "(version unknown: not installed)"


def add_connection_args(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Add ``--connect`` (repeatable), ``--zenoh-config`` and ``--prefix`` to a CLI parser,
    and ``--version``."""
    parser.add_argument("--version", action="version", version=f"%(prog)s {_version()}")
    group = parser.add_argument_group("connection")
    group.add_argument(
        "--connect",
        action="append",
        metavar="ENDPOINT",
        help=f"Zenoh endpoint of the service (repeatable; default ${CONNECT_ENV} "
        f"or {DEFAULT_CONNECT})",
    )
    group.add_argument(
        "--zenoh-config",
        metavar="FILE",
        help=f"Zenoh JSON5 config file for TLS, credentials, ... (default ${CONFIG_ENV})",
    )
    group.add_argument(
        "--prefix",
        default=keys.DEFAULT_PREFIX,
        help=f"key expression prefix of the service (default {keys.DEFAULT_PREFIX!r})",
    )
    return parser


def options_from_args(args: argparse.Namespace) -> ConnectionOptions:
    """The connection options of a namespace parsed with :func:`add_connection_args`."""
    return ConnectionOptions(
        connect=args.connect,
        zenoh_config=args.zenoh_config,
        prefix=keys.validate_prefix(args.prefix),
    )
