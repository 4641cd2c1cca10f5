"""fnc-service wire protocol v1: schemas, msgpack codec and key expressions. No I/O."""

from . import codec, errors, keys, messages, replies, version
from .errors import *  # noqa: F403
from .version import (
    PROTOCOL_MINOR,
    PROTOCOL_REVISION,
    PROTOCOL_VERSION,
    ProtocolVersionError,
)

__all__ = [
    "PROTOCOL_VERSION",
    "PROTOCOL_MINOR",
    "PROTOCOL_REVISION",
    "ProtocolVersionError",
    "codec",
    "errors",
    "keys",
    "messages",
    "replies",
    "version",
    *errors.__all__,
]
