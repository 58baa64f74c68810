"""Each wheel's own motor and friction (``[wheels.drive]``, issue 24 part 1): from the robot
file to the plan's envelope, the simulated plant and what identification writes back."""

from __future__ import annotations

import copy
import dataclasses

import numpy as np
import pytest

from omniwheel.planner import Planner, check_trajectory, parse_request
from omniwheel.plant.identification import fitted_robot
from omniwheel.plant.robot import robot_from_dict, robot_to_toml, load_robot
from omniwheel.plant.simulator import draw_parameters
from omniwheel.plant.wheel_air import WheelRig

#: wheel 3 worn: a weaker motor (C_m -12 %, R +9 %) in a stiffer gearbox (Coulomb +44 %)
WORN = {"torque_constant": 0.0098, "resistance": 5.0, "friction_coulomb": 0.065}
POSE = {"task": {"type": "pose", "goal": [1.0, 0.4, 0.8]}}


@pytest.fixture(scope="module")
def worn(robot_table):
    table = copy.deepcopy(robot_table)
    table["wheels"][2]["drive"] = dict(WORN)
    return robot_from_dict(table)


def _use(traj, limits) -> np.ndarray:
    """Each wheel's largest share of its own torque-speed envelope over the plan (n,)."""
    env = np.abs(traj.wheel_torque + limits.envelope_slope * traj.wheel_speed)
    return np.max(env / limits.torque_envelope, axis=0)


def test_the_plan_keeps_each_wheels_own_envelope(robot, worn, planner):
    """A minimum-time plan of the worn robot keeps wheel 3 inside its own, smaller envelope
    (the checker judges each wheel by its own); the robot file's plan asks that wheel for
    more than it has, and the worn robot's plan is slower for it."""
    req = parse_request(POSE)
    own = Planner(worn)
    limits = own.limits(req)
    assert limits.torque_envelope[2] < 0.87 * limits.torque_envelope[0]
    np.testing.assert_array_equal(limits.torque_envelope[[0, 1, 3]], limits.torque_envelope[0])
    traj = own.plan(req)
    assert traj.status == "optimal"
    assert not check_trajectory(worn, traj, req, limits=limits, limit_tolerance=1e-6)
    use = _use(traj, limits)
    assert use[2] <= 1.0 + 1e-6 and use[2] > 0.99  # the worn wheel is the one at its limit

    nominal = planner.plan(req)
    assert _use(nominal, limits)[2] > 1.05
    violations = check_trajectory(worn, nominal, req, limits=limits, limit_tolerance=1e-6)
    assert any(v.kind == "torque_envelope" and v.index == 2 for v in violations), violations
    assert traj.duration > nominal.duration * 1.01


def test_the_plant_drives_each_wheel_with_its_own_motor(robot, worn):
    """The ideal plant has each wheel's file values; the realistic one spreads each wheel's
    own values by the same draws as the shared file's; a wheel on the bench stalls at its
    own torque."""
    ideal = draw_parameters(worn, "ideal", 0)
    np.testing.assert_array_equal(ideal[0], [4.6, 4.6, 5.0, 4.6])
    np.testing.assert_array_equal(ideal[1], [0.01115, 0.01115, 0.0098, 0.01115])
    own, shared = draw_parameters(worn, "realistic", 3), draw_parameters(robot, "realistic", 3)
    np.testing.assert_allclose(own[:4] / shared[:4], np.array([
        [1, 1, 5.0 / 4.6, 1], [1, 1, 0.0098 / 0.01115, 1], [1, 1, 0.065 / 0.045, 1],
        [1, 1, 1, 1]]), rtol=1e-12)
    rig = WheelRig.from_robot(worn, "ideal", wheel=2)
    assert rig.motor.torque_constant == 0.0098 and rig.motor.resistance == 5.0
    assert WheelRig.from_robot(worn, "realistic", wheel=2).coulomb == 0.065
    assert WheelRig.from_robot(worn, "realistic", wheel=1).coulomb == 0.045
    stall = rig.motor.gear_efficiency * rig.motor.gear_ratio * 0.0098 * 12.0 / 5.0
    assert worn.stall_wheel_torques[2] == pytest.approx(stall, rel=1e-12)


def test_a_per_wheel_fit_goes_into_each_wheels_drive(robot, tmp_path):
    """``identify --out``'s robot: the shared tables take the mean, each wheel's drive its
    own fitted values, and the file reads back to the same limits."""
    groups = {"rotor_inertia": np.array([6.5e-6]),
              "torque_constant": np.array([0.0110, 0.0112, 0.0101, 0.0114]),
              "friction_coulomb": np.array([0.05, 0.045, 0.07, 0.048]),
              "friction_viscous": np.array([0.0012, 0.0013, 0.0011, 0.0012]),
              "radius_scale": np.array([1.0, 0.99, 1.0, 1.01])}
    fitted = fitted_robot(robot, groups)
    m = fitted.motor_parameters
    np.testing.assert_array_equal(m.torque_constant, groups["torque_constant"])
    np.testing.assert_array_equal(m.back_emf_constant, groups["torque_constant"])
    np.testing.assert_array_equal(fitted.wheel_friction[0], groups["friction_coulomb"])
    np.testing.assert_array_equal(fitted.wheel_friction[1], groups["friction_viscous"])
    assert fitted.motor.torque_constant == pytest.approx(np.mean(groups["torque_constant"]))
    assert fitted.motor.rotor_inertia == 6.5e-6
    np.testing.assert_allclose(fitted.rotor_inertias, 6.5e-6)
    path = tmp_path / "fitted.toml"
    path.write_text(robot_to_toml(fitted, "fitted"))
    again = load_robot(path)
    assert again == fitted
    np.testing.assert_array_equal(again.stall_wheel_torques, fitted.stall_wheel_torques)
    # a common fit (one value for every wheel) leaves the drives empty
    common = fitted_robot(robot, {**groups, "torque_constant": np.array([0.011]),
                                  "friction_coulomb": np.array([0.05]),
                                  "friction_viscous": np.array([0.0012])})
    assert all(not w.drive.given() for w in common.wheels)
    assert common.motor.torque_constant == 0.011


def test_a_fit_of_a_robot_with_drives_starts_from_each_wheels_own(worn):
    """The nominal values a fit reports, and starts from, are each wheel's own."""
    from omniwheel.plant.identification import _layout, _vector

    theta = _vector(worn, _layout(4, True))
    layout = _layout(4, True)
    np.testing.assert_array_equal(theta[layout["torque_constant"]],
                                  [0.01115, 0.01115, 0.0098, 0.01115])
    np.testing.assert_array_equal(theta[layout["friction_coulomb"]],
                                  [0.045, 0.045, 0.065, 0.045])
    common = _vector(worn, _layout(4, False))
    assert common[_layout(4, False)["torque_constant"]][0] == pytest.approx(
        np.mean([0.01115, 0.01115, 0.0098, 0.01115]))
    assert dataclasses.replace(worn.wheels[2].drive, resistance=None).given() == {
        "torque_constant": 0.0098, "friction_coulomb": 0.065}
