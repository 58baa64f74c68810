"""DC motor and gearbox (paper, Table 1), written once for CasADi symbols and NumPy arrays.

Per wheel, with duty ``d`` in [-1, 1], armature current ``I`` and wheel speed ``psi_dot``::

    L dI/dt = d U - R I - C_e i psi_dot        (armature; L/R = 3.4 ms)
    M_motor = eta i C_m I                      (torque on the wheel axle through the gear)
    M_fric  = c tanh(psi_dot / eps) + b psi_dot   (gearbox friction, realistic preset)

``i`` is the gear ratio (motor turns per wheel turn) and ``eta`` the gear efficiency. The rotor
inertia rotates ``i`` times faster than the wheel and is added to the wheel's axial inertia as
``J i^2`` (see :attr:`plant.robot.Robot.wheel_inertias`). The closed forms below (no-load speed,
stall torque, torque-speed envelope) are solved from these same functions, not retyped.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Any

import numpy as np
from omniwheel.plant.array_ops import NUMPY, Ops
from omniwheel.plant.robot import Motor

#: a per-wheel number: a float, an array of shape (n,) or a CasADi expression
Value = Any

__all__ = [
    "MotorParameters",
    "current_rate",
    "torque_per_amp",
    "drive_envelope",
    "friction_torque",
    "motor_torque",
    "no_load_wheel_speed",
    "stall_wheel_torque",
    "steady_state_current",
    "steady_state_duty",
    "torque_envelope",
]


@dataclass(frozen=True)
class MotorParameters:
    """The per-wheel motor numbers the equations use; arrays of shape (n,) or scalars.

    Built from :class:`plant.robot.Motor` (identical wheels) or with a per-wheel spread by the
    realistic preset.
    """

    resistance: Value  # R [Ohm]
    inductance: Value  # L [H]
    torque_constant: Value  # C_m [N m/A]
    back_emf_constant: Value  # C_e [V s/rad]
    gear_ratio: float
    gear_efficiency: float
    supply_voltage: float

    @classmethod
    def from_motor(cls, motor: Motor, n: int | None = None) -> "MotorParameters":
        """The parameters of ``motor``, scalars, or arrays of ``n`` equal values (one per
        wheel)."""
        shape = () if n is None else (n,)
        return cls(
            resistance=np.full(shape, motor.resistance),
            inductance=np.full(shape, motor.inductance),
            torque_constant=np.full(shape, motor.torque_constant),
            back_emf_constant=np.full(shape, motor.back_emf_constant),
            gear_ratio=motor.gear_ratio,
            gear_efficiency=motor.gear_efficiency,
            supply_voltage=motor.supply_voltage,
        )

    @classmethod
    def of_robot(cls, robot) -> "MotorParameters":
        """Each wheel's motor of ``robot``, arrays of shape (n,): the shared ``[motor]`` with
        what each wheel's ``drive`` sets (its back-EMF constant, where it is not set, keeps the
        shared ``C_e / C_m`` ratio to its torque constant)."""
        m, drives = robot.motor, [w.drive for w in robot.wheels]
        ratio = m.back_emf_constant / m.torque_constant
        c_m = np.array([d.own("torque_constant", m.torque_constant) for d in drives])
        return cls(
            resistance=np.array([d.own("resistance", m.resistance) for d in drives]),
            inductance=np.full(robot.n_wheels, m.inductance),
            torque_constant=c_m,
            back_emf_constant=np.array([d.own("back_emf_constant", ratio * c)
                                        for d, c in zip(drives, c_m)]),
            gear_ratio=m.gear_ratio,
            gear_efficiency=m.gear_efficiency,
            supply_voltage=m.supply_voltage,
        )

    def wheel(self, k: int) -> "MotorParameters":
        """Wheel ``k``'s parameters, scalars."""
        def at(v):
            return float(np.asarray(v, float).reshape(-1)[k]) if np.ndim(v) else v

        return MotorParameters(**{f.name: at(getattr(self, f.name)) for f in fields(self)})


def current_rate(p: MotorParameters, duty, current, wheel_speed):
    """dI/dt [A/s] for duty [-], current [A], wheel speed [rad/s] (elementwise)."""
    voltage = duty * p.supply_voltage
    return (voltage - p.resistance * current - p.back_emf_constant * p.gear_ratio * wheel_speed) / (
        p.inductance
    )


