"""Logging setup for the daemon: the standard library, one line per lifecycle event, stderr.

``setup_logging("info")`` once at start; ``FNC_LOG`` in the environment overrides the
level. Zenoh's own (Rust) logging is left at ``warn`` unless ``RUST_LOG`` says otherwise.
"""

from __future__ import annotations

import logging
import os
import sys

import zenoh

__all__ = ["setup_logging", "LOG_FORMAT"]

LOG_FORMAT = "%(asctime)s %(levelname)s %(name)s: %(message)s"


def setup_logging(level: str = "info") -> None:
    level = os.environ.get("FNC_LOG", level).upper()
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter(LOG_FORMAT))
    root = logging.getLogger("fnc_service")
    root.handlers[:] = [handler]
    root.setLevel(getattr(logging, level, logging.INFO))
    root.propagate = False
    # The unix-socket link warns once per start about a bind it does not need.
    zenoh.init_log_from_env_or("warn,zenoh_link_unixsock_stream=error")
