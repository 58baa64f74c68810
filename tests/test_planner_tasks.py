"""Planner tasks: the paper's lines and circles, waypoints, obstacles, limits, warm replans.

Every trajectory is checked with the public checker against the planner's own limits (the
robot's, at the planner's 90 % supply fraction) to 1e-6 relative.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from omniwheel.planner import check_trajectory, parse_request
from omniwheel.planner.request import CircleTask


def checked(planner, plan_limits, request, **kw):
    req = parse_request(request)
    traj = planner.plan(req, **kw)
    violations = check_trajectory(planner.robot, traj, req, limits=plan_limits(req),
                                  limit_tolerance=1e-6)
    assert not violations, violations
    return traj, req


@pytest.mark.parametrize("n", range(13))
def test_paper_lines_hold_heading_and_line(planner, plan_limits, n):
    heading = 30 * n
    traj, _ = checked(planner, plan_limits, {"task": {"type": "line", "heading_deg": heading,
                                                      "speed": 0.5, "duration": 2.0}})
    assert traj.status == "optimal"
    th = math.radians(heading)
    across = -traj.pose[:, 0] * math.sin(th) + traj.pose[:, 1] * math.cos(th)
    along_speed = np.cos(traj.pose[:, 2] - th) * traj.velocity[:, 0]  # heading stays 0
    assert np.max(np.abs(np.degrees(traj.pose[:, 2]))) < 0.05  # orientation held
    assert np.max(np.abs(across)) < 2e-3  # on the line (m)
    # from rest the wheels reach the nominal speed within 0.3 s (0.25 s before the envelope
    # counted the gearbox friction against the motor: 0.045 N m of the 0.66 N m the plan may use)
    late = traj.t > 0.3
    speed = np.hypot(traj.velocity[late, 0], traj.velocity[late, 1])
    np.testing.assert_allclose(speed, 0.5, atol=5e-3)
    # it completes the nominal 1 m, taking what the start from rest costs on top of 2 s
    along = traj.pose[:, 0] * math.cos(th) + traj.pose[:, 1] * math.sin(th)
    assert along[-1] == pytest.approx(1.0, abs=1e-6)
    timing = traj.extra["timing"]
    assert timing["nominal_duration"] == 2.0 and timing["stop"] is None
    assert 0.1 < timing["start"] < 0.3
    # the lag of an acceleration to 0.5 m/s is about half the time it takes
    assert traj.duration - 2.0 == pytest.approx(timing["start"] / 2, abs=0.04)
    del along_speed


def test_circle_without_rotation_holds_heading(planner, plan_limits):
    traj, req = checked(planner, plan_limits, {"task": {"type": "circle", "radius": 0.65,
                                                        "speed": 0.5, "rotate": False}})
    assert traj.status == "optimal"
    assert np.max(np.abs(traj.pose[:, 2])) < 1e-3
    centre = np.array([0.0, 0.65])
    r = np.hypot(traj.pose[:, 0] - centre[0], traj.pose[:, 1] - centre[1])
    assert np.max(np.abs(r - 0.65)) < 5e-3
    # it closes its lap, taking what the start from rest costs on top of the nominal
    np.testing.assert_allclose(traj.pose[-1], [0.0, 0.0, 0.0], atol=1e-3)
    nominal = 2 * math.pi * 0.65 / 0.5
    assert traj.extra["timing"]["nominal_duration"] == pytest.approx(nominal)
    assert nominal < traj.duration < nominal + traj.extra["timing"]["start"]


def test_paper_circle_with_rotation_is_feasible(planner, plan_limits, record_property):
    """V = 1 m/s, R = 0.65 m, one turn per lap: the steady motion needs 28.5 rad/s at two
    wheels (89 % of the 32 rad/s limit) and fits the torque envelope, so the planner returns
    it as optimal; only the start from rest lags behind the nominal."""
    traj, req = checked(planner, plan_limits, {"task": {"type": "circle", "radius": 0.65,
                                                        "speed": 1.0, "rotate": True}})
    assert traj.status == "optimal" and not traj.notes
    peak = float(np.max(np.abs(traj.wheel_speed)))
    record_property("circle_rotation_peak_wheel_speed", peak)
    assert 28.0 < peak < 32.0
    late = traj.t > 1.0
    centre = np.array([0.0, 0.65])
    r = np.hypot(traj.pose[late, 0] - centre[0], traj.pose[late, 1] - centre[1])
    assert np.max(np.abs(r - 0.65)) < 5e-3
    np.testing.assert_allclose(traj.velocity[late, 2], 1.0 / 0.65, atol=0.02)
    # the platform keeps its angle to the radius: phi - theta stays at its start value
    theta = np.arctan2(traj.pose[:, 1] - centre[1], traj.pose[:, 0] - centre[0])
    rel = np.remainder(traj.pose[:, 2] - theta + np.pi, 2 * np.pi) - np.pi
    assert np.max(np.abs(rel[late] - rel[0])) < 0.02


def test_too_fast_circle_is_limited_and_says_which_limit(planner, plan_limits):
    traj, _ = checked(planner, plan_limits, {"task": {"type": "circle", "radius": 0.65,
                                                      "speed": 1.5, "rotate": True}})
    assert traj.status == "limited"
    assert any(n.startswith("wheel_speed") for n in traj.notes)
    assert np.max(np.abs(traj.wheel_speed)) <= 32.0


def test_too_fast_line_against_a_body_speed_limit(planner, plan_limits):
    traj, _ = checked(planner, plan_limits, {"task": {"type": "line", "heading_deg": 0,
                                                      "speed": 1.0, "duration": 1.5},
                                             "limits": {"body_speed": 0.6}})
    assert traj.status == "limited" and traj.notes[0].startswith("body_speed")
    assert np.max(np.hypot(traj.velocity[:, 0], traj.velocity[:, 1])) <= 0.6 * (1 + 1e-6)


def test_pose_with_two_obstacles_keeps_clear(planner, plan_limits, robot):
    request = {"task": {"type": "pose", "goal": [2.0, 0.5, 1.0]},
               "obstacles": [{"type": "circle", "center": [1.0, 0.2], "radius": 0.25},
                             {"type": "circle", "center": [1.6, 0.9], "radius": 0.2}]}
    traj, req = checked(planner, plan_limits, request)
    for o in req.obstacles:
        gap = np.hypot(traj.pose[:, 0] - o.center[0], traj.pose[:, 1] - o.center[1])
        assert np.min(gap) >= o.radius + robot.body.footprint_radius
    np.testing.assert_allclose(traj.pose[-1], [2.0, 0.5, 1.0], atol=1e-4)
    np.testing.assert_allclose(traj.velocity[-1], 0.0, atol=1e-4)


def test_waypoints_with_headings_and_an_obstacle(planner, plan_limits):
    traj, req = checked(planner, plan_limits, {
        "task": {"type": "waypoints", "points": [[1, 0], [1, 1, 1.57], [0, 1]]},
        "obstacles": [{"type": "circle", "center": [0.5, 0.6], "radius": 0.1}]})
    assert traj.solver.intervals == 3 * 33
    np.testing.assert_allclose(traj.pose[-1, :2], [0, 1], atol=1e-4)
    # the second waypoint is passed with its heading
    k = np.argmin(np.hypot(traj.pose[:, 0] - 1, traj.pose[:, 1] - 1))
    assert traj.pose[k, 2] == pytest.approx(1.57, abs=0.02)


def test_a_waypoint_reached_while_still_turning_is_judged_where_it_is_met(robot):
    """Regression: at a lower speed share the plan reaches the last waypoint's position while
    still turning into its heading, then turns on the spot. The checker judged the heading at
    the nearest position (2.85 mm-rad off) and the planner refused its own optimal plan."""
    from omniwheel.planner import Planner, PlannerOptions

    planner = Planner(robot, PlannerOptions(speed_fraction=0.8))
    doc = {"task": {"type": "waypoints",
                    "points": [[0.6, 0.3], [1.2, 0.0, 1.5708], [0.6, -0.3, 3.1416]]},
           "obstacles": [{"type": "circle", "center": [0.9, 0.55], "radius": 0.1}]}
    req = parse_request(doc)
    traj = planner.plan(req)
    assert traj.status == "optimal"
    assert not check_trajectory(robot, traj, req, limits=planner.limits(req),
                                limit_tolerance=1e-6)
    # and a heading the plan never meets is still caught: the same plan against a last
    # waypoint turned by 0.05 rad
    doc["task"]["points"][-1][2] += 0.05
    other = parse_request(doc)
    misses = [v for v in check_trajectory(robot, traj, other, limits=planner.limits(other))
              if v.kind == "waypoint"]
    assert [v.index for v in misses] == [2] and misses[0].size == pytest.approx(0.05, abs=2e-3)


def test_energy_objective_spends_less_than_minimum_time(planner, plan_limits, robot):
    fast, _ = checked(planner, plan_limits, {"task": {"type": "pose", "goal": [1.0, 0.5, 0.0]}})
    slow, _ = checked(planner, plan_limits, {"task": {"type": "pose", "goal": [1.0, 0.5, 0.0],
                                                      "duration": 2.0 * fast.duration},
                                             "objective": "energy"})
    m = robot.motor
    gain = m.gear_efficiency * m.gear_ratio * m.torque_constant

    def copper(traj):
        h = np.diff(traj.control.t)
        return float(np.sum(h * np.sum((traj.control.torque / gain) ** 2, axis=1)) * m.resistance)

    assert slow.duration == pytest.approx(2.0 * fast.duration)
    assert copper(slow) < 0.5 * copper(fast)


def test_line_in_minimum_time_rest_to_rest(planner, plan_limits):
    traj, _ = checked(planner, plan_limits, {"task": {"type": "line", "heading_deg": 30,
                                                      "speed": 0.5, "duration": 2.0},
                                             "objective": "time"})
    np.testing.assert_allclose(traj.pose[-1, :2], [math.cos(math.pi / 6), 0.5], atol=1e-4)
    assert traj.duration < 2.0  # going flat out beats the nominal 0.5 m/s
    th = math.pi / 6
    assert np.max(np.abs(-traj.pose[:, 0] * math.sin(th) + traj.pose[:, 1] * math.cos(th))) < 1e-4


def test_warm_replan_after_the_start_moved(planner, plan_limits):
    request = {"task": {"type": "pose", "goal": [2.0, 0.5, 1.0]},
               "obstacles": [{"type": "circle", "center": [1.0, 0.2], "radius": 0.25},
                             {"type": "circle", "center": [1.6, 0.9], "radius": 0.2}]}
    checked(planner, plan_limits, request)
    moved = {**request, "start": {"pose": [0.05, 0.0, 0.0]}}
    warm, _ = checked(planner, plan_limits, moved, warm=True)
    cold, _ = checked(planner, plan_limits, moved)
    assert warm.solver.warm_start and not cold.solver.warm_start
    assert warm.duration == pytest.approx(cold.duration, rel=1e-4)
    assert warm.solver.iterations < cold.solver.iterations


def test_structure_is_built_once_per_shape(planner):
    request = {"task": {"type": "pose", "goal": [0.8, -0.3, 0.2]}}
    planner.plan(request)
    second = planner.plan({"task": {"type": "pose", "goal": [-0.5, 0.4, -1.0]}})
    assert second.solver.build_time == 0.0


@pytest.mark.slow
def test_the_protocols_example_plans_around_its_obstacle(vm_planner, robot):
    # the PlanRequest example of the wire contract: a circle with rotation past an obstacle
    # (refused as invalid before issue 11: obstacles were only taken on pose and waypoints)
    request = parse_request({
        "version": 1, "start": {"pose": [0, 0, 0], "velocity": [0, 0, 0]},
        "task": {"type": "circle", "radius": 0.65, "speed": 1.0, "rotate": True, "laps": 1},
        "objective": "track", "obstacles": [{"type": "circle", "center": [1.0, 0.0],
                                             "radius": 0.3}],
        "limits": {"wheel_speed": 30.0, "wheel_torque": 0.5}, "dt": 0.01})
    traj = vm_planner.plan(request)  # the only plan of this shape in the suite
    assert not check_trajectory(robot, traj, request)
    gap = np.min(np.hypot(traj.pose[:, 0] - 1.0, traj.pose[:, 1])) - 0.3 \
        - robot.body.footprint_radius
    # the margin is kept at the NLP's nodes (between them the path may sag by O(h^2), here
    # 4e-5 m); the nominal circle would pass 0.027 m inside it
    assert gap >= request.margin - 1e-3
    # one lap, one turn (the track objective holds the heading by its cost: to 1e-4 rad here)
    assert abs(traj.pose[-1, 2] - 2 * math.pi) < 1e-3


@pytest.mark.parametrize("request_", [
    {"task": {"type": "circle", "radius": 0.65, "speed": 1.0, "rotate": True}},
    {"task": {"type": "line", "heading_deg": 30.0, "speed": 0.6, "duration": 2.0}},
], ids=["circle", "line"])
def test_a_tracked_paths_guess_starts_from_the_robots_speed(planner, request_):
    """The guess of a tracked path (issue 25) leaves the start's speed as a drive does: it
    follows the dynamics closely from the first interval (a guess that jumped to the path's
    speed left a velocity gap of the whole speed there), its speed rises without overshoot,
    and it covers the path's length in the duration it allows."""
    req = parse_request(request_)
    limits = planner.limits(req)
    setup = planner.tasks.setup(req, limits)
    X = setup.guess_X
    speed = np.hypot(X[3], X[4])
    nominal = req.task.speed
    assert speed[0] == 0.0 and np.all(np.diff(speed) >= -1e-12) and speed[-1] <= nominal
    assert speed[-1] > 0.95 * nominal
    h = setup.durations_guess[0] / setup.shape.total_intervals
    first_step = np.hypot(*(X[0:2, 1] - X[0:2, 0]))
    assert first_step < 0.5 * nominal * h  # not at the path's speed from the start
    length = 2 * math.pi * 0.65 if isinstance(req.task, CircleTask) else 0.6 * 2.0
    assert np.sum(np.hypot(np.diff(X[0]), np.diff(X[1]))) == pytest.approx(length, rel=1e-2)
