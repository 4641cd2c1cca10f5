"""Throwaway PKI, password dictionary and per-role Zenoh configs for ``deploy/secure``.

The test configs are the deploy files themselves, loaded with Zenoh's own parser and
changed only where a test must differ (ports, certificate and dictionary paths,
passwords), so the access-control rules and transport settings under test are exactly
the shipped ones. Every listen endpoint of the router file gets its own free port on
127.0.0.1 (its ``#...`` options kept), and each client file's endpoints are pointed at
the port standing in for the one they name::

    setup = SecureSetup.create(tmp_path, router_file="router.json5")
    daemon = start_secure_daemon(setup, tmp_path / "data")   # listens on TLS only
    with zenoh.open(setup.client("agent")) as agent: ...
"""

from __future__ import annotations

import json
import os
import secrets
import shutil
import subprocess
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import zenoh

from clients.config import client_config

from .daemon import REPO_ROOT, Daemon, free_port

__all__ = [
    "DEPLOY_DIR",
    "ROLES",
    "SecureSetup",
    "make_certs",
    "openssl_available",
    "start_secure_daemon",
]

DEPLOY_DIR = Path(__file__).resolve().parents[2] / "deploy" / "secure"
#: role -> (username = certificate common name, client config file of deploy/secure)
ROLES = {
    "admin": ("admin", "client-admin.json5"),
    "agent": ("agent-1", "client-agent.json5"),
    "feedback": ("feedback-1", "client-feedback.json5"),
    "planner": ("planner-1", "client-planner.json5"),
}


def openssl_available() -> bool:
    return shutil.which("openssl") is not None


def make_certs(out: Path) -> Path:
    """Run ``deploy/secure/gen-certs.sh`` (the script users run) into ``out``."""
    subprocess.run(
        ["sh", str(DEPLOY_DIR / "gen-certs.sh"), str(out)],
        check=True,
        capture_output=True,
        text=True,
        timeout=60,
    )
    return out


def _insert(conf: zenoh.Config, key: str, value: Any) -> None:
    conf.insert_json5(key, json.dumps(value))


def _split_endpoint(endpoint: str) -> tuple[str, str, int, str]:
    """``tls/host:port?meta#conf`` -> (``tls``, ``host``, port, ``?meta#conf``)."""
    proto, _, rest = endpoint.partition("/")
    cut = min((i for i in (rest.find("?"), rest.find("#")) if i >= 0), default=len(rest))
    address, tail = rest[:cut], rest[cut:]
    host, _, port = address.rpartition(":")
    if not proto or not host or not port.isdigit():
        raise ValueError(f"endpoint {endpoint!r} is not <proto>/<host>:<port>")
    return proto, host, int(port), tail


