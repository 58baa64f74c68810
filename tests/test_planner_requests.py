"""Bad PlanRequests: each answered with the right error code naming the field."""

from __future__ import annotations

import json

import numpy as np
import pytest

from omniwheel.planner import PlanError, parse_request

GOOD = {"task": {"type": "pose", "goal": [1.0, 0.0, 0.0]}}


def _with(**changes):
    req = json.loads(json.dumps(GOOD))
    req.update(changes)
    return req


BAD = [
    ("missing task", {"objective": "time"}, "task"),
    ("unknown type", {"task": {"type": "spiral"}}, "task.type"),
    ("missing type", {"task": {"goal": [1, 0, 0]}}, "task.type"),
    ("negative radius", {"task": {"type": "circle", "radius": -0.5, "speed": 1.0,
                                  "rotate": True}}, "task.radius"),
    ("NaN", '{"task": {"type": "pose", "goal": [NaN, 0, 0]}}', None),
    ("NaN in a field", {"task": {"type": "line", "heading_deg": float("nan"), "speed": 0.5,
                                 "duration": 2}}, "task.heading_deg"),
    ("zero speed", {"task": {"type": "line", "heading_deg": 0, "speed": 0, "duration": 2}},
     "task.speed"),
    ("dt zero", _with(dt=0), "dt"),
    ("dt negative", _with(dt=-0.01), "dt"),
    ("a million waypoints", {"task": {"type": "waypoints", "points": [[0.1, 0.1]] * 1_000_000}},
     "task.points"),
    ("malformed JSON", '{"task": {"type": "pose", ', None),
    ("not an object", "[1, 2, 3]", None),
    ("unknown field", _with(colour="red"), "colour"),
    ("unknown task field", {"task": {"type": "pose", "goal": [1, 0, 0], "speed": 2}},
     "task.speed"),
    ("wrong type", {"task": {"type": "circle", "radius": "big", "speed": 1, "rotate": True}},
     "task.radius"),
    ("bool as number", {"task": {"type": "circle", "radius": True, "speed": 1, "rotate": True}},
     "task.radius"),
    ("rotate not bool", {"task": {"type": "circle", "radius": 1, "speed": 1, "rotate": 1}},
     "task.rotate"),
    ("goal too short", {"task": {"type": "pose", "goal": [1, 0]}}, "task.goal"),
    ("bad waypoint", {"task": {"type": "waypoints", "points": [[1, 2, 3, 4]]}}, "task.points[0]"),
    ("obstacle radius", _with(obstacles=[{"type": "circle", "center": [1, 1], "radius": 0}]),
     "obstacles[0].radius"),
    ("obstacle type", _with(obstacles=[{"type": "box", "center": [1, 1], "radius": 1}]),
     "obstacles[0].type"),
    ("track on a pose", _with(objective="track"), "objective"),
    ("unknown objective", _with(objective="fastest"), "objective"),
    ("version", _with(version=2), "version"),
    ("too many samples", {"task": {"type": "line", "heading_deg": 0, "speed": 0.5,
                                   "duration": 100}, "dt": 1e-5}, "dt"),
    ("intervals", _with(intervals=1), "intervals"),
    ("negative limit", _with(limits={"wheel_speed": -1}), "limits.wheel_speed"),
]


@pytest.mark.parametrize("name, request_, field", BAD, ids=[b[0] for b in BAD])
def test_invalid_requests_name_the_field(name, request_, field):
    with pytest.raises(PlanError) as info:
        parse_request(request_)
    assert info.value.code == "invalid_request"
    assert info.value.field == field
    doc = info.value.to_json()["error"]
    assert doc["code"] == "invalid_request" and doc["message"]
    assert doc.get("field") == field


ROBOT_BAD = [
    ("start inside an obstacle", _with(obstacles=[{"type": "circle", "center": [0.1, 0.0],
                                                    "radius": 0.2}]),
     "invalid_request", "start.pose"),
    ("limits that loosen the robot's own", _with(limits={"wheel_speed": 100.0}),
     "invalid_request", "limits.wheel_speed"),
    ("torque above the robot's", _with(limits={"wheel_torque": 2.0}),
     "invalid_request", "limits.wheel_torque"),
    ("goal inside an obstacle", _with(obstacles=[{"type": "circle", "center": [1.0, 0.0],
                                                   "radius": 0.3}]), "infeasible", "task.goal"),
    ("waypoint inside an obstacle", {"task": {"type": "waypoints", "points": [[1, 0], [2, 0]]},
                                     "obstacles": [{"type": "circle", "center": [2.0, 0.1],
                                                    "radius": 0.3}]},
     "infeasible", "task.points[1]"),
    ("goal walled in", {**_with(obstacles=[
        {"type": "circle", "center": [1.0 + 0.7 * np.cos(a), 0.7 * np.sin(a)], "radius": 0.3}
        for a in np.linspace(0, 2 * np.pi, 6, endpoint=False)]),
        "start": {"pose": [-1.0, 0.0, 0.0]}}, "infeasible", "task.goal"),
]


@pytest.mark.parametrize("name, request_, code, field", ROBOT_BAD, ids=[b[0] for b in ROBOT_BAD])
def test_requests_checked_against_the_robot(planner, name, request_, code, field):
    with pytest.raises(PlanError) as info:
        planner.plan(request_)
    assert info.value.code == code
    assert info.value.field == field


def test_a_bad_request_never_changes_later_answers(planner):
    before = planner.plan(GOOD)
    for _, bad, *_ in BAD[:8] + ROBOT_BAD:
        with pytest.raises(PlanError):
            planner.plan(bad)
    after = planner.plan(GOOD)
    assert after.duration == before.duration
    assert (after.pose == before.pose).all()


def test_request_json_round_trip():
    req = parse_request({"task": {"type": "waypoints", "points": [[1, 0], [1, 1, 0.5]]},
                         "obstacles": [{"type": "circle", "center": [0.5, 0.5], "radius": 0.1}],
                         "limits": {"wheel_speed": 20}, "dt": 0.02})
    assert parse_request(json.dumps(req.to_json())) == req


def test_a_plan_past_its_budget_is_refused_timeout(robot):
    """Issue 22: a plan has a compute budget (PlannerOptions.budget); one that runs out is
    answered ``timeout``, saying what was tried, never solved on and on."""
    from omniwheel.planner import PlanError, Planner, PlannerOptions

    planner = Planner(robot, PlannerOptions(solver="ipopt", budget=0.05))
    request = {"task": {"type": "pose", "goal": [2.0, 0.5, 1.0]}, "intervals": 400,
               "obstacles": [{"center": [1.0, 0.2], "radius": 0.25}]}
    with pytest.raises(PlanError) as info:
        planner.plan(request)
    assert info.value.code == "timeout" and "budget" in info.value.message
    with pytest.raises(ValueError, match="budget"):
        PlannerOptions(budget=0.0)
