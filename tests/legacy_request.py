"""The hand-written PlanRequest validator that the message models replaced (planner/request.py
before issue 11), kept verbatim as the oracle of tests/test_messages.py: every error object an
outside client saw from it, the models must give too."""
# ruff: noqa
# mypy: ignore-errors

from __future__ import annotations

import json
import math

from dataclasses import dataclass, field
from typing import Literal, Union

from omniwheel.planner.request import PlanError, MAX_SAMPLES

Objective = Literal["time", "energy", "track"]
Transcription = Literal["multiple_shooting", "collocation"]


# the request types as they were before issue 21 (the models are the planner's types now)
@dataclass(frozen=True)
class Obstacle:
    center: tuple[float, float]  # m, world frame
    radius: float  # m


@dataclass(frozen=True)
class Limits:
    """Tightenings of the robot's own limits; None keeps the robot's."""

    wheel_speed: float | None = None  # rad/s
    wheel_torque: float | None = None  # N m
    body_speed: float | None = None  # m/s
    body_acceleration: float | None = None  # m/s^2


@dataclass(frozen=True)
class LineTask:
    """The paper's line: heading (world, degrees), speed, duration, orientation held."""

    heading_deg: float
    speed: float  # m/s
    duration: float  # s
    type: Literal["line"] = "line"


@dataclass(frozen=True)
class CircleTask:
    """A circle through the start position, tangent to the start heading.

    ``rotate``: the platform turns once per lap (omega = V / R, velocity fixed in the body);
    otherwise the orientation is held. Counterclockwise unless ``clockwise`` (extension).
    """

    radius: float  # m
    speed: float  # m/s
    rotate: bool
    laps: float = 1.0
    clockwise: bool = False
    type: Literal["circle"] = "circle"


@dataclass(frozen=True)
class PoseTask:
    """Point to point, from rest to rest. ``duration`` (extension) fixes T for ``energy``."""

    goal: tuple[float, float, float]  # x [m], y [m], phi [rad]
    duration: float | None = None
    type: Literal["pose"] = "pose"


@dataclass(frozen=True)
class WaypointsTask:
    """Through the points in order, at rest at the last. A point is (x, y) or (x, y, phi)."""

    points: tuple[tuple[float, ...], ...]
    duration: float | None = None
    type: Literal["waypoints"] = "waypoints"


Task = Union[LineTask, CircleTask, PoseTask, WaypointsTask]


@dataclass(frozen=True)
class PlanRequest:
    task: Task
    start_pose: tuple[float, float, float] = (0.0, 0.0, 0.0)
    start_velocity: tuple[float, float, float] = (0.0, 0.0, 0.0)  # body frame
    objective: Objective = "time"
    obstacles: tuple[Obstacle, ...] = ()
    limits: Limits = field(default_factory=Limits)
    dt: float = 0.01  # s, output sampling period
    intervals: int = 100  # extension: NLP intervals (per waypoint leg: see docs/planner.md)
    transcription: Transcription = "multiple_shooting"  # extension
    margin: float = 0.05  # extension: m of clearance beyond footprint + obstacle radius
    version: int = 1

    def to_json(self) -> dict:
        """Back to the protocol's JSON (with every default written out)."""
        task = {k: v for k, v in self.task.__dict__.items() if v is not None}
        if isinstance(self.task, PoseTask):
            task["goal"] = list(self.task.goal)
        if isinstance(self.task, WaypointsTask):
            task["points"] = [list(p) for p in self.task.points]
        limits = {k: v for k, v in self.limits.__dict__.items() if v is not None}
        return {
            "version": self.version,
            "start": {"pose": list(self.start_pose), "velocity": list(self.start_velocity)},
            "task": task,
            "objective": self.objective,
            "obstacles": [{"type": "circle", "center": list(o.center), "radius": o.radius}
                          for o in self.obstacles],
            "limits": limits,
            "dt": self.dt,
            "intervals": self.intervals,
            "transcription": self.transcription,
            "margin": self.margin,
        }




def nominal_duration(task) -> float | None:
    if isinstance(task, LineTask):
        return task.duration
    if isinstance(task, CircleTask):
        return task.laps * 2 * math.pi * task.radius / task.speed
    return task.duration

from omniwheel.planner.messages import MAX_INTERVALS, MAX_LAPS, MAX_OBSTACLES, MAX_WAYPOINTS


def _invalid(field, message):
    return PlanError("invalid_request", message, field)


