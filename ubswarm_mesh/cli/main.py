"""``ubswarm``: the command line.

Each sub-command lives in its own module of this package with two functions,
``add_parser(subparsers)`` and ``run(args) -> int``; ``COMMANDS`` lists them and
they are imported lazily so ``ubswarm --help`` stays fast.  Any
``UbswarmError``/``ValueError``/``OSError`` that escapes a command becomes one
line on stderr and exit code 2.
"""

from __future__ import annotations

import argparse
import faulthandler
import importlib
import logging
import os
import signal
import sys
import threading
from collections.abc import Sequence

from ..errors import UbswarmError

__all__ = ["main", "build_parser", "COMMANDS", "UsageError"]

# name -> (module, one-line help).  Order is the order of ``--help``.
COMMANDS: dict[str, tuple[str, str]] = {
    "demo": ("demo", "run a virtual swarm through a mission end to end and report"),
    "plan": ("plan", "plan a mission centrally (Algorithm 1) and print the plan"),
    "peer": ("peer", "launch robot proxies (Zenoh peers) from a fleet file"),
    "supervise": ("supervise", "run the optional central supervisor (centralized mode)"),
    "router": ("router", "run a Zenoh router from Python, joining sites (no other binary)"),
    "relay": ("relay", "a TCP relay that delays, jitters and stalls a link (labs without tc netem)"),
    "certs": ("certs", "make the fleet's TLS certificates and access-control policy (for --secure)"),
    "mission": ("mission", "start, stop or inspect missions on the mesh"),
    "watch": ("watch", "live view of the swarm's keys"),
    "status": ("status", "one-shot table of the swarm"),
    "robot": ("robot", "operator actions on one robot (restore a suspect)"),
    "hal": ("hal", "read, write, set or lock one device of a remote robot (remote HAL)"),
    "record": ("record", "record every message on the mesh into an MCAP file"),
    "replay": ("replay", "republish a recording so tools see the run again"),
    "foxglove": ("foxglove", "serve the swarm live to Foxglove (a Foxglove WebSocket server on loopback)"),
    "boards": ("boards", "list detected serial boards"),
    "flash": ("flash", "build the firmware and upload it to a board (avrdude)"),
    "compare": ("compare", "centralized vs decentralized runs: table and plot"),
    "chaos": ("chaos", "replay one seeded fault schedule of the coordinator and its invariants"),
    "dashboard": ("dashboard", "the operator dashboard: a web page for the swarm, live from Zenoh"),
    "bench": ("bench", "benchmarks (plan, failover, sim, chaos, dashboard, serial, hal)"),
}


class UsageError(UbswarmError, ValueError):
    """A command-line argument is wrong; the message says how to fix it."""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, exit 2
        self.exit(2, f"{self.prog}: error: {message} (see --help)\n")


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    parser = _Parser(
        prog="ubswarm",
        description="Deploy and coordinate heterogeneous robot swarms peer to peer over Eclipse Zenoh.",
    )
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more logging (-vv: debug)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for name, (module, help_) in COMMANDS.items():
        if only is not None and name != only:
            sub.add_parser(name, help=help_)
            continue
        mod = _load(module)
        if mod is None:
            continue
        p = sub.add_parser(name, help=help_, description=(mod.__doc__ or help_).strip())
        mod.add_parser(p)
        p.set_defaults(_module=mod)
    return parser


def _load(module: str):  # type: ignore[no-untyped-def]
    try:
        return importlib.import_module(f"{__package__}.{module}")
    except ModuleNotFoundError as exc:
        if exc.name == f"{__package__}.{module}":
            return None  # command not built yet
        raise


#: after Ctrl-C, how long a command may take to close down before the backstop ends the process;
#: ``UBSWARM_INTERRUPT_GRACE_S`` overrides it (tests hold commands to a tighter bound)
INTERRUPT_GRACE_S = 15.0
#: what the backstop prints when it fires: a shutdown that blocked, a bug (tests look for it)
BACKSTOP_MESSAGE = "after Ctrl-C: exiting now"


def _grace_s() -> float:
    raw = os.environ.get("UBSWARM_INTERRUPT_GRACE_S")
    if raw is None:
        return INTERRUPT_GRACE_S
    try:
        value = float(raw)
    except ValueError:
        value = -1.0
    if not value > 0:
        raise UsageError(f"UBSWARM_INTERRUPT_GRACE_S must be a number of seconds > 0, got {raw!r}")
    return value


def _exit_if_stuck_after_interrupt() -> None:
    """Ctrl-C raises KeyboardInterrupt as usual, and also arms a backstop: a command whose shutdown
    blocks (a bug: every command closes within a few seconds) still ends, 130, after printing where
    each thread was stuck, so the bug can be found."""
    grace = _grace_s()

    def on_sigint(signum: int, frame: object) -> None:
        def force() -> None:
            logging.getLogger(__name__).error("still closing down %g s %s; where each thread was:",
                                              grace, BACKSTOP_MESSAGE)
            faulthandler.dump_traceback(file=sys.stderr, all_threads=True)
            logging.shutdown()
            os._exit(130)
        timer = threading.Timer(grace, force)
        timer.daemon = True
        timer.start()
        raise KeyboardInterrupt

    signal.signal(signal.SIGINT, on_sigint)


def _stacks_on_sigusr1() -> None:
    """``kill -USR1 <pid>`` prints where each thread of a running command is, to stderr, and the
    command goes on: how a peer that seems stuck (a loop that stopped ticking) is looked into."""
    if hasattr(signal, "SIGUSR1"):
        faulthandler.register(signal.SIGUSR1, file=sys.stderr, all_threads=True)


def main(argv: Sequence[str] | None = None) -> int:
    if argv is None and threading.current_thread() is threading.main_thread():
        try:
            _exit_if_stuck_after_interrupt()  # the command line itself, not a caller's main(argv)
            _stacks_on_sigusr1()
        except UsageError as exc:
            print(f"ubswarm: error: {exc}", file=sys.stderr)
            return 2
    argv = list(sys.argv[1:] if argv is None else argv)
    # Only import the chosen command's module (fast --help of one command).
    first = next((a for a in argv if not a.startswith("-")), None)
    parser = build_parser(only=first if first in COMMANDS else None)
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=[logging.WARNING, logging.INFO, logging.DEBUG][min(args.verbose, 2)],
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )
    if not getattr(args, "_module", None):
        if args.command:
            print(f"ubswarm: '{args.command}' is not available in this build yet", file=sys.stderr)
            return 2
        parser.print_help()
        return 0
    try:
        return int(args._module.run(args) or 0)
    except KeyboardInterrupt:
        print("ubswarm: interrupted", file=sys.stderr)
        return 130
    except (UbswarmError, ValueError, OSError) as exc:
        print(f"ubswarm {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
