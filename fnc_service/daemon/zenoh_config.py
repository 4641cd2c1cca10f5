"""Building the daemon's Zenoh configurations from the validated ``[zenoh]`` section.

The only place that turns service settings into ``zenoh.Config`` (and
``zenoh.ZError`` into :class:`~fnc_service.daemon.config.ConfigError`)::

    conf = front_config(cfg.zenoh, prefix="fnc")
    listen_endpoints(conf)             # ["tcp/127.0.0.1:7447"]
"""

from __future__ import annotations

import json
from typing import Any

import zenoh

from fnc_service.daemon.config import DEFAULT_LISTEN, ConfigError, ZenohSection
from protocol import keys

__all__ = [
    "front_config",
    "listen_endpoints",
    "mode_of",
    "router_config",
    "worker_zenoh",
    "WORKER_LINK",
]


def _insert(conf: zenoh.Config, path: str, value: Any) -> None:
    try:
        conf.insert_json5(path, json.dumps(value))
    except (zenoh.ZError, ValueError) as exc:
        raise ConfigError(f"zenoh config {path} = {value!r}: {exc}") from exc


def _get(conf: zenoh.Config, path: str) -> Any:
    try:
        return json.loads(conf.get_json(path))
    except (zenoh.ZError, ValueError):
        return None


def mode_of(conf: zenoh.Config) -> str:
    return _get(conf, "mode") or "peer"  # Zenoh's own default when unset


_BLOCK_WAIT = "transport/link/tx/queue/congestion_control/block/wait_before_close"

#: Zenoh 1.10 gives a reply the QoS of its query (``Query.reply``'s own
#: ``congestion_control`` is ignored), and a BLOCK reply to a client that stopped reading
#: waits up to ``wait_before_close`` (30 s here) on the daemon's thread. Marking every
#: incoming query DROP makes its replies DROP: a stuck querier loses its own replies
#: (after at most ``wait_before_drop`` / ``max_wait_before_drop_fragments``) instead of
#: stalling the daemon. Steps and other puts keep their BLOCK.
_REPLIES_DROP = {
    "id": "fnc-replies-drop",
    "messages": ["query"],
    "flows": ["ingress"],
    "overwrite": {"congestion_control": "drop"},
}


#: The link protocols Zenoh 1.10 names in a ``qos/network`` rule: every link to
#: another process.
_REMOTE_LINKS = [
    "tcp",
    "udp",
    "tls",
    "quic",
    "serial",
    "unixpipe",
    "unixsock-stream",
    "vsock",
    "ws",
]


def _forward_drop(prefix: str) -> dict[str, Any]:
    """Every put/delete on ``<prefix>/**`` that the daemon's router sends out over a
    network link goes DROP (after at most ``wait_before_drop``, 1 ms by default).

    The router forwards a BLOCK put (a step: SPEC section 3) to every matching
    subscriber and waits for room on each link. With one remote subscriber on
    ``fnc/**`` that stopped reading (SIGSTOPped), every step waited up to
    ``wait_before_close`` (30 s here) on its full queue: no other instance's step was
    applied and info from other sessions got no reply (tests/test_daemon_isolation.py,
    bench/bench_isolation.py ``--scenario subscriber``). With this rule a stuck
    subscriber loses its own copies. Delivery inside the daemon (its subscribers are in
    the router's own session) keeps the publisher's BLOCK, so an agent's steps stay
    loss-free up to the daemon. What this
    router forwards to another router over a network link (a fabric) is droppable too."""
    return {
        "id": "fnc-forward-drop",
        "messages": ["put", "delete"],
        "flows": ["egress"],
        "key_exprs": [f"{prefix}/**"],
        "link_protocols": list(_REMOTE_LINKS),
        "overwrite": {"congestion_control": "drop"},
    }


def _add_rule(conf: zenoh.Config, rule: dict[str, Any]) -> None:
    rules = _get(conf, "qos/network") or []
    if not any(isinstance(r, dict) and r.get("id") == rule["id"] for r in rules):
        _insert(conf, "qos/network", [*rules, rule])


def _replies_drop(conf: zenoh.Config) -> None:
    _add_rule(conf, _REPLIES_DROP)


def listen_endpoints(conf: zenoh.Config) -> list[str]:
    """The endpoints this config listens on, for its mode."""
    raw = _get(conf, "listen/endpoints")
    if isinstance(raw, dict):
        raw = raw.get(mode_of(conf), [])
    return [str(e) for e in raw or []]


