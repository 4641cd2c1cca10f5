"""The daemon's configuration: a small TOML file validated with pydantic, plus flags.

Layering (later wins)::

    embedded defaults  ->  Zenoh JSON5 file (--zenoh-config / [zenoh] config_file)
                       ->  [zenoh] mode/listen/connect of the TOML  ->  command-line flags

With no file and no flag the daemon is a Zenoh router on ``tcp/127.0.0.1:7447`` with
multicast scouting off and its data under ``./var``. Example (every key optional)::

    [service]
    id = "lab"                 # names the admin space fnc/@admin/<id>/...
    prefix = "fnc"
    data_dir = "./var"

    [zenoh]
    listen = ["tcp/127.0.0.1:7447"]

    [snapshot]
    every_steps = 10000
    every_seconds = 60

    [limits]
    max_payload_bytes = 4194304
    max_model_bytes = 2147483648    # also enforced on growth: a step that could pass it
    max_parked_per_instance = 1000  # predicts waiting for min_seq, per instance

    [metrics]
    listen = "127.0.0.1:9464"       # Prometheus endpoint http://127.0.0.1:9464/metrics (off
                                    # when absent; binds exactly this address)

    [[instances]]
    name = "bandit"
    n_features = 16
    n_actions = 4
    reward_names = ["reward"]
    params = { learning_rate = 0.05 }

Every error names the offending key and is raised as :class:`ConfigError`.
"""

from __future__ import annotations

import ipaddress
import tomllib
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from protocol import keys, messages
from protocol.errors import InvalidError

__all__ = [
    "ConfigError",
    "SessionOpenError",
    "ServiceSection",
    "ZenohSection",
    "SnapshotSection",
    "JournalSection",
    "LimitsSection",
    "MetricsSection",
    "InstanceSpec",
    "Config",
    "DEFAULT_LISTEN",
    "MAX_WORKERS",
    "PRESETS",
    "load_config",
    "metrics_address",
]

DEFAULT_LISTEN = "tcp/127.0.0.1:7447"
#: The most worker processes ``serve --workers`` starts (one per core is the sizing rule).
MAX_WORKERS = 64
#: ``preset`` values accepted by ``create`` and ``[[instances]]``.
PRESETS = ("naive-cartographer",)


class ConfigError(InvalidError):
    """A configuration file or flag that cannot be used; the message says which key."""


class SessionOpenError(ConfigError):
    """Zenoh could not open the service's session (e.g. its listen address is in use), or
    the metrics endpoint could not bind its address.
    Unlike other configuration errors this may pass by itself: the CLI exits with the
    code systemd restarts."""


class _Section(BaseModel):
    # Unknown keys are mistakes (a typo would silently keep a default otherwise). Strict
    # types: `max_instances = true` or `every_steps = "5"` is refused, not read as 1 or 5
    # (an int is still a valid float). Paths are the one exception: TOML gives strings.
    model_config = ConfigDict(extra="forbid", frozen=True, strict=True)


class ServiceSection(_Section):
    id: str = "default"
    prefix: str = keys.DEFAULT_PREFIX
    data_dir: Path = Field(Path("./var"), strict=False)
    #: Answer ``not_found`` (queries) and publish ``unknown_instance`` events (puts) for
    #: instance names this service does not host. "auto": only while no other service is
    #: alive on the same prefix (SPEC section 2); true: always; false: never.
    serve_unknown: bool | Literal["auto"] = "auto"
    #: Threads answering predict/info queries (off the Zenoh callback thread); one
    #: instance uses at most half of them at once, so the others stay served.
    query_threads: int = Field(4, ge=1, le=64, strict=True)
    #: Python's GIL switch interval in the daemon (``sys.setswitchinterval``; Python's
    #: default is 5 ms): how long a busy thread may keep the GIL from a waiting query.
    gil_switch_interval_ms: float = Field(1.0, gt=0, le=100)
    #: With other services on the prefix: how long a create (import, fork) waits after
    #: claiming a name before it looks for rival claims (SPEC 8.2). Must exceed the time
    #: a liveliness token takes to reach every service of the fabric.
    create_settle_ms: int = Field(300, ge=0, le=60_000, strict=True)
    #: How long a move waits for each answer of its target, and a target for the next
    #: part of a move (SPEC 8.3).
    move_timeout_ms: int = Field(30_000, ge=100, le=600_000, strict=True)
    #: Worker processes behind one embedded router (``serve --workers N``; README
    #: "Workers"): None runs the service in this one process.
    workers: int | None = Field(None, ge=1, le=MAX_WORKERS, strict=True)
    #: A copy followed here is served once its primary's service has been gone this
    #: long and no service serves it (SPEC 8.4).
    failover_ms: int = Field(2_000, ge=100, le=600_000, strict=True)

    @field_validator("id")
    @classmethod
    def _id(cls, v: str) -> str:
        keys.validate_name(v, "service id")
        return v

    @field_validator("prefix")
    @classmethod
    def _prefix(cls, v: str) -> str:
        keys.validate_prefix(v)
        return v


