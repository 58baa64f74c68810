"""The planner: requests in, trajectories out, problem structures cached and warm-started.

    planner = Planner(robot)
    traj = planner.plan(request)                 # PlanRequest, dict or JSON text
    traj = planner.plan(moved_request, warm=True)  # replan from the previous solution

Errors are :class:`planner.request.PlanError` (``invalid_request``, ``infeasible``,
``solver_failed``), never a trajectory that breaks a limit: every result is checked by
:func:`planner.checker.check_trajectory` before it is returned.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass

import numpy as np
from scipy.optimize import linprog

from omniwheel.plant.model import Model
from omniwheel.plant.motor import MotorParameters, drive_envelope
from omniwheel.plant.robot import Robot
from omniwheel.planner import guess as guesslib
from omniwheel.planner.checker import check_trajectory
from omniwheel.planner.problem import Problem, Shape
from omniwheel.planner.propagate import Propagator
from omniwheel.planner.request import (CircleTask, LineTask, PlanError, PlanRequest, PoseTask,
                             WaypointsTask, nominal_duration, parse_request,
                             validate_against_robot)
from omniwheel.planner.trajectory import Control, SolverStats, Trajectory

__all__ = ["EffectiveLimits", "Planner", "PlannerOptions", "limits_for"]

_SUCCESS = {"Solve_Succeeded", "Solved_To_Acceptable_Level"}
_INFEASIBLE = {"Infeasible_Problem_Detected"}
# The NLP enforces its limits at the nodes; between nodes a wheel speed held at its limit can
# bulge over it by O(h^2). The NLP therefore keeps each limit this much (relative) inside the
# true one, and tightens further, warm-started, if the check of the result still finds a
# violation (at most _TIGHTENINGS times).
_INITIAL_BACKOFF = {"wheel_speed": 5e-4, "torque_envelope": 5e-4, "body_speed": 5e-4,
                    "body_acceleration": 5e-4, "wheel_torque": 1e-6, "obstacle": 0.0}
_TIGHTENINGS = 3
_MIN_DURATION, _MAX_DURATION = 0.05, 600.0


@dataclass(frozen=True)
class PlannerOptions:
    """How the planner solves (not what: that is the request).

    supply_fraction : share of the supply voltage a plan may use for its torque-speed
        envelope (friction included); the rest is the tracking reserve in torque, headroom
        for the wheel PIDs and the MPC (default 0.95, chosen by measurement: docs/planner.md)
    speed_fraction : share of the robot's wheel speed limit a plan may use; the rest is the
        tracking reserve in speed. It must stay below the MPC's share
        (``mpc.controller.MpcSettings.speed_fraction``), which stays below the plant's 1
    tol : IPOPT's convergence tolerance
    max_iter : IPOPT iteration limit
    """

    supply_fraction: float = 0.95
    speed_fraction: float = 0.9
    tol: float = 1e-6
    max_iter: int = 1000

    def __post_init__(self):
        if not 0 < self.supply_fraction <= 1:
            raise ValueError(f"supply_fraction must be in (0, 1], got {self.supply_fraction}")
        if not 0 < self.speed_fraction <= 1:
            raise ValueError(f"speed_fraction must be in (0, 1], got {self.speed_fraction}")


@dataclass(frozen=True)
class EffectiveLimits:
    """The limits a plan keeps: the robot's, tightened by the request and the supply fraction.

    wheel_speed [rad/s], wheel_torque [N m] (box), envelope_torque [N m] and envelope_slope
    [N m s/rad] (``|tau + slope psi_dot| <= envelope_torque``), body_speed [m/s] and
    body_acceleration [m/s^2] or None.
    """

    wheel_speed: float
    wheel_torque: float
    envelope_torque: float
    envelope_slope: float
    body_speed: float | None
    body_acceleration: float | None


def limits_for(robot: Robot, request: PlanRequest | None = None,
               supply_fraction: float = 1.0, speed_fraction: float = 1.0) -> EffectiveLimits:
    """The limits a trajectory for ``request`` must keep (both fractions 1: physical).

    The torque-speed envelope is the net torque at the wheel: the motor's at a duty within
    ``+-supply_fraction`` minus the robot's gearbox friction (``plant.motor.drive_envelope``),
    so that a plan's torques are ones the motors can really give against the friction the
    plant has. The wheel speed limit is ``speed_fraction`` of the robot's."""
    req = request.limits if request is not None else None

    def tighter(own, asked):
        if asked is None:
            return own
        return asked if own is None else min(own, asked)

    rz = robot.realism
    bound, slope = drive_envelope(MotorParameters.from_motor(robot.motor), rz.friction_coulomb,
                                  rz.friction_viscous, rz.friction_smoothing, supply_fraction)
    return EffectiveLimits(
        wheel_speed=tighter(speed_fraction * robot.limits.wheel_speed, req and req.wheel_speed),
        wheel_torque=tighter(robot.wheel_torque_limit, req and req.wheel_torque),
        envelope_torque=bound,
        envelope_slope=slope,
        body_speed=tighter(robot.limits.body_speed, req and req.body_speed),
        body_acceleration=tighter(robot.limits.body_acceleration, req and req.body_acceleration),
    )


