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
from omniwheel.planner.stages import (
    BODY_ACCELERATION,
    BODY_SPEED,
    OBSTACLE,
    TORQUE_ENVELOPE,
    WHEEL_SPEED,
    WHEEL_TORQUE,
)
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
    """One violation: its kind (the table above), how far beyond what it was judged
    against, when, and which wheel, obstacle or waypoint."""

    kind: str
    size: float  # how far beyond, in the quantity's unit
    limit: float  # the limit (or tolerance) it was judged against
    time: float  # s
    index: int | None = None  # wheel or obstacle
    detail: str = ""

    @property
    def relative(self) -> float:
        """The size relative to the limit (infinite against a zero tolerance)."""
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

    model = model_for(robot)
    if limits is None:
        limits = limits_for(robot, request, 1.0)
    n = model.n
    if traj.wheel_speed.shape[1] != n:
        return [Violation("kinematics", float(abs(traj.wheel_speed.shape[1] - n)), 0.0, 0.0,
                          detail=f"trajectory has {traj.wheel_speed.shape[1]} wheels, robot {n}")]
    motion = _reintegrate(robot, traj)
    out = _state_violations(model, traj, motion, state_tolerance)
    out += _limit_violations(model, motion, limits, limit_tolerance)
    if request is not None:
        out += _request_violations(robot, motion, request, goal_tolerance)
    return out


@dataclass(frozen=True)
class _Motion:
    """The trajectory re-integrated: states on ``grid`` (the samples and the switching
    times), the torque of each grid segment, the states at the samples."""

    grid: np.ndarray
    states: np.ndarray  # (G, 6)
    seg_tau: np.ndarray  # (G - 1, n)
    at_samples: np.ndarray  # (m, 6)
    t: np.ndarray  # the samples' times


def _reintegrate(robot: Robot, traj: Trajectory) -> _Motion:
    """The trajectory's torques integrated through eq. 5 from its first sample."""
    if traj.control is not None:
        knots, torques = traj.control.t, traj.control.torque
    else:
        knots, torques = traj.t, traj.wheel_torque[:-1]
    grid = np.union1d(knots, traj.t)
    grid = grid[(grid >= traj.t[0]) & (grid <= traj.t[-1])]
    x0 = np.r_[traj.pose[0], traj.velocity[0]]
    seg_k = np.clip(np.searchsorted(knots, grid[:-1], side="right") - 1, 0, len(torques) - 1)
    seg_tau = torques[seg_k]
    states = _fine_propagator(robot).segments(x0, seg_tau, np.diff(grid))
    return _Motion(grid, states, seg_tau, states[np.searchsorted(grid, traj.t)], traj.t)


def _state_violations(model, traj: Trajectory, motion: _Motion, tolerance: float
                      ) -> list[Violation]:
    """The dynamics defect of the samples, and eq. 3 between their velocities and wheel
    speeds."""
    out = []
    diff = np.c_[traj.pose, traj.velocity] - motion.at_samples
    diff[:, 2] = wrap_angle(diff[:, 2])
    defect = np.max(np.abs(diff), axis=1)
    k = int(np.argmax(defect))
    if defect[k] > tolerance:
        out.append(Violation("dynamics", float(defect[k]), tolerance, float(traj.t[k]),
                             detail=f"state component {int(np.argmax(np.abs(diff[k])))}"))
    kin = np.abs(traj.wheel_speed - traj.velocity @ model.kinematic_matrix.T)
    if kin.max() > tolerance * max(1.0, np.abs(traj.wheel_speed).max()):
        at = np.unravel_index(np.argmax(kin), kin.shape)
        out.append(Violation("kinematics", float(kin[at]), tolerance,
                             float(traj.t[at[0]]), int(at[1])))
    return out


