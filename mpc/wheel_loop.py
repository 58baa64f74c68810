"""The MPC's model of the PID-driven wheels (issue 24 part 2): it plans each motor's duty,
and sends the setpoints that make each wheel's PID give it.

The paper's wheel PIDs reach full duty at a setpoint 1.6 rad/s ahead of the wheel (Kp 17.1
counts per r/min against 255 counts), so in a hard manoeuvre they sit at their duty limit.
A linear model of the wheels' closed loop (``mpc.wheel_response``) does not know it: on a
time-optimal plan it kept raising the setpoints of two voltage-limited wheels 13 to 15 rad/s
ahead of their speeds, expecting speed they could not give, while the other two kept to
the plan, and the heading paid (1.18 deg, docs/mpc.md). Here:

* **The plan is in duties.** The prediction is eq. 5 driven by each wheel's motor at a duty
  held over the period: the plant's own physics (``plant.simulator.wheel_rate``) at the
  robot file's values per wheel (``file_parameters``: resistance, torque constant, Coulomb
  and viscous friction), integrated over the period's PID ticks. The QP's variables are the
  duties, bounded by ``+-duty_limit``: the PID's saturation is a bound of the QP, not a kink
  in its model, and the torque-speed line and the friction are in the model. It is
  linearised each tick along the previous solution's duties, shifted, from the measured
  state (:meth:`WheelLoop.rollout`), and condensed onto the duties (``N n`` variables).
* **The setpoints are what makes each PID give its duty.** The wheels' PID law
  (``plant.pid``: its gains, anti-windup and the one-tick duty delay) runs in a model of the
  loop (:meth:`WheelLoop.loop`) whose state (each PID's error sum, last error and pending
  duty, the armature currents) is carried along by the setpoints sent and reset each tick
  to the measured motion. The first setpoint is solved from it (Newton's method on the
  period's mean duty); the later rows of the sequence come from the PID law at the
  predicted wheel speeds. A wheel planned at its duty limit gets :data:`SATURATION_LEAD` more,
  so that its PID saturates. A setpoint arrives after the state it answers: until it does,
  the previous sequence's row plays, and the loop model knows it (the ``delay`` a tick is
  given).

Offset-free action: the loop model's one-period prediction error of the body velocity
(``observer_gain``) feeds two disturbances, each bounded by ``max_disturbance``: ``w``, a
change of the body velocity per period in both models (a motor weaker or a gearbox stiffer
than its file: the PIDs' integrators reject it in the steady state, the duties must not),
and ``offset``, the body velocity the wheels hold beyond what their setpoints say in the
loop model (a wheel radius or roller angle off its drawing: a gain between setpoints and
motion, which the PIDs hold), taken off the setpoints.
"""

from __future__ import annotations

import math

import casadi as ca
import numpy as np

from omniwheel.plant.compiled import SYMBOLIC_LOCK, bind_buffers, compile_function
from omniwheel.plant.model import model_for, rk4
from omniwheel.plant.motor import friction_torque, steady_state_duty, torque_per_amp
from omniwheel.plant.pid import RPM_PER_RAD_S, pid_update
from omniwheel.plant.array_ops import CASADI
from omniwheel.plant.robot import Robot
from omniwheel.plant.simulator import file_parameters, wheel_rate

__all__ = ["NEWTON_STEPS", "SATURATION_BAND", "SATURATION_LEAD", "WheelLoop"]

#: a planned duty this close to the duty limit is a saturated wheel: its setpoint gets
#: :data:`SATURATION_LEAD` more, so that its PID gives its full duty
SATURATION_BAND = 0.08
SATURATION_LEAD = 2.0  # rad/s
NEWTON_STEPS = 2  # on the first setpoint's mean duty (measured: one step less, 0.3 mm more)


