"""The shared equations (each written once in plant/model.py and planner/nominal.py) agree with
closed forms and with each other."""

from __future__ import annotations

import math

import casadi as ca
import numpy as np
import pytest

from omniwheel.plant.model import Model, model_for, rk4, to_body, to_world
from omniwheel.planner.nominal import nominal_path, nominal_twist
from omniwheel.planner.request import parse_request


def test_rk4_is_fourth_order_on_a_rotation():
    # y' = A y, a rotation: the exact solution is known; halving h cuts the error ~16x
    A = np.array([[0.0, -2.0], [2.0, 0.0]])
    exact = np.array([math.cos(2.0), math.sin(2.0)])
    err = [np.linalg.norm(rk4(lambda y: A @ y, np.array([1.0, 0.0]), 1.0, steps=k) - exact)
           for k in (10, 20)]
    assert 14 < err[0] / err[1] < 18


def test_rk4_passes_held_arguments_and_works_on_casadi():
    y, u, h = ca.SX.sym("y"), ca.SX.sym("u"), ca.SX.sym("h")
    f = ca.Function("f", [y, u, h], [rk4(lambda y, u: u - y, y, h, u, steps=4)])
    # y' = u - y from 0: one RK4 step multiplies y - u by R(z) = 1 + z + z^2/2 + z^3/6 + z^4/24
    z = -0.5 / 4
    R = 1 + z + z**2 / 2 + z**3 / 6 + z**4 / 24
    assert float(f(0.0, 3.0, 0.5)) == pytest.approx(3.0 * (1 - R**4), rel=1e-12)


def test_rotation_round_trip_numpy_and_casadi():
    phi = np.array([0.0, 0.3, -2.0])
    v = np.array([[1.0, 0.5, -1.0], [0.0, 2.0, 0.25]])
    w = to_world(phi, v)
    assert w[:, 1] == pytest.approx([math.cos(0.3) * 0.5 - math.sin(0.3) * 2.0,
                                     math.sin(0.3) * 0.5 + math.cos(0.3) * 2.0])
    assert to_body(phi, w) == pytest.approx(v)
    sym = ca.Function("r", [p := ca.SX.sym("p")], [to_world(p, ca.DM([0.5, 2.0]))])
    assert np.array(sym(0.3)).ravel() == pytest.approx(w[:, 1])


def test_pose_rate_and_body_acceleration_use_the_same_rotation(robot):
    model = Model(robot)
    xi, xi_dot = np.array([0.4, -0.2, 1.5]), np.array([0.1, 0.3, -0.5])
    rate = np.array(model.pose_rate_fn([0.0, 0.0, 0.7], xi)).ravel()
    assert rate[:2] == pytest.approx(to_world(0.7, xi[:2]))
    # the world acceleration is d/dt R(phi) v = R (v' + omega J v)
    a = model.body_acceleration(xi, xi_dot)
    world = to_world(0.7, xi_dot[:2]) + xi[2] * to_world(0.7 + math.pi / 2, xi[:2])
    assert to_world(0.7, a) == pytest.approx(world)


def test_one_model_per_robot(robot):
    assert model_for(robot) is model_for(robot)
    assert robot.kinematic_matrix is model_for(robot).kinematic_matrix


@pytest.mark.parametrize("task", [
    {"type": "line", "heading_deg": 210.0, "speed": 0.3, "duration": 2.0},
    {"type": "circle", "radius": 0.5, "speed": 0.3, "rotate": False},
    {"type": "circle", "radius": 0.5, "speed": 0.3, "rotate": True, "clockwise": True},
])
def test_nominal_path_is_the_integral_of_the_nominal_twist(task):
    request = parse_request({"task": task, "start": {"pose": [0.2, -0.1, 0.6]}})
    start = request.start_pose
    t = np.linspace(0.0, 3.0, 3001)
    xi = np.array([nominal_twist(request.task, start[2], ti)[0] for ti in t]).T
    phi = start[2] + np.concatenate([[0.0], np.cumsum(0.5 * (xi[2, 1:] + xi[2, :-1]) * np.diff(t))])
    world = to_world(phi, xi[:2])
    path = nominal_path(request.task, start, t)
    assert path[0] == pytest.approx(start[:2])
    assert np.gradient(path, t, axis=0)[1:-1] == pytest.approx(world.T[1:-1], abs=2e-4)
    # and xi_dot is the derivative of xi
    xi_dot = np.array([nominal_twist(request.task, start[2], ti)[1] for ti in t]).T
    assert np.gradient(xi, t, axis=1)[:, 1:-1] == pytest.approx(xi_dot[:, 1:-1], abs=2e-4)
