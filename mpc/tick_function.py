"""Everything a tick computes before OSQP, in one compiled call.

From the reference's poses and velocities on the horizon's grid, the disturbance estimate,
the measured state, the last setpoint and the limits: the reference states and feedforward
setpoints (``Mpc._reference_inputs``'s), the linearisation along them (``mpc.prediction``'s
mapped Jacobians), the QP's bounds and linear cost, and the constraint matrix's values in
OSQP's order (``QpLayout.A_data``'s). The controller fills its input buffers, calls it once,
and reads its outputs in place: the numerical work of a tick is one native function, so
what remains in Python is the glue around OSQP (BENCHMARKS.md: the tick against bare OSQP).
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from omniwheel.mpc.wheel_response import WheelResponse
from omniwheel.mpc.prediction import NX, PredictionModel
from omniwheel.mpc.qp import QpLayout
from omniwheel.plant.compiled import bind_buffers, compile_function
from omniwheel.plant.model import model_for

__all__ = ["TickAssembly"]


class TickAssembly:
    """The compiled tick of horizon ``layout.N``, bound to buffers it owns.

    Inputs (write them, then call :meth:`evaluate`): ``pose``, ``xi`` (N+2, 3) the
    reference at ``t - dt .. t + N dt``; ``disturbance`` (3); ``x0`` (9) the measured state;
    ``last`` (n) the last setpoint clamped into the limits; ``limits`` (2) the wheel speed
    limit and the rate limit per period (may be inf).
    Outputs: ``x_ref`` (N+1, 9), ``r_ref`` (N, n), ``F0`` (9), ``A0`` (9, 9) row-major
    transposed (``A0.T`` is the Jacobian), ``B0`` (n, 9) likewise, ``Ax`` (nnz A), ``lower``,
    ``upper`` (m), ``q`` (nz).
    """

    def __init__(self, model: PredictionModel, response: WheelResponse, layout: QpLayout,
                 kinematic: np.ndarray, null_q: np.ndarray):
        N, n, S = layout.N, layout.n, 6
        pose = ca.MX.sym("pose", 3, N + 2)
        xi = ca.MX.sym("xi", 3, N + 2)
        d = ca.MX.sym("d", 3)
        x0 = ca.MX.sym("x0", NX)
        last = ca.MX.sym("last", n)
        limits = ca.MX.sym("limits", 2)
        # the reference states and the feedforward (Mpc._reference_inputs)
        xi_prev, xi_now = xi[:, :-1], xi[:, 1:]
        x_ref = ca.vertcat(pose[:, 1:], xi_now, xi_prev)  # 9 x (N+1)
        drive = (xi_now[:, 1:] - ca.DM(response.A1) @ xi_now[:, :-1]
                 - ca.DM(response.A2) @ xi_prev[:, :-1])
        u = ca.DM(response.B_inv) @ drive - ca.repmat(d, 1, N)
        r_ref = ca.DM(kinematic) @ u  # n x N
        # the linearisation along the horizon (the prediction model's, mapped)
        F, A, B = model.linearise_sx.map(N)(x_ref[:, :-1], r_ref, ca.repmat(d, 1, N))
        c = F - x_ref[:, 1:]
        dx0 = x0 - x_ref[:, 0]
        Ak = [A[:, NX * k:NX * (k + 1)] for k in range(N)]
        Bk = [B[:, n * k:n * (k + 1)] for k in range(N)]
        rhs = c[:S, :]
        first = rhs[:, 0] + Ak[0][:S, :] @ dx0  # pose, xi and xi- of now are known
        second = rhs[:, 1] + Ak[1][:S, 6:9] @ dx0[3:6]  # xi- of the next stage: xi of now
        dynamics = ca.vec(ca.horzcat(first, second, rhs[:, 2:]))
        lim, rate = limits[0], limits[1]
        r_flat = ca.vec(r_ref)
        step = ca.vec(r_ref[:, :-1] - r_ref[:, 1:])
        lower = ca.vertcat(dynamics, -lim - r_flat, last - rate - r_ref[:, 0], step - rate)
        upper = ca.vertcat(dynamics, lim - r_flat, last + rate - r_ref[:, 0], step + rate)
        q = ca.vertcat(ca.MX(S * N, 1), ca.vec(ca.DM(null_q.T) @ r_ref))
        if layout.envelope is not None:
            env_lower, env_upper, env_q = _envelope_bounds(layout, model, x_ref, x0)
            lower, upper = ca.vertcat(lower, env_lower), ca.vertcat(upper, env_upper)
            q = ca.vertcat(q, env_q)
        # the matrix values in QpLayout's listed order, then OSQP's (A_perm)
        listed = ca.vertcat(
            ca.DM.ones(S * N),
            *[-ca.vec(Ak[k][:S, :S].T) for k in range(1, N)],
            *[-ca.vec(Ak[k][:S, 6:9].T) for k in range(2, N)],
            *[-ca.vec(Bk[k][:S, :].T) for k in range(N)],
            ca.DM(layout._A_fixed))
        Ax = listed[layout.A_perm.tolist()]
        outputs = [x_ref, r_ref, F[:, 0], Ak[0], Bk[0], Ax, lower, upper, q]
        # dense: the buffer interface passes stored entries only
        f = ca.Function("mpc_tick", [pose, xi, d, x0, last, limits],
                        [ca.densify(o) for o in outputs])
        self.function = compile_function(f)
        m, nz = layout.m, layout.nz
        self.pose, self.xi = np.zeros((N + 2, 3)), np.zeros((N + 2, 3))
        self.disturbance, self.x0 = np.zeros(3), np.zeros(NX)
        self.last, self.limits = np.zeros(n), np.zeros(2)
        self.x_ref, self.r_ref = np.zeros((N + 1, NX)), np.zeros((N, n))
        self.F0, self.A0, self.B0 = np.zeros(NX), np.zeros((NX, NX)), np.zeros((n, NX))
        self.Ax, self.lower = np.zeros(layout.A_perm.size), np.zeros(m)
        self.upper, self.q = np.zeros(m), np.zeros(nz)
        self._buffer, self.evaluate = bind_buffers(
            self.function,
            (self.pose, self.xi, self.disturbance, self.x0, self.last, self.limits),
            (self.x_ref, self.r_ref, self.F0, self.A0, self.B0, self.Ax, self.lower,
             self.upper, self.q))


def _envelope_bounds(layout: QpLayout, model: PredictionModel, x_ref, x0):
    """The envelope rows' bounds (``qp.EnvelopeRows``) about the reference, and the slacks'
    linear cost: per stage, ``-E - c <= row + s`` and ``row - s <= E - c`` with ``c`` the
    reference's own row (stage 0 from the measured velocity, which is no variable) and the
    velocity terms of eq. 5 at the stage's start."""
    env = layout.envelope
    assert env is not None
    N, n = layout.N, layout.n
    body = model_for(model.robot)
    xi = ca.SX.sym("xi", 3)
    bias = ca.Function("bias", [xi], [-ca.DM(body.mass_matrix) @ body.dynamics(
        xi, ca.DM.zeros(n))])  # M xi_dot + bias = K' tau: the bias of eq. 5
    start = ca.horzcat(x0[3:6], x_ref[3:6, 1:N])  # each stage's first velocity
    c = (ca.DM(env.a) @ x_ref[3:6, 1:] + ca.DM(env.b) @ start
         + ca.DM(env.torque) @ bias.map(N)(start))
    E = ca.repmat(ca.DM(env.bound), 1, N)
    inf = ca.DM.inf(n, N)
    lower = ca.vertcat(-inf, -E - c)  # per stage: its n upper rows, then its n lower rows
    upper = ca.vertcat(E - c, inf)
    return (ca.vertcat(ca.vec(lower), ca.DM.zeros(N)),
            ca.vertcat(ca.vec(upper), ca.DM.inf(N)),
            ca.vertcat(ca.DM.ones(N) * env.linear, ca.DM.zeros(layout.nl)))
