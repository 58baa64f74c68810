"""The optimal control problem in its general form, for IPOPT (multiple shooting or Radau
collocation): the pieces of :mod:`omniwheel.planner.stages` laid out as one NLP.

The NLP is an MX graph of per-interval SX functions mapped over the intervals (one RK4 step,
one collocation block, one stage cost, one constraint group), so its derivatives are mapped
too: compact to build, fast to evaluate. Constraints may couple stages here (the phase
durations, the circle's winding); :mod:`omniwheel.planner.stagewise` writes the same problem
stage-local for Fatrop. A built :class:`Problem` is cached by shape and reused for every
request of that shape.
"""

from __future__ import annotations

import casadi as ca
import numpy as np
from omniwheel.planner.nlp import Nlp, NlpBuilder
from omniwheel.planner.stages import (BODY_ACCELERATION, BODY_SPEED, COLLOCATION_DEGREE,
                                      DYNAMICS, OBSTACLE, ON_PATH, TORQUE_ENVELOPE, TURN,
                                      WHEEL_SPEED, WINDING, Shape, StageFunctions,
                                      envelope_torques, knot_times, parameter_sizes,
                                      wheel_speeds)
from omniwheel.plant.model import Model

__all__ = ["Problem"]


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
    """One built problem shape in the general form: the NLP, its solvers and the index maps."""

    def __init__(self, shape: Shape, model: Model, solver: str, options: dict,
                 compile_missing: bool = True):
        """``compile_missing`` False: the NLP runs on CasADi's VM unless its compiled library
        is in the disk cache already (``planner.nlp.Nlp``)."""
        self.shape = shape
        self.model = model
        self.n = model.n
        self.fn = StageFunctions(shape, model)
        b = NlpBuilder()
        N, P = shape.total_intervals, shape.phases
        X = b.variable("X", 6, N + 1)
        U = b.variable("U", model.n, N)
        T = b.variable("T", P) if shape.free_time else b.parameter("T", P)
        self.phase_of = np.repeat(np.arange(P), shape.intervals)
        self.node_of_phase_end = np.cumsum(shape.intervals)
        p = {name: b.parameter(name, *size)
             for name, size in parameter_sizes(shape, self.n).items()}
        # interval lengths h_k = T_phase / N_phase, a 1 x N row
        select = np.zeros((P, N))
        select[self.phase_of, np.arange(N)] = 1.0 / np.array(shape.intervals)[self.phase_of]
        H = ca.mtimes(T.T, ca.DM(select))
        points = self._dynamics(b, X, U, H)
        self._limits(b, X, U, points, p)
        self._path_constraints(b, X, p)
        objective = ca.sum2(self.fn.running_cost.map(N)(U, H, p["torque_scale"]))
        if shape.objective == "time":
            objective += ca.sum1(T)
        if self.fn.tracking_cost is not None:
            stage = self.fn.tracking_cost.map(N + 1)(X, ca.repmat(p[shape.kind], 1, N + 1))
            objective += ca.sum2(0.5 * H * (stage[:, :-1] + stage[:, 1:]))  # trapezoid rule
        self.nlp: Nlp = b.build(objective, solver, options, compile_missing)

    def _dynamics(self, b: NlpBuilder, X, U, H):
        """The dynamics constraints; returns the positions the obstacles keep clear of (the
        nodes', and the collocation points')."""
        N = self.shape.total_intervals
        X0, X1 = X[:, :-1], X[:, 1:]
        if self.shape.transcription == "multiple_shooting":
            b.constrain(DYNAMICS, X1 - self.fn.step.map(N)(X0, U, H))
            return X[0:2, :]
        d = COLLOCATION_DEGREE
        tau, C, D = _radau(d)
        self.collocation_tau = tau
        xs, us, hs = ca.SX.sym("x", 6), ca.SX.sym("u", self.n), ca.SX.sym("h")
        xc = ca.SX.sym("xc", 6, d)
        pts = [xs] + [xc[:, j] for j in range(d)]
        res = [hs * self.fn.ode(pts[j], us) - sum(C[r, j] * pts[r] for r in range(d + 1))
               for j in range(1, d + 1)]
        x_end = sum(D[r] * pts[r] for r in range(d + 1))
        block = ca.Function("radau", [xs, xc, us, hs], [ca.horzcat(*res), x_end]).map(N)
        Xc = b.variable("Xc", 6, d * N)
        residual, ends = block(X0, Xc, U, H)
        b.constrain(DYNAMICS, ca.horzcat(residual, X1 - ends))
        return ca.horzcat(X[0:2, :], Xc[0:2, :])

    def _limits(self, b: NlpBuilder, X, U, points, p) -> None:
        """The wheel speeds and the envelope, the optional body limits, the obstacles."""
        shape, fn = self.shape, self.fn
        N = shape.total_intervals
        X0, X1 = X[:, :-1], X[:, 1:]
        b.constrain(WHEEL_SPEED, wheel_speeds(fn.K, X))
        b.constrain(TORQUE_ENVELOPE, envelope_torques(U, p["envelope_slope"],
                                                      p["envelope_scale"], fn.K, X0, X1))
        if shape.body_speed:
            b.constrain(BODY_SPEED, fn.body_speed.map(N + 1)(X))
        if shape.body_acceleration:
            b.constrain(BODY_ACCELERATION, fn.body_acceleration.map(N)(X0, U, X1))
        if shape.obstacle_slots:
            m = points.shape[1]
            b.constrain(OBSTACLE, fn.obstacle.map(m)(points, p["obstacle_center"],
                                                     p["obstacle_clearance"]))

    def _path_constraints(self, b: NlpBuilder, X, p) -> None:
        """On the path (time and energy objectives), and for a circle, whatever the
        objective, progress: each interval turns forward, the laps add up."""
        shape = self.shape
        if not shape.on_a_path:
            return
        N = shape.total_intervals
        geometry = p[shape.kind]
        if shape.path_constrained:
            assert self.fn.path_errors is not None
            e = self.fn.path_errors.map(N + 1)(X, ca.repmat(geometry, 1, N + 1))
            b.constrain(ON_PATH, e[0:2, :])
        if shape.kind == "circle":
            turn = self.fn.turn(X[0:2, :-1], X[0:2, 1:], geometry)
            b.constrain(TURN, turn)
            b.constrain(WINDING, ca.sum2(turn))

    def knot_times(self, durations: np.ndarray) -> np.ndarray:
        """Times of the N+1 nodes for phase durations ``durations`` [s]."""
        return knot_times(self.shape, durations)