def _path_timing(request: PlanRequest, traj: Trajectory, setup: "_Setup") -> dict:
    """How long a line or circle plan takes to start from rest to its (planned) speed and to
    stop from it, against the task's nominal duration: the PlanReply extension ``timing``.
    ``stop`` is null where the plan ends moving (the ``track`` objective)."""
    geometry = setup.params.get("line", setup.params.get("circle"))
    speed = float(geometry[5] if "line" in setup.params else geometry[3])
    v = np.hypot(traj.velocity[:, 0], traj.velocity[:, 1])
    at_speed = np.flatnonzero(v >= 0.98 * speed)
    start = float(traj.t[at_speed[0]] - traj.t[0]) if at_speed.size else traj.duration
    stop = None
    if request.objective != "track":
        stop = float(traj.t[-1] - traj.t[at_speed[-1]]) if at_speed.size else traj.duration
    return {"start": start, "stop": stop, "speed": speed,
            "nominal_duration": float(nominal_duration(request.task))}


def _ipopt_options(opts: PlannerOptions, shape: Shape) -> dict:
    """IPOPT settings, measured on the benchmark problems (BENCHMARKS.md): the monotone
    barrier update takes a third fewer iterations than the adaptive default, from mu = 1e-2
    for minimum-time and energy problems and from 1e-4 for tracking (45 -> 23 iterations on
    the paper's circle); primal feasibility is held to 1e-9 so that limits hold to 1e-6
    relative."""
    base = {"print_time": False, "ipopt.print_level": 0, "ipopt.sb": "yes",
            "ipopt.tol": opts.tol, "ipopt.max_iter": opts.max_iter,
            "ipopt.acceptable_tol": 1e-5, "ipopt.acceptable_iter": 5,
            "ipopt.constr_viol_tol": 1e-9, "ipopt.acceptable_constr_viol_tol": 1e-9,
            "ipopt.mu_strategy": "monotone",
            "ipopt.mu_init": 1e-4 if shape.objective == "track" else 1e-2,
            "ipopt.linear_solver": "mumps"}
    warm = dict(base)
    warm.update({"ipopt.warm_start_init_point": "yes", "ipopt.mu_init": 1e-5,
                 "ipopt.warm_start_bound_push": 1e-7, "ipopt.warm_start_mult_bound_push": 1e-7,
                 "ipopt.warm_start_slack_bound_push": 1e-7})
    return {"cold": base, "warm": warm}


@dataclass
class _Setup:
    """Everything a solve needs beyond the problem structure."""

    shape: Shape
    start: np.ndarray  # (6,)
    bounds_end: list  # per phase: (lb, ub) arrays (6,) for the phase's last node
    durations_guess: np.ndarray
    fixed_durations: np.ndarray | None
    guess_X: np.ndarray  # (6, N+1)
    params: dict
    notes: list
    status: str
    obstacles: list  # (center, clearance) in slots
    duration_bounds: tuple[float, float] = (_MIN_DURATION, _MAX_DURATION)


