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
    opts = options_from_args(parser.parse_args())   # a ConnectionOptions
    AgentClient("robot1", connection=opts)           # every client takes one

:class:`ConnectionOptions` is the one object that says how a client reaches the service
(endpoints, Zenoh file, prefix, a ready ``zenoh.Config``, the default timeout). Every
client takes it as ``connection=``, or its fields as keywords (``connect=``,
``zenoh_config=``, ``prefix=``, ``config=``, ``timeout=``; :class:`ConnectionKwargs`);
a client that opens another (the agent's planner) passes its own on, so both share one
Zenoh configuration.
"""

from __future__ import annotations

import argparse
import functools
import json
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields, replace
from typing import Any, TypedDict

import zenoh

from protocol import keys
from protocol.errors import InvalidError

from .transport import DEFAULT_TIMEOUT

__all__ = [
    "DEFAULT_CONNECT",
    "CONNECT_ENV",
    "CONFIG_ENV",
    "ConnectionOptions",
    "ConnectionKwargs",
    "DEFAULT_TIMEOUT",
    "client_config",
    "check_timeout",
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
    if isinstance(connect, str):
        items = [connect]
    elif isinstance(connect, Sequence) and not isinstance(connect, (bytes, bytearray)):
        items = list(connect)
    else:
        raise InvalidError(
            f"connect: expected an endpoint string or a list of them, got {connect!r:.60}"
        )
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


@dataclass(frozen=True)
class ConnectionOptions:
    """How a client reaches the service: every client takes one (``connection=``).

    ``connect``: endpoint(s), else ``FNC_CONNECT``, else the file's, else the default;
    ``zenoh_config``: a Zenoh JSON5 file (else ``ZENOH_CONFIG``); ``prefix``: the
    service's key prefix; ``config``: a ready ``zenoh.Config`` (then ``connect`` and
    ``zenoh_config`` are not used); ``timeout``: seconds to wait for a reply when a call
    does not say. Checked when built: a bad value raises naming it.
    """

    connect: str | Sequence[str] | None = None
    zenoh_config: str | os.PathLike[str] | None = None
    prefix: str = keys.DEFAULT_PREFIX
    config: zenoh.Config | None = None
    timeout: float = DEFAULT_TIMEOUT

    def __post_init__(self) -> None:
        object.__setattr__(self, "prefix", keys.validate_prefix(self.prefix))
        object.__setattr__(self, "timeout", check_timeout(self.timeout))
        _endpoint_list(self.connect)  # checked now, not when the first session opens
        if self.config is not None and not isinstance(self.config, zenoh.Config):
            raise InvalidError(f"config: expected a zenoh.Config, got {self.config!r:.60}")

    @classmethod
    def of(
        cls, connection: ConnectionOptions | None, options: Mapping[str, Any]
    ) -> ConnectionOptions:
        """``connection``, with ``options`` (keywords of :class:`ConnectionKwargs`) over it."""
        unknown = set(options) - _OPTION_NAMES
        if unknown:
            raise TypeError(
                f"unexpected keyword argument(s) {sorted(unknown)}; connection "
                f"options are {sorted(_OPTION_NAMES)}"
            )
        base = connection if connection is not None else cls()
        if not isinstance(base, cls):
            raise TypeError(f"connection: expected a ConnectionOptions, got {base!r:.60}")
        return replace(base, **options) if options else base

    def wait(self, timeout: float | None) -> float:
        """A call's timeout: ``timeout`` checked, or this connection's default."""
        return self.timeout if timeout is None else check_timeout(timeout)

    def kwargs(self) -> dict:
        """The options as keywords (``connect``, ``zenoh_config``, ``prefix``)."""
        return {"connect": self.connect, "zenoh_config": self.zenoh_config, "prefix": self.prefix}

    @functools.cached_property
    def zenoh(self) -> zenoh.Config:
        """The Zenoh configuration, built once (sessions opened from it share it)."""
        if self.config is not None:
            return self.config
        return client_config(connect=self.connect, zenoh_config=self.zenoh_config)


class ConnectionKwargs(TypedDict, total=False):
    """The keywords every client accepts for its :class:`ConnectionOptions`."""

    connect: str | Sequence[str] | None
    zenoh_config: str | os.PathLike[str] | None
    prefix: str
    config: zenoh.Config | None
    timeout: float


_OPTION_NAMES = frozenset(f.name for f in fields(ConnectionOptions))


def check_timeout(timeout: Any) -> float:
    """A timeout in seconds: a finite number > 0 (ValueError naming it otherwise)."""
    if (
        isinstance(timeout, bool)
        or not isinstance(timeout, (int, float))
        or not (math.isfinite(timeout) and timeout > 0)
    ):
        raise ValueError(f"timeout: expected a number of seconds > 0, got {timeout!r}")
    return float(timeout)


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
        connect=args.connect, zenoh_config=args.zenoh_config, prefix=args.prefix
    )
