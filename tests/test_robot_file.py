"""The robot description file: the default robot, eq. 6, and every validation error."""

from __future__ import annotations

import math
import sys
from importlib import resources

import numpy as np
import pytest

from omniwheel.plant.robot import (DEFAULT_ROBOT, RobotFileError, load_robot, robot_from_dict,
                                   robot_to_toml)

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

# Eq. 6 of the paper, rows = wheels 1..4, columns = v1, v2, omega.
EQ6 = np.array([
    [21.053, 21.053, 4.764],
    [-21.053, 21.053, 4.764],
    [-21.053, -21.053, 4.764],
    [21.053, -21.053, 4.764],
])


def test_default_robot_reproduces_eq6_all_twelve_coefficients(robot):
    K = robot.kinematic_matrix
    assert K.shape == (4, 3)
    np.testing.assert_array_equal(np.round(K, 3), EQ6)
    # and the closed forms the paper's digits come from: 1/h and sqrt(2) H / h
    assert K[0, 0] == pytest.approx(1 / 0.0475, rel=1e-12)
    assert K[0, 2] == pytest.approx(math.sqrt(2) * 0.16 / 0.0475, rel=1e-12)


def test_default_robot_matches_the_papers_geometry(robot):
    for w in robot.wheels:
        assert math.hypot(*w.position) == pytest.approx(0.16)
        assert w.radius == 0.0475
        assert w.s == pytest.approx(math.sin(math.radians(45)))
    # the convention documented in the robot file: r_i at phi_ri - 90 deg, n_i at r_i + delta_i
    phi_r = [45, 135, 225, 315]
    delta = [-45, 45, -45, 45]
    xi = [45, 135, 45, 135]
    for w, p, d, x in zip(robot.wheels, phi_r, delta, xi):
        ang_r = math.radians(p - 90)
        np.testing.assert_allclose(w.position, [0.16 * math.cos(ang_r), 0.16 * math.sin(ang_r)],
                                   atol=1e-15)
        ang_n = ang_r + math.radians(d)
        np.testing.assert_allclose(w.axis, [math.cos(ang_n), math.sin(ang_n)], atol=1e-15)
        ang_a = ang_n - math.radians(x)
        # alpha is defined up to sign (chosen so that s > 0)
        assert abs(np.dot(w.roller, [math.cos(ang_a), math.sin(ang_a)])) == pytest.approx(1.0)


def three_wheel_table(L: float = 0.2, h: float = 0.03) -> dict:
    """The shipped robot file with three plain omniwheels in place of its four Mecanum ones:
    a kiwi drive, axles radial at ``L`` [m], radius ``h`` [m], rollers in the wheel plane."""
    text = resources.files("omniwheel.plant.robots").joinpath(f"{DEFAULT_ROBOT}.toml")
    table = tomllib.loads(text.read_text())
    wheels = []
    for k in range(3):
        a = 2 * math.pi * k / 3
        r = [L * math.cos(a), L * math.sin(a)]
        n = [math.cos(a), math.sin(a)]  # axle radial
        tau = [n[1], -n[0]]
        wheels.append(dict(table["wheels"][0], name=f"w{k}", position=r, axis=n, roller=tau,
                           radius=h))
    table["wheels"] = wheels
    return table


def test_a_three_wheel_omni_robot_is_a_valid_description():
    """The model is general: a kiwi drive with plain omniwheels (rollers in the wheel plane)."""
    L, h = 0.2, 0.03
    robot = robot_from_dict(three_wheel_table(L, h))
    K = robot.kinematic_matrix
    for k in range(3):
        a = 2 * math.pi * k / 3
        # tau = (sin a, -cos a); psi_dot = -(v + omega J r, tau)/h
        expected = -np.array([math.sin(a), -math.cos(a), -L]) / h
        np.testing.assert_allclose(K[k], expected, atol=1e-12)
    assert all(w.s == pytest.approx(1.0) for w in robot.wheels)


def _set(table, path, value):
    node = table
    *head, last = path
    for key in head:
        node = node[key]
    if value is _DELETE:
        del node[last]
    else:
        node[last] = value


