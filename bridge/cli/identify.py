"""``identify excite`` (plan an excitation manoeuvre from where the robot stands, track it and
record it) and ``identify FILE.mcap`` (fit the robot's parameters to a recording, write the
fitted robot file): docs/identification.md."""

from __future__ import annotations

import argparse
import json
import math
import sys
import time

from omniwheel.bridge.cli.common import (
    ExitCode,
    PlanFailure,
    RunProgress,
    UsageError,
    add_json,
    add_progress,
    add_robot,
    add_wait,
    add_zenoh,
    load_robot,
    plot_path,
    positive_float,
    record_path,
    robot_id,
    show_progress,
    wrote,
)
from omniwheel.bridge.cli.services import client_session, session_errors

__all__ = ["register"]

EXCITE_RMS = 0.05  # m: the excitation's tracking tolerance (a robot unlike its file)
EXCITE_HEADING_DEG = 15.0


def cmd_identify(args) -> int:
    """``omniwheel identify``: fit a recording (or record an excitation run to fit)."""
    if args.target == "excite":
        if not args.record:
            raise UsageError("identify excite needs --record FILE.mcap (the run to fit)",
                             "record")
        try:
            record_path(args.record)
        except argparse.ArgumentTypeError as exc:
            raise UsageError(str(exc), "record") from None
        return _excite(args)
    if args.record:
        raise UsageError("--record belongs to 'identify excite'", "record")
    if not args.out:
        raise UsageError("identify FILE.mcap needs --out FILE.toml (the fitted robot file)",
                         "out")
    return _fit(args)


@session_errors
def _excite(args) -> int:
    from omniwheel.bridge.client import latest_state, track, wait_for_services
    from omniwheel.bridge.wire.keys import Keys
    from omniwheel.bridge.transport.net import install_shutdown
    from omniwheel.bridge.recording import Recorder, RecordingError
    from omniwheel.planner import PlanError, Planner
    from omniwheel.planner.excitation import excitation

    robot = load_robot(args.robot)
    keys = Keys(args.id, args.prefix)
    stop = install_shutdown()
    session = client_session(args, wait=args.wait, stop=stop)
    bar = RunProgress("excitation run") if show_progress(args) else None
    try:
        try:
            wait_for_services(session, keys, ("plant", "mpc"), args.wait, stop)
            state = latest_state(session, keys, robot.n_wheels, timeout=10.0, at_rest=True)
            traj = _plan_excitation(robot, state, args, excitation, Planner)
            if stop.is_set():
                raise KeyboardInterrupt
            try:
                recorder = Recorder(session, keys, args.record,
                                    {"command": "identify excite",
                                     "robot_file": str(args.robot or "")})
            except RecordingError as exc:
                raise UsageError(str(exc), "record") from None
            try:
                report = track(session, keys, {}, robot.n_wheels, robot=robot,
                               on_progress=bar.update if bar else None, trajectory=traj,
                               recorder=recorder, cancel=stop,
                               tolerances={"rms_position_error": args.rms_tolerance,
                                           "max_heading_error_deg": args.heading_tolerance_deg})
            finally:
                time.sleep(0.2)  # the last states in flight
                recorder.close()
        except PlanError as err:
            raise PlanFailure(err) from None
    finally:
        if bar is not None:
            bar.close()
        session.close()
    wrote(args.record, "the excitation run's recording")
    f = report.final
    doc = {"run": report.run, "state": "cancelled" if report.cancelled else f.get("state"),
           "reason": f.get("reason", ""), "duration": traj.duration, "record": args.record,
           "rms_position_error": f.get("rms_position_error"),
           "max_heading_error": f.get("max_heading_error"),
           "states": recorder.writer.counts["state"]}
    if args.json:
        print(json.dumps(doc))
    else:
        print(f"excitation run {doc['run']}: {doc['state']}"
              + (f" ({doc['reason']})" if doc["reason"] else "")
              + f", {doc['duration']:.1f} s, {doc['states']} states recorded to {args.record}")
        if not report.cancelled:
            print(f"next: omniwheel identify {args.record} --out robot-fitted.toml")
    if report.cancelled:
        return ExitCode.INTERRUPTED
    return ExitCode.OK if report.ok else ExitCode.RUN_FAILED


def _plan_excitation(robot, state, args, excitation, Planner):
    """The excitation manoeuvre from ``state``'s pose, with a progress bar on a terminal."""
    bar = None
    if show_progress(args):
        from tqdm import tqdm

        bar = tqdm(desc="planning the excitation", unit="segment")

    def progress(done, total):
        if bar is not None:
            bar.total = total
            bar.n = done
            bar.refresh()

    try:
        return excitation(Planner(robot), start_pose=state.pose, reach=args.reach,
                          progress=progress)
    finally:
        if bar is not None:
            bar.close()


