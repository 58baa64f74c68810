"""The MPC's prediction model: pose kinematics of eq. 5 plus the identified wheel response.

State ``x = (x, y, phi, v1, v2, omega, v1-, v2-, omega-)`` (pose, body velocity now and one
period ago), input the wheel-speed setpoints ``r`` (n), and ``d`` (3) the estimated velocity
deficit of the real wheels (friction, spread, faults; the controller's disturbance
observer). One period ``dt``::

    u      = K^+ r + d                               (eq. 3, least squares)
    xi+    = A1 xi + A2 xi- + B u                    (mpc.wheel_response)
    pose+  = pose + dt * pose_rate(pose_mid, xi_mid) (explicit midpoint; pose_rate is
                                                      plant.model.Model.pose_rate)

written once in CasADi; the MPC evaluates it and its Jacobians along the whole horizon in one
call of a mapped, natively compiled function.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from omniwheel.plant.compiled import compile_function
from omniwheel.plant.model import Model
from omniwheel.plant.robot import Robot
from omniwheel.mpc.wheel_response import WheelResponse

__all__ = ["PredictionModel"]

NX = 9


class PredictionModel:
    """The MPC's prediction model: the body on eq. 3 behind the identified wheel response,
    linearised each tick."""

    def __init__(self, robot: Robot, response: WheelResponse, horizon: int):
        self.robot = robot
        self.response = response
        self.dt = response.dt
        self.n = robot.n_wheels
        self.K = robot.kinematic_matrix
        self.K_pinv = np.linalg.pinv(self.K)
        x = ca.SX.sym("x", NX)
        r = ca.SX.sym("r", self.n)
        d = ca.SX.sym("d", 3)
        f = self.step(x, r, d)
        self.step_fn = ca.Function("predict", [x, r, d], [f], ["x", "r", "d"], ["x_next"])
        # dense outputs: the controller reads them through CasADi's buffer interface, which
        # passes the stored entries only
        lin = ca.Function("linearise", [x, r, d], [f, ca.densify(ca.jacobian(f, x)),
                                                    ca.densify(ca.jacobian(f, r))])
        self.linearise_sx = lin  # one period, symbolic: mpc.tick_function maps it into the tick
        self.linearise = compile_function(
            ca.Function("mpc_linearise", [x, r, d], lin.call([x, r, d])).map(horizon))
        self.horizon = horizon

    def step(self, x, r, d=0):
        """One period of the model (CasADi SX or MX)."""
        w = self.response
        pose, xi, xi_prev = x[0:3], x[3:6], x[6:9]
        u = ca.DM(self.K_pinv) @ r + d
        xi_next = ca.DM(w.A1) @ xi + ca.DM(w.A2) @ xi_prev + ca.DM(w.B) @ u
        xi_mid = 0.5 * (xi + xi_next)
        pose_mid = pose + 0.5 * self.dt * Model.pose_rate(pose, xi)
        pose_next = pose + self.dt * Model.pose_rate(pose_mid, xi_mid)
        return ca.vertcat(pose_next, xi_next, xi)

    def step_numeric(self, x, r, d=(0.0, 0.0, 0.0)) -> np.ndarray:
        """One period's state from ``x`` under setpoints ``r`` and disturbance ``d``, as an
        array."""
        return np.asarray(self.step_fn(x, r, d)).ravel()
