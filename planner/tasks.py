"""Task setup: from a request to what a solve needs (problem shape, boundary conditions,
obstacle slots, initial guess, path parameters), one method per kind of task."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Literal

import numpy as np
from omniwheel.planner import guess as guesslib
from omniwheel.planner.limits import EffectiveLimits
from omniwheel.planner.nominal import nominal_twist
from omniwheel.planner.stages import CircleGeometry, LineGeometry, Shape
from omniwheel.planner.request import (
    CircleTask,
    LineTask,
    PlanError,
    PlanRequest,
    PoseTask,
    WaypointsTask,
    nominal_duration,
)
from omniwheel.planner.trajectory import Trajectory
from omniwheel.plant.model import Model, to_body
from omniwheel.plant.robot import Robot
from omniwheel.plant.angles import wrap_angle
from scipy.optimize import linprog

__all__ = ["MAX_DURATION", "MIN_DURATION", "Setup", "TaskSetup", "path_timing"]

MIN_DURATION, MAX_DURATION = 0.05, 600.0


@dataclass
class Setup:
    """Everything a solve needs beyond the problem structure."""

    shape: Shape
    start: np.ndarray  # (6,)
    bounds_end: list  # per phase: (lb, ub) arrays (6,) for the phase's last node
    durations_guess: np.ndarray
    fixed_durations: np.ndarray | None
    guess_X: np.ndarray  # (6, N+1)
    path: LineGeometry | CircleGeometry | None  # lines and circles
    notes: list
    status: Literal["optimal", "limited"]
    obstacles: list  # (center, clearance) in slots
    duration_bounds: tuple[float, float] = (MIN_DURATION, MAX_DURATION)
    winding: float | None = None  # rad, circles: the laps' angle


class TaskSetup:
    """Sets up the requests of one robot. ``minimum_time`` plans a request's minimum-time
    version (an energy task without a duration takes 1.5 times it)."""

    def __init__(self, robot: Robot, model: Model,
                 minimum_time: Callable[[PlanRequest], float]):
        self.robot = robot
        self.model = model
        self.minimum_time = minimum_time

    def setup(self, request: PlanRequest, limits: EffectiveLimits) -> Setup:
        """Everything a solve of ``request`` needs beyond its shape: bounds, durations, the
        guess, the path geometry, the notes."""
        task = request.task
        start = np.array([*request.start_pose, *request.start_velocity], float)
        if isinstance(task, (PoseTask, WaypointsTask)):
            return self._setup_points(request, limits, start)
        return self._setup_path(request, limits, start)

    def _obstacle_slots(self, request: PlanRequest, goals: list[np.ndarray],
                        extent: float = 0.0):
        """Obstacles as (center, clearance) with the margin reduced where the start or a
        goal lies inside it; an unused slot is a zero disc out of the task's reach (its
        goals, ``goals[0]`` the start, and ``extent`` m around the start: a path's).

        Out of reach, not at infinity: its row ``|p - c|^2`` is a number the solver carries
        in a slack, and at 1e6 m (2e12) the slack's rounding alone (2.4e-4) exceeds the
        constraint tolerance (1e-9). Fatrop then never converges and loops in restoration
        (the demo's slalom from a circle's end, one start in five). Beyond the farthest
        point of the task by 10 m, its row stays near (10 + span)^2."""
        reach = self.robot.body.footprint_radius
        out = []
        for i, o in enumerate(request.obstacles):
            c = np.array(o.center)
            hard = o.radius + reach
            margin = request.margin
            for j, g in enumerate(goals):
                gap = float(np.linalg.norm(g - c)) - hard
                if gap < 0:
                    field = "task.goal" if isinstance(request.task, PoseTask) else \
                        f"task.points[{j - 1}]"
                    raise PlanError("infeasible", f"the goal puts the robot's footprint inside "
                                                  f"obstacle {i} (by {-gap:.3f} m)", field)
                margin = min(margin, 0.999 * gap)
            out.append((c, hard + margin))
        slots = 0 if not out else 1 << (len(out) - 1).bit_length()
        points = np.array([*goals, *(c for c, _ in out)])
        origin = points[0]
        span = max(float(np.max(np.linalg.norm(points - origin, axis=1))), extent) \
            + max((r for _, r in out), default=0.0)
        far = origin + (span + 10.0) / math.sqrt(2.0)
        while len(out) < slots:
            out.append((far, 0.0))
        return out, slots

    def _setup_points(self, request: PlanRequest, limits: EffectiveLimits, start) -> Setup:
        task = request.task
        assert isinstance(task, (PoseTask, WaypointsTask))
        points: list[tuple[float, ...]] = [task.goal] if isinstance(task, PoseTask) else \
            [tuple(p) for p in task.points]
        goals_xy = [start[:2]] + [np.array(p[:2], float) for p in points]
        obstacles, slots = self._obstacle_slots(request, goals_xy)
        phases = len(points)
        per_phase = request.intervals if phases == 1 else max(8, request.intervals // phases)
        shape = Shape(
            kind="pose" if isinstance(task, PoseTask) else "waypoints",
            objective=request.objective, transcription=request.transcription,
            intervals=(per_phase,) * phases, obstacle_slots=slots,
            body_speed=limits.body_speed is not None,
            body_acceleration=limits.body_acceleration is not None)
        # end conditions: position (and heading where given); rest at the last point
        bounds_end = []
        phi = start[2]
        headings = []
        for i, p in enumerate(points):
            lb = np.full(6, -np.inf)
            ub = np.full(6, np.inf)
            lb[:2] = ub[:2] = p[:2]
            if len(p) == 3:
                phi = _nearest_angle(p[2], phi)
                lb[2] = ub[2] = phi
            headings.append(phi if len(p) == 3 else None)
            if i == phases - 1:
                lb[3:] = ub[3:] = 0.0
            bounds_end.append((lb, ub))
        # initial guess along a collision-free polyline
        speed, accel = self._cautious_speed(limits), self._cautious_accel(limits)
        centers = [c for c, r in obstacles if r > 0]
        radii = [r for c, r in obstacles if r > 0]
        legs = []
        for i in range(phases):
            try:
                legs.append(guesslib.polyline(goals_xy[i], goals_xy[i + 1], centers, radii))
            except guesslib.NoPath:
                raise PlanError("infeasible", "no collision-free path reaches the goal",
                                "task.goal" if phases == 1 else f"task.points[{i}]") from None
        durations = np.array([max(0.3, guesslib.trapezoid_duration(
            max(guesslib.length(leg), 1e-3), speed, accel)) for leg in legs])
        # rotation takes time too: at most ~2 rad/s in the guess
        phi_prev = start[2]
        for i, hd in enumerate(headings):
            if hd is not None:
                durations[i] = max(durations[i], abs(hd - phi_prev) / 1.5 + 0.3)
                phi_prev = hd
        fixed = None
        if request.objective == "energy":
            total = task.duration
            if total is None:
                t_min = self.minimum_time(_as_time_request(request))
                total = 1.5 * t_min
            fixed = durations / durations.sum() * total
            durations = fixed
        X = self._polyline_guess(shape, start, legs, durations, headings, speed, accel)
        return Setup(shape, start, bounds_end, durations, fixed, X, None, [], "optimal",
                      obstacles)

    def _polyline_guess(self, shape, start, legs, durations, headings, speed, accel):
        X = np.zeros((6, shape.total_intervals + 1))
        col = 0
        phi0 = start[2]
        X[:, 0] = start
        for leg, T, n, hd in zip(legs, durations, shape.intervals, headings):
            L = max(guesslib.length(leg), 1e-9)
            t = np.linspace(0, T, n + 1)[1:]
            # scale the trapezoid to the leg's duration
            s = guesslib.trapezoid(L, speed, accel, t * guesslib.trapezoid_duration(
                L, speed, accel) / T) if L > 1e-6 else np.zeros(n)
            xy = guesslib.along(leg, s)
            phi1 = hd if hd is not None else phi0
            phi = phi0 + (phi1 - phi0) * t / T
            X[0:2, col + 1:col + n + 1] = xy.T
            X[2, col + 1:col + n + 1] = phi
            vel = np.gradient(np.vstack([X[0:2, col:col + 1].T, xy]), T / n, axis=0)[1:]
            omega = np.full(n, (phi1 - phi0) / T)
            X[3:5, col + 1:col + n + 1] = to_body(phi, vel.T)
            X[5, col + 1:col + n + 1] = omega
            col += n
            phi0 = phi1
        X[3:, -1] = 0.0
        return X

    def _cautious_speed(self, limits: EffectiveLimits) -> float:
        K = self.model.kinematic_matrix
        worst = np.max(np.linalg.norm(K[:, :2], axis=1))
        v = 0.6 * limits.wheel_speed / worst
        if limits.body_speed is not None:
            v = min(v, 0.8 * limits.body_speed)
        return v

    def _cautious_accel(self, limits: EffectiveLimits) -> float:
        K = self.model.kinematic_matrix
        force = np.sum(np.abs(K[:, 0])) * min(limits.wheel_torque,
                                                 float(np.min(limits.torque_envelope)))
        a = 0.4 * force / self.model.mass_matrix[0, 0]
        if limits.body_acceleration is not None:
            a = min(a, 0.8 * limits.body_acceleration)
        return a

    # ---------------------------------------------------------------- line / circle

    def _setup_path(self, request: PlanRequest, limits: EffectiveLimits, start) -> Setup:
        task = request.task
        assert isinstance(task, (LineTask, CircleTask))
        notes: list[str] = []
        status: Literal["optimal", "limited"] = "optimal"
        speed = task.speed
        usage, binding = self._steady_usage(task, speed, start, limits)
        if usage > 1.0:
            lo, hi = 0.0, speed
            for _ in range(40):
                mid = 0.5 * (lo + hi)
                if self._steady_usage(task, mid, start, limits)[0] <= 0.99:
                    lo = mid
                else:
                    hi = mid
            if lo <= 1e-6:
                raise PlanError("infeasible", f"no speed keeps the {binding} limit on this path",
                                "task.speed")
            notes.append(f"{binding}: the nominal speed {speed:g} m/s needs {usage:.0%} of the "
                         f"limit; planned at {lo:.4g} m/s")
            status = "limited"
            speed = lo
        path_constrained = request.objective != "track"
        path, length, nominal_T, end_xy, end_phi = _path_geometry(task, start, speed)
        rotate = isinstance(task, CircleTask) and task.rotate
        N = request.intervals
        # obstacles on a fixed path: the plan keeps clear of them where it may leave the path
        # (the track objective); on the path (time, energy) one in the way is infeasible
        obstacles, slots = self._obstacle_slots(
            request, [start[:2]], extent=2.0 * task.radius if isinstance(task, CircleTask)
            else float(np.linalg.norm(np.asarray(end_xy, float) - start[:2])))
        shape = Shape(kind="line" if isinstance(task, LineTask) else "circle",
                      objective=request.objective, transcription=request.transcription,
                      intervals=(N,), body_speed=limits.body_speed is not None,
                      body_acceleration=limits.body_acceleration is not None,
                      rotate=rotate, path_constrained=path_constrained, obstacle_slots=slots)
        lb, ub = np.full(6, -np.inf), np.full(6, np.inf)
        if path_constrained or isinstance(task, LineTask):  # every objective completes the
            lb[:3] = ub[:3] = [*end_xy, end_phi]  # length; a circle its laps ("winding")
        if path_constrained:
            lb[3:] = ub[3:] = 0.0
        winding = 2 * math.pi * task.laps if isinstance(task, CircleTask) else None
        if request.objective == "track":
            # the duration is free: from rest the robot falls behind the nominal motion while
            # it accelerates, and the plan takes what it needs to still complete the length
            # (a line) or close its laps (a circle) at the nominal speed. Guess: the lag of
            # a start at the planner's cautious acceleration, speed / (2 a).
            lag = speed / (2 * self._cautious_accel(limits)) * (
                1.0 - min(1.0, float(np.hypot(*start[3:5])) / speed))
            durations = np.array([nominal_T + lag])
            fixed = None
        else:
            fixed = None if request.objective == "time" else np.array([nominal_T])
            durations = np.array([nominal_T if fixed is None else fixed[0]])
        if request.objective == "time":
            durations = durations * 1.3
        X = self._path_guess(task, shape, start, path, durations[0], path_constrained,
                             self._cautious_accel(limits))
        return Setup(shape, start, [(lb, ub)], durations, fixed, X, path, notes, status,
                     obstacles, winding=winding)

    def _path_guess(self, task, shape, start, path, T, rest_to_rest, accel):
        """States along the path (6, N+1): rest to rest, or from the start's speed up to
        the path's (``accel``: the cautious acceleration) and on at it. A guess that jumped
        to the path's speed at once left the solver's first steps to close that jump, each
        cut short where the first intervals' forward turn has little room (a circle from
        rest: 16 of Fatrop's 35 iterations)."""
        speed = path.speed
        N = shape.total_intervals
        t = np.linspace(0, T, N + 1)
        if rest_to_rest:
            L = speed * T / 1.3 if shape.objective == "time" else speed * T
            s = guesslib.trapezoid(L, 1.5 * L / T, 4 * L / T**2, t)
            s_dot = np.gradient(s, t)
        else:
            # approaching the path's speed as a drive does, its acceleration falling with
            # the speed (a constant one breaks the torque-speed envelope near top speed):
            # the time constant loses the lag the duration allows for, speed / (2 a)
            v0 = min(speed, float(np.hypot(*start[3:5])))
            tc = speed / (2 * accel)
            s = speed * t - (speed - v0) * tc * (1 - np.exp(-t / tc))
            s_dot = speed - (speed - v0) * np.exp(-t / tc)
        X = np.zeros((6, N + 1))
        phi0 = start[2]
        if isinstance(task, LineTask):
            p0, d = np.asarray(path.origin), np.asarray(path.direction)
            X[0:2] = (p0[:, None] + d[:, None] * s)
            X[2] = phi0
            vw = d[:, None] * s_dot
        else:
            centre, R, sense = np.asarray(path.centre), path.radius, path.sense
            rel0 = start[:2] - centre
            theta = math.atan2(rel0[1], rel0[0]) + sense * s / R
            X[0] = centre[0] + R * np.cos(theta)
            X[1] = centre[1] + R * np.sin(theta)
            X[2] = phi0 + (theta - theta[0]) if task.rotate else phi0
            vw = sense * s_dot * np.vstack([-np.sin(theta), np.cos(theta)])
            X[5] = (sense * s_dot / R) if task.rotate else 0.0
        X[3:5] = to_body(X[2], vw)
        X[:, 0] = start
        return X

    def _steady_usage(self, task, speed, start, limits: EffectiveLimits):
        """Largest share of any limit that the steady nominal motion at ``speed`` needs, and
        that limit's name. The torques are distributed to minimise the worst share (LP)."""
        model = self.model
        K = model.kinematic_matrix
        steady = isinstance(task, LineTask) or task.rotate  # else the twist turns in the body
        times = [0.0] if steady else task.radius / speed * np.linspace(0, 2 * math.pi, 24,
                                                                        endpoint=False)
        samples = [nominal_twist(task, start[2], t, speed) for t in times]
        worst, which = 0.0, "wheel_speed"
        for xi, xi_dot in samples:
            psi = K @ xi
            use = {"wheel_speed": np.max(np.abs(psi)) / limits.wheel_speed}
            if limits.body_speed is not None:
                use["body_speed"] = np.hypot(xi[0], xi[1]) / limits.body_speed
            if limits.body_acceleration is not None:
                a = model.body_acceleration(xi, xi_dot)
                use["body_acceleration"] = np.linalg.norm(a) / limits.body_acceleration
            # generalised force needed: M (xi_dot - xi_dot at zero torque)
            free = np.array(model.dynamics_fn(xi, np.zeros(model.n))).ravel()
            Q = model.mass_matrix @ (xi_dot - free)
            use["wheel_torque"] = self._torque_share(K, Q, psi, limits)
            name = max(use, key=lambda k: use[k])
            if use[name] > worst:
                worst, which = use[name], name
        return worst, which

    @staticmethod
    def _torque_share(K, Q, psi, limits: EffectiveLimits) -> float:
        n = K.shape[0]
        # variables (tau, s): min s, K^T tau = Q, |tau + k psi| <= s E, |tau| <= s tau_max
        c = np.r_[np.zeros(n), 1.0]
        E, kt, tmax = limits.torque_envelope, limits.envelope_slope, limits.wheel_torque
        A, b = [], []
        for i in range(n):
            e = np.zeros(n + 1)
            e[i] = 1.0
            A += [np.r_[e[:n], -E[i]], np.r_[-e[:n], -E[i]], np.r_[e[:n], -tmax],
                  np.r_[-e[:n], -tmax]]
            b += [-kt[i] * psi[i], kt[i] * psi[i], 0.0, 0.0]
        res = linprog(c, A_ub=np.array(A), b_ub=np.array(b),
                      A_eq=np.hstack([K.T, np.zeros((3, 1))]), b_eq=Q,
                      bounds=[(None, None)] * n + [(0, None)], method="highs")
        return float(res.x[-1]) if res.status == 0 else math.inf


