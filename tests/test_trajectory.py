"""Trajectory <-> PlanReply JSON, and the checker catching what it should."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from omniwheel.planner import Trajectory, check_trajectory, parse_request

REQUEST = {"task": {"type": "pose", "goal": [1.2, 0.4, 0.5]},
           "obstacles": [{"type": "circle", "center": [0.6, 0.45], "radius": 0.15}]}


@pytest.fixture(scope="module")
def planned(planner):
    req = parse_request(REQUEST)
    return planner.plan(req), req


def test_plan_reply_round_trip_is_exact(planned):
    traj, _ = planned
    text = json.dumps(traj.to_json())
    back = Trajectory.from_json(text)
    for name in ("t", "pose", "velocity", "wheel_speed", "wheel_torque"):
        np.testing.assert_array_equal(getattr(back, name), getattr(traj, name))
    np.testing.assert_array_equal(back.control.t, traj.control.t)
    np.testing.assert_array_equal(back.control.torque, traj.control.torque)
    assert back.status == traj.status and back.notes == traj.notes
    assert back.solver == traj.solver
    assert json.dumps(back.to_json()) == text


def test_plan_reply_has_the_protocol_fields(planned):
    doc = planned[0].to_json()
    for key in ("version", "status", "duration", "t", "pose", "velocity", "wheel_speed",
                "wheel_torque", "solver"):
        assert key in doc
    assert {"name", "iterations", "solve_time"} <= set(doc["solver"])
    dt = np.diff(doc["t"])
    np.testing.assert_allclose(dt[:-1], 0.01, rtol=1e-9)  # the request's dt
    assert doc["t"][-1] == pytest.approx(doc["duration"])


@pytest.mark.parametrize("field, value", [
    ("t", "soon"), ("pose", [[0, 0]]), ("wheel_torque", [[0, 0, 0, 0]]), ("status", "great"),
])
def test_malformed_replies_name_the_field(planned, field, value):
    doc = planned[0].to_json()
    doc[field] = value
    with pytest.raises(ValueError, match=field):
        Trajectory.from_json(doc)


def test_checker_passes_the_plan_and_catches_tampering(planned, robot):
    traj, req = planned
    assert not check_trajectory(robot, traj, req)

    def kinds(t):
        return {v.kind for v in check_trajectory(robot, t, req)}

    hot = dataclasses.replace(traj, control=dataclasses.replace(
        traj.control, torque=traj.control.torque * 1.3))
    assert {"dynamics", "wheel_torque"} <= kinds(hot)
    half = len(traj.t) // 2
    jumped = traj.pose.copy()
    jumped[half:, 1] += 0.01  # a 1 cm jump halfway
    assert "dynamics" in kinds(dataclasses.replace(traj, pose=jumped))
    # a rigid shift of the whole trajectory is still a solution of eq. 5 (translation
    # invariance): only the start condition notices
    shifted = dataclasses.replace(traj, pose=traj.pose + np.array([0.0, 0.3, 0.0]))
    assert kinds(shifted) >= {"start"} and "dynamics" not in kinds(shifted)
    start_moved = parse_request({**REQUEST, "start": {"pose": [0.0, 0.1, 0.0]}})
    assert "start" in {v.kind for v in check_trajectory(robot, traj, start_moved)}
    other_goal = parse_request({**REQUEST, "task": {"type": "pose", "goal": [1.2, 0.5, 0.5]}})
    assert "end" in {v.kind for v in check_trajectory(robot, traj, other_goal)}
    blocking = parse_request({**REQUEST, "obstacles": [
        {"type": "circle", "center": list(traj.pose[len(traj.t) // 2, :2]), "radius": 0.05}]})
    assert "obstacle" in {v.kind for v in check_trajectory(robot, traj, blocking)}
    tight = parse_request({**REQUEST, "limits": {"wheel_speed": 10.0}})
    assert "wheel_speed" in {v.kind for v in check_trajectory(robot, traj, tight)}


def test_checker_without_control_knots_holds_sample_torques(planned, robot, planner):
    """A trajectory from elsewhere (no ``control``): torques are held between samples. The
    planner's samples read that way switch torque at the wrong instants, and the open-loop
    re-integration drifts: the checker reports it as a dynamics defect, not as a crash."""
    traj, req = planned
    bare = dataclasses.replace(traj, control=None)
    kinds = {v.kind for v in check_trajectory(robot, bare, req)}
    assert "dynamics" in kinds
    # the same plan sampled on its own control grid is exact without knots
    t, u = traj.control.t, traj.control.torque
    x = planner.propagator.sample(np.r_[traj.pose[0], traj.velocity[0]], t, u, t)
    exact = Trajectory(t, x[:, :3], x[:, 3:], x[:, 3:] @ robot.kinematic_matrix.T,
                       np.vstack([u, u[-1:]]))
    assert not [v for v in check_trajectory(robot, exact, req) if v.kind == "dynamics"
                and v.size > 1e-4]
