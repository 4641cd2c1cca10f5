"""The one exception tree of fnc-service, shared by the model, the daemon and the clients.

::

    FncError                         base of everything raised on purpose
    ├── InvalidError (ValueError)    code "invalid": bad input, nothing was changed
    │   ├── DimensionError           wrong length (field, expected, got)
    │   ├── ValueRangeError          a value outside its domain (field, index, expected, got)
    │   ├── FieldTypeError           wrong type (field, expected, got)
    │   ├── SnapshotError            a snapshot blob that is corrupt, truncated or from the future
    │   └── TooLargeError            code "too_large": over a configured limit
    ├── NotFoundError                code "not_found": no such instance
    ├── ExistsError                  code "exists": the instance already exists
    ├── NotReadyError                code "not_ready": min_seq not reached before the timeout
    ├── StorageError                 code "storage": the data directory cannot be written
    ├── GapError                     code "gap": an earlier message must be resent first
    ├── ConflictError                code "conflict": another writer holds the instance
    ├── UnreachableError (ConnectionError)  no service answered at all (client side)
    ├── DeliveryError                a client closed with messages never acknowledged
    ├── UnavailableError             code "unavailable": stored, but its start-up recovery failed
    └── RemoteError                  code "internal" or unknown: the service failed

Every error has a wire ``code`` and a ``message``; remote failures travel as
``{"error": code, "message": text}`` (see :func:`error_to_wire` / :func:`error_from_wire`),
so a client raises the same class the service raised.
"""

from __future__ import annotations

import reprlib
from typing import Any

__all__ = [
    "FncError",
    "InvalidError",
    "DimensionError",
    "ValueRangeError",
    "FieldTypeError",
    "SnapshotError",
    "TooLargeError",
    "NotFoundError",
    "ExistsError",
    "NotReadyError",
    "StorageError",
    "GapError",
    "ConflictError",
    "UnreachableError",
    "DeliveryError",
    "UnavailableError",
    "RemoteError",
    "error_to_wire",
    "error_from_wire",
]


_REPR = reprlib.Repr()
_REPR.maxlevel, _REPR.maxlist, _REPR.maxdict = 3, 8, 4
_REPR.maxstring = _REPR.maxother = 40


def _short(value: Any, limit: int = 60) -> str:
    # reprlib stops at a few levels: a hostile value nested 1,000 deep (msgpack allows
    # that) must not make the error message itself fail with RecursionError.
    text = _REPR.repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


class FncError(Exception):
    """Base of every error fnc-service raises on purpose."""

    code = "internal"
    #: On an error rebuilt from a reply: the service that sent it and the op it answered
    #: (SPEC section 9), so a reply to a wildcard query can be attributed.
    service: str | None = None
    op: str | None = None

    def __init__(self, message: str) -> None:
        super().__init__(message)
        self.message = message


class InvalidError(FncError, ValueError):
    """Input that was rejected; nothing was changed."""

    code = "invalid"


class DimensionError(InvalidError):
    """A list or array of the wrong length."""

    def __init__(self, field: str, expected: int, got: int) -> None:
        self.field, self.expected, self.got = field, expected, got
        super().__init__(f"{field}: expected {expected} values, got {got}")


class ValueRangeError(InvalidError):
    """A value outside its domain (NaN, inf, outside [0, 1], not 0/1, ...)."""

    def __init__(self, field: str, expected: str, got: Any, index: int | None = None) -> None:
        self.field, self.expected, self.got, self.index = field, expected, got, index
        where = f"{field}[{index}]" if index is not None else field
        super().__init__(f"{where}: expected {expected}, got {_short(got)}")


class FieldTypeError(InvalidError):
    """A value of the wrong type."""

    def __init__(self, field: str, expected: str, got: Any, index: int | None = None) -> None:
        self.field, self.expected, self.got, self.index = field, expected, got, index
        where = f"{field}[{index}]" if index is not None else field
        super().__init__(f"{where}: expected {expected}, got {type(got).__name__} {_short(got)}")