def front_config(section: ZenohSection, *, prefix: str = keys.DEFAULT_PREFIX) -> zenoh.Config:
    """The main session: the Zenoh file (or the embedded default), then the section's keys.

    Rules ``fnc-replies-drop`` and ``fnc-forward-drop`` are appended to the file's
    ``qos/network`` unless a rule of that id is already there."""
    if section.config_file is not None:
        try:
            conf = zenoh.Config.from_file(str(section.config_file))
        except (zenoh.ZError, OSError, ValueError) as exc:
            raise ConfigError(f"zenoh config file {section.config_file}: {exc}") from exc
    else:
        conf = zenoh.Config()
        _insert(conf, "mode", "router")
        _insert(conf, "listen/endpoints", [DEFAULT_LISTEN])
        _insert(conf, "scouting/multicast/enabled", False)
        # A consumer stalled > 5 s (Zenoh's default) makes a BLOCK link close and lose
        # what it carried (docs/zenoh.md, BLOCK stalls); give slow links 30 s instead.
        _insert(conf, _BLOCK_WAIT, 30_000_000)
    _replies_drop(conf)
    _add_rule(conf, _forward_drop(prefix))
    if section.mode is not None:
        _insert(conf, "mode", section.mode)
    if section.listen is not None:
        _insert(conf, "listen/endpoints", list(section.listen))
    if section.connect is not None:
        _insert(conf, "connect/endpoints", list(section.connect))
    elif section.config_file is None:
        # Nothing to scout for (multicast off, no router to connect to): without this, a
        # router's open() waits scouting.delay (500 ms) for remote sessions that cannot
        # come (docs/zenoh.md, Startup).
        _insert(conf, "scouting/delay", 0)
    return conf


#: The link protocol between a worker and its router (README "Workers").
WORKER_LINK = "unixsock-stream"


def _workers_rules(zids: list[str]) -> list[dict[str, Any]]:
    """What the router sends its own workers is never made droppable.

    ``fnc-forward-drop`` makes every put the router sends over a link DROP; to a worker
    that is a step on its way to the instance, which must keep the agent's BLOCK (a full
    link then slows the agent down instead of losing its steps). Zenoh applies the
    ``qos/network`` rules in order, so this one, later, wins for the workers' sessions
    only (their Zenoh ids, on the private link protocol; docs/zenoh.md, "QoS rules by
    link"). Queries to a worker go on a
    higher priority than steps: a step flood filling the worker's link does not make
    them wait (and be dropped: queries are DROP, ``fnc-replies-drop``) behind it
    (tests/test_workers.py's flood test passed with the first rule alone too; the lane
    is kept so that a query never shares a full step queue)."""
    return [
        {
            "id": "fnc-workers-block",
            "zids": list(zids),
            "link_protocols": [WORKER_LINK],
            "messages": ["put", "delete"],
            "flows": ["egress"],
            "overwrite": {"congestion_control": "block"},
        },
        {
            "id": "fnc-workers-queries",
            "zids": list(zids),
            "link_protocols": [WORKER_LINK],
            "messages": ["query"],
            "flows": ["egress"],
            "overwrite": {"priority": "data_high"},
        },
    ]


def router_config(
    section: ZenohSection,
    *,
    prefix: str = keys.DEFAULT_PREFIX,
    private_endpoint: str,
    worker_zids: list[str],
) -> zenoh.Config:
    """The parent's router of ``serve --workers``: :func:`front_config` (public endpoints,
    TLS, access control as configured), plus a listener on ``private_endpoint`` for the
    workers and the rules that keep their links loss-free (:func:`_workers_rules`)."""
    conf = front_config(section, prefix=prefix)
    mode = mode_of(conf)
    if mode == "client":
        raise ConfigError(
            "serve --workers: the Zenoh mode must be router or peer (the parent routes "
            "between clients and its workers), got client"
        )
    if _get(conf, "access_control/enabled") is True:
        raise ConfigError(
            "serve --workers with Zenoh access_control is not supported yet (the rules "
            "would apply to the workers' own links): run one process per service, each "
            "with the ACL (deploy/secure/), connected as a fabric"
        )
    _insert(conf, "listen/endpoints", [*listen_endpoints(conf), private_endpoint])
    rules = _get(conf, "qos/network") or []
    _insert(conf, "qos/network", [*rules, *_workers_rules(worker_zids)])
    return conf


def worker_zenoh(*, private_endpoint: str, zid: str) -> dict[str, Any]:
    """A worker's Zenoh config (written as a JSON5 file for its ``[zenoh] config_file``):
    a client of the parent's router on the private link, under a Zenoh id the router's
    rules name. Nothing else: no listener, no scouting."""
    return {
        "id": zid,
        "mode": "client",
        "connect": {
            "endpoints": [private_endpoint],
            "timeout_ms": 10_000,
            "retry": {"period_init_ms": 100, "period_max_ms": 500},
        },
        "listen": {"endpoints": []},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {
            "link": {
                "tx": {
                    "queue": {"congestion_control": {"block": {"wait_before_close": 30_000_000}}}
                }
            }
        },
    }
