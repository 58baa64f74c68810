"""``omniwheel demo``: the whole system on one machine, over Zenoh, in under a minute.

Starts a router, the plant (realistic preset), the planner and the MPC as child processes on a
free loopback port, then, as a client over Zenoh: plans and tracks the paper's circle with
rotation (V = 1 m/s, R = 0.65 m), then a slalom between three posts with a half turn (in 5 s
at least copper loss: smooth torques a PID-driven robot can follow, where a minimum-time
slalom at the torque limit cannot be tracked to the MPC's goals); prints the tracking
metrics, writes a plot, shuts everything down.
"""

from __future__ import annotations

import math
import socket
import threading
import time
from typing import Any, Callable

import numpy as np

from omniwheel.planner import PlanError

__all__ = ["SHOWCASE", "free_endpoint", "plot_runs", "run_demo"]

SHOWCASE: list[tuple[str, dict]] = [
    ("circle with rotation (paper, Figure 10)",
     {"task": {"type": "circle", "radius": 0.65, "speed": 1.0, "rotate": True}}),
    ("slalom between posts with a half turn",
     {"task": {"type": "waypoints", "points": [[0.9, -0.25], [1.7, 0.25], [2.5, -0.25, math.pi]],
               "duration": 5.0},
      "objective": "energy",
      "obstacles": [{"type": "circle", "center": [0.9, 0.25], "radius": 0.12},
                    {"type": "circle", "center": [1.7, -0.25], "radius": 0.12},
                    {"type": "circle", "center": [2.5, 0.25], "radius": 0.12}]}),
]


