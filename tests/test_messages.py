"""The message models (planner/messages.py, bridge/wire/messages.py): the error objects outside
clients see are those of the hand-written validators they replaced, the published JSON
Schemas are the models', and the protocol page's examples are valid messages."""

from __future__ import annotations

import copy
import json
import math
import re
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import legacy_request
from omniwheel.bridge.wire.messages import schemas, status_problem
from omniwheel.planner import PlanError, Trajectory, parse_request

ROOT = Path(__file__).resolve().parents[1]

BASES = [
    {"task": {"type": "line", "heading_deg": 30, "speed": 0.5, "duration": 2}},
    {"task": {"type": "circle", "radius": 0.65, "speed": 1.0, "rotate": True, "laps": 1,
              "clockwise": False}, "objective": "track", "dt": 0.02},
    {"version": 1, "start": {"pose": [0, 0, 0], "velocity": [0, 0, 0]},
     "task": {"type": "pose", "goal": [1, 0.5, 0.3], "duration": 3.0}, "objective": "energy",
     "obstacles": [{"type": "circle", "center": [0.5, 0.2], "radius": 0.1}],
     "limits": {"wheel_speed": 30.0, "wheel_torque": 0.5, "body_speed": 1.0,
                "body_acceleration": 2.0},
     "intervals": 60, "transcription": "collocation", "margin": 0.02},
    {"task": {"type": "waypoints", "points": [[1, 0], [1, 1, 1.5], [0, 1]]},
     "obstacles": [{"center": [0.5, 0.5], "radius": 0.1}]},
]

NASTY = [None, True, False, "x", "circle", "line", -1, 0, 1, 2.5, 3, 401, 1e-9, float("inf"),
         float("nan"), [], {}, [1, 2], [1, 2, 3], [1, 2, 3, 4], [[1, 2]] * 51, ["a", 1],
         {"a": 1}, [{"center": [0, 0], "radius": 1}] * 33, "time", "track"]


def _paths(doc, prefix=()):
    yield prefix
    if isinstance(doc, dict):
        for k, v in doc.items():
            yield from _paths(v, (*prefix, k))
    elif isinstance(doc, list):
        for i, v in enumerate(doc):
            yield from _paths(v, (*prefix, i))


def _mutate(base, path, action, value):
    doc = copy.deepcopy(base)
    if not path:
        return value if action == "replace" else doc
    parent = doc
    for s in path[:-1]:
        parent = parent[s]
    last = path[-1]
    if action == "replace":
        parent[last] = value
    elif action == "delete":
        del parent[last]
    elif action == "add" and isinstance(parent[last], dict):
        parent[last]["extra_field"] = value
    return doc


def _outcome(parse, doc):
    try:
        return ("ok", parse(doc))
    except PlanError as err:
        return ("error", err.to_json())
    except Exception as exc:  # the old validator crashed on some (a task type of [])
        return ("crash", type(exc).__name__)


def _same(doc):
    new, old = _outcome(parse_request, doc), _outcome(legacy_request.parse_request, doc)
    if old[0] == "error" and old[1]["error"]["message"].endswith("task follows a fixed path"):
        return  # the old refusal of the protocol's own example (obstacles on a circle)
    if old[0] == "crash":  # a bug of the old validator: the models answer invalid_request
        assert new[0] == "error" and new[1]["error"]["code"] == "invalid_request", new
    elif old[0] == "ok":  # the old request type: compared through its full JSON
        assert new == ("ok", parse_request(old[1].to_json()))
    else:
        assert new == old


@st.composite
def mutations(draw):
    base = draw(st.sampled_from(BASES))
    path = draw(st.sampled_from(list(_paths(base))))
    action = draw(st.sampled_from(["replace", "replace", "delete", "add"]))
    if action == "delete" and not path:
        action = "replace"
    return _mutate(base, path, action, draw(st.sampled_from(NASTY)))


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(mutations())
def test_every_error_object_is_the_hand_validators(doc):
    _same(doc)  # as a decoded object (Python callers)
    _same(json.dumps(doc))  # and as JSON text (the wire)


@pytest.mark.parametrize("text", [
    "", "{", "[]", "3", '"task"', '{"task": NaN}', '{"task": {"type": "line", "speed": '
    'Infinity}}', b"\xff\xfe".decode("latin-1"), '{"task": {"type": "pose", "goal": [1e999, 0, '
    '0]}}', '{"task": {"type": "waypoints", "points": []}}', "[" * 5000 + "]" * 5000,
])
def test_malformed_text_is_worded_as_before(text):
    _same(text)
    _same(text.encode("latin-1"))


def test_the_published_schemas_are_the_models():
    folder = ROOT / "docs" / "schemas"
    for name, doc in schemas().items():
        published = json.loads((folder / name).read_text())
        assert published == json.loads(json.dumps(doc)), (f"docs/schemas/{name} is out of date: run "
                                  "python -m omniwheel.bridge.wire.messages docs/schemas")
    assert sorted(p.name for p in folder.glob("*.json")) == sorted(schemas())


def _examples(heading: str) -> list[dict]:
    text = (ROOT / "docs" / "protocol.md").read_text()
    section = text.split(f"## {heading}")[1].split("\n## ")[0]
    return [json.loads(block) for block in re.findall(r"```json\n(.*?)```", section, re.S)]


def test_the_protocol_pages_examples_are_valid_messages():
    (request,) = _examples("PlanRequest (JSON)")
    assert parse_request(request).task.radius == 0.65
    (reply,) = _examples("PlanReply (JSON)")
    traj = Trajectory.from_json(reply)
    assert traj.duration == pytest.approx(0.01) and traj.n_wheels == 4


def test_a_track_status_is_checked_field_by_field():
    good = {"version": 1, "run": "r-1", "state": "tracking", "t": 1.0, "position_error": 0.01,
            "heading_error": 0.001}
    assert status_problem(good) is None
    final = {**good, "state": "done", "rms_position_error": 0.002, "max_heading_error": 0.004}
    assert status_problem(final) is None
    assert status_problem({**good, "state": "done"}) == "final metrics"
    assert status_problem({**good, "run": 7}) == "run"
    assert status_problem({**good, "state": "won"}) == "state"
    assert status_problem({**good, "t": math.nan}) == "t"
    assert status_problem({**good, "position_error": True}) == "position_error"
    assert status_problem({**good, "reason": 3}) == "reason"
    assert status_problem([good]) == "not an object"
