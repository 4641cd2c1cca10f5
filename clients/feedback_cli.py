"""``fnc-feedback``: send reward to an instance by hand.

::

    fnc-feedback robot1 1                 # +1 on channel 0
    fnc-feedback robot1 --channel comfort -0.5 --source alice
    fnc-feedback robot1 1 --at-seq 41     # rates step 41 (its trace), even if sent late
    fnc-feedback robot1 --interactive     # keys: + (+1)  - (-1)  0 (0)  q (quit)
    fnc-feedback --web [robot1] [--port 0]  # a page in the browser: watch and rate

Interactive mode shows the instance's newest step as the agent advances ("step 41"),
reads single key presses from the terminal (no Enter), sends +1, -1 or 0 on the chosen
channel for the last step it showed (``at_seq``) and prints each value sent, so a person
watching an agent can reward what it just did; while no service is reachable it says so
at each key (the value is kept and resent once the service is back). Exit codes as for
``fnc``: 0 success, 1 refused by the service, 2 bad command line, 3 service unreachable.

``--web`` serves the feedback console (:mod:`clients.web`) on 127.0.0.1 until Ctrl-C.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import os
import sys
import termios
import threading
import tty
from collections.abc import Iterator, Sequence
from typing import IO

from protocol.errors import FncError

from .config import add_connection_args, options_from_args
from .exits import EXIT_USAGE, exit_code
from .feedback import FeedbackClient
from .transport import DEFAULT_TIMEOUT
from .web import server as web_server
from .web.server import add_web_args

__all__ = ["main", "build_parser", "KEYS"]

#: Interactive key -> value sent.
KEYS = {"+": 1.0, "=": 1.0, "-": -1.0, "0": 0.0}
_QUIT = {"q", "Q", "\x04", "\x1b"}  # q, Ctrl-D, Esc


def _channel(text: str) -> int | str:
    return int(text) if text.isdigit() else text


def _value(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return value


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="fnc-feedback", description="Send reward (feedback) to an fnc-service instance."
    )
    add_connection_args(parser)
    parser.add_argument(
        "name", nargs="?", help="instance name (with --web: the one shown first; optional)"
    )
    parser.add_argument("value", nargs="?", type=_value, help="the reward value to send")
    parser.add_argument(
        "--channel", "-c", type=_channel, default=0, help="reward channel index or name (default 0)"
    )
    parser.add_argument("--source", help="who sends it (logged by the service)")
    parser.add_argument(
        "--at-seq",
        type=int,
        default=None,
        metavar="SEQ",
        help="the step this rates: applied with the trace right after step SEQ "
        "(interactive mode rates the last step it shows)",
    )
    parser.add_argument(
        "--interactive", "-i", action="store_true", help="send +1/-1/0 with the keys + - 0; q quits"
    )
    parser.add_argument(
        "--timeout", type=float, default=DEFAULT_TIMEOUT, help="seconds to wait for the service"
    )
    add_web_args(parser)
    return parser


@contextlib.contextmanager
def _cbreak(stream: IO[str]) -> Iterator[None]:
    """Single key presses without Enter or echo; Ctrl-C still interrupts."""
    fd = stream.fileno()
    saved = termios.tcgetattr(fd)
    try:
        # TCSANOW, not the default TCSAFLUSH: keys typed before this point are kept.
        tty.setcbreak(fd, termios.TCSANOW)
        yield
    finally:
        termios.tcsetattr(fd, termios.TCSADRAIN, saved)


def _fmt(value: float) -> str:
    return f"{value:+g}" if value else "0"


class _StepWatch:
    """Shows the instance's newest step as it advances (polling ``info``), and remembers
    the last one shown: that is the step a key press rates (``at_seq``)."""

    def __init__(
        self, client: FeedbackClient, out: IO[str], lock: threading.Lock, period: float = 0.25
    ) -> None:
        self.client, self.out, self.lock, self.period = client, out, lock, period
        self.shown: int | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="fnc-feedback-watch", daemon=True)

    def __enter__(self) -> _StepWatch:
        self.poll()
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(timeout=5)

    def poll(self) -> None:
        try:
            info = self.client.info()
        except (FncError, TimeoutError, ConnectionError):
            return
        seq = info.get("seq")
        if isinstance(seq, int) and seq != self.shown:
            with self.lock:
                self.shown = seq
                self.out.write(f"step {seq}\n")
                self.out.flush()

    def _run(self) -> None:
        while not self._stop.wait(self.period):
            self.poll()


def interactive(
    client: FeedbackClient,
    channel: int | str,
    *,
    stdin: IO[str],
    out: IO[str],
    at_steps: bool = True,
) -> int:
    """The key loop; returns how many values were sent. With ``at_steps``, the newest
    step is shown as the agent advances and each key rates the last step shown."""
    sent = 0
    fd = stdin.fileno()
    lock = threading.Lock()
    watch = _StepWatch(client, out, lock)
    with contextlib.ExitStack() as stack:
        stack.enter_context(_cbreak(stdin))
        # The prompt only once keys are read one by one: whoever reacts to it is safe.
        out.write(
            f"feedback for {client.name!r} channel {channel!r}: "
            "press + (+1), - (-1), 0 (0); q quits\n"
        )
        out.flush()
        if at_steps:
            stack.enter_context(watch)  # then the newest step, and each one after it
        while True:
            raw = os.read(fd, 1)
            if not raw:
                break  # end of input
            key = raw.decode("utf-8", "replace")
            if key in _QUIT:
                break
            if key not in KEYS:
                continue  # ignore other keys (arrows, letters) without noise
            value = KEYS[key]
            at_seq = watch.shown if at_steps else None
            client.send(value, channel=channel, at_seq=at_seq)
            sent += 1
            with lock:
                rated = "" if at_seq is None else f" for step {at_seq}"
                if client.connected:
                    out.write(f"sent {_fmt(value)}{rated} (#{sent})\n")
                else:  # say so now, not only at exit: the value waits in the outbox
                    out.write(
                        f"not sent {_fmt(value)}{rated} (#{sent}): no fnc service is "
                        "reachable; kept and resent when it is back (q reports what "
                        "was lost)\n"
                    )
                for err in client.rejections():
                    out.write(f"  refused by the service: {err.message}\n")
                out.flush()
    return sent


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    # Intermixed: `NAME --channel C VALUE` must work like `NAME VALUE --channel C`.
    args = parser.parse_intermixed_args(argv)
    if args.web:
        if args.interactive or args.value is not None or args.at_seq is not None:
            parser.error("--web takes no VALUE, --interactive or --at-seq: rate on the page")
        try:
            opts = options_from_args(args)
        except FncError as exc:
            parser.error(exc.message)
        return web_server.run(
            opts,
            name=args.name,
            host=args.host,
            port=args.port,
            allow_remote=args.allow_remote,
            timeout=args.timeout,
            source=args.source or "web",
        )
    if args.name is None:
        parser.error("the instance name is required (except with --web)")
    if args.interactive == (args.value is not None):
        parser.error("give either a VALUE or --interactive")
    if args.interactive and not os.isatty(sys.stdin.fileno()):
        print("fnc-feedback: --interactive needs a terminal on stdin", file=sys.stderr)
        return EXIT_USAGE
    try:
        opts = options_from_args(args)
        with FeedbackClient(
            args.name, timeout=args.timeout, source=args.source, **opts.kwargs()
        ) as client:
            if args.interactive:
                try:
                    interactive(client, args.channel, stdin=sys.stdin, out=sys.stdout)
                except KeyboardInterrupt:
                    pass
                applied = client.confirm()
                print(f"done: the service applied {applied} value(s)")
            else:
                client.send(args.value, channel=args.channel, at_seq=args.at_seq)
                client.confirm()
                rated = "" if args.at_seq is None else f" for step {args.at_seq}"
                print(f"sent {_fmt(args.value)} to {args.name} channel {args.channel}{rated}")
    except (ConnectionError, TimeoutError, FncError) as exc:  # Unreachable/DeliveryError too
        return exit_code(exc, "fnc-feedback")
    return 0


if __name__ == "__main__":
    sys.exit(main())
