"""Pins the public names of ``clients`` and checks it never depends on the daemon."""

from __future__ import annotations

import ast
import importlib
import inspect
from pathlib import Path

import pytest

import clients

CLIENT_NAMES = {
    "AdminClient",
    "AgentClient",
    "CuriousPlanner",
    "EventStream",
    "FeedbackClient",
    "Outbox",
    "PlannerClient",
    "Prediction",
    "add_connection_args",
    "client_config",
    "options_from_args",
    "ConnectionOptions",
    "Planner",
}
MODULES = [
    "admin",
    "admin_cli",
    "agent",
    "base",
    "config",
    "events",
    "exits",
    "feedback",
    "feedback_cli",
    "gym",
    "outbox",
    "planner",
    "planner_client",
    "transport",
]


def test_the_public_names_are_pinned():
    assert set(clients.__all__) == CLIENT_NAMES
    for name in CLIENT_NAMES:
        assert getattr(clients, name) is not None


@pytest.mark.parametrize("module", MODULES)
def test_every_module_declares_all_and_documents_itself(module):
    mod = importlib.import_module(f"clients.{module}")
    assert mod.__doc__ and mod.__doc__.strip()
    assert isinstance(mod.__all__, list)
    for name in mod.__all__:
        assert hasattr(mod, name), f"clients.{module}.__all__ names missing {name}"


def test_clients_never_import_the_daemon_package():
    root = Path(clients.__file__).parent
    for path in root.glob("*.py"):
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                names = [node.module or ""]
            else:
                continue
            assert not any(n.split(".")[0] == "fnc_service" for n in names), path.name


def test_the_reference_planner_does_not_need_zenoh():
    source = inspect.getsource(importlib.import_module("clients.planner"))
    assert "zenoh" not in "\n".join(
        line for line in source.splitlines() if line.startswith(("import", "from"))
    )


def test_client_options_are_keyword_only_and_the_connection_is_one_object():
    from clients.config import ConnectionOptions

    for cls in (
        clients.AgentClient,
        clients.PlannerClient,
        clients.FeedbackClient,
        clients.AdminClient,
    ):
        params = list(inspect.signature(cls).parameters.values())
        if cls is not clients.AdminClient:
            assert params[0].name == "name"
            params = params[1:]
        assert all(p.kind is p.KEYWORD_ONLY for p in params[:-1]), cls
        # the connection options: one object, or its fields as keywords (one TypedDict)
        assert "connection" in {p.name for p in params}, cls
        assert params[-1].kind is inspect.Parameter.VAR_KEYWORD and "ConnectionKwargs" in str(
            params[-1].annotation
        ), cls
    with pytest.raises(TypeError, match="conect"):
        clients.PlannerClient("x", conect="tcp/127.0.0.1:1")
    assert clients.ConnectionOptions is ConnectionOptions
