"""The exit codes of the client CLIs (``fnc``, ``fnc-feedback``) and the one rule that maps
an error to one::

    try:
        ...
    except Exception as exc:
        code = exit_code(exc, "fnc list")   # prints what went wrong on stderr; raises
        return code                         # again what is not a service error

==  ======================================================================
0   done
1   refused by the service (an :class:`~protocol.errors.FncError` reply)
2   usage: bad arguments or environment (argparse's own code too)
3   unreachable: no service answered, a reply timed out, or messages could
    not be confirmed delivered (``DeliveryError``)
==  ======================================================================
"""

from __future__ import annotations

import sys

from protocol.errors import DeliveryError, FncError

__all__ = ["EXIT_OK", "EXIT_REFUSED", "EXIT_USAGE", "EXIT_UNREACHABLE", "exit_code"]

EXIT_OK = 0
EXIT_REFUSED = 1
EXIT_USAGE = 2
EXIT_UNREACHABLE = 3


def exit_code(exc: BaseException, prog: str) -> int:
    """Report ``exc`` on stderr as ``prog: ...`` and return its exit code; an exception
    that is neither a service error nor unreachability is raised again."""
    if isinstance(exc, (ConnectionError, TimeoutError, DeliveryError)):  # UnreachableError
        print(f"{prog}: {exc}", file=sys.stderr)
        return EXIT_UNREACHABLE
    if isinstance(exc, FncError):
        who = f" from service {exc.service}" if exc.service else ""
        print(f"{prog}: error ({exc.code}){who}: {exc.message}", file=sys.stderr)
        return EXIT_REFUSED
    raise exc
