"""One wheel spun in the air by its gearmotor under the PID: the paper's tuning rig.

The wheel-in-air model is the robot's drive with no ground contact: the armature of
:mod:`plant.motor` driving the wheel's axial inertia (wheel plus reflected rotor, as in eq. 5)
against the gearbox friction. Between PID ticks the duty is constant, and the model is linear
but for the Coulomb friction, so each 5 ms tick is integrated exactly (zero-order hold,
matrix exponential of the Jacobians of the same motor equations) with the Coulomb torque
held at its value at the start of the tick. That makes the 52,111-run grid a few NumPy
operations per tick; ``tests/test_tuning.py`` checks it against an adaptive integration of the
continuous model.

Measurement, as on the robot: the speed the PID sees is the change of the encoder reading
over the last tick (quantised to ``counts_per_rev`` in the realistic preset) plus noise; the
10 Hz log of the tuning experiment records the mean speed over each 0.1 s logging interval.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import casadi as ca
import numpy as np
import scipy.linalg
from omniwheel.plant.motor import (
    MotorParameters,
    current_rate,
    friction_torque,
    motor_torque,
)
from omniwheel.plant.array_ops import CASADI, NUMPY, Ops
from omniwheel.plant.pid import RPM_PER_RAD_S, pid_update
from omniwheel.plant.robot import Preset, Robot

__all__ = ["StepLog", "WheelRig", "settling", "step_response"]



@dataclass(frozen=True)
class WheelRig:
    """A single wheel in the air: motor, inertia, friction, encoder and PID timing."""

    motor: MotorParameters  # scalar parameters
    inertia: float  # wheel + J i^2 [kg m^2]
    coulomb: float  # [N m]
    viscous: float  # [N m s/rad]
    smoothing: float  # [rad/s]
    counts_per_rev: int | None  # None: no quantisation
    speed_noise: float  # [rad/s], 1 sigma
    period: float  # PID period [s]
    pwm_max: float
    delay_ticks: int

    @classmethod
    def from_robot(cls, robot: Robot, preset: Preset | str = Preset.REALISTIC,
                   wheel: int = 0) -> "WheelRig":
        """The rig for wheel ``wheel`` of ``robot``; ``ideal`` drops friction, quantisation and
        noise (the paper's Simulink model), ``realistic`` keeps the robot file's values."""
        if preset not in tuple(Preset):
            raise ValueError(f"preset must be 'ideal', 'realistic' or 'paper', got {preset!r}")
        real = Preset(preset).realistic
        rz = robot.realism
        coulomb, viscous = robot.wheel_friction
        return cls(
            motor=robot.motor_parameters.wheel(wheel),
            inertia=float(robot.wheel_inertias[wheel]),
            coulomb=float(coulomb[wheel]) if real else 0.0,
            viscous=float(viscous[wheel]) if real else 0.0,
            smoothing=rz.friction_smoothing,
            counts_per_rev=robot.encoder.counts_per_rev if real else None,
            speed_noise=rz.speed_noise if real else 0.0,
            period=robot.pid.period,
            pwm_max=float(robot.pid.pwm_max),
            delay_ticks=robot.pid.delay_ticks,
        )

    def without_imperfections(self) -> "WheelRig":
        """The same rig without friction, encoder quantisation and noise."""
        return replace(self, coulomb=0.0, viscous=0.0, counts_per_rev=None, speed_noise=0.0)

    # ------------------------------------------------------------------ model

    def rate(self, current, speed, duty, coulomb_torque, ops: Ops = NUMPY):
        """Continuous model: (dI/dt, d psi_dot/dt, d psi/dt) with the Coulomb torque an input."""
        viscous = friction_torque(speed, 0.0, self.viscous, self.smoothing, ops)
        accel = (motor_torque(self.motor, current) - viscous - coulomb_torque) / self.inertia
        return current_rate(self.motor, duty, current, speed), accel, speed

    def coulomb_torque(self, speed, ops: Ops = NUMPY):
        """The (smoothed) Coulomb friction torque at wheel speed ``speed`` [N m]."""
        return friction_torque(speed, self.coulomb, 0.0, self.smoothing, ops)

    def discretisation(self) -> tuple[np.ndarray, np.ndarray]:
        """Exact zero-order-hold map over one PID period.

        Returns ``Ad`` (3, 3) and ``Bd`` (3, 2): ``x+ = Ad x + Bd (duty, coulomb_torque)`` for
        ``x = (I [A], psi_dot [rad/s], psi [rad])``. The continuous model is affine, so its
        CasADi Jacobians are its exact matrices.
        """
        x = ca.SX.sym("x", 3)
        u = ca.SX.sym("u", 2)
        f = ca.vertcat(*self.rate(x[0], x[1], u[0], u[1], CASADI))
        A = np.array(ca.evalf(ca.jacobian(f, x)))
        B = np.array(ca.evalf(ca.jacobian(f, u)))
        block = np.zeros((5, 5))
        block[:3, :3] = A
        block[:3, 3:] = B
        E = scipy.linalg.expm(block * self.period)
        return E[:3, :3], E[:3, 3:]


@dataclass(frozen=True)
class StepLog:
    """Result of a batch of step responses.

    t : ndarray (samples,) [s], log times (0 .. duration at the log rate)
    speed_rpm : ndarray (runs, samples) [r/min], logged wheel speed
    duty : ndarray (runs, ticks) or None, the duty in effect on each tick (``keep_trace``)
    tick_speed_rpm : ndarray (runs, ticks) or None, true wheel speed at each tick end
    """

    t: np.ndarray
    speed_rpm: np.ndarray
    duty: np.ndarray | None = None
    tick_speed_rpm: np.ndarray | None = None


def step_response(rig: WheelRig, kp, ki, kd, setpoint_rpm: float = 170.0,
                  duration: float = 3.0, log_rate: float = 10.0, seed: int = 0,
                  keep_trace: bool = False) -> StepLog:
    """Step the wheel from rest to ``setpoint_rpm``, vectorised over gain arrays.

    Parameters
    ----------
    rig : the wheel rig
    kp, ki, kd : array_like, shape (runs,) or scalars; gains per sample
    setpoint_rpm : r/min
    duration : s
    log_rate : Hz, logging rate (the paper: 10 Hz)
    seed : the measurement noise is drawn once from this seed and shared by every run
        (common random numbers, so that runs differ only by their gains)
    keep_trace : also return the per-tick duty and true speed (memory: runs x ticks)
    """
    kp, ki, kd = np.broadcast_arrays(*(np.atleast_1d(np.asarray(g, float)) for g in (kp, ki, kd)))
    runs = kp.shape[0]
    ticks = int(round(duration / rig.period))
    per_log = int(round(1.0 / (log_rate * rig.period)))
    if per_log < 1 or abs(per_log * rig.period * log_rate - 1.0) > 1e-9:
        raise ValueError("log_rate must divide the PID rate")
    Ad, Bd = rig.discretisation()
    noise = np.random.default_rng(seed).normal(0.0, rig.speed_noise, ticks)
    step = None if rig.counts_per_rev is None else 2.0 * np.pi / rig.counts_per_rev

    def read(angle):
        return angle if step is None else np.floor(angle / step) * step

    x = np.zeros((3, runs))
    integral = np.zeros(runs)
    prev_error = np.zeros(runs)
    pending = np.zeros(runs)
    reading_prev = np.zeros(runs)
    log_prev = np.zeros(runs)
    samples = ticks // per_log + 1
    log = np.zeros((runs, samples))
    duty_trace = np.zeros((runs, ticks)) if keep_trace else None
    speed_trace = np.zeros((runs, ticks)) if keep_trace else None
    for k in range(ticks):
        reading = read(x[2])
        measured = ((reading - reading_prev) / rig.period + noise[k]) * RPM_PER_RAD_S
        reading_prev = reading
        if k > 0 and k % per_log == 0:
            log[:, k // per_log] = (reading - log_prev) / (per_log * rig.period) * RPM_PER_RAD_S
            log_prev = reading
        out = pid_update(kp, ki, kd, rig.pwm_max, integral, prev_error, setpoint_rpm, measured)
        integral, prev_error = out.integral, out.error
        if rig.delay_ticks:
            applied, pending = pending, out.duty
        else:
            applied = out.duty
        coulomb = rig.coulomb_torque(x[1])
        x = Ad @ x + Bd[:, :1] * applied + Bd[:, 1:] * coulomb
        if duty_trace is not None and speed_trace is not None:
            duty_trace[:, k] = applied
            speed_trace[:, k] = x[1] * RPM_PER_RAD_S
    reading = read(x[2])
    log[:, -1] = (reading - log_prev) / (per_log * rig.period) * RPM_PER_RAD_S
    t = np.arange(samples) / log_rate
    return StepLog(t, log, duty_trace, speed_trace)


def settling(t: np.ndarray, speed_rpm: np.ndarray, setpoint_rpm: float, band: float = 0.02):
    """Settling time and RMS deviation after it, from a logged step response.

    Parameters
    ----------
    t : (samples,) [s]
    speed_rpm : (runs, samples) [r/min]
    band : relative half-width of the settling band (2 %: 3.4 r/min at 170 r/min)

    Returns
    -------
    t_set : (runs,) [s], the first log time from which every later sample stays inside the
        band; ``inf`` where the last sample is outside it (never settled)
    sigma : (runs,) [r/min], RMS of (speed - setpoint) over the samples from t_set on;
        ``nan`` where never settled
    """
    speed_rpm = np.atleast_2d(speed_rpm)
    outside = np.abs(speed_rpm - setpoint_rpm) > band * abs(setpoint_rpm)
    samples = speed_rpm.shape[1]
    # index of the last sample outside the band, -1 if none
    last_out = np.where(outside.any(axis=1), samples - 1 - np.argmax(outside[:, ::-1], axis=1), -1)
    settled = last_out < samples - 1
    first_in = np.minimum(last_out + 1, samples - 1)
    t_set = np.where(settled, t[first_in], np.inf)
    after = np.arange(samples)[None, :] >= first_in[:, None]
    dev2 = np.where(after, (speed_rpm - setpoint_rpm) ** 2, 0.0)
    count = after.sum(axis=1)
    sigma = np.where(settled, np.sqrt(dev2.sum(axis=1) / np.maximum(count, 1)), np.nan)
    return t_set, sigma
