"""The commands a robot's user runs against the services: ``track`` (plan and track one
request over Zenoh) and ``demo`` (everything on this machine, the showcase)."""

from __future__ import annotations

import contextlib
import json
import math
import sys
import time

from omniwheel.bridge.cli.common import (
    CliError,
    ExitCode,
    PlanFailure,
    RunProgress,
    Unavailable,
    UsageError,
    add_json,
    add_progress,
    add_robot,
    add_wait,
    add_zenoh,
    load_robot,
    plot_path,
    positive_float,
    read_request_argument,
    record_path,
    robot_id,
    show_progress,
    wrote,
)
from omniwheel.bridge.cli.services import client_session, session_errors

__all__ = ["register"]


def parse_track_request(text: str) -> dict:
    """REQUEST of ``track`` as a PlanRequest object, validated before anything connects
    (a missing ``start`` is filled in later from the robot's state)."""
    from omniwheel.planner import PlanError, parse_request

    try:
        request = json.loads(text)
    except json.JSONDecodeError as exc:
        raise PlanFailure(PlanError("invalid_request", f"malformed JSON: {exc}")) from None
    try:
        parse_request(request)
    except PlanError as err:
        raise PlanFailure(err) from None
    return request


def run_line(report) -> str:
    """One line on a finished run for a reader: id, outcome, duration and errors."""
    f = report.final
    state = "cancelled" if report.cancelled else f.get("state")
    reason = "" if report.cancelled else f.get("reason", "")
    rms, head = f.get("rms_position_error"), f.get("max_heading_error")
    return (f"run {report.run}: {state}" + (f" ({reason})" if reason else "")
            + f", {report.trajectory.duration:.2f} s planned, RMS position error "
              f"{1e3 * (rms or 0):.2f} mm, max heading error {math.degrees(head or 0):.3f} deg"
            + ("" if not report.cancelled else "; the robot is at rest" if report.at_rest
               else "; the robot was NOT seen at rest after it: check it"))


@session_errors
def cmd_track(args) -> int:
    """``omniwheel track``: plan from the robot's state, have it tracked, follow it to the
    end."""
    from omniwheel.bridge.client import WrongRobot, start_detached, track, wait_for_services
    from omniwheel.bridge.wire.keys import Keys
    from omniwheel.bridge.transport.net import install_shutdown
    from omniwheel.planner import PlanError

    robot = load_robot(args.robot)
    request = parse_track_request(read_request_argument(args.request))
    if args.detach and (args.record or args.plot):
        raise UsageError("--detach starts a run and leaves: it cannot --record or --plot it",
                         "detach")
    tolerances = {"rms_position_error": args.rms_tolerance,
                  "max_heading_error_deg": args.heading_tolerance_deg}
    stop = install_shutdown()
    session = client_session(args, wait=args.wait, stop=stop)
    keys = Keys(args.id, args.prefix)
    recorder = None
    bar = RunProgress(f"run on {args.id}") if show_progress(args) else None
    try:
        wait_for_services(session, keys, ("plant", "mpc", "planner"), args.wait, stop)
        if args.detach:
            reply, traj = start_detached(session, keys, request, robot.n_wheels, tolerances)
            lasts = float(reply.get("duration") or traj.duration)  # with its tail to rest
            doc = {"run": reply["run"], "state": "tracking", "detached": True,
                   "duration": lasts}
            print(json.dumps(doc) if args.json else
                  f"run {reply['run']} started, detached ({lasts:.2f} s): it goes on "
                  f"without this client; stop it with `omniwheel cancel --id {args.id}`")
            return ExitCode.OK
        if args.record:
            recorder = _recorder(session, keys, args.record, request)
        report = track(session, keys, request, robot.n_wheels, robot=robot,
                       on_progress=bar.update if bar else None, tolerances=tolerances,
                       recorder=recorder, cancel=stop)
    except PlanError as err:
        raise PlanFailure(err) from None
    except WrongRobot as exc:
        raise CliError(str(exc), ExitCode.USAGE, "invalid_robot", "robot") from None
    finally:
        if bar is not None:
            bar.close()
        if recorder is not None:
            time.sleep(0.2)  # the run's last setpoints and states, still in flight
            recorder.close()
        session.close()
    if recorder is not None:
        wrote(args.record, "the run's recording")
    if args.plot:
        from omniwheel.bridge.demo import plot_runs

        plot_runs(robot, [(_title(request), request, report)], args.plot)
        wrote(args.plot, "plan, path and errors")
    _print_outcome(args, report)
    if report.cancelled:
        return ExitCode.INTERRUPTED
    return ExitCode.OK if report.ok else ExitCode.RUN_FAILED


def _recorder(session, keys, path: str, request: dict):
    from omniwheel.bridge.recording import Recorder, RecordingError, yield_to_control

    yield_to_control()
    try:
        return Recorder(session, keys, path, {"command": "track",
                                              "request": json.dumps(request)})
    except RecordingError as exc:
        raise UsageError(str(exc), "record") from None


def _print_outcome(args, report) -> None:
    f = report.final
    if args.json:
        doc = f if report.cancelled else {
            "run": report.run, "state": f.get("state"), "reason": f.get("reason", ""),
            "duration": report.duration,
            "rms_position_error": f.get("rms_position_error"),
            "max_heading_error": f.get("max_heading_error")}
        print(json.dumps(doc))
    else:
        print(run_line(report))


