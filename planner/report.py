"""The plan summary the command line prints (``omniwheel plan``), built here for tests too."""

from __future__ import annotations

import numpy as np
from omniwheel.planner.limits import EffectiveLimits
from omniwheel.planner.request import PlanRequest
from omniwheel.planner.trajectory import Trajectory
from omniwheel.plant.robot import Robot

__all__ = ["plan_summary_text"]


def plan_summary_text(traj: Trajectory, request: PlanRequest, robot: Robot,
                      limits: EffectiveLimits) -> str:
    """A plan for a reader (``omniwheel plan``): status, solver, peaks against the limits, end
    pose, timing of a path task and the footprint's gap to each obstacle."""
    lines = [f"{traj.status}: {request.task.type} task, duration {traj.duration:.3f} s, "
             f"{len(traj.t)} samples at dt = {request.dt:g} s"]
    lines += [f"  note: {n}" for n in traj.notes]
    if traj.solver is not None:
        s = traj.solver
        lines.append(f"  solver: {s.name} ({s.transcription}, {s.intervals} intervals), "
                     f"{s.iterations} iterations, solve {s.solve_time * 1e3:.1f} ms, "
                     f"build {s.build_time * 1e3:.0f} ms, total {s.wall_time * 1e3:.0f} ms")
    env = np.abs(traj.wheel_torque + limits.envelope_slope * traj.wheel_speed)
    asked = request.limits.get("wheel_speed") if request is not None else None
    own = robot.limits.wheel_speed
    if asked is not None and asked <= limits.wheel_speed + 1e-12:
        why = "the request's"
    elif limits.wheel_speed < own:
        why = (f"the robot's {own:g} rad/s less the planner's "
               f"{1 - limits.wheel_speed / own:.0%} tracking reserve")
    else:
        why = "the robot's"
    lines.append(f"  peak wheel speed {np.abs(traj.wheel_speed).max():.3f} rad/s "
                 f"(limit {limits.wheel_speed:g} rad/s: {why}), peak torque "
                 f"{np.abs(traj.wheel_torque).max():.4f} N m (limit {limits.wheel_torque:.4g}), "
                 f"torque-speed envelope use {np.max(env / limits.torque_envelope):.1%}")
    x, y, phi = traj.pose[-1]
    lines.append(f"  end pose ({x:.4f} m, {y:.4f} m, {phi:.4f} rad)")
    timing = traj.extra.get("timing")
    if timing:
        stop = "ends moving" if timing["stop"] is None else f"stop {timing['stop']:.3f} s"
        lines.append(f"  start from rest {timing['start']:.3f} s to {timing['speed']:g} m/s, "
                     f"{stop}; nominal duration {timing['nominal_duration']:.3f} s")
    reach = robot.body.footprint_radius
    for i, o in enumerate(request.obstacles):
        gap = np.min(np.hypot(traj.pose[:, 0] - o.center[0], traj.pose[:, 1] - o.center[1]))
        lines.append(f"  obstacle {i}: closest footprint gap {gap - o.radius - reach:.4f} m")
    return "\n".join(lines)