class SnapshotError(InvalidError):
    """A snapshot that cannot be loaded: corrupt, truncated, foreign or too new."""

    def __init__(self, reason: str) -> None:
        self.reason = reason
        super().__init__(f"snapshot rejected: {reason}")


class TooLargeError(InvalidError):
    """Something over a configured limit (payload bytes, dimensions, instances, memory)."""

    code = "too_large"

    def __init__(self, what: str, limit: int | float, got: int | float) -> None:
        self.what, self.limit, self.got = what, limit, got
        super().__init__(f"{what}: limit is {limit}, got {got}")


class NotFoundError(FncError):
    code = "not_found"


class ExistsError(FncError):
    code = "exists"


class NotReadyError(FncError):
    code = "not_ready"


class StorageError(FncError):
    code = "storage"


class GapError(FncError):
    """A message refused because an earlier one is missing: resend from ``resend_from``.

    Raised by the service for a step that would overtake a step it refused for storage,
    or a stream message whose number skips one (SPEC section 3).
    """

    code = "gap"

    def __init__(self, message: str, **details: Any) -> None:
        super().__init__(message)
        #: What to resend: ``resend_from`` (a seq) or ``writer``/``n``/``expected_n``.
        self.details = details


class ConflictError(FncError):
    """A stream message refused because another writer has taken the instance over."""

    code = "conflict"

    def __init__(self, message: str, **details: Any) -> None:
        super().__init__(message)
        #: ``writer``/``n`` of the refused message and ``holder``, the writer in charge.
        self.details = details


class UnreachableError(FncError, ConnectionError):
    """No service answered at all: nothing serves the key (client side, never on the wire)."""

    code = "unreachable"


class DeliveryError(FncError):
    """A client was closed while some of its messages were never acknowledged.

    ``undelivered`` is how many; ``entries`` the messages themselves (client specific).
    """

    code = "undelivered"

    def __init__(self, message: str, undelivered: int = 0, entries: Any = ()) -> None:
        super().__init__(message)
        self.undelivered = undelivered
        self.entries = list(entries)


class UnavailableError(FncError):
    """An instance that exists on disk but could not be recovered at start (the message
    says why); its files are kept until an operator fixes the cause."""

    code = "unavailable"


class RemoteError(FncError):
    """A failure reported by the service with no more specific class."""

    def __init__(self, message: str, code: str = "internal") -> None:
        super().__init__(message)
        self.code = code


_BY_CODE: dict[str, type[FncError]] = {
    "invalid": InvalidError,
    "too_large": TooLargeError,
    "not_found": NotFoundError,
    "exists": ExistsError,
    "not_ready": NotReadyError,
    "storage": StorageError,
    "gap": GapError,
    "conflict": ConflictError,
    "unavailable": UnavailableError,
}


def error_to_wire(
    exc: BaseException, *, service: str | None = None, op: str | None = None
) -> dict[str, str]:
    """The ``{error, message, service?, op?}`` map a queryable sends with ``reply_err``."""
    if isinstance(exc, FncError):
        out = {"error": exc.code, "message": exc.message}
    else:
        out = {"error": "internal", "message": f"{type(exc).__name__}: {exc}"}
    if service is not None:
        out["service"] = service
    if op is not None:
        out["op"] = op
    return out


def error_from_wire(data: Any) -> FncError:
    """Rebuild the matching :class:`FncError` from a ``reply_err`` payload (already decoded)."""
    if not isinstance(data, dict):
        return RemoteError(f"malformed error reply: {_short(data)}")
    code = str(data.get("error", "internal"))
    message = str(data.get("message", ""))
    cls = _BY_CODE.get(code)
    if cls is None:
        return RemoteError(message, code=code)
    # Bypass the structured constructors: the remote side already built the text.
    err = cls.__new__(cls)
    FncError.__init__(err, message)
    if isinstance(err, GapError | ConflictError):
        err.details = {}
    for attr in ("service", "op"):
        if isinstance(data.get(attr), str):
            setattr(err, attr, data[attr])
    return err