def free_endpoint() -> str:
    """A loopback TCP endpoint on a port free now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def _final_error(report) -> float:
    """Distance from the run's end (the plan's, or its tail's to rest) at the run's end time
    (robot clock)."""
    if len(report.path) < 2:
        return float("nan")
    t_end = report.t0 + report.duration
    x = np.interp(t_end, report.path_t, report.path[:, 0])
    y = np.interp(t_end, report.path_t, report.path[:, 1])
    end = report.end_pose
    return float(np.hypot(x - end[0], y - end[1]))


def secure_endpoint(secure: str) -> str:
    """A free loopback endpoint for the deployment in ``secure`` (initialised for robot r1
    if the directory holds none yet): tls/ for a TLS deployment, tcp/ otherwise."""
    from pathlib import Path

    from omniwheel.bridge.deployment.access import init_deployment, load_deployment

    if not (Path(secure) / "deployment.json").exists():
        init_deployment(secure, ids=["r1"])
        print(f"wrote a secured deployment for r1 in {secure} (omniwheel secure init)",
              flush=True)
    dep = load_deployment(secure)
    if "r1" not in dep.ids:
        raise ValueError(f"--secure {secure}: the demo drives robot r1, which this deployment "
                         f"has not: add it with `omniwheel secure init {secure} --id r1`")
    port = free_endpoint().rsplit(":", 1)[1]
    return f"tls/localhost:{port}" if dep.tls else f"tcp/127.0.0.1:{port}"


def run_demo(robot, out: str = "demo.png", endpoint: str | None = None,
             progress: Callable[[str], Any] | None = None, log_dir: str | None = None,
             robot_file: str | None = None, secure: str | None = None,
             stop: threading.Event | None = None) -> list[dict]:
    """The demo; with ``secure`` (a deployment directory) every process, the demo's own
    client included, opens a secured session with its role's credentials. ``progress(title)``
    makes a run's progress bar (an object with ``update(t, total)`` and ``close()``), or
    None. When ``stop`` is set (Ctrl-C), the current run is cancelled, everything is
    stopped, and KeyboardInterrupt is raised."""
    from omniwheel.bridge.client import track
    from omniwheel.bridge.transport.net import Keys
    from omniwheel.bridge.services.processes import Supervisor

    endpoint = endpoint or (secure_endpoint(secure) if secure else free_endpoint())
    t_begin = time.monotonic()
    results: list[dict] = []
    sup = Supervisor(endpoint, ids=["r1"], robot_file=robot_file, log_dir=log_dir,
                     secure=secure)
    print(f"starting router, plant, planner and MPC on {endpoint}"
          + (f", secured by {secure}" if secure else "") + " ...", flush=True)
    sup.start(stop=stop)
    print(f"up in {time.monotonic() - t_begin:.1f} s", flush=True)
    reports = []
    interrupted = False
    try:
        session = sup.client("operator", "r1")
        try:
            keys = Keys("r1")
            for title, request in SHOWCASE:
                bar = progress(title) if progress is not None else None
                try:
                    report = track(session, keys, request, robot.n_wheels, robot=robot,
                                   on_progress=bar.update if bar else None, cancel=stop)
                except PlanError as err:  # one failed manoeuvre: say so, go on with the next
                    results.append({"name": title, "state": "failed",
                                    "reason": f"{err.code}: {err.message}"})
                    print(f"{title}: failed ({err.code}: {err.message})", flush=True)
                    continue
                finally:
                    if bar is not None:
                        bar.close()
                reports.append((title, request, report))
                results.append(_row(title, report))
                print(_line(results[-1]), flush=True)
                if report.cancelled:
                    interrupted = True
                    break
        finally:
            session.close()
    except KeyboardInterrupt:
        interrupted = True
    finally:
        codes = sup.stop()
    if reports:
        plot_runs(robot, reports, out)
    print((f"wrote {out}; " if reports else "")
          + f"all processes stopped ({', '.join(f'{k} {v}' for k, v in codes.items())})"
          f"; {time.monotonic() - t_begin:.1f} s in all", flush=True)
    if interrupted:
        raise KeyboardInterrupt
    return results


def _row(title: str, report) -> dict:
    f = report.final
    return {"name": title, "state": "cancelled" if report.cancelled else f.get("state"),
            "reason": f.get("reason", ""), "duration_s": report.trajectory.duration,
            "tail_s": report.tail,
            "rms_position_error_m": f.get("rms_position_error"),
            "max_heading_error_deg": math.degrees(f.get("max_heading_error") or 0.0),
            "final_position_error_m": _final_error(report),
            "plan_status": report.trajectory.status}


def _line(row: dict) -> str:
    return (f"{row['name']}: {row['state']}" + (f" ({row['reason']})" if row["reason"] else "")
            + f", {row['duration_s']:.2f} s"
            + (f" and {row['tail_s']:.2f} s to rest" if row.get("tail_s") else "")
            + ", RMS position error "
              f"{1e3 * (row['rms_position_error_m'] or 0):.2f} mm, max heading error "
              f"{row['max_heading_error_deg']:.3f} deg, final position error "
              f"{1e3 * row['final_position_error_m']:.2f} mm")


def plot_runs(robot, reports, out) -> None:
    """One column per tracked run ``(title, request, report)``: the robot's path (over Zenoh)
    with the plan dashed on top, start, goal, obstacles, footprints and travel direction;
    below it the position and heading errors against the plan over the run."""
    from matplotlib.figure import Figure

    from omniwheel.planner.plots import below, draw_errors, draw_path
    from omniwheel.planner.request import parse_request

    fig = Figure(figsize=(6.5 * len(reports), 7.0), layout="constrained")
    grid = fig.add_gridspec(2, len(reports), height_ratios=(2.6, 1))
    for i, (title, request, report) in enumerate(reports):
        ax = fig.add_subplot(grid[0, i])
        traj = report.trajectory
        req = parse_request({**request, "start": {"pose": list(traj.pose[0])}})
        keep = (report.path_t >= report.t0) & (report.path_t <= report.t0 + report.duration
                                               + 0.05) if len(report.path) else []
        if len(report.path) and np.any(keep):
            draw_path(ax, robot, traj, req, label="robot (over Zenoh)", pose=report.path[keep])
        else:
            draw_path(ax, robot, traj, req, label="plan (no states received)", color="0.3")
        f = report.final
        state = "cancelled" if getattr(report, "cancelled", False) else f.get("state")
        ax.set_title(f"{title}\n{state}: RMS position error "
                     f"{1e3 * (f.get('rms_position_error') or 0):.1f} mm, max heading error "
                     f"{math.degrees(f.get('max_heading_error') or 0):.2f} deg", fontsize=9)
        below(ax)
        err = fig.add_subplot(grid[1, i])
        if len(report.path):
            draw_errors(err, traj, report.path_t, report.path, report.t0,
                        report.reference_path)
        err.set_title("tracking error against the plan", fontsize=8)
    fig.savefig(out, dpi=110)
