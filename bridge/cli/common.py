"""What every command shares: exit codes, the one-line error, JSON output, argument types and
the option groups (robot file, JSON, progress, Zenoh session). Nothing here imports Zenoh,
NumPy or CasADi: building the parser stays cheap."""

from __future__ import annotations

import argparse
import enum
import json
import math
import os
import sys
from pathlib import Path
from typing import Any, NoReturn

from omniwheel.bridge.wire.keys import DEFAULT_PREFIX, Keys, default_endpoint
from omniwheel.plant.errors import OmniwheelError

__all__ = ["CliError", "ExitCode", "UsageError", "CliParser", "RunProgress", "add_json",
           "add_progress", "add_robot", "add_wait", "add_zenoh", "emit", "load_robot",
           "non_negative_float", "plot_path", "positive_float", "positive_int", "rate_factor",
           "read_request_argument", "record_path", "recording_file", "robot_id", "seed",
           "show_progress", "wrote"]


class ExitCode(enum.IntEnum):
    """The exit status of every command (docs/cli.md)."""

    OK = 0
    #: a run that ended, but not ``done``: degraded (tolerances missed), aborted, cancelled
    RUN_FAILED = 1
    #: a bad argument, robot file or request (the command did nothing)
    USAGE = 2
    #: the request is valid but no trajectory exists for it, or the solver failed
    INFEASIBLE = 3
    #: a router, service, port or device could not be reached or opened
    UNAVAILABLE = 4
    INTERRUPTED = 130
    #: stdout was closed early (``| head``)
    BROKEN_PIPE = 141


class CliError(OmniwheelError):
    """A failure a user can act on: printed as one line (or as the protocol's error object
    with ``--json``), no traceback. ``code`` is the error object's code."""

    def __init__(self, message: str, exit_code: ExitCode, code: str, field: str | None = None):
        super().__init__(message)
        self.exit_code = exit_code
        self.code = code
        self.field = field

    def to_json(self) -> dict:
        """The failure as the protocol's error object (``--json``)."""
        err: dict[str, Any] = {"code": self.code, "message": str(self)}
        if self.field:
            err["field"] = self.field
        return {"error": err}


class UsageError(CliError):
    """A bad argument or file: exit status 2."""

    def __init__(self, message: str, field: str | None = None):
        super().__init__(message, ExitCode.USAGE, "invalid_argument", field)


class Unavailable(CliError):
    """A router, service, port or device that cannot be reached or opened: exit status 4."""

    def __init__(self, message: str):
        super().__init__(message, ExitCode.UNAVAILABLE, "unavailable")