class ZenohSection(_Section):
    """Transport. ``None`` means: keep what the Zenoh file (or the default) says."""

    config_file: Path | None = Field(None, strict=False)
    mode: Literal["router", "peer", "client"] | None = None
    listen: list[str] | None = None
    connect: list[str] | None = None


class SnapshotSection(_Section):
    #: Snapshot an instance after this many accepted steps (0 = never by count).
    every_steps: int = Field(10_000, ge=0)
    #: ... or when this many seconds passed since its last snapshot and it changed (0 = never).
    every_seconds: float = Field(60.0, ge=0)
    #: Snapshots kept per instance.
    keep: int = Field(3, ge=1)


class JournalSection(_Section):
    #: "always": fsync every record before applying it; "interval": at most every
    #: ``fsync_interval_ms`` (worst case that much is lost on power failure); "never".
    fsync: Literal["always", "interval", "never"] = "interval"
    fsync_interval_ms: int = Field(50, ge=1)


class LimitsSection(_Section):
    max_payload_bytes: int = Field(4 << 20, ge=64)
    max_features: int = Field(100_000, ge=1)
    max_actions: int = Field(256, ge=1)
    max_rewards: int = Field(64, ge=1)
    max_instances: int = Field(1000, ge=1)
    #: Total approximate model memory (Cartographer.nbytes summed) over all instances,
    #: enforced at create and on growth: a step that could pass it is refused.
    max_model_bytes: int = Field(2 << 30, ge=1024)
    #: The same for each instance alone (None: only the total); an instance's own
    #: ``max_model_bytes`` (create option) may set a lower one.
    max_instance_model_bytes: int | None = Field(None, ge=1024, strict=True)
    #: Longest a predict with ``min_seq``, or a reward with ``at_seq``, may wait (ms).
    max_wait_ms: int = Field(10_000, ge=0)
    #: Completed steps per instance whose trace is kept for rewards with ``at_seq``, and
    #: the most bytes that may take per instance (older steps go first); counted in the
    #: memory budgets.
    feedback_window: int = Field(10_000, ge=0)
    feedback_window_bytes: int = Field(16 * 2**20, ge=0)
    #: Predict/info queries waiting for a query thread, per instance; more: ``too_large``.
    max_queued_queries: int = Field(1000, ge=1, strict=True)
    #: Predicts waiting for ``min_seq`` at once, per instance and for the whole service;
    #: a predict beyond either is refused ``too_large`` naming the limit.
    max_parked_per_instance: int = Field(1000, ge=1, strict=True)
    max_parked: int = Field(10_000, ge=1, strict=True)
    #: Messages in one step batch (SPEC 3.4); a longer batch is refused whole.
    max_batch_steps: int = Field(messages.DEFAULT_MAX_BATCH_STEPS, ge=1, le=1 << 20, strict=True)


def metrics_address(text: str) -> tuple[str, int]:
    """``(host, port)`` of a metrics ``listen`` address: ``HOST:PORT`` with HOST an IP
    address (IPv6 in brackets: ``[::1]:9464``) or ``localhost``, PORT in 1..65535. No
    empty host: binding every interface must be asked for (``0.0.0.0:9464``)."""
    example = 'e.g. "127.0.0.1:9464" or "[::1]:9464"'
    if not isinstance(text, str):
        raise ValueError(f"expected a string HOST:PORT ({example}), got {text!r}")
    host, sep, port_text = text.rpartition(":")
    if not sep or not host:
        raise ValueError(f"expected HOST:PORT ({example}), got {text!r}")
    if host.startswith("[") and host.endswith("]"):
        host = host[1:-1]
        if not _is_ip(host, 6):
            raise ValueError(f"{text!r}: {host!r} in brackets is not an IPv6 address")
    elif host != "localhost" and not _is_ip(host, 4):
        raise ValueError(
            f"{text!r}: the host must be an IPv4 address, [IPv6] or localhost "
            f"({example}), got {host!r}"
        )
    if not (port_text.isascii() and port_text.isdigit()) or not 1 <= int(port_text) <= 65535:
        raise ValueError(f"{text!r}: the port must be a number in 1..65535, got {port_text!r}")
    return host, int(port_text)


def _is_ip(text: str, version: int) -> bool:
    try:
        return ipaddress.ip_address(text).version == version
    except ValueError:
        return False


class MetricsSection(_Section):
    #: ``HOST:PORT`` of the Prometheus endpoint (``/metrics``); None: no endpoint.
    listen: str | None = None

    @field_validator("listen")
    @classmethod
    def _listen(cls, v: str | None) -> str | None:
        if v is not None:
            metrics_address(v)
        return v


