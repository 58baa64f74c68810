"""The paper's wheel-speed PID: 200 Hz, setpoint in r/min, output a signed PWM duty.

Discrete position form, gains per sample (the paper's Ziegler-Nichols formulas use the
oscillation period in samples, see docs/pid.md)::

    e_k = r_k - y_k                                   r/min
    u_k = Kp e_k + Ki S_k + Kd (e_k - e_{k-1})        PWM counts, S_k = S_{k-1} + e_k
    duty_k = clip(u_k, -pwm_max, pwm_max) / pwm_max

Anti-windup by clamping: S is held (not advanced) on a tick where the unclamped output is
beyond the PWM range and the error pushes it further out. The law is written once against
:class:`plant.array_ops.Ops`, so it runs in the simulator's CasADi tick and vectorised in NumPy.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

from omniwheel.plant.array_ops import NUMPY, Ops

__all__ = ["RPM_PER_RAD_S", "PidOutput", "pid_update"]

#: r/min per rad/s. The paper's PID works in r/min; everything else in the project is SI.
RPM_PER_RAD_S = 60.0 / (2.0 * math.pi)


class PidOutput(NamedTuple):
    """One PID step: the duty, the integral and the error it carries to the next step."""

    duty: Any  # [-1, 1]; NumPy arrays or CasADi expressions, as the inputs
    integral: Any  # S_k [r/min sample]
    error: Any  # e_k [r/min]
    saturated: Any  # bool (1.0/0.0 in CasADi): |u_k| >= pwm_max


def pid_update(kp, ki, kd, pwm_max, integral, prev_error, setpoint_rpm, measured_rpm,
               ops: Ops = NUMPY) -> PidOutput:
    """One PID tick, elementwise over wheels (or over grid runs).

    Parameters
    ----------
    kp, ki, kd : gains per sample (scalars or arrays broadcasting with the signals)
    pwm_max : PWM counts at 100 % duty
    integral : S_{k-1}, the error sum [r/min sample]
    prev_error : e_{k-1} [r/min]
    setpoint_rpm, measured_rpm : r_k and y_k [r/min]
    ops : :data:`plant.array_ops.NUMPY` or :data:`plant.array_ops.CASADI`
    """
    error = setpoint_rpm - measured_rpm
    derivative = error - prev_error
    advanced = integral + error
    trial = kp * error + ki * advanced + kd * derivative
    winding_up = ops.logical_or(
        ops.logical_and(trial > pwm_max, error > 0), ops.logical_and(trial < -pwm_max, error < 0)
    )
    integral = ops.where(winding_up, integral, advanced)
    u = kp * error + ki * integral + kd * derivative
    duty = ops.clip(u, -pwm_max, pwm_max) / pwm_max
    return PidOutput(duty, integral, error, ops.abs(u) >= pwm_max)