def _fit(args) -> int:
    from omniwheel.bridge.recording import Keep, RecordingError, read_recording
    from omniwheel.plant.identification import (
        FIT_RUN,
        MAX_FIT_STATES,
        IdentificationError,
        Measurements,
        identify,
    )
    from omniwheel.plant.robot import robot_to_toml

    robot = load_robot(args.robot)
    try:  # streamed, at most MAX_FIT_STATES kept: the fit's memory is bounded
        rec = read_recording(args.target, {"state": Keep(MAX_FIT_STATES, FIT_RUN)})
        data = Measurements.from_states(rec.states())
    except RecordingError as exc:
        raise UsageError(str(exc), "file") from None
    if rec.thinned:
        print(f"{args.target}: {rec.count('state')} states, over the {MAX_FIT_STATES} one fit "
              f"takes: fitting {len(data.t)} of them, every {rec.thinned['state']}th run of "
              f"{FIT_RUN} consecutive states", file=sys.stderr)
    if data.wheel_speed.shape[1] != robot.n_wheels:
        raise UsageError(f"{args.target} holds {data.wheel_speed.shape[1]}-wheel states; the "
                         f"robot file has {robot.n_wheels} wheels", "robot")
    t0 = time.perf_counter()
    try:
        fit = identify(robot, data, per_wheel=not args.common, fix_radius=args.fix_radius,
                       fix_body=args.fix_body)
    except IdentificationError as exc:
        raise UsageError(str(exc), "file") from None
    elapsed = time.perf_counter() - t0
    lines = [f"fitted by omniwheel identify from {args.target}",
             f"({fit.samples} states over {fit.duration:.1f} s; robot file: "
             f"{args.robot or 'the paper robot'})"]
    for e in fit.estimates.values():
        lines.append(f"  {e.name} = {e.value:.6g} +- {e.ci95:.2g} (95 %), file {e.nominal:.6g}")
    if not args.common:
        lines.append("each wheel's torque constant and friction are in its [wheels.drive]; "
                     "[motor] and [realism] hold their means")
    try:
        with open(args.out, "w") as f:
            f.write(robot_to_toml(fit.robot, "\n".join(lines)) + "\n")
    except OSError as exc:
        raise UsageError(f"cannot write {args.out}: {exc.strerror}", "out") from None
    if args.plot:
        from omniwheel.plant.plots import plot_identification

        plot_identification(fit, args.plot)
    doc = {"file": args.target, "out": args.out, "samples": fit.samples,
           "duration": fit.duration, "iterations": fit.iterations, "fit_time": elapsed,
           "estimates": fit.table(), "notes": fit.notes,
           "residual_rms": {k: v.tolist() for k, v in fit.residual_rms.items()}}
    if args.plot:
        doc["plot"] = args.plot
    if args.json:
        print(json.dumps(doc))
        return ExitCode.OK
    print(f"{args.target}: {fit.samples} states over {fit.duration:.1f} s, fitted in "
          f"{elapsed:.1f} s ({fit.iterations} iterations)")
    width = max(len(e.name) for e in fit.estimates.values())
    for e in fit.estimates.values():
        change = e.relative_change
        print(f"  {e.name:{width}s} {e.value:11.5g} +- {e.ci95:8.2g} {e.unit:10s} "
              f"file {e.nominal:<10.5g}" + (f" ({100 * change:+.1f} %)"
                                           if math.isfinite(change) else ""))
    print("  residual RMS: wheel speeds "
          + ", ".join(f"{v:.3f}" for v in fit.residual_rms["kinematic"]) + " rad/s; velocity "
          + ", ".join(f"{v:.2e}" for v in fit.residual_rms["dynamic"]) + " (m/s, m/s, rad/s)")
    print(f"  fitted robot: {args.out}" + (f"; plot: {args.plot}" if args.plot else ""))
    return ExitCode.OK


def register(sub, parser_class) -> None:
    """The ``identify`` command."""
    ident = sub.add_parser(
        "identify", help="fit the robot's parameters to a recording (or record an excitation)",
        description="identify excite --record FILE.mcap: plan an excitation manoeuvre from "
                    "where the robot stands (at rest), track it over Zenoh and record it. "
                    "identify FILE.mcap --out FILE.toml: fit rotor inertia, torque constants, "
                    "friction, wheel radii and the platform's mass and inertia to a recording "
                    "(docs/identification.md) and write the fitted robot file.")
    ident.add_argument("target", metavar="excite|FILE.mcap",
                       help="'excite' to record an excitation run, or a recording to fit")
    add_robot(ident)
    ident.add_argument("--out", metavar="FILE.toml", help="the fitted robot file to write")
    ident.add_argument("--plot", metavar="FILE.png", type=plot_path,
                       help="measured against predicted wheel speeds and velocities")
    ident.add_argument("--common", action="store_true",
                       help="one torque constant and friction for all wheels (default: one "
                            "per wheel)")
    ident.add_argument("--fix-radius", action="store_true",
                       help="keep the file's wheel radii (velocities from odometry carry "
                            "nothing on them)")
    ident.add_argument("--fix-body", action="store_true",
                       help="keep the file's platform mass and inertia (a robot weighed) and "
                            "fit the torque constants' scale instead (default: the wheels' mean "
                            "torque constant is the file's, the platform is fitted)")
    ident.add_argument("--record", metavar="FILE.mcap",
                       help="excite: the recording to write")
    ident.add_argument("--id", type=robot_id, default="r1", help="excite: robot id (default r1)")
    ident.add_argument("--reach", type=positive_float, default=0.6, metavar="M",
                       help="excite: how far from its start the robot goes [m] (default 0.6)")
    ident.add_argument("--rms-tolerance", type=positive_float, default=EXCITE_RMS, metavar="M",
                       help=f"excite: RMS position error the run may have and be done [m] "
                            f"(default {EXCITE_RMS}: a robot unlike its file tracks worse)")
    ident.add_argument("--heading-tolerance-deg", type=positive_float,
                       default=EXCITE_HEADING_DEG, metavar="DEG",
                       help=f"excite: max heading error [deg] (default {EXCITE_HEADING_DEG})")
    add_progress(ident)
    add_json(ident, "print the result as JSON")
    add_wait(ident)
    add_zenoh(ident)
    ident.set_defaults(func=cmd_identify, role="operator")