class WheelLoop:
    """The compiled models of the wheels of ``robot`` at the MPC's period ``dt`` over
    ``horizon`` periods.

    Duty model, state ``x = (pose, xi, current)`` (6 + n), input the duties (n), the
    disturbance ``w`` (3) added to xi each period. Loop model, state ``z = (x, integral,
    prev_error, pending, measured)`` (6 + 5n: the PID's error sum and last error in its own
    units, r/min; the duty it computed on the last tick, applied on the next; the wheel
    speed it measured on the last tick, the mean over the tick before, as an encoder's
    difference gives it [rad/s]), input the setpoints (n) [rad/s].
    """

    def __init__(self, robot: Robot, dt: float, horizon: int):
        pid = robot.pid
        ticks = int(round(dt / pid.period))
        if ticks < 1 or abs(ticks * pid.period - dt) > 1e-9:
            raise ValueError(f"the MPC period {dt} s is not a whole number of PID periods "
                             f"({pid.period} s)")
        self.robot, self.dt, self.N, self.ticks = robot, float(dt), int(horizon), ticks
        self.n = n = robot.n_wheels
        self.nx = 6 + n
        self.nz = 6 + 5 * n
        self._motor = robot.motor_parameters
        self._friction = robot.wheel_friction
        with SYMBOLIC_LOCK:
            step, loop = self._functions()
            rollout = self._rollout_function(step)
        self._compiled_rollout = compile_function(rollout)
        self._compiled_loop = compile_function(loop)
        N = self.N
        # buffers (column-major views of C-ordered arrays: (N, n) is CasADi's (n, N))
        self.x0, self.duties, self.w = np.zeros(self.nx), np.zeros((N, n)), np.zeros(3)
        self.xs = np.zeros((N + 1, self.nx))
        self.A = np.zeros((N, self.nx, self.nx))  # A[j].T is stage j's Jacobian
        self.B = np.zeros((N, n, self.nx))  # B[j].T likewise
        self._rollout_buffers = bind_buffers(
            self._compiled_rollout, (self.x0, self.duties, self.w), (self.xs, self.A, self.B))
        self.z, self.setpoint = np.zeros(self.nz), np.zeros(n)
        self.before, self.late, self.offset = np.zeros(n), np.zeros(1), np.zeros(3)
        self.z_next, self.mean_duty = np.zeros(self.nz), np.zeros(n)
        self.duty_slope = np.zeros((n, n))  # transposed: duty_slope.T[i, k] = d duty_i / d r_k
        self._loop_buffers = bind_buffers(
            self._compiled_loop, (self.z, self.setpoint, self.w, self.before, self.late,
                                  self.offset),
            (self.z_next, self.mean_duty, self.duty_slope))

    def _functions(self) -> tuple[ca.Function, ca.Function]:
        robot, n, ticks = self.robot, self.n, self.ticks
        model = model_for(robot)
        p = ca.DM(file_parameters(robot))
        pid = robot.pid
        period = pid.period

        def rate(y, duty):
            return wheel_rate(model, robot, y, duty, p)

        x = ca.SX.sym("x", self.nx)
        duty = ca.SX.sym("duty", n)
        w = ca.SX.sym("w", 3)
        angles = ca.DM.zeros(2 * n)  # wheel angles and charges: not the MPC's
        y = ca.vertcat(x, angles)
        for _ in range(ticks):  # one RK4 step per PID tick, as the duty changes per tick
            y = rk4(rate, y, period, duty)
            y[3:6] += w / ticks
        x_next = y[:self.nx]
        step = ca.Function("duty_step", [x, duty, w], [
            x_next, ca.densify(ca.jacobian(x_next, x)), ca.densify(ca.jacobian(x_next, duty))])
        # the PID loop around it: the setpoint playing until the new one arrives, ``late``
        # PID ticks into the period, then the new one
        z = ca.SX.sym("z", self.nz)
        r = ca.SX.sym("r", n)
        before = ca.SX.sym("before", n)
        late = ca.SX.sym("late")
        offset = ca.SX.sym("offset", 3)  # the body velocity the wheels hold beyond the model's
        held = model.wheel_speeds(offset)
        x_now = z[:self.nx]
        integral, error = z[self.nx:self.nx + n], z[self.nx + n:self.nx + 2 * n]
        pending, measured = z[self.nx + 2 * n:self.nx + 3 * n], z[self.nx + 3 * n:]
        mean = ca.SX.zeros(n)
        for k in range(ticks):
            setpoint = ca.if_else(k < late, before, r) + held
            out = pid_update(pid.kp, pid.ki, pid.kd, float(pid.pwm_max), integral, error,
                             setpoint * RPM_PER_RAD_S, measured * RPM_PER_RAD_S, CASADI)
            applied = pending if pid.delay_ticks else out.duty
            mean = mean + applied / ticks
            y = rk4(rate, ca.vertcat(x_now, angles), period, applied)  # angles from 0
            x_now = y[:self.nx]
            x_now[3:6] += w / ticks
            measured = y[self.nx:self.nx + n] / period  # this tick's mean speed
            integral, error, pending = out.integral, out.error, out.duty
        z_next = ca.vertcat(x_now, integral, error, pending, measured)
        loop = ca.Function("mpc_wheel_loop", [z, r, w, before, late, offset], [
            z_next, mean, ca.densify(ca.jacobian(mean, r))])
        return step, loop

    def _rollout_function(self, step: ca.Function) -> ca.Function:
        x0 = ca.MX.sym("x0", self.nx)
        duties = ca.MX.sym("duties", self.n, self.N)
        w = ca.MX.sym("w", 3)
        xs, As, Bs = [x0], [], []
        for j in range(self.N):
            x_next, A, B = step(xs[-1], duties[:, j], w)
            xs.append(x_next)
            As.append(A)
            Bs.append(B)
        return ca.Function("mpc_rollout", [x0, duties, w],
                           [ca.horzcat(*xs), ca.horzcat(*As), ca.horzcat(*Bs)])

    # ------------------------------------------------------------------ evaluation

    def rollout(self) -> None:
        """From :attr:`x0` under :attr:`duties` (N, n) and :attr:`w`: the states
        :attr:`xs` (N+1, nx) and each stage's Jacobians ``A[j].T`` (nx, nx), ``B[j].T``
        (nx, n), in place."""
        self._rollout_buffers[1]()

    def loop(self) -> None:
        """One period of the PID loop from :attr:`z` under :attr:`w`, the setpoint
        :attr:`before` for the period's first :attr:`late` PID ticks (the one playing until
        the new one arrives) and :attr:`setpoint` after, the wheels holding :attr:`offset`
        beyond them: :attr:`z_next`, the period's :attr:`mean_duty` and its Jacobian in
        :attr:`setpoint` (``duty_slope.T``), in place."""
        self._loop_buffers[1]()

    def late_ticks(self, delay: float) -> int:
        """PID ticks of a period a setpoint misses when it arrives ``delay`` s after the
        state it answers: the robot takes it at its next PID tick (at most the period; a
        delay that is not a positive finite number: none)."""
        if not (math.isfinite(delay) and delay > 0):
            return 0
        period = self.robot.pid.period
        return int(min(self.ticks, max(0, np.ceil(delay / period - 1e-9))))

    def duty_for(self, torque: np.ndarray, wheel_speed: np.ndarray) -> np.ndarray:
        """The steady duty (..., n) at which each wheel gives ``torque`` [N m] net of its
        friction at ``wheel_speed`` [rad/s] (both (..., n)): the plan's torques as duties."""
        m = self._motor
        coulomb, viscous = self._friction
        motor = torque + friction_torque(wheel_speed, coulomb, viscous,
                                         self.robot.realism.friction_smoothing)
        return steady_state_duty(m, motor / torque_per_amp(m), wheel_speed)

    def pid_error_for(self, duty: np.ndarray, integral: np.ndarray,
                      error: np.ndarray) -> np.ndarray:
        """The setpoint lead [rad/s] over the wheel speed at which the PID's output over a
        period averages ``duty``, from its error sum and last error (all (..., n)): the
        period's mean of ``Kp e + Ki S + Kd (e_k - e_k-1)`` with the lead held (the
        derivative terms telescope to ``Kd (e - e_prev) / ticks``)."""
        pid, k = self.robot.pid, self.ticks
        counts = duty * pid.pwm_max - pid.ki * integral + pid.kd * error / k
        return counts / (pid.kp + pid.kd / k) / RPM_PER_RAD_S
