"""The limits a plan keeps: the robot's, tightened by the request, with the tracking reserve.

The torque-speed envelope is the net torque at the wheel (``plant.motor.drive_envelope``): the
motor's at a duty within ``+-supply_fraction`` less the robot file's gearbox friction.
"""

from __future__ import annotations

from dataclasses import dataclass

from omniwheel.planner.request import PlanRequest
from omniwheel.plant.motor import MotorParameters, drive_envelope
from omniwheel.plant.robot import Robot

__all__ = ["EffectiveLimits", "limits_for"]


@dataclass(frozen=True)
class EffectiveLimits:
    """The limits a plan keeps: the robot's, tightened by the request and the supply fraction.

    wheel_speed [rad/s], wheel_torque [N m] (box), torque_envelope [N m] and envelope_slope
    [N m s/rad] (``|tau + slope psi_dot| <= torque_envelope``), body_speed [m/s] and
    body_acceleration [m/s^2] or None.
    """

    wheel_speed: float
    wheel_torque: float
    torque_envelope: float
    envelope_slope: float
    body_speed: float | None
    body_acceleration: float | None


def limits_for(robot: Robot, request: PlanRequest | None = None,
               supply_fraction: float = 1.0, speed_fraction: float = 1.0) -> EffectiveLimits:
    """The limits a trajectory for ``request`` must keep (both fractions 1: physical).

    The torque-speed envelope is the net torque at the wheel: the motor's at a duty within
    ``+-supply_fraction`` minus the robot's gearbox friction (``plant.motor.drive_envelope``),
    so that a plan's torques are ones the motors can really give against the friction the
    plant has. The wheel speed limit is ``speed_fraction`` of the robot's."""
    asked = request.limits.given() if request is not None else {}

    def tighter(own, name):
        if name not in asked:
            return own
        return asked[name] if own is None else min(own, asked[name])

    rz = robot.realism
    bound, slope = drive_envelope(MotorParameters.from_motor(robot.motor), rz.friction_coulomb,
                                  rz.friction_viscous, rz.friction_smoothing, supply_fraction)
    return EffectiveLimits(
        wheel_speed=tighter(speed_fraction * robot.limits.wheel_speed, "wheel_speed"),
        wheel_torque=tighter(robot.wheel_torque_limit, "wheel_torque"),
        torque_envelope=bound,
        envelope_slope=slope,
        body_speed=tighter(robot.limits.body_speed, "body_speed"),
        body_acceleration=tighter(robot.limits.body_acceleration, "body_acceleration"),
    )
