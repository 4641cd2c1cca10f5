"""The service's error tree: exactly :mod:`protocol.errors`, re-exported for convenience.

``from fnc_service.errors import NotFoundError`` and ``from protocol.errors import
NotFoundError`` name the same class, so the daemon, the model and the clients all
raise and catch one tree (drawn in :mod:`protocol.errors`).
"""

from protocol.errors import *  # noqa: F403
from protocol.errors import __all__ as _protocol_all

__all__ = list(_protocol_all)
