"""The protocol's revision and the rule a client applies to a revision it receives.

The service reports ``protocol: "<major>.<minor>"`` in every ``info`` (and ``create``)
reply and in ``list`` (SPEC section 13). A client built for major ``M``:

- same major, any minor (older or newer): use the reply; ignore fields, event kinds
  and error codes it does not know (a newer minor only adds);
- no ``protocol`` field: a service older than revision 1.1's version field, read as
  ``"1.0"``;
- another major, or a value that is not ``"<digits>.<digits>"``: refuse, raising
  :class:`ProtocolVersionError` naming both revisions.
"""

from __future__ import annotations

import re
from typing import Any

from .errors import FncError

__all__ = [
    "PROTOCOL_VERSION",
    "PROTOCOL_MINOR",
    "PROTOCOL_REVISION",
    "ProtocolVersionError",
    "parse_revision",
    "check_revision",
]

#: The major version: a service and a client of different majors cannot talk.
PROTOCOL_VERSION = 1
#: The minor version: additions only (fields, event kinds, error codes, messages).
PROTOCOL_MINOR = 6
#: ``"<major>.<minor>"``, as the service reports it in ``info`` and ``list``.
PROTOCOL_REVISION = f"{PROTOCOL_VERSION}.{PROTOCOL_MINOR}"

_REVISION = re.compile(r"(0|[1-9][0-9]{0,8})\.(0|[1-9][0-9]{0,8})")


class ProtocolVersionError(FncError):
    """A reply of a protocol major this client does not speak (client side only)."""

    code = "unsupported_protocol"


def parse_revision(value: Any) -> tuple[int, int]:
    """``(major, minor)`` of a ``"<major>.<minor>"`` string; ProtocolVersionError otherwise."""
    if not isinstance(value, str) or not _REVISION.fullmatch(value):
        raise ProtocolVersionError(
            f'protocol: expected a revision "<major>.<minor>" such as '
            f"{PROTOCOL_REVISION!r}, got {value!r:.40}"
        )
    major, minor = value.split(".")
    return int(major), int(minor)


def check_revision(value: Any, *, missing: bool = False) -> tuple[int, int]:
    """Apply the client rule to the ``protocol`` field of a reply (``missing``: the reply
    has none, i.e. revision 1.0). Returns ``(major, minor)``."""
    if missing:
        return 1, 0
    major, minor = parse_revision(value)
    if major != PROTOCOL_VERSION:
        raise ProtocolVersionError(
            f"protocol: the service speaks revision {value!r}, this client speaks "
            f"{PROTOCOL_REVISION!r} (major {PROTOCOL_VERSION}); use a client of major "
            f"{major}"
        )
    return major, minor