_DELETE = object()

BAD_FIELDS = [
    # (path in the table, bad value, field named in the message, words in the message)
    (("body", "mass"), _DELETE, "body.mass", "missing"),
    (("motor", "resistance"), _DELETE, "motor.resistance", "missing"),
    (("wheels", 1, "radius"), _DELETE, "wheels[1].radius", "missing"),
    (("body", "colour"), "red", "body.colour", "unknown field"),
    (("wheels", 0, "tyre"), 1.0, "wheels[0].tyre", "unknown field"),
    (("motor", "inductance"), "15.7 mH", "motor.inductance", "must be a number"),
    (("wheels", 2, "position"), [0.1], "wheels[2].position", "2 entries"),
    (("wheels", 2, "position"), "front", "wheels[2].position", "must be an array"),
    (("pid", "pwm_max"), 255.5, "pid.pwm_max", "integer"),
    (("pid", "kp"), True, "pid.kp", "must be a number"),
    (("body", "inertia"), float("nan"), "body.inertia", "finite"),
    (("motor", "gear_ratio"), float("inf"), "motor.gear_ratio", "finite"),
    (("wheels", 3, "position"), [0.1, float("-inf")], "wheels[3].position[1]", "finite"),
    (("wheels", 0, "radius"), 0.0, "wheels[0].radius", "positive"),
    (("wheels", 3, "radius"), -0.05, "wheels[3].radius", "positive"),
    (("body", "mass"), 0.0, "body.mass", "positive"),
    (("wheels", 1, "mass"), -1.0, "wheels[1].mass", "positive"),
    (("motor", "gear_efficiency"), 1.2, "motor.gear_efficiency", "(0, 1]"),
    (("wheels", 0, "axis"), [0.0, 0.0], "wheels[0].axis", "non-zero"),
    (("limits", "wheel_torque"), 5.0, "limits.wheel_torque", "stall torque"),
    (("limits",), _DELETE, "limits", "missing"),
    (("wheels",), [], "wheels", "at least one wheel"),
    (("name",), 7, "name", "must be a string"),
    (("realism", "speed_noise"), -0.1, "realism.speed_noise", "non-negative"),
    (("wheels", 2, "drive"), {"torque_constant": -0.01}, "wheels[2].drive.torque_constant",
     "positive"),
    (("wheels", 1, "drive"), {"friction_kinetic": 0.1}, "wheels[1].drive.friction_kinetic",
     "unknown field"),
    (("wheels", 0, "drive"), {"friction_coulomb": 0.9}, "wheels[0].drive.friction_coulomb",
     "stall torque"),
    (("realism", "friction_coulomb"), 0.8, "realism.friction_coulomb", "stall torque"),
    (("wheels", 3, "drive"), 0.5, "wheels[3].drive", "must be a table"),
    (("wheels", 3, "drive"), {"resistance": "4.6 Ohm"}, "wheels[3].drive.resistance",
     "must be a number"),
]


@pytest.mark.parametrize("path, value, field, words", BAD_FIELDS,
                         ids=[f"{b[2]}-{b[3]}" for b in BAD_FIELDS])
def test_every_bad_field_is_named(table, path, value, field, words):
    _set(table, path, value)
    with pytest.raises(RobotFileError) as info:
        robot_from_dict(table)
    assert info.value.field == field
    assert str(info.value).startswith(field + ":")
    assert words in str(info.value)


def test_roller_along_the_axle_is_rejected(table):
    table["wheels"][2]["roller"] = list(table["wheels"][2]["axis"])
    with pytest.raises(RobotFileError, match=r"wheels\[2\]\.roller: .*cannot drive"):
        robot_from_dict(table)


def test_all_rollers_parallel_gamma_degenerate(table):
    for w in table["wheels"]:
        w["roller"] = [0.7071067811865475, 0.7071067811865475]
    with pytest.raises(RobotFileError, match="Gamma is degenerate") as info:
        robot_from_dict(table)
    assert info.value.field == "wheels[*].roller"