class CliParser(argparse.ArgumentParser):
    """One line on a bad argument, exit status 2, and the usage only when asked."""

    def error(self, message: str) -> NoReturn:
        """A usage error: one line naming it, exit status 2."""
        self.exit(ExitCode.USAGE, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def wrote(path, what: str = "") -> None:
    """Say where a command wrote a file (stderr: stdout may carry JSON)."""
    print(f"omniwheel: wrote {path}" + (f" ({what})" if what else ""), file=sys.stderr,
          flush=True)


def emit(obj, as_json: bool, text: str) -> None:
    """Print ``obj`` as JSON or ``text`` for a person."""
    if as_json:
        json.dump(obj, sys.stdout, indent=2, allow_nan=False)
        sys.stdout.write("\n")
    else:
        sys.stdout.write(text.rstrip("\n") + "\n")


def load_robot(path):
    """The robot file at ``path`` (the paper's prototype when None)."""
    from omniwheel.plant.robot import load_robot as load

    return load(path)


def read_request_argument(text: str) -> str:
    """REQUEST as given on the command line: ``-`` (stdin), inline JSON, or a file path."""
    if text == "-":
        return sys.stdin.read()
    if text.lstrip().startswith("{"):
        return text
    try:
        with open(text, encoding="utf-8") as f:
            return f.read()
    except OSError as exc:
        raise UsageError(f"cannot read request file {text!r}: {exc.strerror}") from None


# ----------------------------------------------------------------------------- types


def _integer_at_least(minimum: int, what: str):
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            value = None
        if value is None or value < minimum:
            raise argparse.ArgumentTypeError(f"must be a {what} integer, got {text!r}")
        return value
    return parse


positive_int = _integer_at_least(1, "positive")
seed = _integer_at_least(0, "non-negative")


def positive_float(text: str) -> float:
    """An argument that must be a positive finite number."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}") from None
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
    return value


rate_factor = positive_float


def ros_domain(text: str) -> int:
    """A ROS 2 domain id: an integer in 0..232 (the range ROS 2 allows)."""
    value = _integer_at_least(0, "non-negative")(text)
    if value > 232:
        raise argparse.ArgumentTypeError(f"a ROS 2 domain id is 0..232, got {text!r}")
    return value


def robot_id(text: str) -> str:
    """An argument that must be a robot id (a key chunk, docs/protocol.md)."""
    try:
        Keys(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return text


def baud(text: str) -> int:
    """An argument that must be a serial baud rate."""
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value <= 0:
        raise argparse.ArgumentTypeError(f"must be a positive baud rate, got {text!r}")
    return value


def niceness(text: str) -> int | None:
    """An argument that must be a niceness in -20..19, or 'off' (None: leave it)."""
    if text == "off":
        return None
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"takes an integer -20..19 or 'off', got "
                                         f"{text!r}") from None
    if not -20 <= value <= 19:
        raise argparse.ArgumentTypeError(f"takes an integer -20..19 or 'off', got {value}")
    return value


#: what matplotlib writes (its Agg canvas), without importing it to build the parser
PLOT_FORMATS = ("png", "pdf", "svg", "svgz", "eps", "ps", "jpg", "jpeg", "tif", "tiff", "webp",
                "pgf", "raw", "rgba")


def plot_path(text: str) -> str:
    """A plot file: a known image extension in a directory that exists and can be written,
    checked before any work is done."""
    path = Path(text)
    ext = path.suffix.lower().lstrip(".")
    if ext not in PLOT_FORMATS:
        raise argparse.ArgumentTypeError(
            f"{text!r}: unknown image type {('.' + ext) if ext else '(no extension)'}; "
            f"use one of .{', .'.join(PLOT_FORMATS[:4])}, ...")
    folder = path.parent if str(path.parent) else Path(".")
    if not folder.is_dir():
        raise argparse.ArgumentTypeError(f"{text!r}: no such directory {str(folder)!r}")
    if not os.access(folder, os.W_OK) or (path.exists() and not os.access(path, os.W_OK)):
        raise argparse.ArgumentTypeError(f"{text!r}: not writable")
    if path.is_dir():
        raise argparse.ArgumentTypeError(f"{text!r} is a directory")
    return text


def record_path(text: str) -> str:
    """A recording to write: ``.mcap`` in a directory that exists and can be written."""
    path = Path(text)
    if path.suffix.lower() != ".mcap":
        raise argparse.ArgumentTypeError(f"{text!r}: a recording is an .mcap file")
    folder = path.parent if str(path.parent) else Path(".")
    if not folder.is_dir():
        raise argparse.ArgumentTypeError(f"{text!r}: no such directory {str(folder)!r}")
    if path.is_dir():
        raise argparse.ArgumentTypeError(f"{text!r} is a directory")
    if not os.access(folder, os.W_OK) or (path.exists() and not os.access(path, os.W_OK)):
        raise argparse.ArgumentTypeError(f"{text!r}: not writable")
    return text


def recording_file(text: str) -> str:
    """A recording to read: a file that exists."""
    path = Path(text)
    if not path.is_file():
        raise argparse.ArgumentTypeError(f"{text!r}: no such file")
    return text


def existing_directory(text: str) -> str:
    """An argument that must be an existing, writable directory."""
    if not Path(text).is_dir():
        raise argparse.ArgumentTypeError(f"{text!r}: no such directory")
    if not os.access(text, os.W_OK):
        raise argparse.ArgumentTypeError(f"{text!r}: not writable")
    return text


# ----------------------------------------------------------------------------- option groups


def add_robot(p: argparse.ArgumentParser) -> None:
    """``--robot FILE``."""
    p.add_argument("--robot", metavar="FILE", help="robot TOML file (default: the paper's "
                                                   "prototype, docs/robot-file.md)")


def add_json(p: argparse.ArgumentParser, what: str = "print JSON (keys: docs/cli.md); "
                                                    "errors too, as the protocol's error "
                                                    "object") -> None:
    """``--json``: machine-readable output."""
    p.add_argument("--json", action="store_true", help=what)


def add_progress(p: argparse.ArgumentParser) -> None:
    """``--no-progress``."""
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")


def add_zenoh(parser: argparse.ArgumentParser) -> None:
    """The Zenoh options (--connect, --listen, --zenoh-config, --prefix, --secure,
    --insecure), made a SessionConfig by :func:`session_config`."""
    g = parser.add_argument_group("zenoh")
    g.add_argument("--connect", metavar="ENDPOINT", action="append", default=[],
                   help=f"endpoint to connect to (repeatable; default {default_endpoint()}, "
                        "or $OMNIWHEEL_ENDPOINT)")
    g.add_argument("--listen", metavar="ENDPOINT", action="append", default=[],
                   help="endpoint to listen on (repeatable)")
    g.add_argument("--zenoh-config", metavar="FILE.json5",
                   help="a zenoh configuration file, taken as it is")
    g.add_argument("--prefix", default=DEFAULT_PREFIX, help="key prefix (default omniwheel)")
    g.add_argument("--secure", metavar="DIR",
                   help="open the session with this process' credentials from a deployment "
                        "written by `omniwheel secure init DIR` (docs/security.md)")
    g.add_argument("--insecure", action="store_true",
                   help="allow listening on a non-loopback address without --secure (anyone "
                        "who reaches it can drive the robots)")


def session_config(args, mode: str = "peer"):
    """The :class:`bridge.transport.config.SessionConfig` of a command's Zenoh options (``add_zenoh``),
    checked here in the command line's words: the options that exclude each other, a
    listener beyond loopback without ``--secure`` or ``--insecure``, and, with ``--secure``,
    ``--prefix`` and ``--id`` against the deployment. ``mode``: the session the command
    opens (``router``, ``peer`` or ``client``)."""
    from omniwheel.bridge.transport.config import SessionConfig
    from omniwheel.bridge.transport.net import session_conf

    secure = getattr(args, "secure", None)
    if secure and args.zenoh_config:
        raise UsageError("--secure and --zenoh-config exclude each other: the deployment "
                         "directory holds the whole configuration")
    if secure and args.listen and mode != "router":
        raise UsageError("--listen is the router's: a secured process connects to the "
                         "router as a client (give --connect)")
    robot = getattr(args, "id", None)
    if isinstance(robot, list):
        robot = robot[0] if robot else "r1"
    cfg = SessionConfig(tuple(args.connect), tuple(args.listen), args.zenoh_config, secure,
                        bool(getattr(args, "insecure", False)), args.prefix,
                        getattr(args, "role", None) or "observer",
                        None if robot == "*" else robot)
    if secure and mode != "router":
        from omniwheel.bridge.deployment.access import load_deployment

        wrong = load_deployment(secure).mismatch(cfg.prefix, cfg.robot)
        if wrong is not None:
            which, value, why = wrong
            raise UsageError(f"--{'id' if which == 'robot' else which} {value}: {why}")
    elif not secure:
        refuse_exposure(session_conf(cfg, mode, check=False), mode, cfg.insecure)
    return cfg


def refuse_exposure(conf, mode: str, insecure: bool) -> None:
    """A listener other machines reach, without ``--secure`` or ``--insecure``: a usage
    error naming both."""
    from omniwheel.bridge.transport.net import exposed_endpoints

    exposed = exposed_endpoints(conf, mode)
    if exposed and not insecure:
        raise UsageError(f"listening on {exposed[0]} would let anyone who reaches it drive "
                         "the robots: add --secure DIR (`omniwheel secure init`, "
                         "docs/security.md), or --insecure to allow it unprotected")


def add_nice(p: argparse.ArgumentParser) -> None:
    """A control loop: its niceness, and one BLAS thread (set in ``main``)."""
    p.set_defaults(control_loop=True)
    p.add_argument("--nice", type=niceness, default=-10, metavar="N",
                   help="niceness of this control process (default -10: ahead of other work "
                        "on a busy machine; needs root or CAP_SYS_NICE, else a warning; 'off' "
                        "leaves it)")


#: PlanError codes (docs/protocol.md) -> exit status
_PLAN_EXIT = {"invalid_request": ExitCode.USAGE, "infeasible": ExitCode.INFEASIBLE,
              "solver_failed": ExitCode.INFEASIBLE, "busy": ExitCode.UNAVAILABLE,
              "timeout": ExitCode.UNAVAILABLE}


class PlanFailure(CliError):
    """A PlanError as a command's failure: with ``--json`` the protocol's error object, kept
    exactly; else a sentence naming the field and the kind (``invalid_request``, ...)."""

    def __init__(self, err):
        where = f"{err.field}: " if err.field and not err.message.startswith(err.field) else ""
        super().__init__(f"{where}{err.message} ({err.code})",
                         _PLAN_EXIT.get(err.code, ExitCode.USAGE), err.code, err.field)
        self.document = err.to_json()

    def to_json(self) -> dict:
        """The PlanError's own error object, exactly."""
        return self.document


def add_wait(p: argparse.ArgumentParser) -> None:
    """``--wait S``: how long a client waits for the router and the services it needs."""
    p.add_argument("--wait", type=non_negative_float, default=30.0, metavar="S",
                   help="wait up to S seconds for the router and the services this command "
                        "needs (default 30; 0: fail at once)")


def non_negative_float(text: str) -> float:
    """An argument that is a finite number >= 0."""
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not (math.isfinite(value) and value >= 0):
        raise argparse.ArgumentTypeError(f"expected a number >= 0, got {text!r}")
    return value


def show_progress(args) -> bool:
    """Whether a command draws a progress bar: on a terminal only (a log file gets none),
    and not with ``--no-progress``."""
    return not getattr(args, "no_progress", False) and sys.stderr.isatty()


class RunProgress:
    """A progress bar on stderr over a run's ``total`` seconds (tqdm), fed by
    ``update(t, total)``: the ``on_progress`` of :func:`bridge.client.track`."""

    def __init__(self, desc: str):
        from tqdm import tqdm

        self._tqdm = tqdm
        self.desc = desc
        self.bar: Any = None

    def update(self, t: float, total: float) -> None:
        """Show the run at ``t`` of ``total`` s."""
        if self.bar is None:
            self.bar = self._tqdm(total=round(total, 2), desc=self.desc, unit="s",
                                  bar_format="{l_bar}{bar}| {n:.2f}/{total:.2f} s [{elapsed}]")
        self.bar.n = min(round(t, 2), self.bar.total)
        self.bar.refresh()

    def close(self, complete: bool = False) -> None:
        """Close the bar (``complete``: filled to the end first)."""
        if self.bar is not None:
            if complete:
                self.bar.n = self.bar.total
                self.bar.refresh()
            self.bar.close()