def _limit_violations(model, motion: _Motion, limits, tolerance: float) -> list[Violation]:
    """Each limit on the re-integrated motion, both sides of every segment (the kinds are
    the constraints' names, ``planner.stages``)."""
    out: list[Violation] = []
    grid, states, seg_tau = motion.grid, motion.states, motion.seg_tau
    psi = states[:, 3:6] @ model.kinematic_matrix.T  # (G, n)
    rel = 1.0 + tolerance
    sides = [(psi[:-1], grid[:-1]), (psi[1:], grid[1:])]
    both = np.concatenate([grid[:-1], grid[1:]])

    def worst(kind, value, limit, times, index=True):  # limit: one, or each wheel's
        limit = np.broadcast_to(limit, value.shape)
        excess = value - limit * rel
        if np.max(excess) > 0:
            j = np.unravel_index(np.argmax(excess), excess.shape)
            idx = int(j[1]) if index and len(j) > 1 else None
            out.append(Violation(kind, float(value[j] - limit[j]), float(limit[j]),
                                 float(times[j[0]]), idx))

    worst(WHEEL_TORQUE, np.abs(seg_tau), limits.wheel_torque, grid[:-1])
    env = np.concatenate([np.abs(seg_tau + limits.envelope_slope * w) for w, _ in sides])
    worst(TORQUE_ENVELOPE, env, limits.torque_envelope, both)
    worst(WHEEL_SPEED, np.abs(psi), limits.wheel_speed, grid)
    if limits.body_speed is not None:
        worst(BODY_SPEED, np.hypot(states[:, 3], states[:, 4])[:, None], limits.body_speed,
              grid, index=False)
    if limits.body_acceleration is not None:
        acc = []
        for xs in (states[:-1], states[1:]):
            xdot = np.array(model.ode_fn(xs.T, seg_tau.T)).T
            acc.append(np.linalg.norm(model.body_acceleration(xs[:, 3:6].T, xdot[:, 3:6].T),
                                      axis=0))
        worst(BODY_ACCELERATION, np.concatenate(acc)[:, None], limits.body_acceleration,
              both, index=False)
    return out


def _request_violations(robot: Robot, motion: _Motion, request: PlanRequest,
                        tolerance: float) -> list[Violation]:
    """The obstacles, the start, and the goal: the end pose, rest, the waypoints."""
    out = []
    states, grid = motion.states, motion.grid
    reach = robot.body.footprint_radius
    for i, o in enumerate(request.obstacles):
        depth = o.radius + reach - np.linalg.norm(states[:, 0:2] - np.array(o.center), axis=1)
        deepest = int(np.argmax(depth))
        if depth[deepest] > tolerance * 1e-3:
            out.append(Violation(OBSTACLE, float(depth[deepest]), o.radius + reach,
                                 float(grid[deepest]), i))
    start = np.r_[request.start_pose, request.start_velocity]
    d0 = np.abs(states[0] - start)
    d0[2] = abs(wrap_angle(states[0, 2] - start[2]))
    if d0.max() > tolerance:
        out.append(Violation("start", float(d0.max()), tolerance, float(motion.t[0])))
    end = states[-1]
    task = request.task
    rest_at_end = isinstance(task, (PoseTask, WaypointsTask)) or (
        isinstance(task, (LineTask, CircleTask)) and request.objective != "track")
    if rest_at_end and np.max(np.abs(end[3:6])) > tolerance:
        out.append(Violation("end", float(np.max(np.abs(end[3:6]))), tolerance,
                             float(grid[-1]), detail="not at rest"))
    if isinstance(task, PoseTask):
        miss = max(float(np.linalg.norm(end[0:2] - np.array(task.goal[0:2]))),
                   abs(wrap_angle(end[2] - task.goal[2])))
        if miss > tolerance:
            out.append(Violation("end", float(miss), tolerance, float(grid[-1]),
                                 detail="goal pose missed"))
    if isinstance(task, WaypointsTask):
        out += _waypoint_violations(states, grid, task, tolerance)
    return out


def _waypoint_violations(states, grid, task, tolerance: float) -> list[Violation]:
    """Each waypoint passed in order, the last one reached."""
    out = []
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
        if miss > tolerance:
            out.append(Violation("waypoint", miss, tolerance, float(grid[nearest]), i))
        j0 = nearest
    last = task.points[-1]
    if np.linalg.norm(states[-1, 0:2] - np.array(last[:2])) > tolerance:
        out.append(Violation("end", float(np.linalg.norm(states[-1, 0:2] - np.array(last[:2]))),
                             tolerance, float(grid[-1]), detail="last waypoint missed"))
    return out
