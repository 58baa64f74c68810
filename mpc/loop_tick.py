"""One tick of the MPC on the wheels' own loop (``MpcSettings.model = "wheel_loop"``, the
default; ``mpc.wheel_loop`` says why and how): the loop's state estimate, the rollout of
the duties along the horizon, the QP condensed onto the duties, and the setpoints that make
each PID give its planned duty.

Cost: ``sum_j (y_j - y_ref,j)' W (y_j - y_ref,j) + a |d - d_ff|^2 + b |d_j - d_j-1|^2`` over
the stages' poses and body velocities ``y`` (``W`` the stage weights of ``MpcSettings``, the
last stage's :data:`TERMINAL_SCALE` times), the plan's own duties ``d_ff`` (its torques, as
duties at its wheel speeds: they carry the plan's internal torques, which the tracking
cost cannot see) and the duties' change per period. Bounds: ``|d| <= duty_limit``.
"""

from __future__ import annotations

import time

import numpy as np
import osqp
import scipy.sparse as sp

from omniwheel.plant.angles import wrap_angle
from omniwheel.plant.robot import Robot
from omniwheel.mpc.reference import Reference
from omniwheel.mpc.wheel_loop import NEWTON_STEPS, SATURATION_BAND, SATURATION_LEAD, WheelLoop

__all__ = ["TERMINAL_SCALE", "LoopSolution", "LoopTick"]

TERMINAL_SCALE = 10.0  # the last stage's weight over a stage's
_ACCEPTED = {osqp.SolverStatus.OSQP_SOLVED, osqp.SolverStatus.OSQP_SOLVED_INACCURATE}
_NEWTON_STEP_MAX = 5.0  # rad/s per Newton step on the first setpoint


class LoopSolution:
    """A tick's result: ``setpoints`` (N, n) [rad/s] (None when there are none: ``reason``
    says why), OSQP's ``status`` and ``iterations``, ``timings`` [s]."""

    def __init__(self, setpoints, status: str, iterations: int, timings: dict,
                 reason: str = ""):
        self.setpoints, self.status = setpoints, status
        self.iterations, self.timings = iterations, timings
        self.reason = reason or f"OSQP: {status}"


