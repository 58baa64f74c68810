"""Eq. 3 kinematics: the wheel-speed map and its least-squares inverse."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

finite = st.floats(min_value=-5.0, max_value=5.0, allow_nan=False)


@settings(max_examples=200, deadline=None, derandomize=True)
@given(st.tuples(finite, finite, finite))
def test_body_velocity_round_trip(model, xi):
    xi = np.array(xi)
    psi_dot = np.array(model.wheel_speeds_fn(xi)).ravel()
    back = np.array(model.body_velocity_fn(psi_dot)).ravel()
    np.testing.assert_allclose(back, xi, atol=1e-10 * (1 + np.abs(xi).max()))


@settings(max_examples=200, deadline=None, derandomize=True)
@given(st.lists(finite, min_size=4, max_size=4))
def test_least_squares_inverse_of_inconsistent_wheel_speeds(model, psi):
    """Four wheel speeds over three DOF: the inverse is the least-squares fit, so the
    residual is orthogonal to every column of K (normal equations)."""
    psi = np.array(psi)
    K = model.kinematic_matrix
    xi = np.array(model.body_velocity_fn(psi)).ravel()
    residual = K @ xi - psi
    np.testing.assert_allclose(K.T @ residual, 0.0, atol=1e-9)
    # and no other xi does better
    rng = np.random.default_rng(0)
    for _ in range(5):
        other = xi + rng.normal(0, 0.1, 3)
        assert np.linalg.norm(K @ other - psi) >= np.linalg.norm(residual) - 1e-12


def test_wheel_speed_function_is_the_kinematic_matrix(model):
    rng = np.random.default_rng(1)
    for _ in range(20):
        xi = rng.normal(size=3)
        np.testing.assert_allclose(np.array(model.wheel_speeds_fn(xi)).ravel(),
                                   model.kinematic_matrix @ xi, rtol=1e-13, atol=1e-13)


def test_paper_line_wheel_speeds_at_210_degrees(model):
    """The paper: at 210 degrees two wheels turn at only about 3.9 rad/s."""
    th = np.radians(210)
    psi = np.array(model.wheel_speeds_fn([0.5 * np.cos(th), 0.5 * np.sin(th), 0.0])).ravel()
    np.testing.assert_allclose(np.sort(np.abs(psi))[:2], [3.853, 3.853], atol=1e-3)


def test_wrap_angle_is_the_shortest_signed_turn():
    """plant.angles.wrap_angle, the one helper every layer wraps headings with: numbers and
    arrays alike land in [-pi, pi] and differ from the input by whole turns."""
    import math

    from omniwheel.plant.angles import wrap_angle

    rng = np.random.default_rng(3)
    angles = rng.uniform(-50, 50, 1000)
    wrapped = wrap_angle(angles)
    assert wrapped.shape == angles.shape
    assert np.all((wrapped >= -math.pi) & (wrapped < math.pi))
    turns = (angles - wrapped) / (2 * math.pi)
    np.testing.assert_allclose(turns, np.round(turns), atol=1e-9)
    for a in angles[:50]:
        w = wrap_angle(float(a))
        assert isinstance(w, float) and -math.pi <= w <= math.pi
        assert abs(w - wrap_angle(np.array([a]))[0]) < 1e-9
    assert wrap_angle(3 * math.pi / 2) == -math.pi / 2 and wrap_angle(0.25) == 0.25
