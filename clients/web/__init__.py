"""The feedback console in the browser (``fnc-feedback --web``).

:mod:`clients.web.console` holds the state behind the page (instances, live views,
exactly-once ratings), :mod:`clients.web.server` serves it over HTTP, and ``static/``
holds the page itself: plain HTML, JavaScript and CSS, no build step.
"""

from .console import Console
from .server import DEFAULT_PORT, make_server

__all__ = ["Console", "DEFAULT_PORT", "make_server"]
