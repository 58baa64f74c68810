"""``record`` (a robot's traffic into an MCAP file until stopped) and ``replay`` (what a
recording holds, and a plot of it): docs/recording.md."""

from __future__ import annotations

import argparse
import json
import math
import sys
import time

from omniwheel.bridge.cli.common import (
    ExitCode,
    UsageError,
    add_json,
    add_robot,
    add_wait,
    add_zenoh,
    plot_path,
    positive_float,
    load_robot,
    record_path,
    recording_file,
    robot_id,
)
from omniwheel.bridge.cli.services import client_session, session_errors

__all__ = ["register"]


@session_errors
def cmd_record(args) -> int:
    """``omniwheel record``: a robot's traffic to an MCAP file (or, ``--ros2``, a ROS 2 bag)
    until stopped."""
    from omniwheel.bridge.recording import Recorder, RecordingError

    if args.ros2:
        return _record_ros2(args)
    try:
        record_path(args.file)
    except argparse.ArgumentTypeError as exc:
        raise UsageError(str(exc), "file") from None

    def start(session, keys):
        try:
            return Recorder(session, keys, args.file, {"command": "record"})
        except RecordingError as exc:
            raise UsageError(str(exc), "file") from None

    recorder = _record(args, start, args.file)
    counts, dropped = recorder.writer.counts, recorder.writer.dropped
    if args.json:
        print(json.dumps({"file": args.file, "messages": counts, "dropped": dropped}))
    else:
        print(f"{args.file}: " + ", ".join(f"{v} {k}" for k, v in counts.items() if v)
              + (f"; dropped {dropped}" if dropped else "") if any(counts.values())
              else f"{args.file}: nothing heard from robot {args.id}")
    return ExitCode.OK


def _record(args, start, target: str):
    """Open the session, start the recorder (``start(session, keys)``), record until
    Ctrl-C, SIGTERM or ``--duration``, close both; returns the recorder."""
    from omniwheel.bridge.recording import yield_to_control
    from omniwheel.bridge.transport.net import install_shutdown
    from omniwheel.bridge.wire.keys import Keys

    stop = install_shutdown()
    yield_to_control()
    session = client_session(args, wait=args.wait, stop=stop)
    try:
        recorder = start(session, Keys(args.id, args.prefix))
        if not args.json:
            print(f"recording robot {args.id} to {target}"
                  + (f" for {args.duration:g} s" if args.duration else " until Ctrl-C"),
                  file=sys.stderr)
        deadline = time.monotonic() + args.duration if args.duration else math.inf
        while not stop.wait(0.1) and time.monotonic() < deadline:
            pass
        recorder.close()
    finally:
        session.close()
    return recorder


def _record_ros2(args) -> int:
    """``record DIR --ros2``: the robot's traffic as a ROS 2 bag (rosbag2, MCAP storage)."""
    from pathlib import Path

    from omniwheel.bridge.ros2.bag import BagError, Ros2BagRecorder

    bag = Path(args.file)
    if bag.exists():
        raise UsageError(f"{args.file}: exists (a ROS 2 bag is a new directory)", "file")
    if not bag.parent.is_dir():
        raise UsageError(f"{args.file}: no such directory {str(bag.parent)!r}", "file")
    robot = load_robot(args.robot)

    def start(session, keys):
        try:
            return Ros2BagRecorder(session, keys, bag, robot, args.ros_distro)
        except BagError as exc:
            raise UsageError(str(exc), "file") from None

    recorder = _record(args, start, f"the ROS 2 bag {args.file}")
    if args.json:
        print(json.dumps({"bag": args.file, "messages": recorder.counts,
                          "dropped": recorder.dropped}))
    else:
        print(f"{args.file}: " + ", ".join(f"{v} {k}" for k, v in recorder.counts.items())
              + (f"; dropped {recorder.dropped}" if recorder.dropped else ""))
    return ExitCode.OK