class Planner:
    """Plans for one robot. Thread-safe; one solve at a time per problem shape."""

    def __init__(self, robot: Robot, options: PlannerOptions | None = None):
        self.robot = robot
        self.options = options or PlannerOptions()
        self.model = Model(robot)
        self.propagator = Propagator(self.model)
        self._problems: dict[Shape, Problem] = {}
        self._last: dict[Shape, dict] = {}
        self._lock = threading.Lock()
        self._shape_locks: dict[Shape, threading.Lock] = {}

    # ------------------------------------------------------------------ public

    def limits(self, request: PlanRequest | None = None) -> EffectiveLimits:
        """The limits this planner's plans keep: the physical ones less the tracking reserve."""
        return limits_for(self.robot, request, self.options.supply_fraction,
                          self.options.speed_fraction)

    def plan(self, request, warm: bool = False) -> Trajectory:
        """Plan ``request`` (PlanRequest, dict or JSON). ``warm``: start from the previous
        solution of the same problem shape (replanning)."""
        t_wall = time.perf_counter()
        if not isinstance(request, PlanRequest):
            request = parse_request(request)
        validate_against_robot(request, self.robot)
        limits = self.limits(request)
        setup = self._setup(request, limits)
        problem, build_time = self._problem(setup.shape)
        backoff = dict(_INITIAL_BACKOFF)
        iterations, solve_time = 0, 0.0
        with self._shape_lock(setup.shape):
            for attempt in range(_TIGHTENINGS + 1):
                solution, stats = self._solve(problem, setup, limits, warm or attempt > 0,
                                              backoff)
                iterations += stats.iterations
                solve_time += stats.solve_time
                traj = self._sample(problem, setup, solution, request.dt)
                violations = check_trajectory(self.robot, traj, request, limits=limits,
                                              limit_tolerance=1e-6)
                if not violations or not _tighten(backoff, violations):
                    break
        if violations:
            worst = max(violations, key=lambda v: v.relative)
            raise PlanError("solver_failed", f"the solution fails its own check: {worst}")
        stats = SolverStats(**{**stats.__dict__, "build_time": build_time,
                               "iterations": iterations, "solve_time": solve_time,
                               "wall_time": time.perf_counter() - t_wall})
        extra = {}
        if isinstance(request.task, (LineTask, CircleTask)):
            extra["timing"] = _path_timing(request, traj, setup)
        return Trajectory(traj.t, traj.pose, traj.velocity, traj.wheel_speed, traj.wheel_torque,
                          setup.status, tuple(setup.notes), stats, traj.control, extra)

    def cached_shapes(self) -> list[Shape]:
        return list(self._problems)

    def initial_guess(self, request) -> tuple[np.ndarray, np.ndarray]:
        """The guess a cold solve of ``request`` starts from: node states (6, N+1) and phase
        durations [s]."""
        if not isinstance(request, PlanRequest):
            request = parse_request(request)
        setup = self._setup(request, self.limits(request))
        return setup.guess_X, setup.durations_guess

    # ------------------------------------------------------------------ structure

    def _shape_lock(self, shape: Shape) -> threading.Lock:
        with self._lock:
            return self._shape_locks.setdefault(shape, threading.Lock())

    def _problem(self, shape: Shape) -> tuple[Problem, float]:
        with self._shape_lock(shape):
            problem = self._problems.get(shape)
            if problem is not None:
                return problem, 0.0
            t0 = time.perf_counter()
            problem = Problem(shape, self.model, "ipopt",
                              _ipopt_options(self.options, shape))
            problem.nlp.solver("cold")
            build = time.perf_counter() - t0
            self._problems[shape] = problem
            return problem, build

    # ------------------------------------------------------------------ tasks

    def _setup(self, request: PlanRequest, limits: EffectiveLimits) -> _Setup:
        task = request.task
        start = np.array([*request.start_pose, *request.start_velocity], float)
        if isinstance(task, (PoseTask, WaypointsTask)):
            return self._setup_points(request, limits, start)
        return self._setup_path(request, limits, start)

    def _obstacle_slots(self, request: PlanRequest, goals: list[np.ndarray]):
        """Obstacles as (center, clearance) with the margin reduced where the start or a
        goal lies inside it; an unused slot is a zero disc far away."""
        reach = self.robot.body.footprint_radius
        out = []
        for i, o in enumerate(request.obstacles):
            c = np.array(o.center)
            hard = o.radius + reach
            margin = request.margin
            for j, g in enumerate(goals):
                gap = np.linalg.norm(g - c) - hard
                if gap < 0:
                    field = "task.goal" if isinstance(request.task, PoseTask) else \
                        f"task.points[{j - 1}]"
                    raise PlanError("infeasible", f"the goal puts the robot's footprint inside "
                                                  f"obstacle {i} (by {-gap:.3f} m)", field)
                margin = min(margin, 0.999 * gap)
            out.append((c, hard + margin))
        slots = 0 if not out else 1 << (len(out) - 1).bit_length()
        while len(out) < slots:
            out.append((np.array([1e6, 1e6]), 0.0))
        return out, slots

    def _setup_points(self, request: PlanRequest, limits: EffectiveLimits, start) -> _Setup:
        task = request.task
        if isinstance(task, PoseTask):
            points = [task.goal]
        else:
            points = list(task.points)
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
            total = task.duration if task.duration is not None else None
            if total is None:
                t_min = self.plan(_as_time_request(request)).duration
                total = 1.5 * t_min
            fixed = durations / durations.sum() * total
            durations = fixed
        X = self._polyline_guess(shape, start, legs, durations, headings, speed, accel)
        return _Setup(shape, start, bounds_end, durations, fixed, X, {}, [], "optimal",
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
            c, sn = np.cos(phi), np.sin(phi)
            X[3, col + 1:col + n + 1] = c * vel[:, 0] + sn * vel[:, 1]
            X[4, col + 1:col + n + 1] = -sn * vel[:, 0] + c * vel[:, 1]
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
        force = np.sum(np.abs(K[:, 0])) * min(limits.wheel_torque, limits.envelope_torque)
        a = 0.4 * force / self.model.mass_matrix[0, 0]
        if limits.body_acceleration is not None:
            a = min(a, 0.8 * limits.body_acceleration)
        return a

    # ---------------------------------------------------------------- line / circle

    def _setup_path(self, request: PlanRequest, limits: EffectiveLimits, start) -> _Setup:
        task = request.task
        notes: list[str] = []
        status = "optimal"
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
        p0 = start[:2]
        phi0 = start[2]
        path_constrained = request.objective != "track"
        if isinstance(task, LineTask):
            th = math.radians(task.heading_deg)
            direction = np.array([math.cos(th), math.sin(th)])
            params = {"line": np.r_[p0, direction, phi0, speed]}
            length = speed * task.duration
            nominal_T = task.duration
            end_xy = p0 + length * direction
            end_phi = phi0
            rotate = False
        else:
            sense = -1.0 if task.clockwise else 1.0
            t0 = np.array([math.cos(phi0), math.sin(phi0)])
            centre = p0 + sense * task.radius * np.array([-t0[1], t0[0]])
            rel0 = p0 - centre
            theta0 = math.atan2(rel0[1], rel0[0])
            params = {"circle": np.r_[centre, task.radius, speed, sense, phi0, phi0 - theta0]}
            length = task.laps * 2 * math.pi * task.radius
            nominal_T = length / speed
            theta_end = theta0 + sense * 2 * math.pi * task.laps
            end_xy = centre + task.radius * np.array([math.cos(theta_end), math.sin(theta_end)])
            end_phi = phi0 + (sense * 2 * math.pi * task.laps if task.rotate else 0.0)
            rotate = task.rotate
        N = request.intervals
        shape = Shape(kind="line" if isinstance(task, LineTask) else "circle",
                      objective=request.objective, transcription=request.transcription,
                      intervals=(N,), body_speed=limits.body_speed is not None,
                      body_acceleration=limits.body_acceleration is not None,
                      rotate=rotate, path_constrained=path_constrained)
        lb, ub = np.full(6, -np.inf), np.full(6, np.inf)
        if path_constrained or isinstance(task, LineTask):  # every objective completes the
            lb[:3] = ub[:3] = [*end_xy, end_phi]  # length; a circle its laps ("winding")
        if path_constrained:
            lb[3:] = ub[3:] = 0.0
        if isinstance(task, CircleTask):
            params["winding"] = 2 * math.pi * task.laps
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
        X = self._path_guess(task, shape, start, params, speed, durations[0], path_constrained)
        return _Setup(shape, start, [(lb, ub)], durations, fixed, X, params, notes, status, [])

    def _path_guess(self, task, shape, start, params, speed, T, rest_to_rest):
        N = shape.total_intervals
        t = np.linspace(0, T, N + 1)
        if rest_to_rest:
            L = speed * T / 1.3 if shape.objective == "time" else speed * T
            s = guesslib.trapezoid(L, 1.5 * L / T, 4 * L / T**2, t)
            s_dot = np.gradient(s, t)
        else:
            s = speed * t
            s_dot = np.full_like(t, speed)
        X = np.zeros((6, N + 1))
        phi0 = start[2]
        if isinstance(task, LineTask):
            p0, d = params["line"][0:2], params["line"][2:4]
            X[0:2] = (p0[:, None] + d[:, None] * s)
            X[2] = phi0
            vw = d[:, None] * s_dot
        else:
            centre, R, _, sense = params["circle"][0:2], params["circle"][2], 0, \
                params["circle"][4]
            rel0 = start[:2] - centre
            theta = math.atan2(rel0[1], rel0[0]) + sense * s / R
            X[0] = centre[0] + R * np.cos(theta)
            X[1] = centre[1] + R * np.sin(theta)
            X[2] = phi0 + (theta - theta[0]) if task.rotate else phi0
            vw = sense * s_dot * np.vstack([-np.sin(theta), np.cos(theta)])
            X[5] = (sense * s_dot / R) if task.rotate else 0.0
        c, sn = np.cos(X[2]), np.sin(X[2])
        X[3] = c * vw[0] + sn * vw[1]
        X[4] = -sn * vw[0] + c * vw[1]
        X[:, 0] = start
        return X

    def _steady_usage(self, task, speed, start, limits: EffectiveLimits):
        """Largest share of any limit that the steady nominal motion at ``speed`` needs, and
        that limit's name. The torques are distributed to minimise the worst share (LP)."""
        model = self.model
        K = model.kinematic_matrix
        phi0 = start[2]
        samples = []
        if isinstance(task, LineTask):
            th = math.radians(task.heading_deg) - phi0
            samples.append((np.array([speed * math.cos(th), speed * math.sin(th), 0.0]),
                            np.zeros(3)))
        elif task.rotate:
            sense = -1.0 if task.clockwise else 1.0
            samples.append((np.array([speed, 0.0, sense * speed / task.radius]), np.zeros(3)))
        else:
            sense = -1.0 if task.clockwise else 1.0
            for a in np.linspace(0, 2 * math.pi, 24, endpoint=False):
                tw = np.array([math.cos(phi0 + sense * a), math.sin(phi0 + sense * a)])
                aw = sense * (speed**2 / task.radius) * np.array([-tw[1], tw[0]])
                c, s = math.cos(phi0), math.sin(phi0)
                Rt = np.array([[c, s], [-s, c]])
                samples.append((np.r_[Rt @ (speed * tw), 0.0], np.r_[Rt @ aw, 0.0]))
        worst, which = 0.0, "wheel_speed"
        for xi, xi_dot in samples:
            psi = K @ xi
            use = {"wheel_speed": np.max(np.abs(psi)) / limits.wheel_speed}
            if limits.body_speed is not None:
                use["body_speed"] = np.hypot(xi[0], xi[1]) / limits.body_speed
            if limits.body_acceleration is not None:
                a = xi_dot[:2] + xi[2] * np.array([-xi[1], xi[0]])
                use["body_acceleration"] = np.linalg.norm(a) / limits.body_acceleration
            # generalised force needed: M (xi_dot - xi_dot at zero torque)
            free = np.array(model.dynamics_fn(xi, np.zeros(model.n))).ravel()
            Q = model.mass_matrix @ (xi_dot - free)
            use["wheel_torque"] = self._torque_share(K, Q, psi, limits)
            name = max(use, key=use.get)
            if use[name] > worst:
                worst, which = use[name], name
        return worst, which

    @staticmethod
    def _torque_share(K, Q, psi, limits: EffectiveLimits) -> float:
        n = K.shape[0]
        # variables (tau, s): min s, K^T tau = Q, |tau + k psi| <= s E, |tau| <= s tau_max
        c = np.r_[np.zeros(n), 1.0]
        E, kt, tmax = limits.envelope_torque, limits.envelope_slope, limits.wheel_torque
        A, b = [], []
        for i in range(n):
            e = np.zeros(n + 1)
            e[i] = 1.0
            A += [np.r_[e[:n], -E], np.r_[-e[:n], -E], np.r_[e[:n], -tmax], np.r_[-e[:n], -tmax]]
            b += [-kt * psi[i], kt * psi[i], 0.0, 0.0]
        res = linprog(c, A_ub=np.array(A), b_ub=np.array(b),
                      A_eq=np.hstack([K.T, np.zeros((3, 1))]), b_eq=Q,
                      bounds=[(None, None)] * n + [(0, None)], method="highs")
        return float(res.x[-1]) if res.status == 0 else math.inf

    # ------------------------------------------------------------------ solve

    def _solve(self, problem: Problem, setup: _Setup, limits: EffectiveLimits, warm: bool,
               backoff: dict):
        nlp = problem.nlp
        a = nlp.new_arrays()
        shape = setup.shape
        n, N = problem.n, shape.total_intervals
        # states: start fixed, phase ends bounded, the rest free
        lbX = np.full((6, N + 1), -np.inf)
        ubX = np.full((6, N + 1), np.inf)
        lbX[:, 0] = ubX[:, 0] = setup.start
        for (lb, ub), node in zip(setup.bounds_end, problem.node_of_phase_end):
            lbX[:, node] = np.maximum(lbX[:, node], lb)
            ubX[:, node] = np.minimum(ubX[:, node], ub)
        nlp.set_w(a, "lbx", "X", lbX)
        nlp.set_w(a, "ubx", "X", ubX)
        tau = limits.wheel_torque * (1 - backoff["wheel_torque"])
        nlp.set_w(a, "lbx", "U", -tau)
        nlp.set_w(a, "ubx", "U", tau)
        if shape.free_time:
            nlp.set_w(a, "lbx", "T", setup.duration_bounds[0])
            nlp.set_w(a, "ubx", "T", setup.duration_bounds[1])
            nlp.set_w(a, "x0", "T", setup.durations_guess)
        else:
            nlp.set_p(a, "T", setup.fixed_durations)
        nlp.set_p(a, "envelope_slope", limits.envelope_slope)
        nlp.set_p(a, "torque_scale", limits.wheel_torque)
        nlp.set_g(a, "dynamics", 0.0, 0.0)
        w = limits.wheel_speed * (1 - backoff["wheel_speed"])
        nlp.set_g(a, "wheel_speed", -w, w)
        e = limits.envelope_torque * (1 - backoff["torque_envelope"])
        nlp.set_g(a, "envelope", -e, e)
        if shape.body_speed:
            v = limits.body_speed * (1 - backoff["body_speed"])
            nlp.set_g(a, "body_speed", -np.inf, v**2)
        if shape.body_acceleration:
            acc = limits.body_acceleration * (1 - backoff["body_acceleration"])
            nlp.set_g(a, "body_acceleration", -np.inf, acc**2)
        if shape.obstacle_slots:
            nlp.set_p(a, "obstacle_center", np.column_stack([c for c, r in setup.obstacles]))
            nlp.set_p(a, "obstacle_clearance",
                      [r + backoff["obstacle"] if r > 0 else 0.0 for c, r in setup.obstacles])
            nlp.set_g(a, "obstacle", 0.0, np.inf)
        for name, value in setup.params.items():
            if name == "winding":
                continue
            nlp.set_p(a, name, value)
        if shape.path_constrained:
            nlp.set_g(a, "on_path", 0.0, 0.0)
        if shape.kind == "circle":
            nlp.set_g(a, "turn", 0.0, np.inf)
            nlp.set_g(a, "winding", setup.params["winding"], setup.params["winding"])
        # initial guess
        previous = self._last.get(shape) if warm else None
        if previous is not None:
            a["x0"] = previous["x"].copy()
            lam_x, lam_g = previous["lam_x"], previous["lam_g"]
            # the start moved: blend the displacement into the guess, fading to zero at the
            # end, so that the warm point is nearly feasible again
            X = nlp.get(a["x0"], "X").copy()
            fade = np.linspace(1.0, 0.0, X.shape[1])
            X += np.outer(setup.start - X[:, 0], fade)
            nlp.set_w(a, "x0", "X", X)
            variant = "warm"
        else:
            nlp.set_w(a, "x0", "X", setup.guess_X)
            nlp.set_w(a, "x0", "U", self._guess_torques(setup, problem))
            if shape.transcription == "collocation":
                nlp.set_w(a, "x0", "Xc", self._collocation_guess(setup, problem))
            lam_x = lam_g = None
            variant = "cold"
        solver = nlp.solver(variant)
        kwargs = {k: a[k] for k in ("x0", "lbx", "ubx", "lbg", "ubg", "p")}
        if lam_x is not None:
            kwargs.update(lam_x0=lam_x, lam_g0=lam_g)
        t0 = time.perf_counter()
        res = solver(**kwargs)
        elapsed = time.perf_counter() - t0
        st = solver.stats()
        status = st.get("return_status", "")
        if status in _INFEASIBLE:
            raise PlanError("infeasible", "no trajectory keeps every limit and constraint "
                                          f"(IPOPT: {status})")
        if status not in _SUCCESS:
            raise PlanError("solver_failed", f"the solver stopped with {status} after "
                                             f"{st.get('iter_count', 0)} iterations")
        x = np.array(res["x"]).ravel()
        self._last[shape] = {"x": x, "lam_x": np.array(res["lam_x"]).ravel(),
                             "lam_g": np.array(res["lam_g"]).ravel()}
        stats = SolverStats(name="ipopt", iterations=int(st.get("iter_count", 0)),
                            solve_time=elapsed, transcription=shape.transcription,
                            intervals=N, warm_start=variant == "warm", return_status=status)
        solution = {"X": nlp.get(x, "X"), "U": nlp.get(x, "U"),
                    "T": nlp.get(x, "T").ravel() if shape.free_time else setup.fixed_durations}
        return solution, stats

    def _guess_torques(self, setup: _Setup, problem: Problem) -> np.ndarray:
        """Inverse dynamics of the guess, least norm: tau = K^+T M (xi_dot - xi_dot_free)."""
        X = setup.guess_X
        knots = problem.knot_times(setup.durations_guess)
        h = np.diff(knots)
        xi = X[3:6]
        xi_dot = np.diff(xi, axis=1) / h
        M, K = self.model.mass_matrix, self.model.kinematic_matrix
        pinv = np.linalg.pinv(K.T)
        U = np.zeros((problem.n, problem.shape.total_intervals))
        for k in range(U.shape[1]):
            free = np.array(self.model.dynamics_fn(xi[:, k], np.zeros(problem.n))).ravel()
            U[:, k] = pinv @ (M @ (xi_dot[:, k] - free))
        return np.clip(U, -0.9 * self.robot.wheel_torque_limit, 0.9 * self.robot.wheel_torque_limit)

    def _collocation_guess(self, setup: _Setup, problem: Problem) -> np.ndarray:
        X = setup.guess_X
        tau = problem.collocation_tau[1:]
        cols = []
        for k in range(X.shape[1] - 1):
            for tj in tau:
                cols.append((1 - tj) * X[:, k] + tj * X[:, k + 1])
        return np.column_stack(cols)

    # ------------------------------------------------------------------ output

    def _sample(self, problem: Problem, setup: _Setup, solution: dict, dt: float) -> Trajectory:
        knots = problem.knot_times(solution["T"])
        U = solution["U"].T  # (N, n)
        T = knots[-1]
        count = int(math.floor(T / dt + 1e-9))
        times = np.arange(count + 1) * dt
        if T - times[-1] > 1e-9 * max(1.0, T):
            times = np.append(times, T)
        else:
            times[-1] = T
        states = self.propagator.sample(setup.start, knots, U, times)
        states[:, 2] = np.unwrap(states[:, 2])
        control = Control(knots, U)
        torque = control.at(times)
        wheel = states[:, 3:6] @ self.model.kinematic_matrix.T
        return Trajectory(times, states[:, 0:3], states[:, 3:6], wheel, torque,
                          control=control)


def _tighten(backoff: dict, violations) -> bool:
    """Tighten the back-off of every violated limit; False if a violation is not a limit."""
    for v in violations:
        if v.kind == "obstacle":
            backoff["obstacle"] += 2 * v.size + 1e-6
        elif v.kind in backoff:
            backoff[v.kind] = min(0.05, backoff[v.kind] + 2 * v.relative)
        else:
            return False
    return True


def _nearest_angle(target: float, reference: float) -> float:
    """``target`` + 2 pi k closest to ``reference``."""
    return reference + math.remainder(target - reference, 2 * math.pi)


def _as_time_request(request: PlanRequest) -> PlanRequest:
    from dataclasses import replace

    return replace(request, objective="time")


__all__ += ["nominal_duration"]
