"""AdminClient: create, list, inspect, snapshot and delete instances.

::

    with AdminClient() as admin:
        admin.create("robot1", n_features=16, n_actions=4, n_rewards=1,
                     params={"learning_rate": 0.1})
        admin.create("door", n_features=2, n_actions=2, feature_names=["open", "closed"])
        admin.list()                   # every instance of every service
        admin.snapshot("robot1")
        data = admin.export("robot1")    # bytes; admin.import_("copy", data) recreates it
        admin.fork("robot1", "robot1-b") # a live clone, for an A/B test
        admin.checksum("robot1")         # sha256 of the live model's to_bytes()
        admin.delete("robot1")

Services are found by their liveliness tokens (``<prefix>/@live/service/<id>``).
``create`` and ``import_`` go to ``service=``, or to the one service there is, or, with
several, to the one with the fewest model bytes (then instances, then the lowest id;
the reply's ``service`` says which); names are unique across services (SPEC 8.2);
``list`` and ``services_load`` ask every service; ``delete``, ``snapshot``, ``export``, ``fork``
and ``checksum`` go to ``service=`` or to every service, succeeding if one of them does.
Each service is asked on its own concrete key ``<prefix>/@admin/<id>/<op>`` (services
refuse admin queries on wildcard keys, SPEC section 8). Dimensions and ``params`` may be
numpy scalars.
"""

from __future__ import annotations

import builtins
import concurrent.futures
from collections.abc import Callable, Sequence
from typing import Any, Unpack

from protocol import keys, replies, validate
from protocol.errors import FncError, InvalidError, NotFoundError, RemoteError

from .base import ClientBase, plain
from .config import ConnectionKwargs, ConnectionOptions
from .planner_client import Prediction, predict_query
from .transport import query_one

__all__ = ["AdminClient", "MAX_REPLY_BYTES"]

#: The largest admin reply this client accepts (an ``export`` of a big model, from a
#: service whose ``limits.max_payload_bytes`` was raised).
MAX_REPLY_BYTES = 1 << 31


#: Ops that make a new instance: without ``service=`` and with several services up,
#: they go where :meth:`AdminClient._place` says (SPEC 8.2).
PLACED_OPS = ("create", "import")
#: Passes of :meth:`AdminClient.drain` over the drained service's instances.
DRAIN_PASSES = 5


