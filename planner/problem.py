"""The optimal control problem on eq. 5 and its two transcriptions.

States ``x = (x, y, phi, v1, v2, omega)`` (pose and body velocities), controls the wheel axle
torques ``tau`` (n). Torques, not voltages: the torque is what eq. 5 takes and what the
motor's envelope bounds, the constraints stay linear in it, and the armature lag (3.4 ms) is
far below the planning resolution (tens of ms). The dynamics are ``plant.model.Model``'s
expressions, never retyped.

A :class:`Shape` fixes the structure (task family, objective, transcription, intervals per
phase, obstacle slots, which optional constraints exist); everything else (start, goal,
obstacles, limits, path geometry, durations) enters as bounds and parameters. A built
:class:`Problem` is cached by shape and reused for every request of that shape.

The NLP is an MX graph of per-interval SX functions mapped over the intervals (one RK4 step,
one collocation block, one stage cost), so its derivatives are mapped too: compact to build,
fast to evaluate.

Constraints, per interval ``k`` with its torque ``u_k`` held over ``[t_k, t_k+1]``:

* dynamics: multiple shooting (RK4, ``SHOOTING_SUBSTEPS`` steps per interval) or Radau IIA
  collocation of degree 3;
* torque box ``|u| <= tau_max`` (variable bounds);
* torque-speed envelope ``|u_k + k_e psi_dot| <= f M_stall`` at both ends of the interval
  (``psi_dot = K xi``; linear in both, so it holds inside wherever the wheel speed is
  monotone over the interval);
* wheel speeds ``|K xi| <= w_max`` at every node;
* optional ``|v| <= v_max`` and ``|a| <= a_max`` (body acceleration, world frame);
* circular obstacles: ``|p - c|^2 >= r^2`` at every node (and collocation point), with
  ``r`` = obstacle radius + footprint radius + margin;
* start and end conditions as bounds on the first and last nodes.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import casadi as ca
import numpy as np
from omniwheel.planner.nlp import Nlp, NlpBuilder
from omniwheel.plant.model import Model, rk4, to_world
from omniwheel.plant.motor import MotorParameters, torque_per_amp

__all__ = ["COLLOCATION_DEGREE", "SHOOTING_SUBSTEPS", "TRACK_WEIGHTS", "Problem", "Shape",
           "copper_loss_per_torque2", "knot_times", "path_error_function", "turn_about"]

SHOOTING_SUBSTEPS = 1
COLLOCATION_DEGREE = 3
REGULARISATION = 1e-5  # weight of sum h |u / tau_max|^2 in time objectives
# Tracking weights (docs/planner.md): cross-track [1/m^2], heading [1/rad^2], speed [s^2/m^2]
TRACK_WEIGHTS = {"cross": 1e4, "heading": 1e3, "speed": 10.0, "torque": 1e-2}

Kind = Literal["pose", "waypoints", "line", "circle"]


@dataclass(frozen=True)
class Shape:
    kind: Kind
    objective: str  # time | energy | track
    transcription: str  # multiple_shooting | collocation
    intervals: tuple[int, ...]  # per phase
    obstacle_slots: int = 0
    body_speed: bool = False
    body_acceleration: bool = False
    rotate: bool = False  # circle
    path_constrained: bool = False  # line/circle with time or energy: stay on the path

    @property
    def free_time(self) -> bool:
        """Minimum time; and a line or circle followed (``track``), whose duration is what it
        takes to cover the whole length from rest at the nominal speed."""
        return self.objective == "time" or (self.objective == "track"
                                             and self.kind in ("line", "circle"))

    @property
    def phases(self) -> int:
        return len(self.intervals)

    @property
    def total_intervals(self) -> int:
        return sum(self.intervals)


def path_error_function(shape: Shape) -> ca.Function:
    """``path_errors(x, g)``: the cross-track, heading and speed errors (3,) of state ``x``
    on a line or circle of geometry ``g``.

    line, ``g`` (6): origin (2), unit direction (2), heading, speed;
    circle, ``g`` (7): centre (2), radius, speed, sense (+1 counter-clockwise), initial
    heading, and the initial angle of the body to the radius (held when it rotates)."""
    x = ca.SX.sym("x", 6)
    px, heading = x[0:2], x[2]
    vel_world = to_world(heading, x[3:5])
    if shape.kind == "line":
        g = ca.SX.sym("g", 6)
        origin, direction, phi0, speed = g[0:2], g[2:4], g[4], g[5]
        normal = ca.vertcat(-direction[1], direction[0])
        cross = ca.dot(px - origin, normal)
        heading_err = heading - phi0
        along = ca.dot(vel_world, direction)
    else:
        g = ca.SX.sym("g", 7)
        centre, radius, speed, sense, phi0, delta0 = g[0:2], g[2], g[3], g[4], g[5], g[6]
        rel = px - centre
        dist = ca.sqrt(ca.sumsqr(rel) + 1e-12)
        radial = rel / dist
        tangent = sense * ca.vertcat(-radial[1], radial[0])
        cross = dist - radius
        along = ca.dot(vel_world, tangent)
        if shape.rotate:
            # the body keeps its angle to the radius: sin(phi - theta - delta0) = 0
            want = to_world(delta0, radial)  # the radius turned by delta0
            heading_err = want[0] * ca.sin(heading) - want[1] * ca.cos(heading)
        else:
            heading_err = heading - phi0
    return ca.Function("path_errors", [x, g], [ca.vertcat(cross, heading_err, along - speed)])


def turn_about(a, b, sense):
    """The angle [rad] from ``a`` to ``b`` (2 x m, positions relative to a centre) about the
    centre, positive in the circle's sense (``sense`` +1 counter-clockwise): one interval's
    progress around a circle."""
    return sense * ca.atan2(a[0, :] * b[1, :] - a[1, :] * b[0, :], ca.sum1(a * b))


def copper_loss_per_torque2(robot) -> float:
    """``R / k^2`` [W / (N m)^2]: the copper loss of a wheel per squared wheel torque (the
    wheel torque is ``k`` times the armature current): the energy objective's weight."""
    m = MotorParameters.from_motor(robot.motor)
    return float(m.resistance) / float(torque_per_amp(m)) ** 2


