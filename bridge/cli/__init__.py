"""The ``omniwheel`` command line: one module per group of commands, shared options in
:mod:`omniwheel.bridge.cli.common`.

Every command takes ``--json`` for machine-readable output with documented, stable keys
(docs/cli.md). A user's mistake (a bad argument, robot file, request, port or router) is one
line on stderr naming the cause, or with ``--json`` the protocol's error object on stdout,
never a traceback; the exit status says which kind (:class:`ExitCode`). Heavy imports happen
inside the commands: ``--help``, ``--version`` and the in-process commands never load Zenoh.
"""

from __future__ import annotations

import json
import logging
import os
import sys
from typing import Sequence

from omniwheel.bridge.cli import (
    client,
    identify,
    inprocess,
    recording,
    secure,
    services,
)
from omniwheel.bridge.cli.common import CliError, CliParser, ExitCode

__all__ = ["ExitCode", "build_parser", "forget_interrupt", "main"]

log = logging.getLogger("omniwheel")

DESCRIPTION = """\
Optimal trajectories and MPC for omniwheel mobile robots (Kilin et al. 2017, eq. 5).

Start everything on this machine and watch two manoeuvres:  omniwheel demo
Plan in-process:  omniwheel plan '{"task": {"type": "pose", "goal": [1, 0.5, 0]}}'
"""

EPILOG = """\
exit status:
  0    success (a run: done within its tolerances)
  1    a run ended but is not done: degraded, aborted or cancelled
  2    usage: a bad argument, robot file or request
  3    the request is valid but infeasible, or the solver failed
  4    a router, service, port or device could not be reached or opened
  130  interrupted (Ctrl-C)
  141  stdout closed early (a pipe)

docs/cli.md describes every command and its JSON keys.
"""


def _version() -> str:
    from omniwheel import __version__

    return __version__


def build_parser() -> CliParser:
    """The ``omniwheel`` command's parser, every group of commands registered."""
    import argparse

    parser = CliParser(prog="omniwheel", description=DESCRIPTION, epilog=EPILOG,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--version", action="version", version=f"omniwheel {_version()}",
                        help="print the version and exit")
    parser.add_argument("-v", "--verbose", action="count", default=0,
                        help="more log output on stderr (-v: info, -vv: debug)")
    parser.add_argument("-q", "--quiet", action="count", default=0,
                        help="less output on stderr: errors only")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND",
                                parser_class=CliParser)
    inprocess.register(sub, CliParser)
    services.register(sub, CliParser)
    client.register(sub, CliParser)
    recording.register(sub, CliParser)
    identify.register(sub, CliParser)
    secure.register(sub, CliParser)
    return parser


def _configure_logging(verbose: int, quiet: int) -> None:
    """Warnings by default; each -v one level more (info, debug), -q errors only."""
    level = max(logging.DEBUG, min(logging.WARNING - 10 * verbose + 10 * quiet, logging.ERROR))
    root = logging.getLogger()
    if not root.handlers:
        handler = logging.StreamHandler(sys.stderr)
        handler.setFormatter(logging.Formatter("omniwheel: %(levelname)s: %(name)s: %(message)s"))
        root.addHandler(handler)
    root.setLevel(level)


def _fail(err: CliError, as_json: bool) -> int:
    if as_json:
        sys.stdout.write(json.dumps(err.to_json()) + "\n")
    else:
        print(f"omniwheel: error: {err}", file=sys.stderr)
    return err.exit_code


def forget_interrupt(status: int) -> int:
    """``status``, with CPython's memory of an interrupt this process handled cleared.

    CPython (3.11, ``Python/pythonrun.c``) notes a KeyboardInterrupt that escapes code run by
    ``exec`` of a string (as a dataclass's generated methods are, while a module imports),
    and under ``python -m`` ends the process by SIGINT at exit even after the interrupt was
    caught and answered with status 130 (measured: a Ctrl-C 1 s into ``omniwheel up`` on a
    fresh clone printed its line and ended by signal 2). Running one string clears the note."""
    exec("pass")
    return status


def main(argv: Sequence[str] | None = None) -> int:
    """Run the ``omniwheel`` command line; returns its exit status (docs/cli.md). A Ctrl-C
    at any moment, even while the libraries still load, ends it with status 130 and one
    line."""
    try:
        return _main(argv)
    except KeyboardInterrupt:
        print("omniwheel: interrupted", file=sys.stderr)
        return ExitCode.INTERRUPTED


def _main(argv: Sequence[str] | None) -> int:
    from omniwheel.plant.lifetime import die_with_parent_from_environment

    die_with_parent_from_environment()  # a service of `omniwheel up` ends with it
    parser = build_parser()
    args = parser.parse_args(argv)
    _configure_logging(args.verbose, args.quiet)
    if getattr(args, "control_loop", False):
        # before numpy loads: a control loop's matrices are small, and a BLAS call that
        # waits for a worker thread on a busy core is as late as that thread (measured under
        # load: ticks skipped, BENCHMARKS.md); set the variable to override
        os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
        os.environ.setdefault("OMP_NUM_THREADS", "1")
    from omniwheel.plant.robot import RobotFileError

    as_json = bool(getattr(args, "json", False))
    try:
        return int(args.func(args))
    except RobotFileError as exc:
        return _fail(CliError(str(exc), ExitCode.USAGE, "invalid_robot", exc.field), as_json)
    except CliError as exc:
        return _fail(exc, as_json)
    except KeyboardInterrupt:
        if not as_json:
            print("omniwheel: interrupted", file=sys.stderr)
        return ExitCode.INTERRUPTED
    except BrokenPipeError:
        # the reader went away (``| head``): say nothing more, and keep Python's own flush
        # at exit from failing again on the closed pipe
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return ExitCode.BROKEN_PIPE


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