class AdminClient(ClientBase):
    """Admin operations over one Zenoh session (``service=`` picks one service by id)."""

    def __init__(
        self,
        *,
        service: str | None = None,
        connection: ConnectionOptions | None = None,
        **options: Unpack[ConnectionKwargs],
    ) -> None:
        super().__init__(connection=connection, **options)
        self.service = None if service is None else keys.validate_name(service, "service id")
        #: Services that were asked by the last op sent to every service and did not
        #: answer within ``timeout`` (gone or frozen meanwhile): their part is missing.
        self.unanswered: builtins.list[str] = []
        self._session = self._open()

    # ----------------------------------------------------------------- discovery
    def services(self, *, timeout: float | None = None) -> list[str]:
        """Ids of the services alive now, sorted."""
        return self._live(keys.live_service, timeout)

    def live_instances(self, *, timeout: float | None = None) -> list[str]:
        """Names of the instances served now (their liveliness tokens, SPEC 10), sorted."""
        return self._live(keys.live_instance, timeout)

    def _live(self, key_of: Callable[[str, str], str], timeout: float | None) -> list[str]:
        """The names whose liveliness token ``key_of(name, prefix)`` is declared now: a
        token is recognised by rebuilding its key with the one key function."""
        self._check_open()
        found = set()
        replies = self._session.liveliness().get(
            keys.live_all(self.prefix), timeout=self._wait(timeout)
        )
        for reply in replies:
            if reply.ok is None:
                continue
            key = str(reply.ok.key_expr)
            name = key.rsplit("/", 1)[-1]
            if keys.NAME_PATTERN.fullmatch(name) and key == key_of(name, self.prefix):
                found.add(name)
        return sorted(found)

    def _target(self, op: str) -> str:
        if self.service is not None:
            return self.service
        found = self.services()
        if not found:
            raise ConnectionError(
                f"no fnc service found under prefix {self.prefix!r}: is `fnc-service serve` "
                "running and reachable?"
            )
        if len(found) > 1:
            if op in PLACED_OPS:
                return self._place(found)
            raise InvalidError(
                f"{op}: {len(found)} services are up ({', '.join(found)}); choose one with "
                "service= (--service on the command line)"
            )
        return found[0]

    def _place(self, found: builtins.list[str]) -> str:
        """Where a new instance goes when no service is named (SPEC 8.2): the service
        with the fewest model bytes, then the fewest instances, then the lowest id; a
        service that does not answer ``list`` (or predates its ``load``) comes last."""

        def rank(entry: dict) -> tuple:
            load = entry.get("load")
            if not isinstance(load, dict):
                return (1, 0, 0, entry["service"])
            return (0, load.get("model_bytes") or 0, load.get("instances") or 0, entry["service"])

        loads = [e for e in self.services_load() if e["service"] in found] or [
            {"service": sid} for sid in found
        ]
        return str(min(loads, key=rank)["service"])

    def services_load(self) -> builtins.list[dict]:
        """Each service alive with its load (``list``, SPEC 8): ``{service, protocol,
        load: {instances, model_bytes, steps_per_s}}``, sorted by id; ``load`` is None for
        a service older than revision 1.5 (then ``instances`` is counted here)."""
        self._check_open()
        out = []
        for reply in self._any("list", {}, every=True):
            replies.protocol_from_reply(reply)
            load = reply.get("load")
            if not isinstance(load, dict):
                load = None
            out.append(
                {
                    "service": reply.get("service"),
                    "protocol": reply.get("protocol"),
                    "instances": len(reply.get("instances") or []),
                    "load": load,
                }
            )
        return sorted(out, key=lambda e: str(e["service"]))

    def _one(self, op: str, request: dict) -> dict:
        return query_one(
            self._session,
            keys.admin(self._target(op), op, self.prefix),
            request,
            timeout=self.timeout,
            max_bytes=MAX_REPLY_BYTES,
        )

    def _any(self, op: str, request: dict, *, every: bool = False) -> list[dict]:
        """Send to ``service=`` or to every service; the successful replies, else the error.
        ``every``: a reply that is an error is raised even if others succeeded (``list``
        must not leave a service's instances out without saying so); a service that
        went away meanwhile (no reply) is left out."""
        if self.service is not None:
            return [self._one(op, request)]
        found = self.services()
        if not found:
            raise ConnectionError(
                f"no fnc service found under prefix {self.prefix!r}: is `fnc-service serve` "
                "running and reachable?"
            )
        ok: list[dict] = []
        errors: list[FncError] = []
        silent: list[Exception] = []
        self.unanswered = []

        def ask(sid: str) -> dict:
            return query_one(
                self._session,
                keys.admin(sid, op, self.prefix),
                request,
                timeout=self.timeout,
                max_bytes=MAX_REPLY_BYTES,
            )

        # All at once: one frozen service costs one timeout, not one per service after it.
        with concurrent.futures.ThreadPoolExecutor(max_workers=min(16, len(found))) as pool:
            asked = [(sid, pool.submit(ask, sid)) for sid in found]
            for sid, future in asked:
                try:
                    ok.append(future.result())
                except (TimeoutError, ConnectionError) as exc:  # gone or frozen meanwhile
                    silent.append(exc)  # (UnreachableError too: no reply came at all)
                    self.unanswered.append(sid)
                except FncError as exc:
                    errors.append(exc)
        if errors and every:
            raise errors[0]
        if ok:
            return ok
        # Prefer the most informative error: "not found" from every service says least.
        errors.sort(key=lambda e: isinstance(e, NotFoundError))
        if errors:
            raise errors[0]
        raise silent[0]

    # ----------------------------------------------------------------- operations
    def create(
        self,
        name: str,
        *,
        n_features: int,
        n_actions: int,
        n_rewards: int = 1,
        reward_names: Sequence[str] | None = None,
        feature_names: Sequence[str] | None = None,
        params: dict[str, Any] | None = None,
        preset: str | None = None,
    ) -> dict:
        """Create an instance; returns its ``info``. Raises ``ExistsError``, ``InvalidError``."""
        self._check_open()
        request: dict[str, Any] = {
            "name": keys.validate_name(name),
            "n_features": validate.whole_number(n_features, "n_features", 1),
            "n_actions": validate.whole_number(n_actions, "n_actions", 1),
            "n_rewards": validate.whole_number(n_rewards, "n_rewards", 1),
        }
        if reward_names is not None:
            request["reward_names"] = [plain(n) for n in reward_names]
        if feature_names is not None:  # protocol 1.3
            if isinstance(feature_names, (str, bytes)):  # would be read letter by letter
                raise InvalidError(
                    "feature_names: expected a list of n_features names, got "
                    f"a string {feature_names[:40]!r}"
                )
            request["feature_names"] = [plain(n) for n in feature_names]
        if params:
            request["params"] = plain(dict(params))
        if preset is not None:
            request["preset"] = preset
        reply = self._one("create", request)
        replies.protocol_from_reply(reply)  # another major: ProtocolVersionError (SPEC 13)
        return reply

    def move(self, name: str, to: str, *, timeout: float | None = None) -> dict:
        """Move instance ``name`` to service ``to`` (SPEC 8.3), waiting up to ``timeout``
        (default: the larger of the client's timeout and 120 s) for the move to finish;
        returns ``{service, name, to, seq, frozen_seq, bytes, parts, tail, transfer_ms,
        pause_ms, info}`` (SPEC 8.3).
        Agents streaming to it go on unchanged (their outboxes resend what the old host
        refused meanwhile); a move that fails leaves the instance where it was."""
        self._check_open()
        name = keys.validate_name(name)
        to = keys.validate_name(to, "to")
        host = self.host_of(name)
        reply = query_one(
            self._session,
            keys.admin(host, "move", self.prefix),
            {"name": name, "to": to},
            timeout=max(self.timeout, 120.0) if timeout is None else timeout,
            max_bytes=MAX_REPLY_BYTES,
        )
        return reply

    def drain(self, service: str, *, timeout: float | None = None) -> builtins.list[dict]:
        """Move every instance of ``service`` to the other services (each to where
        :meth:`_place` says at that moment), before a planned stop; the moves' replies."""
        service = keys.validate_name(service, "service id")
        others = [sid for sid in self.services() if sid != service]
        if not others:
            raise InvalidError(f"drain: {service!r} is the only service: nowhere to move to")
        moved: builtins.list[dict] = []
        for _ in range(DRAIN_PASSES):  # creates placed on it meanwhile are moved too
            here = [
                i["name"]
                for i in self.list()
                if i.get("service") == service and i.get("state", "ready") == "ready"
            ]
            if not here:
                return moved
            for name in here:
                moved.append(self.move(name, self._place(others), timeout=timeout))
        raise InvalidError(
            f"drain: {service!r} still hosts instances after {DRAIN_PASSES} passes "
            "(creates keep being placed there: name another --service for them)"
        )

    def follow(self, name: str, by: str | None, *, force: bool = False) -> dict:
        """Make service ``by`` the follower of instance ``name`` (SPEC 8.4: a copy kept
        in step, which takes over if the host of ``name`` goes; ``durable_seq`` then
        counts a step once the follower has it too); ``None``: no follower. Returns the
        instance's info (its ``follower`` says how the copy is doing)."""
        self._check_open()
        name = keys.validate_name(name)
        request: dict[str, Any] = {
            "name": name,
            "by": None if by is None else keys.validate_name(by, "by"),
        }
        if force:  # an earlier follower that does not confirm is left with a stale copy
            request["force"] = True
        return query_one(
            self._session,
            keys.admin(self.host_of(name), "follow", self.prefix),
            request,
            timeout=self.timeout,
        )

    def following(self) -> builtins.list[dict]:
        """The copies followed on every service: ``{service, name, primary, seq,
        epoch, model_bytes}`` each (SPEC 8.4)."""
        self._check_open()
        out: builtins.list[dict] = []
        for reply in self._any("list", {}, every=True):
            for copy in reply.get("following") or []:
                if isinstance(copy, dict):
                    out.append({"service": reply.get("service"), **copy})
        return sorted(out, key=lambda d: (str(d.get("name")), str(d.get("service"))))

    def promote(self, name: str, service: str | None = None) -> dict:
        """Serve the copy of ``name`` that ``service`` follows (default: the one service
        following it), now: an operator's failover (SPEC 8.4). Refused while another
        service serves ``name``."""
        self._check_open()
        name = keys.validate_name(name)
        if service is None:
            hosts = sorted({str(c["service"]) for c in self.following() if c.get("name") == name})
            if len(hosts) != 1:
                raise InvalidError(
                    f"promote: {len(hosts)} services follow {name!r}"
                    + (f" ({', '.join(hosts)}): name one" if hosts else "")
                )
            service = hosts[0]
        return query_one(
            self._session,
            keys.admin(keys.validate_name(service, "service id"), "promote", self.prefix),
            {"name": name},
            timeout=self.timeout,
        )

    def host_of(self, name: str) -> str:
        """The id of the service hosting instance ``name`` (its ``info``)."""
        key = keys.info(keys.validate_name(name), self.prefix)
        reply = query_one(self._session, key, {}, timeout=self.timeout)
        host = reply.get("service")
        if not isinstance(host, str):
            raise InvalidError(f"info of {name!r} names no service")
        return host

    def delete(self, name: str, *, force: bool = False) -> dict:
        """Delete instance ``name`` and its files. With a follower, its copy goes first,
        confirmed; ``force``: even if the follower does not confirm (SPEC 8.4)."""
        self._check_open()
        request: dict[str, Any] = {"name": keys.validate_name(name)}
        if force:
            request["force"] = True
        return self._any("delete", request)[0]

    def list(self) -> list[dict]:
        """Every instance of every service, each map with its ``service`` id added."""
        self._check_open()
        out: list[dict] = []
        for reply in self._any("list", {}, every=True):
            replies.protocol_from_reply(reply)  # another major: ProtocolVersionError (SPEC 13)
            for inst in reply.get("instances") or []:
                if isinstance(inst, dict):
                    out.append({"service": reply.get("service"), **inst})
        return sorted(out, key=lambda d: (str(d.get("name")), str(d.get("service"))))

    # builtins.list: in the class body after ``def list``, plain "list" names that method
    def snapshot(self, name: str | None = None) -> builtins.list[dict]:
        """Snapshot one instance (or every instance of every service); the records written,
        and for each instance whose snapshot failed, ``{service, name, error, message}``."""
        self._check_open()
        request = {} if name is None else {"name": keys.validate_name(name)}
        out: list[dict] = []
        for reply in self._any("snapshot", request):
            for field in ("snapshots", "errors"):
                items = reply.get(field)
                items = items if isinstance(items, list) else [items] if items else []
                out.extend(
                    {"service": reply.get("service"), **s} for s in items if isinstance(s, dict)
                )
        return out

    def export(self, name: str) -> bytes:
        """The export of an instance (SPEC section 8.1): bytes that ``import_`` (or
        ``fnc import``) turns into an instance again, anywhere. Raises ``TooLargeError``
        when the export is over the service's ``limits.max_payload_bytes``."""
        data = self.export_reply(name).get("data")
        if not isinstance(data, bytes):
            raise RemoteError(f"export reply: 'data' should be bytes, got {type(data).__name__}")
        return data

    def export_reply(self, name: str) -> dict:
        """The whole ``export`` reply: ``{service, name, seq, format, model_sha256, bytes,
        data}``."""
        self._check_open()
        reply = self._any("export", {"name": keys.validate_name(name)})[0]
        data = reply.get("data")
        if not isinstance(data, bytes):
            raise RemoteError(f"export reply without data bytes: {sorted(reply)}")
        return reply

    def import_(self, name: str, data: bytes | bytearray | memoryview) -> dict:
        """Create instance ``name`` from the bytes of an export; returns its ``info``.
        Raises ``ExistsError`` (the name is in use), ``InvalidError`` (not an export, an
        unknown format version, a bad checksum: the message names it), ``TooLargeError``
        (over the service's ``limits.max_payload_bytes``)."""
        self._check_open()
        if not isinstance(data, (bytes, bytearray, memoryview)):
            raise TypeError(f"data: expected bytes, got {type(data).__name__}")
        reply = self._one("import", {"name": keys.validate_name(name), "data": bytes(data)})
        replies.protocol_from_reply(reply)  # another major: ProtocolVersionError (SPEC 13)
        return reply

    import_instance = import_

    def fork(self, name: str, as_name: str) -> dict:
        """Clone live instance ``name`` into a new instance ``as_name`` (its state at one
        step boundary); returns the new instance's ``info``."""
        self._check_open()
        request = {"name": keys.validate_name(name), "as": keys.validate_name(as_name, "as")}
        reply = self._any("fork", request)[0]
        replies.protocol_from_reply(reply)
        return reply

    def checksum(self, name: str) -> dict:
        """``{service, name, seq, model_sha256, model_bytes}``: the SHA-256 of the live
        model's ``to_bytes()`` (what ``fnc replay`` prints for its data directory)."""
        self._check_open()
        return self._any("checksum", {"name": keys.validate_name(name)})[0]

    def info(self, name: str) -> dict:
        self._check_open()
        reply = query_one(
            self._session, keys.info(keys.validate_name(name), self.prefix), timeout=self.timeout
        )
        replies.protocol_from_reply(reply)  # another major: ProtocolVersionError (SPEC 13)
        return reply

    def predict(
        self, name: str, sensors: Any = None, *, min_seq: int | None = None, outcomes: bool = True
    ) -> Prediction:
        self._check_open()
        return predict_query(
            self._session,
            keys.predict(keys.validate_name(name), self.prefix),
            sensors,
            min_seq=min_seq,
            outcomes=outcomes,
            timeout=self.timeout,
        )
