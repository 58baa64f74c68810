"""PlanRequest: the typed request of the wire contract (docs/protocol.md), parsed and validated.

Every problem raises :class:`PlanError` with ``code = "invalid_request"`` and ``field`` naming
the offending entry in dotted form (``task.radius``, ``obstacles[1].center``), so a service can
answer with the protocol's error object. Checks that need the robot (limits that would loosen
the robot's own, a start inside an obstacle) are in :func:`validate_against_robot`.

Optional fields beyond version 1 of the contract (allowed by its versioning rule) are marked
"extension". What the wire accepts is the message model's (``planner/messages.py``); this module
turns a decoded message into the typed request and adds the checks across fields.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal, Union

from msgspec import UNSET

from omniwheel.planner.messages import (MAX_OBSTACLES, MAX_WAYPOINTS,
                                        CircleMessage, LineMessage, MessageError, PlanRequestMessage,
                                        PoseMessage, TaskMessage, decode)
from omniwheel.plant.errors import OmniwheelError

__all__ = [
    "CircleTask",
    "LineTask",
    "Limits",
    "Obstacle",
    "PlanError",
    "PlanRequest",
    "PoseTask",
    "WaypointsTask",
    "parse_request",
    "validate_against_robot",
    "MAX_WAYPOINTS",
    "MAX_OBSTACLES",
    "MAX_SAMPLES",
]

ErrorCode = Literal["invalid_request", "infeasible", "solver_failed", "timeout", "busy"]

MAX_SAMPLES = 200_000  # duration / dt
Objective = Literal["time", "energy", "track"]
Transcription = Literal["multiple_shooting", "collocation"]


class PlanError(OmniwheelError):
    """A request that cannot be served, as the protocol's error object (docs/protocol.md)."""

    def __init__(self, code: ErrorCode, message: str, field: str | None = None):
        self.code = code
        self.message = message
        self.field = field
        super().__init__(f"{code}: {message}" + (f" ({field})" if field else ""))

    def to_json(self) -> dict:
        err = {"code": self.code, "message": self.message}
        if self.field is not None:
            err["field"] = self.field
        return {"error": err}


def _invalid(field: str | None, message: str) -> PlanError:
    return PlanError("invalid_request", message, field)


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


# ----------------------------------------------------------------------------- parsing


def parse_request(data) -> PlanRequest:
    """Parse a PlanRequest from JSON text, bytes or an already decoded object, through its
    message model (:class:`omniwheel.planner.messages.PlanRequestMessage`).

    Raises
    ------
    PlanError
        ``invalid_request`` naming the field.
    """
    try:
        msg = decode(data, PlanRequestMessage)
    except MessageError as exc:
        raise _invalid(exc.field, exc.message) from None
    task = _task(msg.task)
    default_objective: Objective = "track" if task.type in ("line", "circle") else "time"
    objective: Objective = default_objective if msg.objective is UNSET else msg.objective
    if objective == "track" and task.type not in ("line", "circle"):
        raise _invalid("objective", f"'track' follows a line or circle; a {task.type} task has "
                                    "no nominal path (use 'time' or 'energy')")
    obstacles = tuple(Obstacle((float(o.center[0]), float(o.center[1])), float(o.radius))
                      for o in msg.obstacles)
    lim = msg.limits
    limits = Limits(*(None if v is UNSET else float(v) for v in
                      (lim.wheel_speed, lim.wheel_torque, lim.body_speed, lim.body_acceleration)))
    request = PlanRequest(task=task, start_pose=_vec3(msg.start.pose),
                          start_velocity=_vec3(msg.start.velocity), objective=objective,
                          obstacles=obstacles, limits=limits, dt=float(msg.dt),
                          intervals=msg.intervals, transcription=msg.transcription,
                          margin=float(msg.margin))
    nominal = nominal_duration(task)
    if nominal is not None and nominal / request.dt > MAX_SAMPLES:
        raise _invalid("dt", f"{nominal:g} s at dt = {request.dt:g} s is more than {MAX_SAMPLES} "
                             "samples")
    return request


def _floats(values) -> tuple[float, ...]:
    return tuple(float(v) for v in values)


def _vec3(v) -> tuple[float, float, float]:
    return float(v[0]), float(v[1]), float(v[2])


def _task(t: TaskMessage) -> Task:
    if isinstance(t, LineMessage):
        return LineTask(float(t.heading_deg), float(t.speed), float(t.duration))
    if isinstance(t, CircleMessage):
        return CircleTask(float(t.radius), float(t.speed), t.rotate, float(t.laps), t.clockwise)
    duration = None if t.duration is None else float(t.duration)
    if isinstance(t, PoseMessage):
        return PoseTask(_vec3(t.goal), duration)
    return WaypointsTask(tuple(_floats(p) for p in t.points), duration)


def nominal_duration(task: Task) -> float | None:
    """The task's nominal duration where it has one [s]."""
    if isinstance(task, LineTask):
        return task.duration
    if isinstance(task, CircleTask):
        return task.laps * 2 * math.pi * task.radius / task.speed
    return task.duration


def validate_against_robot(request: PlanRequest, robot) -> None:
    """Checks that need the robot: limits may only tighten, the start must be clear."""
    own = {
        "wheel_speed": robot.limits.wheel_speed,
        "wheel_torque": robot.wheel_torque_limit,
        "body_speed": robot.limits.body_speed,
        "body_acceleration": robot.limits.body_acceleration,
    }
    for key, value in request.limits.__dict__.items():
        if value is not None and own[key] is not None and value > own[key]:
            raise _invalid(f"limits.{key}", f"{value:g} would loosen the robot's own limit "
                                            f"{own[key]:g}; limits may only tighten")
    reach = robot.body.footprint_radius
    x, y = request.start_pose[0], request.start_pose[1]
    for i, o in enumerate(request.obstacles):
        gap = math.hypot(x - o.center[0], y - o.center[1]) - o.radius - reach
        if gap < 0:
            raise _invalid("start.pose", f"the robot's footprint overlaps obstacle {i} at the "
                                         f"start (by {-gap:.3f} m)")
