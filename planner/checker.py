"""The public trajectory checker: does a trajectory obey the robot and the request?

    from omniwheel.planner.checker import check_trajectory
    violations = check_trajectory(robot, trajectory, request)
    assert not violations, violations

It re-integrates the trajectory's torques through eq. 5 (``plant.model.Model``) from its first
sample, with RK4 steps four times finer than the planner's own sampling, and reports every
violation with its size:

=================== ==========================================================================
kind                what
=================== ==========================================================================
``dynamics``        a sampled state differs from the re-integrated one
``kinematics``      a sampled wheel speed differs from eq. 3 of the sampled velocity
``wheel_torque``    ``|tau|`` above the torque limit
``torque_envelope`` ``|tau + k psi_dot|`` above the motor's envelope at the supply voltage
``wheel_speed``     ``|psi_dot|`` above the wheel speed limit
``body_speed``      ``|v|`` above the body speed limit
``body_acceleration`` the world-frame acceleration above its limit
``obstacle``        the footprint overlaps an obstacle (size: the depth)
``start``           the first sample is not the request's start
``end``             the goal (pose), the last waypoint or rest at the end is missed
``waypoint``        a waypoint is not passed
=================== ==========================================================================

Limits are checked on the re-integrated motion at every sample and every switching time of
the torque, with the torque in effect on each side (``limit_tolerance`` relative).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from omniwheel.planner.limits import limits_for
from omniwheel.planner.propagate import Propagator
from omniwheel.planner.request import (
    CircleTask,
    LineTask,
    PlanRequest,
    PoseTask,
    WaypointsTask,
)
from omniwheel.planner.trajectory import Trajectory
from omniwheel.plant.compiled import SYMBOLIC_LOCK
from omniwheel.plant.model import model_for
from omniwheel.plant.robot import Robot
from omniwheel.plant.angles import wrap_angle

__all__ = ["Violation", "check_trajectory"]



@dataclass(frozen=True)
class Violation:
    kind: str
    size: float  # how far beyond, in the quantity's unit
    limit: float  # the limit (or tolerance) it was judged against
    time: float  # s
    index: int | None = None  # wheel or obstacle
    detail: str = ""

    @property
    def relative(self) -> float:
        return self.size / self.limit if self.limit > 0 else math.inf

    def __str__(self) -> str:
        where = f" #{self.index}" if self.index is not None else ""
        return (f"{self.kind}{where} at t = {self.time:.4f} s: {self.size:.3g} beyond "
                f"{self.limit:.4g}" + (f" ({self.detail})" if self.detail else ""))


def _fine_propagator(robot: Robot) -> Propagator:
    """The checker's propagator of ``robot``: four times finer steps than the planner's
    (built once; thread-safe, as the planner service's workers check at once)."""
    with SYMBOLIC_LOCK:
        return _fine_propagator_of(robot)


@lru_cache(maxsize=16)
def _fine_propagator_of(robot: Robot) -> Propagator:
    return Propagator(model_for(robot), max_step=6.25e-4)


def check_trajectory(robot: Robot, traj: Trajectory, request: PlanRequest | None = None, *,
                     limits=None, limit_tolerance: float = 1e-6,
                     state_tolerance: float = 1e-6, goal_tolerance: float = 1e-3,
                     ) -> list[Violation]:
    """Every violation of ``traj`` against ``robot`` (and ``request``, if given).

    Parameters
    ----------
    robot : the robot description
    traj : the trajectory (for example ``Trajectory.from_json(reply)``)
    request : its PlanRequest; adds the request's limits, obstacles, start and goal
    limits : :class:`omniwheel.planner.limits.EffectiveLimits` to judge against; default the robot's
        physical limits tightened by the request's
    limit_tolerance : relative slack on every limit
    state_tolerance : absolute slack on the dynamics defect (m, rad, m/s, rad/s)
    goal_tolerance : absolute slack on start, end and waypoint conditions
    """

    model, prop = model_for(robot), _fine_propagator(robot)
    if limits is None:
        limits = limits_for(robot, request, 1.0)
    out: list[Violation] = []
    K = model.kinematic_matrix
    n = model.n
    if traj.wheel_speed.shape[1] != n:
        return [Violation("kinematics", float(abs(traj.wheel_speed.shape[1] - n)), 0.0, 0.0,
                          detail=f"trajectory has {traj.wheel_speed.shape[1]} wheels, robot {n}")]

    # ---- re-integrate the torques
    if traj.control is not None:
        knots, torques = traj.control.t, traj.control.torque
    else:
        knots, torques = traj.t, traj.wheel_torque[:-1]
    grid = np.union1d(knots, traj.t)
    grid = grid[(grid >= traj.t[0]) & (grid <= traj.t[-1])]
    x0 = np.r_[traj.pose[0], traj.velocity[0]]
    seg_k = np.clip(np.searchsorted(knots, grid[:-1], side="right") - 1, 0, len(torques) - 1)
    seg_tau = torques[seg_k]
    states = prop.segments(x0, seg_tau, np.diff(grid))
    at_samples = states[np.searchsorted(grid, traj.t)]
    sampled = np.c_[traj.pose, traj.velocity]
    diff = sampled - at_samples
    diff[:, 2] = wrap_angle(diff[:, 2])
    defect = np.max(np.abs(diff), axis=1)
    k = int(np.argmax(defect))
    if defect[k] > state_tolerance:
        out.append(Violation("dynamics", float(defect[k]), state_tolerance, float(traj.t[k]),
                             detail=f"state component {int(np.argmax(np.abs(diff[k])))}"))
    kin = np.abs(traj.wheel_speed - traj.velocity @ K.T)
    if kin.max() > state_tolerance * max(1.0, np.abs(traj.wheel_speed).max()):
        at = np.unravel_index(np.argmax(kin), kin.shape)
        out.append(Violation("kinematics", float(kin[at]), state_tolerance,
                             float(traj.t[at[0]]), int(at[1])))

    # ---- limits on the re-integrated motion, both sides of every segment
    psi = states[:, 3:6] @ K.T  # (G, n)
    rel = 1.0 + limit_tolerance
    sides = [(psi[:-1], seg_tau, grid[:-1]), (psi[1:], seg_tau, grid[1:])]

    def worst(kind, value, limit, times, index=True):
        excess = value - limit * rel
        if np.max(excess) > 0:
            j = np.unravel_index(np.argmax(excess), excess.shape)
            idx = int(j[1]) if index and len(j) > 1 else None
            out.append(Violation(kind, float(value[j] - limit), float(limit),
                                 float(times[j[0]]), idx))

    worst("wheel_torque", np.abs(seg_tau), limits.wheel_torque, grid[:-1])
    env = np.concatenate([np.abs(tau + limits.envelope_slope * w) for w, tau, _ in sides])
    env_t = np.concatenate([t for _, _, t in sides])
    worst("torque_envelope", env, limits.envelope_torque, env_t)
    worst("wheel_speed", np.abs(psi), limits.wheel_speed, grid)
    if limits.body_speed is not None:
        worst("body_speed", np.hypot(states[:, 3], states[:, 4])[:, None], limits.body_speed,
              grid, index=False)
    if limits.body_acceleration is not None:
        acc = []
        for w_idx, t_side in ((slice(0, -1), grid[:-1]), (slice(1, None), grid[1:])):
            xs = states[w_idx]
            xdot = np.array(model.ode_fn(xs.T, seg_tau.T)).T
            a = model.body_acceleration(xs[:, 3:6].T, xdot[:, 3:6].T)
            acc.append(np.linalg.norm(a, axis=0))
        worst("body_acceleration", np.concatenate(acc)[:, None], limits.body_acceleration,
              np.concatenate([grid[:-1], grid[1:]]), index=False)

    if request is None:
        return out

    # ---- obstacles, start, goal
    reach = robot.body.footprint_radius
    for i, o in enumerate(request.obstacles):
        depth = o.radius + reach - np.linalg.norm(states[:, 0:2] - np.array(o.center), axis=1)
        deepest = int(np.argmax(depth))
        if depth[deepest] > goal_tolerance * 1e-3:
            out.append(Violation("obstacle", float(depth[deepest]), o.radius + reach,
                                 float(grid[deepest]), i))
    start = np.r_[request.start_pose, request.start_velocity]
    d0 = np.abs(x0 - start)
    d0[2] = abs(wrap_angle(x0[2] - start[2]))
    if d0.max() > goal_tolerance:
        out.append(Violation("start", float(d0.max()), goal_tolerance, float(traj.t[0])))
    end = states[-1]
    task = request.task
    rest_at_end = isinstance(task, (PoseTask, WaypointsTask)) or (
        isinstance(task, (LineTask, CircleTask)) and request.objective != "track")
    if rest_at_end and np.max(np.abs(end[3:6])) > goal_tolerance:
        out.append(Violation("end", float(np.max(np.abs(end[3:6]))), goal_tolerance,
                             float(grid[-1]), detail="not at rest"))
    if isinstance(task, PoseTask):
        miss = max(float(np.linalg.norm(end[0:2] - np.array(task.goal[0:2]))),
                   abs(wrap_angle(end[2] - task.goal[2])))
        if miss > goal_tolerance:
            out.append(Violation("end", float(miss), goal_tolerance, float(grid[-1]),
                                 detail="goal pose missed"))
    if isinstance(task, WaypointsTask):
        j0: int = 0
        for i, p in enumerate(task.points):
            # the miss of a waypoint with a heading is judged on both at once: the nearest
            # position alone may come while the robot still turns towards that heading
            miss_at = np.linalg.norm(states[j0:, 0:2] - np.array(p[:2]), axis=1)
            if len(p) == 3:
                turn = wrap_angle(states[j0:, 2] - p[2])
                miss_at = np.maximum(miss_at, np.abs(turn))
            nearest = j0 + int(np.argmin(miss_at))
            miss = float(miss_at[nearest - j0])
            if miss > goal_tolerance:
                out.append(Violation("waypoint", miss, goal_tolerance, float(grid[nearest]), i))
            j0 = nearest
        last = task.points[-1]
        if np.linalg.norm(end[0:2] - np.array(last[:2])) > goal_tolerance:
            out.append(Violation("end", float(np.linalg.norm(end[0:2] - np.array(last[:2]))),
                                 goal_tolerance, float(grid[-1]), detail="last waypoint missed"))
    return out
