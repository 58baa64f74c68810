"""The limits a plan keeps: the robot's, tightened by the request, with the tracking reserve.

The torque-speed envelope is each wheel's net torque at the axle (``plant.motor.drive_envelope``):
its motor's at a duty within ``+-supply_fraction`` less its gearbox friction, from the robot
file's shared values and each wheel's own (``[wheels.drive]``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from omniwheel.planner.request import PlanRequest
from omniwheel.plant.array_ops import read_only
from omniwheel.plant.motor import drive_envelope
from omniwheel.plant.robot import Robot, RobotFileError

__all__ = ["EffectiveLimits", "limits_for"]


@dataclass(frozen=True, eq=False)
class EffectiveLimits:
    """The limits a plan keeps: the robot's, tightened by the request and the supply fraction.

    wheel_speed [rad/s], wheel_torque [N m] (box, every wheel), torque_envelope [N m] and
    envelope_slope [N m s/rad], each wheel's own, shape (n,) (``|tau_i + slope_i psi_dot_i|
    <= torque_envelope_i``), body_speed [m/s] and body_acceleration [m/s^2] or None.
    """

    wheel_speed: float
    wheel_torque: float
    torque_envelope: np.ndarray
    envelope_slope: np.ndarray
    body_speed: float | None
    body_acceleration: float | None

    @property
    def envelope_reference(self) -> float:
        """The bound every envelope row of the NLP keeps [N m]: the strongest wheel's; a
        weaker wheel's rows are scaled up by :attr:`envelope_scale`."""
        return float(np.max(self.torque_envelope))

    @property
    def envelope_scale(self) -> np.ndarray:
        """Each wheel's envelope row scale, shape (n,): the reference over its own bound (1
        for every wheel of a robot with one shared motor and friction)."""
        return self.envelope_reference / self.torque_envelope


def limits_for(robot: Robot, request: PlanRequest | None = None,
               supply_fraction: float = 1.0, speed_fraction: float = 1.0) -> EffectiveLimits:
    """The limits a trajectory for ``request`` must keep (both fractions 1: physical).

    The torque-speed envelope is each wheel's net torque at the axle: its motor's at a duty
    within ``+-supply_fraction`` minus its gearbox friction (``plant.motor.drive_envelope``
    of the robot file's per-wheel values), so that a plan's torques are ones each motor can
    really give against the friction its wheel has. The wheel speed limit is
    ``speed_fraction`` of the robot's."""
    asked = request.limits.given() if request is not None else {}

    def tighter(own, name):
        if name not in asked:
            return own
        return asked[name] if own is None else min(own, asked[name])

    coulomb, viscous = robot.wheel_friction
    bound, slope = drive_envelope(robot.motor_parameters, coulomb, viscous,
                                  robot.realism.friction_smoothing, supply_fraction)
    if np.any(bound <= 0):
        weak = robot.wheels[int(np.argmin(bound))].name
        raise RobotFileError(f"wheels[{int(np.argmin(bound))}].drive",
                             f"wheel {weak!r}'s friction takes all of its motor's torque at a "
                             f"duty of {supply_fraction:g}: it cannot move")
    return EffectiveLimits(
        wheel_speed=tighter(speed_fraction * robot.limits.wheel_speed, "wheel_speed"),
        wheel_torque=tighter(robot.wheel_torque_limit, "wheel_torque"),
        torque_envelope=read_only(np.broadcast_to(bound, (robot.n_wheels,)).copy()),
        envelope_slope=read_only(np.broadcast_to(slope, (robot.n_wheels,)).copy()),
        body_speed=tighter(robot.limits.body_speed, "body_speed"),
        body_acceleration=tighter(robot.limits.body_acceleration, "body_acceleration"),
    )