class LoopTick:
    """The wheel-loop MPC's per-tick work for ``robot`` with ``settings``
    (``mpc.controller.MpcSettings``) and kinematic matrix ``K``."""

    def __init__(self, robot: Robot, settings, K: np.ndarray):
        s = settings
        self.settings, self.K = s, K
        self.wheels = WheelLoop(robot, s.dt, s.horizon)
        self.N, self.n = N, n = s.horizon, robot.n_wheels
        nu = N * n
        stage = np.array([s.position_weight, s.position_weight, s.heading_weight,
                          s.velocity_weight, s.velocity_weight, s.velocity_weight])
        self.weights = np.tile(stage, N)
        self.weights[-6:] *= TERMINAL_SCALE
        change = np.eye(nu) - np.eye(nu, k=-n)  # d_j - d_j-1; d_-1 the duty in effect
        self._rate = s.duty_rate_weight * change.T @ change
        self._regular = s.duty_weight * np.eye(nu) + self._rate
        upper = sp.csc_matrix(np.triu(np.ones((nu, nu))))
        self._upper = np.triu_indices(nu)  # row-major; CSC order below
        order = np.lexsort((self._upper[0], self._upper[1]))  # by column, then row
        self._upper = (self._upper[0][order], self._upper[1][order])
        self.solver = osqp.OSQP()
        self.solver.setup(upper, np.zeros(nu), sp.eye(nu, format="csc"), -np.ones(nu),
                          np.ones(nu), verbose=False, warm_starting=True, polishing=False,
                          eps_abs=s.eps_abs, eps_rel=s.eps_rel, max_iter=s.max_iter, rho=s.rho,
                          check_termination=5, adaptive_rho=True,
                          **({"time_limit": s.time_limit} if s.time_limit else {}))
        self._G = np.zeros((N, 6, nu))
        self._S = np.zeros((self.wheels.nx, nu))
        self._bound = np.asarray(s.max_disturbance, float) * s.dt
        self._offset_bound = np.asarray(s.max_disturbance, float)
        self.last_qp: dict | None = None
        self.reset()

    def reset(self) -> None:
        """Forget everything: the loop's state estimate, the disturbances and the duties."""
        self.z: np.ndarray | None = None
        self.w = np.zeros(3)
        self.d = np.zeros(3)
        self.restart()

    def restart(self) -> None:
        """A new run: forget the previous run's duties (the loop's state goes on)."""
        self._before = np.zeros(self.n)  # what played before the last setpoint arrived
        self._late = 0  # for that many PID ticks
        self._duties: np.ndarray | None = None
        self._duties_t = 0.0
        self.solver.warm_start(x=np.zeros(self.N * self.n))

    # ------------------------------------------------------------------ estimate

    def observe(self, pose_ref_phi: float, pose: np.ndarray, velocity: np.ndarray,
                last_sent: np.ndarray) -> np.ndarray:
        """The loop's state now: last tick's estimate run one period under the setpoints
        that played (the one before until the last arrived, then it), its one-period
        velocity error added to the disturbance, then reset
        to the measured pose (in the reference's heading branch) and velocity. A first
        estimate holds each wheel's PID at the error sum that keeps its speed (at rest:
        none)."""
        loop, n, nx = self.wheels, self.n, self.wheels.nx
        if self.z is None:
            z = np.zeros(loop.nz)
            speed = self.K @ velocity
            hold = loop.duty_for(np.zeros(n), speed)
            pid = loop.robot.pid
            z[nx:nx + n] = hold * pid.pwm_max / pid.ki
            z[nx + 2 * n:nx + 3 * n] = hold
        else:
            loop.z[:], loop.setpoint[:], loop.w[:] = self.z, last_sent, self.w
            loop.before[:], loop.late[0], loop.offset[:] = self._before, self._late, self.d
            loop.loop()
            z = loop.z_next.copy()
            gain = self.settings.observer_gain
            if gain > 0:  # the one error feeds both disturbances (docs/mpc.md: measured)
                error = velocity - z[3:6]
                self.w = np.clip(self.w + gain * error, -self._bound, self._bound)
                self.d = np.clip(self.d + gain * error, -self._offset_bound,
                                 self._offset_bound)
        z[0:2] = pose[:2]
        z[2] = pose_ref_phi + wrap_angle(pose[2] - pose_ref_phi)
        z[3:6] = velocity
        z[nx + 3 * n:] = self.K @ velocity  # what the PIDs measure now
        self.z = z
        return z

    # ------------------------------------------------------------------ tick

    def solve(self, t: float, pose: np.ndarray, velocity: np.ndarray, reference: Reference,
              last_sent: np.ndarray, playing: np.ndarray, delay: float = 0.0) -> LoopSolution:
        """This tick's setpoints (N, n) from the measured pose and velocity at ``t``;
        ``playing`` (n) is the setpoint the robot plays until this tick's arrives, ``delay``
        [s] after ``t``."""
        t0 = time.perf_counter()
        s, N, n, dt, loop = self.settings, self.N, self.n, self.settings.dt, self.wheels
        pose_ref, xi_ref = reference.grid(t, dt, N + 1)
        z = self.observe(pose_ref[0, 2], pose, velocity, last_sent)
        # what plays this period until this tick's setpoint arrives (whatever it will be:
        # a solution's, or a fallback's): the next observation's start
        self._before, self._late = np.asarray(playing, float).copy(), loop.late_ticks(delay)
        d_ff = self.feedforward_duties(t, reference, xi_ref)
        loop.x0[:] = z[:loop.nx]
        loop.duties[:] = self._shifted(t, d_ff)
        loop.w[:] = self.w
        loop.rollout()
        # the first late PID ticks play the setpoint before, which gives about the
        # rollout's first duty: the first duty's change acts on the rest of the period only
        share = self._late / loop.ticks
        H, g = self._condensed(np.hstack([pose_ref[1:], xi_ref[1:]]), d_ff,
                               z[loop.nx + 2 * n:loop.nx + 3 * n], 1.0 - share)
        lim = s.duty_limit
        lower, upper = -lim - loop.duties.ravel(), lim - loop.duties.ravel()
        t_update = time.perf_counter()
        P = 2.0 * H[self._upper]
        q = 2.0 * g
        self.last_qp = {"P": P, "q": q, "l": lower, "u": upper, "H": H, "g": g}
        if not np.isfinite(P.sum() + q.sum()):  # the bounds are finite: the duties'
            return LoopSolution(None, "invalid_data", 0, {"linearise": t_update - t0},
                                "non-finite QP data (the rollout or the reference); OSQP "
                                "not called")
        self.solver.update(Px=P, q=q, l=lower, u=upper)
        t_solve = time.perf_counter()
        result = self.solver.solve(raise_error=False)
        t_done = time.perf_counter()
        timings = {"linearise": t_update - t0, "update": t_solve - t_update,
                   "solve": t_done - t_solve, "osqp_solve": result.info.solve_time}
        dd = result.x
        if not (result.info.status_val in _ACCEPTED and dd is not None
                and np.all(np.isfinite(dd))):
            return LoopSolution(None, result.info.status, result.info.iter, timings)
        rollout_first = loop.duties[0].copy()
        duties = np.clip(loop.duties + dd.reshape(N, n), -lim, lim)
        self._duties, self._duties_t = duties, t
        # the predicted body velocities under the new duties (the linearisation's)
        xi = loop.xs[:, 3:6].copy()
        xi[1:] += (self._G[:, 3:6, :] @ dd)
        xi[0] = velocity
        target = share * rollout_first + (1.0 - share) * duties[0]  # the period's mean
        setpoints = self._setpoints(z, duties, xi, playing, self._late, target)
        return LoopSolution(setpoints, result.info.status, result.info.iter, timings)

    def feedforward_duties(self, t: float, reference: Reference, xi_ref=None) -> np.ndarray:
        """The plan's duties (N, n) over the horizon from ``t``: its torques mid-period at
        its wheel speeds there, inside the duty limit."""
        dt, N = self.settings.dt, self.N
        if xi_ref is None:
            xi_ref = reference.grid(t, dt, N + 1)[1]
        torque = reference.torques(t + dt * (np.arange(N) + 0.5))
        speed = 0.5 * (xi_ref[:-1] + xi_ref[1:]) @ self.K.T
        lim = self.settings.duty_limit
        return np.clip(self.wheels.duty_for(torque, speed), -lim, lim)

    def feedforward_setpoints(self, t: float, reference: Reference) -> np.ndarray:
        """The setpoints (n) that make the PIDs give the plan's first duties at the plan's
        wheel speeds: the feedforward mode's."""
        dt = self.settings.dt
        xi_ref = reference.grid(t, dt, self.N + 1)[1]
        duties = self.feedforward_duties(t, reference, xi_ref)
        z = self.z if self.z is not None else np.zeros(self.wheels.nz)
        return self._rows(z, duties[:1], xi_ref[:2])[0]

    def _shifted(self, t: float, d_ff: np.ndarray) -> np.ndarray:
        """The linearisation's duties: the last solution's, shifted by the periods since
        (its last held), the plan's beyond it or without one."""
        if self._duties is None:
            return d_ff
        k = int(round((t - self._duties_t) / self.settings.dt))
        if k < 0 or k >= self.N:
            return d_ff
        out = np.empty_like(d_ff)
        out[:self.N - k] = self._duties[k:]
        out[self.N - k:] = self._duties[-1]
        return out

    def _condensed(self, y_ref: np.ndarray, d_ff: np.ndarray, in_effect: np.ndarray,
                   first_share: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
        """The QP in the duties' deviations ``dd`` from the rollout's: ``dd' H dd + 2 g'
        dd``; ``in_effect`` (n) the duty the PIDs hold now (the first change's start);
        ``first_share`` the share of the first period the first duty's change acts on."""
        loop, N, n = self.wheels, self.N, self.n
        G, S = self._G, self._S
        S[:] = 0.0
        for j in range(N):  # S = d x_j+1 / d duties, built stage by stage
            cols = slice(0, (j + 1) * n)
            S[:, cols] = loop.A[j].T @ S[:, cols]
            S[:, j * n:(j + 1) * n] += loop.B[j].T if j else first_share * loop.B[0].T
            G[j] = S[:6]
        Gf = G.reshape(6 * N, N * n)
        error = (loop.xs[1:, :6] - y_ref).ravel()
        WG = self.weights[:, None] * Gf
        offset = (loop.duties - d_ff).ravel()
        H = Gf.T @ WG + self._regular
        g = WG.T @ error + self.settings.duty_weight * offset + self._rate @ loop.duties.ravel()
        g[:n] -= self.settings.duty_rate_weight * in_effect
        return H, g

    def _setpoints(self, z: np.ndarray, duties: np.ndarray, xi: np.ndarray,
                   playing: np.ndarray, late: int, target: np.ndarray) -> np.ndarray:
        """The setpoints (N, n): the PID law's for each stage's duty at its predicted wheel
        speeds, the first solved on the loop model (Newton's method: the period's mean duty
        ``target``, with ``playing`` its first ``late`` PID ticks) for the wheels not
        planned at their limit."""
        rows = self._rows(z, duties, xi)
        loop = self.wheels
        free = np.abs(duties[0]) < self.settings.duty_limit - SATURATION_BAND
        if not np.any(free) or NEWTON_STEPS == 0:
            return rows
        first = rows[0].copy()
        loop.z[:], loop.w[:], loop.offset[:] = z, self.w, self.d
        loop.before[:], loop.late[0] = playing, late
        for _ in range(NEWTON_STEPS):
            loop.setpoint[:] = first
            loop.loop()
            slope = np.diag(loop.duty_slope)
            ok = free & (np.abs(slope) > 1e-9)
            step = np.where(ok, (target - loop.mean_duty) / np.where(ok, slope, 1.0), 0.0)
            first += np.clip(step, -_NEWTON_STEP_MAX, _NEWTON_STEP_MAX)
        rows[0] = first
        return rows

    def _rows(self, z: np.ndarray, duties: np.ndarray, xi: np.ndarray) -> np.ndarray:
        """The PID law's setpoints for ``duties`` (m, n) at the mid-period wheel speeds of
        the body velocities ``xi`` (m + 1, 3), from the loop's error sum and last error."""
        n, nx = self.n, self.wheels.nx
        speed = 0.5 * (xi[:-1] + xi[1:]) @ self.K.T
        lead = self.wheels.pid_error_for(duties, z[nx:nx + n], z[nx + n:nx + 2 * n])
        at_limit = np.abs(duties) >= self.settings.duty_limit - SATURATION_BAND
        held = self.K @ self.d  # what the wheels hold beyond a setpoint
        return speed - held + lead + np.where(at_limit, np.sign(duties) * SATURATION_LEAD, 0.0)
