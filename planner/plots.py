"""Plots of planned and tracked trajectories, read at a glance: start and goal marked, the
direction of travel on the path, the footprint and heading along it, obstacles and their
footprint clearance in the legend, one line style per wheel, and for a tracked run its
position and heading errors over time. Object API of matplotlib: no backend chosen."""

from __future__ import annotations

import math

import numpy as np
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Circle

from omniwheel.planner.limits import limits_for
from omniwheel.planner.request import PlanRequest, PoseTask, WaypointsTask
from omniwheel.planner.trajectory import Trajectory
from omniwheel.plant.robot import Robot

__all__ = ["below", "draw_errors", "draw_path", "draw_scene", "plot_trajectory", "wheel_style"]

_WHEEL_STYLES = ("-", "--", "-.", ":")


def wheel_style(i: int) -> dict:
    """Colour and line style of wheel ``i``: told apart in colour and in grey print."""
    return {"color": f"C{i % 10}", "ls": _WHEEL_STYLES[i % len(_WHEEL_STYLES)]}


def draw_scene(ax, robot: Robot, request: PlanRequest | None, start=None) -> None:
    """Obstacles (solid) with the clearance the footprint keeps from them (dashed), the start
    (green disc) and the goal or waypoints (red crosses, numbered), each in the legend once."""
    reach = robot.body.footprint_radius
    if request is not None:
        for k, o in enumerate(request.obstacles):
            ax.add_patch(Circle(o.center, o.radius, color="0.5", alpha=0.6,
                                label="obstacle" if k == 0 else None))
            ax.add_patch(Circle(o.center, o.radius + reach, fill=False, ls="--", color="0.5",
                                lw=0.8, label="footprint clearance" if k == 0 else None))
        task = request.task
        points = [task.goal] if isinstance(task, PoseTask) else \
            list(task.points) if isinstance(task, WaypointsTask) else []
        for k, p in enumerate(points):
            ax.plot(p[0], p[1], "x", color="C3", ms=9, mew=2,
                    label=("goal" if isinstance(task, PoseTask) else "waypoints")
                    if k == 0 else None, zorder=5)
            if isinstance(task, WaypointsTask):
                ax.annotate(str(k + 1), (p[0], p[1]), textcoords="offset points",
                            xytext=(5, 5), fontsize=8, color="C3")
        if start is None:
            start = request.start_pose
    if start is not None:
        ax.plot(start[0], start[1], "o", color="C2", ms=8, label="start", zorder=5)


def draw_path(ax, robot: Robot, traj: Trajectory, request: PlanRequest | None = None,
              footprints: int = 8, label: str = "plan", color: str = "C0",
              obstacles: bool = True, pose: np.ndarray | None = None) -> None:
    """The path in the plane (``pose`` (m, 3), default the plan's), arrows along it for the
    direction of travel, the footprint and heading at ``footprints`` instants, and with
    ``obstacles`` the scene of :func:`draw_scene`."""
    reach = robot.body.footprint_radius
    p = traj.pose if pose is None else pose
    if obstacles:
        draw_scene(ax, robot, request, start=p[0])
    ax.plot(p[:, 0], p[:, 1], color=color, lw=1.5, label=label)
    steps = np.hypot(*np.diff(p[:, :2], axis=0).T)
    along = np.r_[0.0, np.cumsum(steps)]
    if along[-1] > 1e-6:  # travel arrows, evenly along the length
        for s in along[-1] * np.array([0.2, 0.45, 0.7, 0.92]):
            k = int(min(np.searchsorted(along, s), len(p) - 2))
            ax.annotate("", xy=p[k + 1, :2], xytext=p[k, :2],
                        arrowprops={"arrowstyle": "-|>", "color": color, "lw": 1.2,
                                    "mutation_scale": 14})
    idx = np.unique(np.linspace(0, len(p) - 1, footprints).round().astype(int))
    for n, i in enumerate(idx):
        x, y, phi = p[i]
        ax.add_patch(Circle((x, y), reach, fill=False, color=color, lw=0.6, alpha=0.6,
                            label="footprint and heading" if n == 0 else None))
        ax.arrow(x, y, 0.8 * reach * math.cos(phi), 0.8 * reach * math.sin(phi), color=color,
                 width=0.003, head_width=0.025, length_includes_head=True, alpha=0.7)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")


def below(ax, columns: int = 3) -> None:
    """The legend of a path plot under its axes, where it hides nothing."""
    ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.2), ncol=columns,
              frameon=False)


def draw_errors(ax, traj: Trajectory, t: np.ndarray, pose: np.ndarray, t0: float = 0.0) -> None:
    """A tracked run's position error [mm] (left axis) and heading error [deg] (right axis)
    against the plan, over the run's time ``t - t0`` [s]."""
    tau = np.asarray(t, float) - t0
    keep = (tau >= 0) & (tau <= traj.duration + 0.05)
    tau, pose = tau[keep], np.asarray(pose)[keep]
    ref = np.column_stack([np.interp(np.clip(tau, 0, traj.duration), traj.t, traj.pose[:, j])
                           for j in range(3)])
    pos = 1e3 * np.hypot(pose[:, 0] - ref[:, 0], pose[:, 1] - ref[:, 1])
    head = np.degrees(np.abs(np.remainder(pose[:, 2] - ref[:, 2] + math.pi, 2 * math.pi)
                             - math.pi))
    ax.plot(tau, pos, color="C0", lw=1.2)
    ax.set_ylabel("position error [mm]", color="C0")
    ax.set_xlabel("t [s]")
    right = ax.twinx()
    right.plot(tau, head, color="C1", lw=1.0, ls="--")
    right.set_ylabel("heading error [deg]", color="C1")
    ax.legend(handles=[Line2D([], [], color="C0", label="position"),
                       Line2D([], [], color="C1", ls="--", label="heading")],
              fontsize=7, loc="upper left")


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
    below(ax)
    sp = fig.add_subplot(grid[0, 1])
    for i in range(traj.n_wheels):
        sp.plot(traj.t, traj.wheel_speed[:, i], lw=1.1, label=robot.wheels[i].name,
                **wheel_style(i))
    for s in (-1, 1):
        sp.axhline(s * limits.wheel_speed, color="k", lw=0.8,
                   label="limit" if s > 0 else None)
    sp.set_ylabel("wheel speed [rad/s]")
    sp.legend(fontsize=7, ncol=3, loc="best")
    tq = fig.add_subplot(grid[1, 1], sharex=sp)
    for i in range(traj.n_wheels):
        style = wheel_style(i)
        tq.step(traj.t, traj.wheel_torque[:, i], where="post", lw=1.1, **style)
        hi = limits.envelope_torque - limits.envelope_slope * traj.wheel_speed[:, i]
        lo = -limits.envelope_torque - limits.envelope_slope * traj.wheel_speed[:, i]
        tq.plot(traj.t, np.minimum(hi, limits.wheel_torque), color=style["color"], lw=0.6,
                alpha=0.6)
        tq.plot(traj.t, np.maximum(lo, -limits.wheel_torque), color=style["color"], lw=0.6,
                alpha=0.6)
    tq.set_ylabel("wheel torque [N m]\n(thin: each wheel's envelope)")
    tq.set_xlabel("t [s]")
    fig.savefig(path, dpi=110)