def _title(request: dict) -> str:
    """A plot title naming the manoeuvre of ``request``."""
    from omniwheel.planner.plots import describe
    from omniwheel.planner.request import parse_request

    return describe(parse_request(request))


@session_errors
def cmd_cancel(args) -> int:
    """``omniwheel cancel``: stop the robot's active run (or the one named)."""
    from omniwheel.bridge.client import cancel_run, wait_for_services
    from omniwheel.bridge.wire.keys import Keys
    from omniwheel.planner import PlanError

    session = client_session(args, wait=args.wait)
    keys = Keys(args.id, args.prefix)
    try:
        wait_for_services(session, keys, ("mpc",), args.wait)
        reply = cancel_run(session, keys, args.run)
    except PlanError as err:
        raise PlanFailure(err) from None
    finally:
        session.close()
    if args.json:
        print(json.dumps(reply))
    elif reply.get("run"):
        print(f"run {reply['run']} on {args.id}: cancelled, the wheels brought to rest")
    else:
        print(f"no run on {args.id} to cancel" + (f" (run {args.run} is not the active one)"
                                                  if args.run else "; the wheels told to rest"))
    return ExitCode.OK


def cmd_demo(args) -> int:
    """``omniwheel demo``: the whole system on this machine, one manoeuvre tracked."""
    from omniwheel.bridge.demo import run_demo
    from omniwheel.bridge.transport.net import install_shutdown

    robot = load_robot(args.robot)
    stop = install_shutdown()
    progress = RunProgress if show_progress(args) else None
    human = contextlib.redirect_stdout(sys.stderr) if args.json else contextlib.nullcontext()
    with human:  # with --json, stdout carries the JSON alone
        try:
            results = run_demo(robot, out=args.out, progress=progress,
                               robot_file=args.robot, secure=args.secure, stop=stop)
        except ValueError as exc:  # a deployment that cannot be used
            raise UsageError(str(exc)) from None
        except RuntimeError as exc:  # the services did not come up
            raise Unavailable(str(exc)) from None
    if args.json:
        print(json.dumps(results))
    return ExitCode.OK if all(r["state"] == "done" for r in results) else ExitCode.RUN_FAILED


def register(sub, parser_class) -> None:
    """The client commands (track, cancel, demo)."""
    tr = sub.add_parser("track", help="plan and track a request over Zenoh, with a progress bar",
                        description="Plan and track a request on a robot over Zenoh: a "
                                    "TrackRequest to the robot's MPC, its status followed to "
                                    "the end. Exit 0 when the run is done, 1 when it is not.")
    tr.add_argument("request", metavar="REQUEST",
                    help="a PlanRequest: a JSON file, - for stdin, or inline JSON")
    add_robot(tr)
    tr.add_argument("--id", type=robot_id, default="r1", help="robot id (default r1)")
    tr.add_argument("--plot", metavar="FILE.png", type=plot_path,
                    help="plot the plan, the robot's path and the errors over time")
    add_progress(tr)
    add_json(tr, "print the result as JSON (an error: the protocol's error object)")
    tr.add_argument("--record", metavar="FILE.mcap", type=record_path,
                    help="record the run (plan, setpoints, states, status) to an MCAP file "
                         "(docs/recording.md)")
    tr.add_argument("--rms-tolerance", type=positive_float, metavar="M", default=0.01,
                    help="RMS position error a run may have and still be done [m] "
                         "(default 0.01)")
    tr.add_argument("--heading-tolerance-deg", type=positive_float, metavar="DEG",
                    default=0.5, help="max heading error a run may have and still be done "
                                      "[deg] (default 0.5)")
    tr.add_argument("--detach", action="store_true",
                    help="start the run and leave: it goes on without this client (stop it "
                         "with `omniwheel cancel`); without it, the run ends when this client "
                         "does (Ctrl-C cancels it)")
    add_wait(tr)
    add_zenoh(tr)
    tr.set_defaults(func=cmd_track, role="operator")

    cn = sub.add_parser("cancel", help="cancel a robot's run (wheels to rest)",
                        description="Cancel the run a robot's MPC is tracking (a detached "
                                    "one, say): the wheels are brought to rest.")
    cn.add_argument("--id", type=robot_id, default="r1", help="robot id (default r1)")
    cn.add_argument("--run", metavar="RUN", help="cancel only this run (its id)")
    add_json(cn, "print the MPC's reply as JSON")
    add_wait(cn)
    add_zenoh(cn)
    cn.set_defaults(func=cmd_cancel, role="operator")

    demo = sub.add_parser("demo", help="the showcase: everything on one machine, < 1 min",
                          description="The showcase: router, plant, planner and MPC on this "
                                      "machine, a circle with rotation and a slalom planned "
                                      "and tracked, one plot. Exit 0 when both runs are done.")
    add_robot(demo)
    demo.add_argument("--out", metavar="FILE.png", type=plot_path, default="demo.png",
                      help="the plot (default ./demo.png)")
    add_progress(demo)
    add_json(demo, "print each run's result as JSON")
    demo.add_argument("--secure", metavar="DIR",
                      help="run secured with this deployment (written for r1 if DIR holds "
                           "none yet; docs/security.md)")
    demo.set_defaults(func=cmd_demo)