def _number(value, where: str, *, positive=False, non_negative=False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise _invalid(where, f"must be a number, got {type(value).__name__}")
    value = float(value)
    if not math.isfinite(value):
        raise _invalid(where, f"must be finite, got {value}")
    if positive and value <= 0:
        raise _invalid(where, f"must be positive, got {value}")
    if non_negative and value < 0:
        raise _invalid(where, f"must be non-negative, got {value}")
    return value


def _vector(value, size, where: str) -> tuple[float, ...]:
    if not isinstance(value, list):
        raise _invalid(where, f"must be an array of {size} numbers")
    if len(value) != size:
        raise _invalid(where, f"must have {size} entries, got {len(value)}")
    return tuple(_number(v, f"{where}[{i}]") for i, v in enumerate(value))


def _object(value, where: str | None, allowed: set[str]) -> dict:
    if not isinstance(value, dict):
        raise _invalid(where, f"must be an object, got {type(value).__name__}")
    for key in value:
        if key not in allowed:
            name = f"{where}.{key}" if where else key
            raise _invalid(name, f"unknown field (expected one of: {', '.join(sorted(allowed))})")
    return value


def _require(obj: dict, key: str, where: str):
    if key not in obj:
        raise _invalid(where, "missing required field")
    return obj[key]


def _bool(value, where: str) -> bool:
    if not isinstance(value, bool):
        raise _invalid(where, f"must be true or false, got {type(value).__name__}")
    return value


def _optional_duration(t: dict, where: str) -> float | None:
    if "duration" not in t or t["duration"] is None:
        return None
    return _number(t["duration"], f"{where}.duration", positive=True)


def _parse_task(t) -> Task:
    t = _object(t, "task", {"type", "heading_deg", "speed", "duration", "radius", "rotate",
                            "laps", "clockwise", "goal", "points"})
    kind = _require(t, "type", "task.type")
    fields = {
        "line": {"type", "heading_deg", "speed", "duration"},
        "circle": {"type", "radius", "speed", "rotate", "laps", "clockwise"},
        "pose": {"type", "goal", "duration"},
        "waypoints": {"type", "points", "duration"},
    }
    if kind not in fields:
        raise _invalid("task.type", f"unknown task type {kind!r} (expected one of: "
                                    f"{', '.join(fields)})")
    for key in t:
        if key not in fields[kind]:
            raise _invalid(f"task.{key}", f"not a field of a {kind} task")
    if kind == "line":
        return LineTask(
            heading_deg=_number(_require(t, "heading_deg", "task.heading_deg"),
                                "task.heading_deg"),
            speed=_number(_require(t, "speed", "task.speed"), "task.speed", positive=True),
            duration=_number(_require(t, "duration", "task.duration"), "task.duration",
                             positive=True),
        )
    if kind == "circle":
        laps = _number(t.get("laps", 1.0), "task.laps", positive=True)
        if laps > MAX_LAPS:
            raise _invalid("task.laps", f"at most {MAX_LAPS} laps, got {laps}")
        return CircleTask(
            radius=_number(_require(t, "radius", "task.radius"), "task.radius", positive=True),
            speed=_number(_require(t, "speed", "task.speed"), "task.speed", positive=True),
            rotate=_bool(_require(t, "rotate", "task.rotate"), "task.rotate"),
            laps=laps,
            clockwise=_bool(t.get("clockwise", False), "task.clockwise"),
        )
    if kind == "pose":
        return PoseTask(goal=_vector(_require(t, "goal", "task.goal"), 3, "task.goal"),
                        duration=_optional_duration(t, "task"))
    points = _require(t, "points", "task.points")
    if not isinstance(points, list) or not points:
        raise _invalid("task.points", "must be a non-empty array of [x, y] or [x, y, phi]")
    if len(points) > MAX_WAYPOINTS:
        raise _invalid("task.points", f"at most {MAX_WAYPOINTS} waypoints, got {len(points)}")
    parsed = []
    for i, p in enumerate(points):
        where = f"task.points[{i}]"
        if not isinstance(p, list) or len(p) not in (2, 3):
            raise _invalid(where, "must be [x, y] or [x, y, phi]")
        parsed.append(_vector(p, len(p), where))
    return WaypointsTask(points=tuple(parsed), duration=_optional_duration(t, "task"))


def parse_request(data) -> PlanRequest:
    """Parse a PlanRequest from JSON text, bytes or an already decoded object.

    Raises
    ------
    PlanError
        ``invalid_request`` naming the field.
    """
    if isinstance(data, (bytes, bytearray)):
        try:
            data = data.decode("utf-8")
        except UnicodeDecodeError:
            raise _invalid(None, "request is not UTF-8 text") from None
    if isinstance(data, str):
        try:
            data = json.loads(data, parse_constant=_reject_constant)
        except PlanError:
            raise
        except (json.JSONDecodeError, RecursionError) as exc:
            raise _invalid(None, f"malformed JSON: {exc}") from None
    # budget and client: the planner service's extensions of issue 22 (the unknown-field
    # message lists every field the contract accepts)
    top = _object(data, None, {"version", "start", "task", "objective", "obstacles", "limits",
                               "dt", "intervals", "transcription", "margin", "budget",
                               "client"})
    version = top.get("version", 1)
    if version != 1 or isinstance(version, bool):
        raise _invalid("version", f"unsupported version {version!r} (this service speaks 1)")
    task = _parse_task(_require(top, "task", "task"))

    start = _object(top.get("start", {}), "start", {"pose", "velocity"})
    pose = _vector(start.get("pose", [0, 0, 0]), 3, "start.pose")
    velocity = _vector(start.get("velocity", [0, 0, 0]), 3, "start.velocity")

    default_objective = "track" if task.type in ("line", "circle") else "time"
    objective = top.get("objective", default_objective)
    if objective not in ("time", "energy", "track"):
        raise _invalid("objective", f"must be 'time', 'energy' or 'track', got {objective!r}")
    if objective == "track" and task.type not in ("line", "circle"):
        raise _invalid("objective", f"'track' follows a line or circle; a {task.type} task has "
                                    "no nominal path (use 'time' or 'energy')")

    raw_obstacles = top.get("obstacles", [])
    if not isinstance(raw_obstacles, list):
        raise _invalid("obstacles", "must be an array")
    if len(raw_obstacles) > MAX_OBSTACLES:
        raise _invalid("obstacles", f"at most {MAX_OBSTACLES} obstacles, got {len(raw_obstacles)}")
    if raw_obstacles and task.type not in ("pose", "waypoints"):
        raise _invalid("obstacles", f"obstacles are avoided on pose and waypoints tasks; a "
                                    f"{task.type} task follows a fixed path")
    obstacles = []
    for i, o in enumerate(raw_obstacles):
        where = f"obstacles[{i}]"
        o = _object(o, where, {"type", "center", "radius"})
        if o.get("type", "circle") != "circle":
            raise _invalid(f"{where}.type", f"unknown obstacle type {o.get('type')!r} "
                                            "(expected 'circle')")
        obstacles.append(Obstacle(_vector(_require(o, "center", f"{where}.center"), 2,
                                          f"{where}.center"),
                                  _number(_require(o, "radius", f"{where}.radius"),
                                          f"{where}.radius", positive=True)))

    lim = _object(top.get("limits", {}), "limits",
                  {"wheel_speed", "wheel_torque", "body_speed", "body_acceleration"})
    limits = Limits(**{k: _number(v, f"limits.{k}", positive=True) for k, v in lim.items()})

    dt = _number(top.get("dt", 0.01), "dt", positive=True)
    intervals = top.get("intervals", 100)
    if isinstance(intervals, bool) or not isinstance(intervals, int) or not (
        4 <= intervals <= MAX_INTERVALS
    ):
        raise _invalid("intervals", f"must be an integer in 4..{MAX_INTERVALS}, got {intervals!r}")
    transcription = top.get("transcription", "multiple_shooting")
    if transcription not in ("multiple_shooting", "collocation"):
        raise _invalid("transcription", "must be 'multiple_shooting' or 'collocation', "
                                        f"got {transcription!r}")
    margin = _number(top.get("margin", 0.05), "margin", non_negative=True)
    request = PlanRequest(task=task, start_pose=pose, start_velocity=velocity,
                          objective=objective, obstacles=tuple(obstacles), limits=limits, dt=dt,
                          intervals=intervals, transcription=transcription, margin=margin)
    nominal = nominal_duration(task)
    if nominal is not None and nominal / dt > MAX_SAMPLES:
        raise _invalid("dt", f"{nominal:g} s at dt = {dt:g} s is more than {MAX_SAMPLES} samples")
    return request


def _reject_constant(name):
    raise _invalid(None, f"malformed JSON: {name} is not a number")

