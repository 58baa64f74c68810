"""Plots of planned (or tracked) trajectories. Object API of matplotlib: no backend chosen."""

from __future__ import annotations

import numpy as np
from matplotlib.figure import Figure
from matplotlib.patches import Circle
from omniwheel.planner.limits import limits_for
from omniwheel.planner.request import PlanRequest
from omniwheel.planner.trajectory import Trajectory
from omniwheel.plant.robot import Robot

__all__ = ["plot_trajectory", "draw_path"]


def draw_path(ax, robot: Robot, traj: Trajectory, request: PlanRequest | None = None,
              footprints: int = 8, label: str = "plan", color: str = "C0",
              obstacles: bool = True) -> None:
    """The path in the plane, with the robot's footprint and heading at ``footprints``
    instants and the obstacles (solid) with their clearance for the footprint (dashed)."""
    reach = robot.body.footprint_radius
    if request is not None and obstacles:
        for o in request.obstacles:
            ax.add_patch(Circle(o.center, o.radius, color="0.5", alpha=0.6))
            ax.add_patch(Circle(o.center, o.radius + reach, fill=False, ls="--", color="0.5",
                                lw=0.8))
    ax.plot(traj.pose[:, 0], traj.pose[:, 1], color=color, lw=1.5, label=label)
    idx = np.unique(np.linspace(0, len(traj.t) - 1, footprints).round().astype(int))
    for i in idx:
        x, y, phi = traj.pose[i]
        ax.add_patch(Circle((x, y), reach, fill=False, color=color, lw=0.6, alpha=0.7))
        ax.arrow(x, y, 0.8 * reach * np.cos(phi), 0.8 * reach * np.sin(phi), color=color,
                 width=0.004, head_width=0.03, length_includes_head=True, alpha=0.8)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")


def plot_trajectory(robot: Robot, traj: Trajectory, path, request: PlanRequest | None = None,
                    limits=None, title: str | None = None) -> None:
    """Path, wheel speeds and wheel torques against their limits, saved to ``path``."""

    limits = limits or limits_for(robot, request)
    fig = Figure(figsize=(12, 5.5), layout="constrained")
    grid = fig.add_gridspec(2, 2, width_ratios=(1.1, 1))
    ax = fig.add_subplot(grid[:, 0])
    draw_path(ax, robot, traj, request)
    ax.set_title(title or f"{traj.status}, T = {traj.duration:.3f} s")
    ax.autoscale_view()
    sp = fig.add_subplot(grid[0, 1])
    for i in range(traj.n_wheels):
        sp.plot(traj.t, traj.wheel_speed[:, i], lw=1, label=robot.wheels[i].name)
    for s in (-1, 1):
        sp.axhline(s * limits.wheel_speed, color="k", ls="--", lw=0.8)
    sp.set_ylabel("wheel speed [rad/s]")
    sp.legend(fontsize=7, ncol=2, loc="best")
    tq = fig.add_subplot(grid[1, 1], sharex=sp)
    for i in range(traj.n_wheels):
        line, = tq.step(traj.t, traj.wheel_torque[:, i], where="post", lw=1)
        hi = limits.envelope_torque - limits.envelope_slope * traj.wheel_speed[:, i]
        lo = -limits.envelope_torque - limits.envelope_slope * traj.wheel_speed[:, i]
        tq.plot(traj.t, np.minimum(hi, limits.wheel_torque), ":", color=line.get_color(), lw=0.8)
        tq.plot(traj.t, np.maximum(lo, -limits.wheel_torque), ":", color=line.get_color(),
                lw=0.8)
    tq.set_ylabel("wheel torque [N m]\n(dotted: envelope)")
    tq.set_xlabel("t [s]")
    fig.savefig(path, dpi=110)
