"""fnc-service wire protocol v1: schemas, msgpack codec and key expressions. No I/O."""

from . import codec, errors, keys, messages
from .errors import *  # noqa: F403

PROTOCOL_VERSION = 1

__all__ = ["PROTOCOL_VERSION", "codec", "errors", "keys", "messages", *errors.__all__]
