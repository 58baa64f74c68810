"""The benchmark problem as a peer's author reads it: numbers and CasADi expressions only.

No omniwheel import: this runs in the peers' own venvs (rockit on its CasADi, acados on the
CasADi 3.6 its wheel ships). ``benchmarks/bench_peers.py`` writes the problem as JSON
(``spec``): eq. 5 as ``Model.export_dynamics`` gives it (``xi_dot = B tau + 1/2 xi' Q_i xi``,
wheel speeds ``K xi``), the start, each phase's end bounds and interval count, the limits
after the planner's back-off, the obstacles (centre, clearance), a circle's geometry and
winding, the objective's weights and the planner's guess.

The problem (every entrant's, whatever the tool's own way of writing it):

* states ``x = (x, y, phi, v1, v2, omega)``, controls the wheel torques ``u``, held constant
  over each of N intervals; each phase of free duration ``T_i`` has ``n_i`` equal intervals;
* dynamics: one RK4 step per interval (:func:`rk4`);
* ``|u| <= tau`` (the torque box), ``|K xi| <= w`` at every node, the torque-speed envelope
  ``|s (u_k + k_e K xi)| <= e`` at both ends of each interval, every obstacle's disc
  ``|p - c|^2 >= r^2`` at every node;
* minimum time: ``sum T_i + rho sum_k h_k |u_k|^2 / tau_ref^2``;
* the circle (tracking): the trapezoid sum of ``w . e(x)^2`` (cross-track, heading, speed
  errors: :func:`path_errors`) plus ``w_u sum_k h |u_k|^2 / tau_ref^2``, each interval
  turning forward about the centre (:func:`turn`) and the turns adding up to the laps.
"""

from __future__ import annotations

import json
import math

import casadi as ca
import numpy as np

INF = float("inf")


def load(path: str) -> dict:
    with open(path) as f:
        return json.load(f)


class Spec:
    """One problem: the JSON's fields as arrays, and its expressions."""

    def __init__(self, spec: dict):
        self.raw = spec
        m = spec["model"]
        self.B, self.Q = np.array(m["input_matrix"]), np.array(m["quadratic"])
        self.K = np.array(m["kinematic_matrix"])
        self.n = int(m["n_wheels"])
        self.kind, self.objective = spec["kind"], spec["objective"]
        self.intervals = [int(k) for k in spec["intervals"]]
        self.N = sum(self.intervals)
        self.start = np.array(spec["start"], float)
        self.ends = [(_array(e["lb"]), _array(e["ub"])) for e in spec["phase_ends"]]
        self.duration_bounds = tuple(spec["duration_bounds"])
        lim = spec["limits"]
        self.w_max, self.envelope = lim["wheel_speed"], lim["envelope"]
        self.slope, self.scale = np.array(lim["slope"]), np.array(lim["scale"])
        self.tau_max, self.tau_ref = lim["torque"], lim["torque_reference"]
        self.obstacles = [tuple(o) for o in spec["obstacles"]]
        self.circle = spec.get("circle")
        self.weights = spec["weights"]
        self.tol = spec["tol"]
        g = spec["guess"]
        self.guess_X, self.guess_U = np.array(g["X"]), np.array(g["U"])
        self.guess_T = np.array(g["durations"], float)

    # ---------------------------------------------------------------- the model

    def ode(self, x, u):
        """Eq. 5 and the pose's rate: the state's derivative."""
        xi, phi = x[3:6], x[2]
        xi_dot = ca.mtimes(ca.DM(self.B), u) + 0.5 * ca.vertcat(
            *[ca.mtimes([xi.T, ca.DM(self.Q[i]), xi]) for i in range(3)])
        return ca.vertcat(ca.cos(phi) * xi[0] - ca.sin(phi) * xi[1],
                          ca.sin(phi) * xi[0] + ca.cos(phi) * xi[1], xi[2], xi_dot)

    def rk4(self, x, u, h):
        """The state after one interval of length ``h``: one RK4 step."""
        k1 = self.ode(x, u)
        k2 = self.ode(x + h / 2 * k1, u)
        k3 = self.ode(x + h / 2 * k2, u)
        k4 = self.ode(x + h * k3, u)
        return x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)

    def wheel_speeds(self, x):
        return ca.mtimes(ca.DM(self.K), x[3:6])

    def envelope_rows(self, u, x):
        """``u + k_e K xi`` (n), bounded by ``+-e / s`` (:meth:`envelope_bound`)."""
        return u + ca.DM(self.slope) * self.wheel_speeds(x)

    def envelope_bound(self) -> np.ndarray:
        return self.envelope / self.scale

    def clearances(self, p):
        """``|p - c|^2 - r^2`` of every obstacle (>= 0)."""
        return ca.vertcat(*[ca.sumsqr(p - ca.DM([cx, cy])) - r**2
                            for cx, cy, r in self.obstacles])

    # ---------------------------------------------------------------- the circle

    def path_errors(self, x, centre):
        """Cross-track, heading and speed errors (3) on the circle about ``centre``."""
        c = self.circle
        rel = x[0:2] - centre
        dist = ca.sqrt(ca.sumsqr(rel) + 1e-12)
        radial = rel / dist
        tangent = c["sense"] * ca.vertcat(-radial[1], radial[0])
        phi = x[2]
        vel = ca.vertcat(ca.cos(phi) * x[3] - ca.sin(phi) * x[4],
                         ca.sin(phi) * x[3] + ca.cos(phi) * x[4])
        if c["rotate"]:  # the body keeps its angle to the radius
            d = c["body_angle"]
            want = ca.vertcat(math.cos(d) * radial[0] - math.sin(d) * radial[1],
                              math.sin(d) * radial[0] + math.cos(d) * radial[1])
            heading = want[0] * ca.sin(phi) - want[1] * ca.cos(phi)
        else:
            heading = phi - c["heading"]
        return ca.vertcat(dist - c["radius"], heading, ca.dot(vel, tangent) - c["speed"])

    def tracking(self, x, centre):
        """The tracking integrand ``w . e^2`` at one node."""
        w = self.weights
        e = self.path_errors(x, centre)
        return w["cross"] * e[0]**2 + w["heading"] * e[1]**2 + w["speed"] * e[2]**2

    def turn(self, p0, p1, centre):
        """The angle from ``p0`` to ``p1`` about ``centre``, positive in the circle's sense."""
        a, b = p0 - centre, p1 - centre
        return self.circle["sense"] * ca.atan2(a[0] * b[1] - a[1] * b[0], ca.dot(a, b))

    def effort_weight(self) -> float:
        """The weight of ``h |u|^2 / tau_ref^2``: the regularisation or the torque term."""
        return self.weights["torque"] if self.objective == "track" else self.weights["regularisation"]


def _array(values) -> np.ndarray:
    return np.array([INF if v is None else v for v in values], float) if values else np.array([])


def fixed(lb: np.ndarray, ub: np.ndarray) -> np.ndarray:
    """The indices a phase end fixes (its lower and upper bounds equal)."""
    return np.flatnonzero(np.isfinite(lb) & (lb == ub))


def finite_or(values: np.ndarray, big: float) -> np.ndarray:
    """``values`` with infinities replaced by ``+-big`` (solvers that take no infinity)."""
    return np.clip(np.where(np.isfinite(values), values, np.sign(values) * big), -big, big)