def torque_per_amp(p: MotorParameters):
    """Wheel torque per armature current [N m/A]: eta N C_m (gear efficiency, ratio, torque
    constant)."""
    return p.gear_efficiency * p.gear_ratio * p.torque_constant


def motor_torque(p: MotorParameters, current):
    """Torque the motor puts on the wheel axle through the gear [N m] (elementwise)."""
    return torque_per_amp(p) * current


def friction_torque(wheel_speed, coulomb, viscous, smoothing, ops: Ops = NUMPY):
    """Gearbox friction opposing the wheel's rotation [N m] (elementwise).

    Parameters
    ----------
    wheel_speed : rad/s
    coulomb : N m, magnitude of the Coulomb part, smoothed by ``tanh(psi_dot / smoothing)``
    viscous : N m s/rad
    smoothing : rad/s
    """
    return coulomb * ops.tanh(wheel_speed / smoothing) + viscous * wheel_speed


def steady_state_current(p: MotorParameters, duty, wheel_speed):
    """Current where dI/dt = 0 [A]. ``current_rate`` is affine in the current: solve it."""
    at_zero = current_rate(p, duty, 0.0, wheel_speed)
    slope = current_rate(p, duty, 1.0, wheel_speed) - at_zero
    return -at_zero / slope


def steady_state_duty(p: MotorParameters, current, wheel_speed):
    """Duty [-] at which ``current`` [A] is steady at ``wheel_speed`` [rad/s]:
    ``current_rate`` is affine in the duty: solve it (elementwise)."""
    at_zero = current_rate(p, 0.0, current, wheel_speed)
    slope = current_rate(p, 1.0, current, wheel_speed) - at_zero
    return -at_zero / slope


def torque_envelope(p: MotorParameters, wheel_speed):
    """Steady wheel torque range at full duty, (min, max) [N m] at ``wheel_speed`` [rad/s].

    The band is ``|M + k psi_dot| <= M_stall``: linear in speed, as the planner uses it.
    """
    return (
        motor_torque(p, steady_state_current(p, -1.0, wheel_speed)),
        motor_torque(p, steady_state_current(p, 1.0, wheel_speed)),
    )


def drive_envelope(p: MotorParameters, coulomb, viscous, smoothing,
                   supply_fraction: float = 1.0) -> tuple[float, float]:
    """The band the net wheel torque (motor torque minus gearbox friction) keeps at a duty
    within ``+-supply_fraction``: ``|tau + slope psi_dot| <= bound`` at every wheel speed.

    The motor part of the steady torque is affine in the speed (``torque_envelope``); the
    friction is bounded by its Coulomb part plus its viscous part, ``|c tanh| <= c``, so the
    band is exact far from rest and conservative by at most ``c (1 - tanh)`` near it. Both
    coefficients are read off ``steady_state_current``, ``motor_torque`` and
    ``friction_torque`` by evaluation, never retyped.

    Elementwise: per wheel for per-wheel parameters and friction.

    Returns
    -------
    bound : N m; slope : N m s/rad (arrays of the parameters' broadcast shape)
    """
    def motor_at(speed):
        return np.asarray(motor_torque(p, steady_state_current(p, supply_fraction, speed)),
                          float)

    stall = motor_at(0.0)
    back_emf = stall - motor_at(1.0)  # N m per rad/s
    far = 1e3 * smoothing  # tanh saturated: friction affine from here on
    f1 = np.asarray(friction_torque(far, coulomb, viscous, smoothing), float)
    f2 = np.asarray(friction_torque(2 * far, coulomb, viscous, smoothing), float)
    viscous_slope = (f2 - f1) / far
    return stall - (f1 - viscous_slope * far), back_emf + viscous_slope


def stall_wheel_torque(p: MotorParameters):
    """Wheel torque at full duty and zero speed [N m], per wheel of ``p``."""
    return torque_envelope(p, 0.0)[1]


def no_load_wheel_speed(p: MotorParameters):
    """Wheel speed at full duty where the motor torque vanishes [rad/s] (no load, no
    friction), per wheel of ``p``.

    The steady torque is affine in the speed; its root is found from two evaluations.
    """
    t0 = torque_envelope(p, 0.0)[1]
    t1 = torque_envelope(p, 1.0)[1]
    return -t0 / (t1 - t0)