def cmd_replay(args) -> int:
    """``omniwheel replay``: a recording's summary and plots."""
    from omniwheel.bridge.recording import (
        PLOT_KEEP,
        RecordingError,
        plot_recording,
        read_recording,
    )

    try:  # streamed: what the summary needs is counted; only a plot keeps messages
        rec = read_recording(args.file, PLOT_KEEP if args.plot else {})
    except RecordingError as exc:
        raise UsageError(str(exc), "file") from None
    doc = rec.summary()
    if args.plot:
        plot_recording(rec, args.plot)
        doc["plot"] = args.plot
    damaged = ExitCode.USAGE if doc["damage"] else ExitCode.OK
    if args.json:
        print(json.dumps(doc))
        return damaged
    state = ("" if doc["complete"] else " (DAMAGED: read around what failed its check)"
             if doc["damage"] else " (cut short: no summary, read up to the cut)")
    print(f"{doc['file']}: robot {doc['robot_id']}{state}")
    for d in doc["damage"]:
        span = (f", {d['from']:.3f} to {d['to']:.3f} s" if isinstance(d.get("from"), float)
                and isinstance(d.get("to"), float) else "")
        lost = f", {d['lost']} messages lost" if d.get("lost") else ""
        print(f"  damage: {d['what']}{span}{lost}")
    for channel, count in doc["messages"].items():
        rate = doc.get(f"{channel}_rate_hz")
        print(f"  {channel:9s} {count:7d}" + (f"  {rate:6.1f} Hz over "
                                             f"{doc[f'{channel}_span_s']:.1f} s" if rate else ""))
    for run in doc["runs"]:
        print(f"  run {run['run']}: {run['state']}"
              + (f" ({run['reason']})" if run.get("reason") else "")
              + (f", RMS {1e3 * run['rms_position_error']:.2f} mm"
                 if run.get("rms_position_error") is not None else "")
              + (f", max heading {math.degrees(run['max_heading_error']):.3f} deg"
                 if run.get("max_heading_error") is not None else ""))
    if doc.get("more_runs"):
        print(f"  ... and {doc['more_runs']} more runs")
    if args.plot:
        thinned = ", ".join(f"every {k}th {c}" for c, k in doc.get("thinned", {}).items())
        print(f"  plot: {args.plot}" + (f" ({thinned})" if thinned else ""))
    return damaged


def register(sub, parser_class) -> None:
    """The record and replay commands."""
    rec = sub.add_parser("record", help="record a robot's traffic to an MCAP file until stopped",
                         description="Record a robot's states, setpoints and statuses from "
                                     "Zenoh into an MCAP file (opens in Foxglove) until "
                                     "Ctrl-C, SIGTERM or --duration. A crash leaves the file "
                                     "readable up to its last second.")
    rec.add_argument("file", metavar="FILE.mcap", help="the recording (with --ros2: the bag "
                                                       "directory to create)")
    rec.add_argument("--id", type=robot_id, default="r1", help="robot id (default r1)")
    rec.add_argument("--ros2", action="store_true",
                     help="write a ROS 2 bag (rosbag2, MCAP storage: ROS 2 topics, cdr, "
                          "ros2msg schemas) as `ros2 bag record -s mcap` does (docs/ros2.md)")
    rec.add_argument("--ros-distro", choices=("jazzy", "kilted", "humble"), default="jazzy",
                     help="with --ros2: the message definitions of this distribution")
    add_robot(rec)
    rec.add_argument("--duration", type=positive_float, metavar="S",
                     help="stop after S seconds (default: until stopped)")
    add_json(rec, "print the message counts as JSON")
    add_wait(rec)
    add_zenoh(rec)
    rec.set_defaults(func=cmd_record, role="observer")

    rp = sub.add_parser("replay", help="what a recording holds; --plot draws it",
                        description="Read an MCAP recording (also one cut short by a crash): "
                                    "message counts and rates, the runs' outcomes; --plot "
                                    "draws the path against the plan, wheel speeds against "
                                    "setpoints, currents and tracking errors.")
    rp.add_argument("file", metavar="FILE.mcap", type=recording_file, help="the recording")
    rp.add_argument("--plot", metavar="FILE.png", type=plot_path, help="draw it to FILE.png")
    add_json(rp, "print the summary as JSON")
    rp.set_defaults(func=cmd_replay)
