"""The benchmark problem as the peers see it: CasADi expressions built from the exported
numbers alone (no omniwheel import: this runs in the peers' own venvs, on their CasADi).

The problem spec (written by benchmarks/bench_peers.py from the planner's stage-wise form,
planner/stagewise.py) holds eq. 5 as ``Model.export_dynamics`` gives it, the bounds of every
node and control, the limits after the planner's back-off, the obstacles, the path of a
circle and the planner's guess. The formulation is the planner's: state
``z = (x, y, phi, v1, v2, omega, h[, theta])``, control ``v = (tau[, dh])``, one RK4 step of
length ``h`` per interval, the torque-speed envelope at both ends of an interval, the
obstacles at every node, the winding as a state.
"""

from __future__ import annotations

import json
import time

import casadi as ca
import numpy as np


def load(path: str) -> dict:
    with open(path) as f:
        return json.load(f)


def dump(path: str, result: dict) -> None:
    with open(path, "w") as f:
        json.dump(result, f)


class Formulation:
    """Stage expressions of one spec, in SX."""

    def __init__(self, spec: dict):
        self.spec = spec
        m = spec["model"]
        self.B = np.array(m["input_matrix"])
        self.Q = np.array(m["quadratic"])
        self.K = np.array(m["kinematic_matrix"])
        self.n = m["n_wheels"]
        self.N = spec["N"]
        self.nz, self.nv = spec["nz"], spec["nv"]
        self.circle = spec["circle"]
        self.multiphase = spec["multiphase"]
        lim = spec["limits"]
        self.ke, self.tau_max = lim["slope"], lim["torque_scale"]
        self.obstacles = [tuple(o) for o in spec["obstacles"]]

    def ode(self, x, u):
        xi = x[3:6]
        phi = x[2]
        xi_dot = ca.mtimes(ca.DM(self.B), u) + 0.5 * ca.vertcat(
            *[ca.mtimes([xi.T, ca.DM(self.Q[i]), xi]) for i in range(3)])
        pose_dot = ca.vertcat(ca.cos(phi) * xi[0] - ca.sin(phi) * xi[1],
                              ca.sin(phi) * xi[0] + ca.cos(phi) * xi[1], xi[2])
        return ca.vertcat(pose_dot, xi_dot)

    def next_state(self, z, v):
        """The state after one interval, and that interval's turn about the circle's centre."""
        x, h, u = z[:6], z[6], v[:self.n]
        k1 = self.ode(x, u)
        k2 = self.ode(x + 0.5 * h * k1, u)
        k3 = self.ode(x + 0.5 * h * k2, u)
        k4 = self.ode(x + h * k3, u)
        x1 = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        parts = [x1, h + v[self.n] if self.multiphase else h]
        turn = None
        if self.circle:
            g = self.spec["path"]
            c0, sense = ca.DM(g[0:2]), g[4]
            a, b = x[0:2] - c0, x1[0:2] - c0
            turn = sense * ca.atan2(a[0] * b[1] - a[1] * b[0], ca.dot(a, b))
            parts.append(z[7] + turn)
        return ca.vertcat(*parts), turn

    def node_constraints(self, z):
        """(expression, lower, upper) of one node: wheel speeds, obstacles."""
        lim = self.spec["limits"]
        w = lim["wheel_speed"]
        out = [(ca.mtimes(ca.DM(self.K), z[3:6]), -w, w)]
        for cx, cy, r in self.obstacles:
            out.append((ca.sumsqr(z[0:2] - ca.DM([cx, cy])) - r**2, 0.0, np.inf))
        return out

    def stage_constraints(self, z, v):
        """(expression, lower, upper) of one interval besides the dynamics: the envelope at
        both ends and, on a circle, its turn."""
        e = self.spec["limits"]["envelope"]
        u = v[:self.n]
        z1, turn = self.next_state(z, v)
        K = ca.DM(self.K)
        out = [(ca.vertcat(u + self.ke * ca.mtimes(K, z[3:6]),
                           u + self.ke * ca.mtimes(K, z1[3:6])), -e, e)]
        if turn is not None:
            out.append((turn, 0.0, np.inf))
        return out

    def path_errors(self, x):
        g = self.spec["path"]
        centre, radius, speed, sense, phi0, delta0 = ca.DM(g[0:2]), g[2], g[3], g[4], g[5], g[6]
        rel = x[0:2] - centre
        dist = ca.sqrt(ca.sumsqr(rel) + 1e-12)
        radial = rel / dist
        tangent = sense * ca.vertcat(-radial[1], radial[0])
        vel = ca.vertcat(ca.cos(x[2]) * x[3] - ca.sin(x[2]) * x[4],
                         ca.sin(x[2]) * x[3] + ca.cos(x[2]) * x[4])
        if self.spec["rotate"]:
            want = ca.vertcat(np.cos(delta0) * radial[0] - np.sin(delta0) * radial[1],
                              np.sin(delta0) * radial[0] + np.cos(delta0) * radial[1])
            heading = want[0] * ca.sin(x[2]) - want[1] * ca.cos(x[2])
        else:
            heading = x[2] - phi0
        return ca.vertcat(dist - radius, heading, ca.dot(vel, tangent) - speed)

    def stage_cost(self, z, v):
        h, u = z[6], v[:self.n]
        reg = h * ca.sumsqr(u) / self.tau_max**2
        if self.spec["objective"] == "time":
            return h + self.spec["regularisation"] * reg
        w = self.spec["track_weights"]
        weights = ca.DM([w["cross"], w["heading"], w["speed"]])
        z1, _ = self.next_state(z, v)

        def squared(x):
            return ca.dot(weights, self.path_errors(x) ** 2)
        return 0.5 * h * (squared(z[:6]) + squared(z1[:6])) + w["torque"] * reg

    def duration(self, Z) -> float:
        return float(np.sum(np.asarray(Z)[6, :self.N]))


def timed(fn, repeats: int):
    """Wall times of ``repeats`` calls after one untimed call, and the last result."""
    out = fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return times, out