def test_no_yaw_authority_is_rejected(table):
    """The paper's angles taken literally put every alpha_i along r_i: no yaw authority."""
    for w in table["wheels"]:
        r = np.array(w["position"])
        w["roller"] = list(r / np.linalg.norm(r))
    with pytest.raises(RobotFileError, match="no yaw authority") as info:
        robot_from_dict(table)
    assert info.value.field == "wheels"


def test_two_wheels_have_no_yaw_authority(table):
    table["wheels"] = table["wheels"][:2]
    with pytest.raises(RobotFileError, match="rank < 3"):
        robot_from_dict(table)


def test_file_errors_name_the_file(tmp_path):
    with pytest.raises(RobotFileError, match="not found"):
        load_robot(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("name = 'x'\n[body\nmass = 1\n")
    with pytest.raises(RobotFileError, match="bad.toml: not valid TOML"):
        load_robot(bad)


def test_directions_are_normalised_and_roller_signed_for_positive_s(table):
    table["wheels"][0]["axis"] = [0.0, -3.0]
    table["wheels"][0]["roller"] = [2.0, 2.0]  # the opposite sign of the default: s < 0
    robot = robot_from_dict(table)
    w = robot.wheels[0]
    np.testing.assert_allclose(w.axis, [0.0, -1.0])
    np.testing.assert_allclose(w.roller, [-math.sqrt(0.5), -math.sqrt(0.5)])
    assert w.s > 0
    np.testing.assert_array_equal(np.round(robot.kinematic_matrix, 3), EQ6)


def test_a_wheel_may_have_its_own_motor_and_friction(table, tmp_path):
    """``[wheels.drive]`` sets what one wheel's motor and gearbox have of their own; the rest
    is the shared ``[motor]`` and ``[realism]``, and the file reads back equal."""
    table["wheels"][2]["drive"] = {"torque_constant": 0.0105, "friction_coulomb": 0.07,
                                   "resistance": 4.9}
    table["wheels"][0]["drive"] = {"friction_viscous": 0.002, "rotor_inertia": 7e-6}
    robot = robot_from_dict(table)
    shared = robot_from_dict({**table, "wheels": [
        {k: v for k, v in w.items() if k != "drive"} for w in table["wheels"]]})
    assert shared.uniform_drives and not robot.uniform_drives
    m = robot.motor_parameters
    np.testing.assert_array_equal(m.torque_constant, [0.01115, 0.01115, 0.0105, 0.01115])
    # the back-EMF constant keeps the shared C_e / C_m (C_e = C_m in SI)
    np.testing.assert_array_equal(m.back_emf_constant, m.torque_constant)
    np.testing.assert_array_equal(m.resistance, [4.6, 4.6, 4.9, 4.6])
    coulomb, viscous = robot.wheel_friction
    np.testing.assert_array_equal(coulomb, [0.045, 0.045, 0.07, 0.045])
    np.testing.assert_array_equal(viscous, [0.002, 0.00125, 0.00125, 0.00125])
    # the weaker motor has the lower stall torque: R up 6.5 %, C_m down 5.8 %
    stall = robot.stall_wheel_torques
    assert stall[2] == pytest.approx(shared.stall_wheel_torque * 0.0105 / 0.01115 * 4.6 / 4.9)
    assert robot.stall_wheel_torque == stall[2] < stall[0] == shared.stall_wheel_torque
    # wheel 1's own rotor, reflected through the gear, in eq. 5's inertia
    ratio = robot.motor.gear_ratio
    assert robot.wheel_inertias[0] - shared.wheel_inertias[0] == pytest.approx(
        (7e-6 - 6.2e-6) * ratio**2)
    np.testing.assert_array_equal(robot.wheel_inertias[1:], shared.wheel_inertias[1:])
    path = tmp_path / "own.toml"
    path.write_text(robot_to_toml(robot, "per-wheel drives"))
    assert load_robot(path) == robot
    assert "[wheels.drive]" in path.read_text()
    # a torque limit above the weak wheel's stall torque is refused, naming that wheel
    table["limits"]["wheel_torque"] = float(stall[0]) - 1e-4
    with pytest.raises(RobotFileError, match="wheel 'rear-left'.s stall torque"):
        robot_from_dict(table)