def path_timing(request: PlanRequest, traj: Trajectory, setup: Setup) -> dict:
    """How long a line or circle plan takes to start from rest to its (planned) speed and to
    stop from it, against the task's nominal duration: the PlanReply extension ``timing``.
    ``stop`` is null where the plan ends moving (the ``track`` objective)."""
    assert setup.path is not None  # a line or circle
    speed = setup.path.speed
    v = np.hypot(traj.velocity[:, 0], traj.velocity[:, 1])
    at_speed = np.flatnonzero(v >= 0.98 * speed)
    start = float(traj.t[at_speed[0]] - traj.t[0]) if at_speed.size else traj.duration
    stop = None
    if request.objective != "track":
        stop = float(traj.t[-1] - traj.t[at_speed[-1]]) if at_speed.size else traj.duration
    return {"start": start, "stop": stop, "speed": speed,
            "nominal_duration": float(nominal_duration(request.task) or 0.0)}


def _path_geometry(task, start: np.ndarray, speed: float):
    """A line's or circle's geometry from the start, its length [m] and nominal duration
    [s], and the pose it ends at (position, heading)."""
    p0 = start[:2]
    phi0 = start[2]
    if isinstance(task, LineTask):
        th = math.radians(task.heading_deg)
        direction = np.array([math.cos(th), math.sin(th)])
        path: LineGeometry | CircleGeometry = LineGeometry(
            (float(p0[0]), float(p0[1])), (float(direction[0]), float(direction[1])),
            float(phi0), float(speed))
        length = speed * task.duration
        return path, length, task.duration, p0 + length * direction, phi0
    sense = -1.0 if task.clockwise else 1.0
    t0 = np.array([math.cos(phi0), math.sin(phi0)])
    centre = p0 + sense * task.radius * np.array([-t0[1], t0[0]])
    rel0 = p0 - centre
    theta0 = math.atan2(rel0[1], rel0[0])
    path = CircleGeometry((float(centre[0]), float(centre[1])), float(task.radius),
                          float(speed), sense, float(phi0), float(phi0 - theta0))
    length = task.laps * 2 * math.pi * task.radius
    theta_end = theta0 + sense * 2 * math.pi * task.laps
    end_xy = centre + task.radius * np.array([math.cos(theta_end), math.sin(theta_end)])
    end_phi = phi0 + (sense * 2 * math.pi * task.laps if task.rotate else 0.0)
    return path, length, length / speed, end_xy, end_phi


def _nearest_angle(target: float, reference: float) -> float:
    """``target`` + 2 pi k closest to ``reference``."""
    return reference + wrap_angle(target - reference)


def _as_time_request(request: PlanRequest) -> PlanRequest:
    return request.with_objective("time")