@dataclass(frozen=True)
class SecureSetup:
    """Certificates, ``user:password`` dictionary and daemon config in one directory."""

    root: Path
    #: shipped listen port -> the free port standing in for it, in the router file's order
    ports: dict[int, int]
    mtls: bool
    passwords: dict[str, str] = field(repr=False)

    @property
    def port(self) -> int:
        """The stand-in for the router's first listen endpoint (the one clients try first)."""
        return next(iter(self.ports.values()))

    @property
    def certs(self) -> Path:
        return self.root / "certs"

    @property
    def router_config(self) -> Path:
        return self.root / "router.json"

    @property
    def endpoint(self) -> str:
        return f"tls/localhost:{self.port}"

    @classmethod
    def create(cls, root: Path, *, router_file: str = "router.json5") -> SecureSetup:
        root.mkdir(parents=True, exist_ok=True)
        make_certs(root / "certs")
        users = [user for user, _ in ROLES.values()]
        passwords = {user: secrets.token_urlsafe(12) for user in users}
        users_file = root / "users.txt"
        users_file.write_text("".join(f"{u}:{p}\n" for u, p in passwords.items()))
        os.chmod(users_file, 0o600)
        conf = zenoh.Config.from_file(str(DEPLOY_DIR / router_file))
        mtls = json.loads(conf.get_json("transport/link/tls/enable_mtls")) is True
        listen = []
        ports: dict[int, int] = {}
        for endpoint in json.loads(conf.get_json("listen/endpoints")):
            proto, _, shipped, tail = _split_endpoint(endpoint)
            ports[shipped] = free_port()
            listen.append(f"{proto}/127.0.0.1:{ports[shipped]}{tail}")
        setup = cls(root=root, ports=ports, mtls=mtls, passwords=passwords)
        _insert(conf, "listen/endpoints", listen)
        tls = setup.certs
        _insert(conf, "transport/link/tls/listen_certificate", str(tls / "server.pem"))
        _insert(conf, "transport/link/tls/listen_private_key", str(tls / "server.key"))
        _insert(conf, "transport/link/tls/root_ca_certificate", str(tls / "ca.pem"))
        _insert(conf, "transport/auth/usrpwd/dictionary_file", str(users_file))
        # str(Config) is the whole configuration as JSON, which Zenoh reads back as JSON5.
        setup.router_config.write_text(str(conf))
        return setup

    def client(
        self,
        role: str,
        *,
        password: str | None = None,
        credentials: bool = True,
        cert_of: str | None = None,
        client_cert: bool = True,
        ca: Path | None = None,
        endpoint: str | None = None,
    ) -> zenoh.Config:
        """The deploy client config of ``role`` pointed at this setup.

        ``password`` overrides the right one, ``credentials=False`` removes user and
        password, ``cert_of`` presents another role's client certificate and
        ``client_cert=False`` none (mTLS only), ``ca`` trusts another CA, and
        ``endpoint`` connects there only (e.g. plain ``tcp/``) instead of the file's
        endpoints.
        """
        user, filename = ROLES[role]
        conf = client_config(connect=endpoint, zenoh_config=DEPLOY_DIR / filename, env={})
        if endpoint is None:
            _insert(
                conf,
                "connect/endpoints",
                [self._local(e) for e in json.loads(conf.get_json("connect/endpoints"))],
            )
        _insert(conf, "transport/link/tls/root_ca_certificate", str(ca or self.certs / "ca.pem"))
        if credentials:
            _insert(
                conf,
                "transport/auth/usrpwd/password",
                self.passwords[user] if password is None else password,
            )
        else:
            _insert(conf, "transport/auth/usrpwd", {"user": None, "password": None})
        if self.mtls and client_cert:
            holder = ROLES[cert_of][0] if cert_of is not None else user
            cert = self.certs
            _insert(conf, "transport/link/tls/enable_mtls", True)
            _insert(conf, "transport/link/tls/connect_certificate", str(cert / f"{holder}.pem"))
            _insert(conf, "transport/link/tls/connect_private_key", str(cert / f"{holder}.key"))
        return conf

    def _local(self, endpoint: str) -> str:
        proto, host, shipped, tail = _split_endpoint(endpoint)
        if shipped not in self.ports:
            raise ValueError(
                f"client endpoint {endpoint!r} names a port the router file "
                f"does not listen on ({sorted(self.ports)})"
            )
        return f"{proto}/{host}:{self.ports[shipped]}{tail}"


def start_secure_daemon(
    setup: SecureSetup,
    data_dir: Path,
    *,
    service_id: str = "secure",
    config_file: Path | None = None,
    ready_timeout: float = 20.0,
) -> Daemon:
    """The real daemon with ``setup.router_config`` (and ``config_file``, a TOML) only.

    Not ``start_daemon``: that one always adds ``--listen tcp/127.0.0.1:<port>``, which
    replaces the config's TLS endpoint with a plain-TCP one.
    """
    data_dir.mkdir(parents=True, exist_ok=True)
    args = [
        "--zenoh-config",
        str(setup.router_config),
        "--data-dir",
        str(data_dir),
        "--id",
        service_id,
    ]
    if config_file is not None:
        args += ["--config", str(config_file)]
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO_ROOT), *filter(None, [env.get("PYTHONPATH")])])
    env.setdefault("RUST_LOG", "warn")
    daemon = Daemon(
        data_dir=data_dir,
        service_id=service_id,
        port=setup.port,
        args=args,
        env=env,
        log_path=data_dir.parent / f"daemon-{service_id}.log",
        ready_timeout=ready_timeout,
    )
    daemon.endpoint = setup.endpoint
    return daemon
