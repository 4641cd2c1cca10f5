"""Clients of fnc-service: agent, planner, feedback and admin, plus a reference planner.

::

    from clients import AdminClient, AgentClient, PlannerClient, FeedbackClient, CuriousPlanner

They speak protocol v1 (``protocol/``) over Zenoh and never import ``fnc_service``.
Every client takes the same keyword-only connection options (``connect=``,
``zenoh_config=``, ``prefix=``; see :mod:`clients.config`) and is a context manager.
"""

from .admin import AdminClient
from .agent import AgentClient
from .config import ConnectionOptions, add_connection_args, client_config, options_from_args
from .events import EventStream
from .feedback import FeedbackClient
from .outbox import Outbox
from .planner import CuriousPlanner, Planner
from .planner_client import PlannerClient, Prediction

__all__ = [
    "AdminClient",
    "AgentClient",
    "CuriousPlanner",
    "EventStream",
    "FeedbackClient",
    "Outbox",
    "Planner",
    "PlannerClient",
    "Prediction",
    "add_connection_args",
    "client_config",
    "options_from_args",
    "ConnectionOptions",
]
