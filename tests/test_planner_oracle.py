"""Analytic oracle and cross-method agreement for the planner."""

from __future__ import annotations

import math

import numpy as np
import pytest

from omniwheel.planner import check_trajectory, parse_request

D = 0.5  # m
TAU = 0.1  # N m, a box small enough that the speed-dependent envelope never binds


def test_rest_to_rest_minimum_time_is_bang_bang(planner, model, plan_limits):
    """Along e1 with |tau_i| <= TAU the best force is K^T (+-TAU pattern): a constant force
    bound on the equivalent mass M11 = m + Gamma_11, so T = 2 sqrt(D / a), a = F / M11."""
    req = parse_request({"task": {"type": "pose", "goal": [D, 0, 0]},
                         "limits": {"wheel_torque": TAU}})
    traj = planner.plan(req)
    K = model.kinematic_matrix
    force = np.sum(np.abs(K[:, 0])) * TAU
    a = force / model.mass_matrix[0, 0]
    T = 2 * math.sqrt(D / a)
    assert traj.duration == pytest.approx(T, rel=1e-4)
    # bang-bang: every wheel at its bound, switching once, at T/2
    u = traj.control.torque
    knots = traj.control.t
    first = knots[:-1] < T / 2 - 1e-9
    pattern = np.sign(K[:, 0])
    np.testing.assert_allclose(u[first], TAU * pattern[None, :] * np.ones((first.sum(), 4)),
                               atol=2e-3 * TAU)
    np.testing.assert_allclose(u[~first], -TAU * pattern[None, :] * np.ones(((~first).sum(), 4)),
                               atol=2e-3 * TAU)
    assert np.max(np.abs(traj.pose[:, 1])) < 1e-6 and np.max(np.abs(traj.pose[:, 2])) < 1e-6
    assert not check_trajectory(planner.robot, traj, req, limits=plan_limits(req))


CASES = {
    "pose": {"task": {"type": "pose", "goal": [1.5, 0.5, 0.8]}},
    "oracle": {"task": {"type": "pose", "goal": [D, 0, 0]}, "limits": {"wheel_torque": TAU}},
    "line": {"task": {"type": "line", "heading_deg": 210, "speed": 0.5, "duration": 2.0}},
    "circle": {"task": {"type": "circle", "radius": 0.65, "speed": 1.0, "rotate": True}},
}


@pytest.mark.parametrize("case", CASES)
def test_multiple_shooting_and_collocation_agree(ipopt_planner, vm_planner, case):
    """RK4 shooting (order 4) and Radau IIA collocation (order 5) on the same grid, by the
    same solver (IPOPT; the Fatrop path is compared with it in test_stagewise.py)."""
    ms = ipopt_planner.plan(CASES[case])
    col = vm_planner.plan({**CASES[case], "transcription": "collocation"})  # only here
    assert col.solver.transcription == "collocation"
    assert col.duration == pytest.approx(ms.duration, rel=1e-6)
    t = np.linspace(0, ms.duration, 200)
    a, b = ms.sample(t), col.sample(t)
    assert np.max(np.abs(a["pose"][:, :2] - b["pose"][:, :2])) < 1e-5  # m
    assert np.max(np.abs(a["pose"][:, 2] - b["pose"][:, 2])) < 1e-5  # rad