def knot_times(shape: Shape, durations) -> np.ndarray:
    """Times of the N+1 nodes of ``shape`` for phase durations ``durations`` [s]."""
    steps = np.concatenate([[0.0]] + [np.full(n, d / n) for n, d in
                                      zip(shape.intervals, durations)])
    return np.cumsum(steps)


def _radau(degree: int):
    """Radau IIA collocation: points tau (degree + 1, with 0), derivative matrix C, continuity
    D (``x(1) = sum D_r x_r``)."""
    tau = np.append(0.0, ca.collocation_points(degree, "radau"))
    C = np.zeros((degree + 1, degree + 1))
    D = np.zeros(degree + 1)
    for j in range(degree + 1):
        poly = np.poly1d([1.0])
        for r in range(degree + 1):
            if r != j:
                poly *= np.poly1d([1.0, -tau[r]]) / (tau[j] - tau[r])
        D[j] = poly(1.0)
        dpoly = np.polyder(poly)
        for r in range(degree + 1):
            C[j, r] = dpoly(tau[r])
    return tau, C, D


class Problem:
    """One built problem shape: the NLP, its solvers and the index maps."""

    def __init__(self, shape: Shape, model: Model, solver: str, options: dict,
                 compile_missing: bool = True):
        """``compile_missing`` False: the NLP runs on CasADi's VM unless its compiled library
        is in the disk cache already (``planner.nlp.Nlp``)."""
        self.shape = shape
        self.model = model
        robot = model.robot
        n = model.n
        self.n = n
        b = NlpBuilder()
        N = shape.total_intervals
        P = shape.phases
        X = b.variable("X", 6, N + 1)
        U = b.variable("U", n, N)
        T = b.variable("T", P) if shape.free_time else b.parameter("T", P)
        phase_of = np.repeat(np.arange(P), shape.intervals)
        self.phase_of = phase_of
        self.node_of_phase_end = np.cumsum(shape.intervals)
        # interval lengths h_k = T_phase / N_phase, a 1 x N row
        select = np.zeros((P, N))
        select[phase_of, np.arange(N)] = 1.0 / np.array(shape.intervals)[phase_of]
        H = ca.mtimes(T.T, ca.DM(select))

        xs, us, hs = ca.SX.sym("x", 6), ca.SX.sym("u", n), ca.SX.sym("h")
        f = model.ode_fn(xs, us)
        ode = ca.Function("ode", [xs, us], [f])
        K = ca.DM(model.kinematic_matrix)
        X0, X1 = X[:, :-1], X[:, 1:]

        # -------------------------------------------------------------- dynamics
        extra_points = None
        if shape.transcription == "multiple_shooting":
            y = rk4(ode, xs, hs, us, steps=SHOOTING_SUBSTEPS)
            step = ca.Function("rk4", [xs, us, hs], [y]).map(N)
            b.constrain("dynamics", X1 - step(X0, U, H))
        else:
            d = COLLOCATION_DEGREE
            tau, C, D = _radau(d)
            self.collocation_tau = tau
            xc = ca.SX.sym("xc", 6, d)
            pts = [xs] + [xc[:, j] for j in range(d)]
            res = [hs * ode(pts[j], us) - sum(C[r, j] * pts[r] for r in range(d + 1))
                   for j in range(1, d + 1)]
            x_end = sum(D[r] * pts[r] for r in range(d + 1))
            block = ca.Function("radau", [xs, xc, us, hs], [ca.horzcat(*res), x_end]).map(N)
            Xc = b.variable("Xc", 6, d * N)
            residual, ends = block(X0, Xc, U, H)
            b.constrain("dynamics", ca.horzcat(residual, X1 - ends))
            extra_points = Xc[0:2, :]

        # -------------------------------------------------------------- limits
        b.constrain("wheel_speed", K @ X[3:6, :])
        ke = b.parameter("envelope_slope", 1)
        b.constrain("envelope", ca.vertcat(U + ke * (K @ X0[3:6, :]), U + ke * (K @ X1[3:6, :])))
        if shape.body_speed:
            b.constrain("body_speed", X[3, :] ** 2 + X[4, :] ** 2)
        if shape.body_acceleration:
            a = model.body_acceleration(xs[3:6], f[3:6])  # body frame; |a| is frame-free
            acc = ca.Function("acc", [xs, us], [ca.sumsqr(a)]).map(N)
            b.constrain("body_acceleration", ca.vertcat(acc(X0, U), acc(X1, U)))
        if shape.obstacle_slots:
            centers = b.parameter("obstacle_center", 2, shape.obstacle_slots)
            radii = b.parameter("obstacle_clearance", shape.obstacle_slots)
            pts2 = X[0:2, :] if extra_points is None else ca.horzcat(X[0:2, :], extra_points)
            rows = []
            for j in range(shape.obstacle_slots):
                diff = pts2 - ca.repmat(centers[:, j], 1, pts2.shape[1])
                rows.append(ca.sum1(diff**2) - radii[j] ** 2)
            b.constrain("obstacle", ca.vertcat(*rows))

        # -------------------------------------------------------------- objective
        tau_max = b.parameter("torque_scale", 1)
        reg = ca.sum2(H * ca.sum1(U**2)) / tau_max**2
        if shape.objective == "time":
            objective = ca.sum1(T) + REGULARISATION * reg
        elif shape.objective == "energy":
            copper = ca.sum2(H * ca.sum1(U**2)) * copper_loss_per_torque2(robot)  # [J]
            objective = copper + REGULARISATION * reg
        else:
            objective = self._tracking(b, X, H, N, shape) + TRACK_WEIGHTS["torque"] * reg
        self._path_constraints(b, X, N, shape)
        self.nlp: Nlp = b.build(objective, solver, options, compile_missing)

    # ------------------------------------------------------------------ paths

    def _path_errors(self, b: NlpBuilder, shape: Shape):
        """Path geometry parameters and the function (cross, heading, speed errors) of a node
        (declared once per problem, shared by the tracking cost and the path constraints)."""
        cached = getattr(self, "_path_cache", None)
        if cached is None:
            cached = self._path_cache = self._declare_path(b, shape)
        return cached

    def _declare_path(self, b: NlpBuilder, shape: Shape):
        errors = path_error_function(shape)
        geometry = b.parameter(shape.kind, errors.size1_in(1))
        self.path_errors = errors
        return errors, geometry

    def _tracking(self, b, X, H, N, shape):
        errors, geometry = self._path_errors(b, shape)
        w = TRACK_WEIGHTS
        e = errors.map(N + 1)(X, ca.repmat(geometry, 1, N + 1))  # 3 x (N+1)
        weights = ca.DM([w["cross"], w["heading"], w["speed"]])
        stage = ca.mtimes(weights.T, e**2)  # 1 x (N+1)
        return ca.sum2(0.5 * H * (stage[:, :-1] + stage[:, 1:]))  # trapezoidal rule

    def _path_constraints(self, b, X, N, shape):
        """On the path (time and energy objectives), and for a circle, whatever the
        objective, progress: each interval turns forward, the laps add up."""
        if shape.kind not in ("line", "circle"):
            return
        errors, geometry = self._path_errors(b, shape)
        if shape.path_constrained:
            e = errors.map(N + 1)(X, ca.repmat(geometry, 1, N + 1))
            b.constrain("on_path", e[0:2, :])
        if shape.kind == "circle":
            # progress around the centre: each interval turns by a non-negative angle
            c0, sense = geometry[0:2], geometry[4]
            A = X[0:2, :-1] - ca.repmat(c0, 1, N)
            B = X[0:2, 1:] - ca.repmat(c0, 1, N)
            turn = turn_about(A, B, sense)
            b.constrain("turn", turn)
            b.constrain("winding", ca.sum2(turn))

    # ------------------------------------------------------------------ helpers

    def knot_times(self, durations: np.ndarray) -> np.ndarray:
        """Times of the N+1 nodes for phase durations ``durations`` [s]."""
        return knot_times(self.shape, durations)
