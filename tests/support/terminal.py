"""Reading what a program under a real pseudo-terminal printed (interactive CLI tests)."""

from __future__ import annotations

import os
import select
import time

__all__ = ["read_until"]


def read_until(fd: int, needle: str, timeout: float = 60.0) -> str:
    """Read the pty master ``fd`` until ``needle`` appears; everything read so far."""
    out = ""
    deadline = time.monotonic() + timeout
    while needle not in out:
        left = deadline - time.monotonic()
        if left <= 0:
            raise AssertionError(f"{needle!r} not seen; output so far:\n{out}")
        ready, _, _ = select.select([fd], [], [], left)
        if ready:
            try:
                chunk = os.read(fd, 4096)
            except OSError:  # the child closed the pty
                break
            if not chunk:
                break
            out += chunk.decode(errors="replace")
    if needle not in out:
        raise AssertionError(f"{needle!r} not seen; output:\n{out}")
    return out