class InstanceSpec(_Section):
    """One instance, as in ``[[instances]]`` or the payload of an admin ``create``."""

    name: str
    n_features: int = Field(ge=1)
    n_actions: int = Field(ge=1)
    n_rewards: int = Field(1, ge=1)
    reward_names: list[str] | None = None
    #: Names of the M features (labels for people and plots; the model never reads them).
    feature_names: list[str] | None = None
    params: dict[str, Any] = Field(default_factory=dict)
    preset: Literal["naive-cartographer"] | None = None
    #: This instance's memory budget (model bytes; None: the service's limits only).
    max_model_bytes: int | None = Field(None, ge=1024, strict=True)

    @field_validator("name")
    @classmethod
    def _name(cls, v: str) -> str:
        keys.validate_name(v)
        return v

    @model_validator(mode="after")
    def _names(self) -> InstanceSpec:
        names = self.reward_names
        if names is not None:
            if len(names) != self.n_rewards:
                raise ValueError(
                    f"reward_names: expected {self.n_rewards} names (n_rewards), got {len(names)}"
                )
            if len(set(names)) != len(names) or any(not n for n in names):
                raise ValueError("reward_names: names must be distinct and non-empty")
        names = self.feature_names
        if names is not None:
            if len(names) != self.n_features:
                raise ValueError(
                    f"feature_names: expected {self.n_features} names "
                    f"(n_features), got {len(names)}"
                )
            empty = [i for i, n in enumerate(names) if not n]
            if empty:
                raise ValueError(
                    f"feature_names: names must be non-empty; name {empty[0]} is empty"
                )
            seen: dict[str, int] = {}
            for i, n in enumerate(names):
                if n in seen:
                    raise ValueError(
                        f"feature_names: names must be distinct; {n!r} is "
                        f"name {seen[n]} and name {i}"
                    )
                seen[n] = i
        return self

    def channel_names(self) -> list[str]:
        if self.reward_names:
            return list(self.reward_names)
        return [str(i) for i in range(self.n_rewards)]


class Config(_Section):
    service: ServiceSection = ServiceSection()
    zenoh: ZenohSection = ZenohSection()
    snapshot: SnapshotSection = SnapshotSection()
    journal: JournalSection = JournalSection()
    limits: LimitsSection = LimitsSection()
    metrics: MetricsSection = MetricsSection()
    instances: list[InstanceSpec] = Field(default_factory=list)

    @model_validator(mode="after")
    def _unique(self) -> Config:
        seen: set[str] = set()
        for spec in self.instances:
            if spec.name in seen:
                raise ValueError(f"instances: name {spec.name!r} declared twice")
            seen.add(spec.name)
        return self

    def with_overrides(
        self,
        *,
        service_id: str | None = None,
        data_dir: Path | None = None,
        listen: list[str] | None = None,
        connect: list[str] | None = None,
        zenoh_config: Path | None = None,
        mode: str | None = None,
        metrics: str | None = None,
        workers: int | None = None,
    ) -> Config:
        """A copy with command-line flags applied (``None``: flag not given)."""
        raw = self.model_dump()
        if service_id is not None:
            raw["service"]["id"] = service_id
        if data_dir is not None:
            raw["service"]["data_dir"] = data_dir
        if workers is not None:
            raw["service"]["workers"] = workers
        for key, value in (
            ("listen", listen),
            ("connect", connect),
            ("mode", mode),
            ("config_file", zenoh_config),
        ):
            if value is not None:
                raw["zenoh"][key] = value
        if metrics is not None:
            raw["metrics"]["listen"] = metrics
        return _validate(raw, "command-line flags")


def describe_errors(exc: ValidationError, whole: str = "(top level)") -> str:
    """One line naming each field a validation refused (``whole``: the object itself)."""
    parts = []
    for err in exc.errors():
        where = ".".join(str(p) for p in err["loc"]) or whole
        parts.append(f"{where}: {err['msg']}")
    return "; ".join(parts)


def _validate(raw: dict[str, Any], origin: str) -> Config:
    try:
        return Config.model_validate(raw)
    except ValidationError as exc:
        raise ConfigError(f"{origin}: {describe_errors(exc)}") from exc


def load_config(path: Path | str | None) -> Config:
    """Read and validate a TOML file (``None``: the embedded defaults)."""
    if path is None:
        return Config()
    path = Path(path)
    try:
        raw = tomllib.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read config file ({exc.strerror or exc})") from exc
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: not valid TOML ({exc})") from exc
    cfg = _validate(raw, str(path))
    # Relative paths in a file are relative to the file, not to wherever the daemon starts.
    base = path.parent
    fixed = cfg.model_dump()
    changed = False
    if "data_dir" in (raw.get("service") or {}) and not cfg.service.data_dir.is_absolute():
        fixed["service"]["data_dir"] = base / cfg.service.data_dir
        changed = True
    if cfg.zenoh.config_file is not None and not cfg.zenoh.config_file.is_absolute():
        fixed["zenoh"]["config_file"] = base / cfg.zenoh.config_file
        changed = True
    return _validate(fixed, str(path)) if changed else cfg
