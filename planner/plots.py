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
from omniwheel.planner.request import (
    CircleTask,
    LineTask,
    PlanRequest,
    PoseTask,
    WaypointsTask,
)
from omniwheel.planner.trajectory import Trajectory
from omniwheel.plant.robot import Robot
from omniwheel.plant.angles import wrap_angle

__all__ = ["below", "describe", "draw_errors", "draw_path", "draw_plan", "draw_scene",
           "plot_trajectory", "wheel_style"]

_WHEEL_STYLES = ("-", "--", "-.", ":")


def wheel_style(i: int) -> dict:
    """Colour and line style of wheel ``i``: told apart in colour and in grey print."""
    return {"color": f"C{i % 10}", "ls": _WHEEL_STYLES[i % len(_WHEEL_STYLES)]}


def draw_scene(ax, reach: float | None, request: PlanRequest | None, start=None) -> None:
    """Obstacles (solid) with the clearance a footprint of radius ``reach`` [m] keeps from
    them (dashed; none when None), the start (green disc) and the goal or waypoints (red
    crosses, numbered), each in the legend once."""
    if request is not None:
        for k, o in enumerate(request.obstacles):
            ax.add_patch(Circle(o.center, o.radius, color="0.5", alpha=0.6,
                                label="obstacle" if k == 0 else None))
            if reach is not None:
                ax.add_patch(Circle(o.center, o.radius + reach, fill=False, ls="--",
                                    color="0.5", lw=0.8,
                                    label="footprint clearance" if k == 0 else None))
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
    ``obstacles`` the scene of :func:`draw_scene`. A tracked run (``pose`` given) is drawn
    under the plan, which goes on top, dashed (:func:`draw_plan`)."""
    reach = robot.body.footprint_radius
    p = traj.pose if pose is None else pose
    if obstacles:
        draw_scene(ax, reach, request, start=p[0])
    ax.plot(p[:, 0], p[:, 1], color=color, lw=1.8 if pose is not None else 1.5, label=label,
            zorder=3)
    steps = np.hypot(*np.diff(p[:, :2], axis=0).T)
    along = np.r_[0.0, np.cumsum(steps)]
    if along[-1] > 1e-6:  # travel arrows, evenly along the length
        for s in along[-1] * np.array([0.2, 0.45, 0.7, 0.92]):
            k = int(min(np.searchsorted(along, s), len(p) - 2))
            ax.annotate("", xy=p[k + 1, :2], xytext=p[k, :2], zorder=3,
                        arrowprops={"arrowstyle": "-|>", "color": color, "lw": 1.2,
                                    "mutation_scale": 14})
    idx = np.unique(np.linspace(0, len(p) - 1, footprints).round().astype(int))
    for n, i in enumerate(idx):
        x, y, phi = p[i]
        ax.add_patch(Circle((x, y), reach, fill=False, color=color, lw=0.6, alpha=0.6,
                            label="footprint and heading" if n == 0 else None))
        ax.arrow(x, y, 0.8 * reach * math.cos(phi), 0.8 * reach * math.sin(phi), color=color,
                 width=0.003, head_width=0.025, length_includes_head=True, alpha=0.7)
    if pose is not None:
        draw_plan(ax, traj.pose)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")


def draw_plan(ax, pose: np.ndarray) -> None:
    """A plan's path (m, 3) over a tracked one: dashed, black, on top, so that it shows
    where the two coincide."""
    ax.plot(pose[:, 0], pose[:, 1], color="k", ls=(0, (4, 3)), lw=0.9, label="plan",
            zorder=6)


def describe(request: PlanRequest) -> str:
    """A short title naming the manoeuvre: task, obstacles and objective."""
    task = request.task
    if isinstance(task, CircleTask):
        what = (f"circle R = {task.radius:g} m at {task.speed:g} m/s, "
                + ("with rotation" if task.rotate else "constant orientation")
                + (f", {task.laps:g} laps" if task.laps != 1 else ""))
    elif isinstance(task, LineTask):
        what = (f"line at {task.heading_deg:g} deg, {task.speed:g} m/s for "
                f"{task.duration:g} s")
    elif isinstance(task, PoseTask):
        x, y, phi = task.goal
        what = f"pose to ({x:g} m, {y:g} m, {phi:g} rad)"
    else:
        what = f"{len(task.points)} waypoints"
    if request.obstacles:
        n = len(request.obstacles)
        what += f" past {n} obstacle{'s' if n > 1 else ''}"
    if request.objective == "time":
        what += ", minimum time"
    elif request.objective == "energy":
        duration = getattr(task, "duration", None)
        what += ", least copper loss" + (f" in {duration:g} s"
                                         if duration and not isinstance(task, LineTask) else "")
    return what


def below(ax, columns: int = 3) -> None:
    """The legend of a path plot under its axes, where it hides nothing."""
    ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.2), ncol=columns,
              frameon=False)


def draw_errors(ax, traj: Trajectory, t: np.ndarray, pose: np.ndarray, t0: float = 0.0,
                run_path: tuple[np.ndarray, np.ndarray] | None = None) -> None:
    """A tracked run's position error [mm] (left axis) and heading error [deg] (right axis)
    against the plan, over the run's time ``t - t0`` [s]; ``run_path`` (times from the
    start, poses): the run's reference where it is not the plan's samples alone (a plan
    that ends moving goes on to rest: ``mpc.reference.Reference.path``)."""
    ref_t, ref_pose = run_path if run_path is not None else (traj.t - traj.t[0], traj.pose)
    end = float(ref_t[-1])
    tau = np.asarray(t, float) - t0
    keep = (tau >= 0) & (tau <= end + 0.05)
    tau, pose = tau[keep], np.asarray(pose)[keep]
    ref = np.column_stack([np.interp(np.clip(tau, 0, end), ref_t, ref_pose[:, j])
                           for j in range(3)])
    pos = 1e3 * np.hypot(pose[:, 0] - ref[:, 0], pose[:, 1] - ref[:, 1])
    head = np.degrees(np.abs(wrap_angle(pose[:, 2] - ref[:, 2])))
    ax.plot(tau, pos, color="C0", lw=1.2)
    ax.set_ylabel("position error [mm]", color="C0")
    ax.set_xlabel("t [s]")
    right = ax.twinx()
    right.plot(tau, head, color="C1", lw=1.0, ls="--")
    right.set_ylabel("heading error [deg]", color="C1")
    ax.legend(handles=[Line2D([], [], color="C0", label="position"),
                       Line2D([], [], color="C1", ls="--", label="heading")],
              fontsize=7, loc="lower right", bbox_to_anchor=(1.0, 1.0), ncol=2,
              frameon=False)


def _extent(traj: Trajectory, request: PlanRequest | None, reach: float) -> tuple[float, float]:
    """Width and height [m] of what a path plot shows: the path, its footprint, obstacles."""
    lo = traj.pose[:, :2].min(axis=0) - reach
    hi = traj.pose[:, :2].max(axis=0) + reach
    for o in (request.obstacles if request is not None else ()):
        lo = np.minimum(lo, np.asarray(o.center) - o.radius - reach)
        hi = np.maximum(hi, np.asarray(o.center) + o.radius + reach)
    return float(hi[0] - lo[0]), float(hi[1] - lo[1])


def plot_trajectory(robot: Robot, traj: Trajectory, path, request: PlanRequest | None = None,
                    limits=None, title: str | None = None) -> None:
    """The path, each wheel's speed against its limit, and each wheel's torque inside its
    torque-speed envelope (one small panel per wheel, the envelope shaded in the wheel's
    colour), saved to ``path``. A path wider than tall goes on top, else on the left."""
    limits = limits or limits_for(robot, request)
    n = traj.n_wheels
    cols = 2 if n > 1 else 1
    rows = math.ceil(n / cols)
    width, height = _extent(traj, request, robot.body.footprint_radius)
    if width > 1.6 * height:
        fig = Figure(figsize=(11, 3.2 + 11 * height / width + 1.7 * rows),
                     layout="constrained")
        grid = fig.add_gridspec(2 + rows, cols,
                                height_ratios=(max(1.0, 7 * height / width), 1.3,
                                               *([1] * rows)))
        ax, sp = fig.add_subplot(grid[0, :]), fig.add_subplot(grid[1, :])
        cells = [grid[2 + i // cols, i % cols] for i in range(n)]
    else:
        fig = Figure(figsize=(13, 4.0 + 1.6 * rows), layout="constrained")
        grid = fig.add_gridspec(1 + rows, 1 + cols, width_ratios=(1.4, *([1] * cols)),
                                height_ratios=(1.3, *([1] * rows)))
        ax, sp = fig.add_subplot(grid[:, 0]), fig.add_subplot(grid[0, 1:])
        cells = [grid[1 + i // cols, 1 + i % cols] for i in range(n)]
    draw_path(ax, robot, traj, request)
    ax.set_aspect("equal")
    name = describe(request) if request is not None else "plan"
    ax.set_title(title or f"{name}: {traj.status}, T = {traj.duration:.3f} s", fontsize=10)
    if width > 1.6 * height:
        ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), frameon=False)
    else:
        below(ax)
    _wheel_speeds(sp, robot, traj, limits)
    first = None
    for i, cell in enumerate(cells):
        tq = fig.add_subplot(cell, sharex=sp, sharey=first)
        first = first or tq
        _wheel_torque(tq, robot, traj, limits, i)
        if i % cols == 0:
            tq.set_ylabel("torque [N m]")
        if i + cols >= n:
            tq.set_xlabel("t [s]")
    fig.savefig(path, dpi=110)


def _wheel_speeds(ax, robot: Robot, traj: Trajectory, limits) -> None:
    for i in range(traj.n_wheels):
        ax.plot(traj.t, traj.wheel_speed[:, i], lw=1.1, label=robot.wheels[i].name,
                **wheel_style(i))
    for s in (-1, 1):
        ax.axhline(s * limits.wheel_speed, color="k", lw=0.8,
                   label="speed limit (less the\ntracking reserve)" if s > 0 else None)
    ax.plot([], [], color="0.5", lw=6, alpha=0.25,
            label="below: each wheel's torque\nin its torque-speed\nenvelope (shaded)")
    ax.set_ylabel("wheel speed [rad/s]")
    ax.set_xlabel("t [s]")
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), frameon=False)


def _wheel_torque(ax, robot: Robot, traj: Trajectory, limits, i: int) -> None:
    style = wheel_style(i)
    speed = traj.wheel_speed[:, i]
    bound, slope = limits.torque_envelope[i], limits.envelope_slope[i]
    hi = np.minimum(bound - slope * speed, limits.wheel_torque)
    lo = np.maximum(-bound - slope * speed, -limits.wheel_torque)
    ax.fill_between(traj.t, lo, hi, color=style["color"], alpha=0.15, lw=0)
    ax.step(traj.t, traj.wheel_torque[:, i], where="post", lw=1.1, **style)
    ax.set_title(robot.wheels[i].name, fontsize=8, color=style["color"])
