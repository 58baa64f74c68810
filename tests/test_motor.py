"""The DC motor and gearbox: the values docs/motor.md states from Table 1."""

from __future__ import annotations

import math

import casadi as ca
import numpy as np
import pytest

from omniwheel.plant.motor import MotorParameters, current_rate, motor_torque, torque_envelope
from omniwheel.plant.array_ops import CASADI
from omniwheel.plant.wheel_air import WheelRig

# As stated in docs/motor.md (derived from Table 1 with C_e = C_m and eta = 0.9).
NO_LOAD_WHEEL_SPEED = 35.874  # rad/s = 12 / (0.01115 * 30)
STALL_WHEEL_TORQUE = 0.7853  # N m  = 0.9 * 30 * 0.01115 * 12 / 4.6
ELECTRICAL_TIME_CONSTANT = 3.413e-3  # s = 15.7 mH / 4.6 Ohm


def test_no_load_speed_and_stall_torque_are_the_documented_values(robot):
    assert robot.no_load_wheel_speed == pytest.approx(NO_LOAD_WHEEL_SPEED, abs=5e-4)
    assert robot.stall_wheel_torque == pytest.approx(STALL_WHEEL_TORQUE, abs=5e-5)
    assert robot.wheel_torque_limit == robot.stall_wheel_torque


def _integrate_rig(rig, duty, duration, hold_speed=False):
    x = ca.MX.sym("x", 3)
    current, speed = x[0], x[1]
    di, dw, dpsi = rig.rate(current, speed, duty, 0.0, CASADI)
    if hold_speed:
        dw = 0 * dw
    F = ca.integrator("F", "cvodes", {"x": x, "ode": ca.vertcat(di, dw, dpsi)}, 0.0,
                      np.linspace(0, duration, 201)[1:], {"abstol": 1e-12, "reltol": 1e-12})
    return np.array(F(x0=[0, 0, 0])["xf"]).T


def test_full_duty_spins_the_free_wheel_up_to_the_no_load_speed(robot):
    rig = WheelRig.from_robot(robot, "ideal")
    traj = _integrate_rig(rig, 1.0, 5.0)
    assert traj[-1, 1] == pytest.approx(robot.no_load_wheel_speed, rel=1e-6)
    assert traj[-1, 1] == pytest.approx(NO_LOAD_WHEEL_SPEED, abs=5e-4)
    assert traj[-1, 0] == pytest.approx(0.0, abs=1e-6)  # no load, no current


def test_locked_rotor_current_gives_the_stall_torque_with_the_l_over_r_lag(robot):
    rig = WheelRig.from_robot(robot, "ideal")
    traj = _integrate_rig(rig, 1.0, 0.05, hold_speed=True)  # speed held at zero
    t = np.linspace(0, 0.05, 201)[1:]
    final = traj[-1, 0]
    assert float(motor_torque(rig.motor, final)) == pytest.approx(STALL_WHEEL_TORQUE, abs=5e-5)
    # current reaches 1 - 1/e of its final value at t = L/R
    t63 = np.interp(1 - math.exp(-1), traj[:, 0] / final, t)
    assert t63 == pytest.approx(ELECTRICAL_TIME_CONSTANT, rel=1e-2)


def test_torque_speed_envelope_is_the_linear_band(robot):
    p = MotorParameters.from_motor(robot.motor)
    w = np.linspace(-40, 40, 81)
    lo, hi = torque_envelope(p, w)
    np.testing.assert_allclose(hi, STALL_WHEEL_TORQUE * (1 - w / NO_LOAD_WHEEL_SPEED), atol=1e-4)
    np.testing.assert_allclose(lo, -STALL_WHEEL_TORQUE * (1 + w / NO_LOAD_WHEEL_SPEED), atol=1e-4)


def test_back_emf_equals_torque_constant_and_power_balances(robot):
    """C_e = C_m in SI (Table 1's 0.053 is not used): the electrical power into the
    back-EMF equals the mechanical power out of the rotor, before the gear."""
    p = MotorParameters.from_motor(robot.motor)
    assert float(p.back_emf_constant) == float(p.torque_constant) == 0.01115
    current, speed = 1.3, 20.0
    emf_power = float(p.back_emf_constant * p.gear_ratio * speed * current)
    shaft_power = float(motor_torque(p, current) / p.gear_efficiency * speed)
    assert emf_power == pytest.approx(shaft_power, rel=1e-12)


def test_current_rate_is_the_armature_equation(robot):
    p = MotorParameters.from_motor(robot.motor)
    # L dI/dt = d U - R I - C_e i psi_dot
    assert float(current_rate(p, 0.5, 0.2, 10.0)) == pytest.approx(
        (0.5 * 12 - 4.6 * 0.2 - 0.01115 * 30 * 10.0) / 15.7e-3, rel=1e-12)
