"""Key expressions of protocol v1: one function owns each key.

All keys live under a configurable prefix (default ``fnc``)::

    <prefix>/<name>/step          pub/sub   agent -> service
    <prefix>/<name>/reward        pub/sub   feedback -> service
    <prefix>/<name>/predict       query
    <prefix>/<name>/info          query
    <prefix>/<name>/events        pub/sub   service -> anyone
    <prefix>/@admin/<id>/<op>     query     create | delete | list | snapshot
    <prefix>/@live/service/<id>   liveliness token of a service
    <prefix>/@live/instance/<name> liveliness token of an instance
    <prefix>/@events/<id>         pub/sub   service -> anyone: rejections with no instance

Chunks starting with ``@`` are never matched by wildcards, so the admin and
liveliness spaces cannot collide with instance names.
"""

from __future__ import annotations

import re

from .errors import InvalidError, ValueRangeError

__all__ = [
    "DEFAULT_PREFIX",
    "NAME_PATTERN",
    "INSTANCE_TOPICS",
    "ADMIN_OPS",
    "validate_name",
    "validate_prefix",
    "step",
    "reward",
    "predict",
    "info",
    "events",
    "admin",
    "admin_any",
    "live_service",
    "live_instance",
    "live_host",
    "live_hosts",
    "live_all",
    "live_services",
    "claim",
    "claims",
    "service_events",
    "instance_wildcard",
    "parse_instance_key",
]

DEFAULT_PREFIX = "fnc"
# Always used with fullmatch: with match and "$", "abc\n" would pass (docs/zenoh.md,
# Instance names).
NAME_PATTERN = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}")
INSTANCE_TOPICS = ("step", "reward", "predict", "info", "events")
ADMIN_OPS = (
    "create",
    "delete",
    "list",
    "snapshot",
    "export",
    "import",
    "fork",
    "checksum",
    "move",
    "receive",
    "tail",
    "activate",
    "follow",
    "replicate",
    "unfollow",
    "promote",
)
_PREFIX_CHUNK = re.compile(r"[A-Za-z0-9_.-]+")


def validate_name(name: object, field: str = "name") -> str:
    """Return ``name`` if it is a legal instance or service name, else raise InvalidError."""
    if not isinstance(name, str) or not NAME_PATTERN.fullmatch(name):
        raise ValueRangeError(field, f"a name wholly matching {NAME_PATTERN.pattern}", name)
    return name


def validate_prefix(prefix: object) -> str:
    """A prefix is one or more plain chunks separated by ``/`` (no wildcards, no ``@``)."""
    if not isinstance(prefix, str) or not prefix:
        raise ValueRangeError("prefix", "a non-empty key prefix", prefix)
    for chunk in prefix.split("/"):
        if not _PREFIX_CHUNK.fullmatch(chunk):
            raise ValueRangeError(
                "prefix", "chunks of letters, digits, '_', '.', '-' separated by '/'", prefix
            )
    return prefix


def _instance_key(prefix: str, name: str, topic: str) -> str:
    return f"{prefix}/{validate_name(name)}/{topic}"


def step(name: str, prefix: str = DEFAULT_PREFIX) -> str:
    return _instance_key(prefix, name, "step")


def reward(name: str, prefix: str = DEFAULT_PREFIX) -> str:
    return _instance_key(prefix, name, "reward")


def predict(name: str, prefix: str = DEFAULT_PREFIX) -> str:
    return _instance_key(prefix, name, "predict")


def info(name: str, prefix: str = DEFAULT_PREFIX) -> str:
    return _instance_key(prefix, name, "info")


def events(name: str, prefix: str = DEFAULT_PREFIX) -> str:
    return _instance_key(prefix, name, "events")


def instance_wildcard(topic: str, prefix: str = DEFAULT_PREFIX) -> str:
    """``<prefix>/*/<topic>``: what the service declares to serve every instance at once."""
    if topic not in INSTANCE_TOPICS:
        raise InvalidError(f"topic: expected one of {INSTANCE_TOPICS}, got {topic!r}")
    return f"{prefix}/*/{topic}"


def admin(service_id: str, op: str, prefix: str = DEFAULT_PREFIX) -> str:
    if op not in ADMIN_OPS:
        raise InvalidError(f"op: expected one of {ADMIN_OPS}, got {op!r}")
    return f"{prefix}/@admin/{validate_name(service_id, 'service id')}/{op}"


def admin_any(op: str, prefix: str = DEFAULT_PREFIX) -> str:
    """``<prefix>/@admin/*/<op>``: reaches every service (``*`` does match a plain id chunk)."""
    if op not in ADMIN_OPS:
        raise InvalidError(f"op: expected one of {ADMIN_OPS}, got {op!r}")
    return f"{prefix}/@admin/*/{op}"


def live_service(service_id: str, prefix: str = DEFAULT_PREFIX) -> str:
    return f"{prefix}/@live/service/{validate_name(service_id, 'service id')}"


def live_instance(name: str, prefix: str = DEFAULT_PREFIX) -> str:
    return f"{prefix}/@live/instance/{validate_name(name)}"


def live_host(name: str, service_id: str, prefix: str = DEFAULT_PREFIX) -> str:
    """``<prefix>/@live/host/<name>/<service-id>``: the service serving instance ``name``
    (revision 1.6, SPEC 10), so that two services serving one name see each other."""
    return f"{prefix}/@live/host/{validate_name(name)}/{validate_name(service_id, 'service id')}"


def live_hosts(prefix: str = DEFAULT_PREFIX) -> str:
    """``<prefix>/@live/host/*/*``: every service's host tokens."""
    return f"{prefix}/@live/host/*/*"


def claim(name: str, service_id: str, prefix: str = DEFAULT_PREFIX) -> str:
    """Liveliness token of a service about to create instance ``name`` (SPEC 8.2)."""
    return f"{prefix}/@claim/{validate_name(name)}/{validate_name(service_id, 'service id')}"


def claims(name: str, prefix: str = DEFAULT_PREFIX) -> str:
    """``<prefix>/@claim/<name>/*``: every service's claim on the name ``name``."""
    return f"{prefix}/@claim/{validate_name(name)}/*"


def service_events(service_id: str, prefix: str = DEFAULT_PREFIX) -> str:
    """Events of a service that belong to no instance (wildcard or malformed keys, ...)."""
    return f"{prefix}/@events/{validate_name(service_id, 'service id')}"


def live_services(prefix: str = DEFAULT_PREFIX) -> str:
    """``<prefix>/@live/service/*``: the tokens of every service on the prefix."""
    return f"{prefix}/@live/service/*"


def live_all(prefix: str = DEFAULT_PREFIX) -> str:
    return f"{prefix}/@live/**"


def parse_instance_key(key: str, topic: str, prefix: str = DEFAULT_PREFIX) -> str:
    """The instance name of a concrete ``<prefix>/<name>/<topic>`` key.

    Raises InvalidError for anything else, including wildcard keys such as
    ``fnc/*/step`` that a publisher may put to in order to reach every instance.
    """
    head = prefix + "/"
    tail = "/" + topic
    if not key.startswith(head) or not key.endswith(tail):
        raise ValueRangeError("key", f"{prefix}/<name>/{topic}", key)
    name = key[len(head) : len(key) - len(tail)]
    if not isinstance(name, str) or not NAME_PATTERN.fullmatch(name):
        raise ValueRangeError("key", f"a concrete instance key {prefix}/<name>/{topic}", key)
    return name
