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
from dataclasses import dataclass
from typing import Literal

import msgspec
from msgspec import UNSET

from omniwheel.planner.messages import (MAX_OBSTACLES, MAX_WAYPOINTS, CircleMessage,
                                        LimitsMessage, LineMessage, MessageError,
                                        ObstacleMessage, PlanRequestMessage, PoseMessage,
                                        TaskMessage, WaypointsMessage, decode)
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
        """The protocol's error object: ``{"error": {"code", "message"[, "field"]}}``."""
        err = {"code": self.code, "message": self.message}
        if self.field is not None:
            err["field"] = self.field
        return {"error": err}


def _invalid(field: str | None, message: str) -> PlanError:
    return PlanError("invalid_request", message, field)


# The types the planner works on are the message models themselves (planner/messages.py,
# the one description of every field, its type, bound and default)
Obstacle = ObstacleMessage
Limits = LimitsMessage
LineTask = LineMessage
CircleTask = CircleMessage
PoseTask = PoseMessage
WaypointsTask = WaypointsMessage
Task = TaskMessage


@dataclass(frozen=True)
class PlanRequest:
    """A PlanRequest as the planner works on it: the decoded message
    (:class:`omniwheel.planner.messages.PlanRequestMessage`, the one description of its
    fields and defaults), its objective resolved from the task (``track`` for lines and
    circles, ``time`` otherwise, when the request leaves it out). Built by
    :func:`parse_request`."""

    message: PlanRequestMessage

    @property
    def objective(self) -> Objective:
        """``time``, ``energy`` or ``track``."""
        return self.message.objective  # type: ignore[return-value]  # resolved when parsed

    def with_objective(self, objective: Objective) -> "PlanRequest":
        """The same request for another objective."""
        return PlanRequest(msgspec.structs.replace(self.message, objective=objective))

    @property
    def task(self) -> Task:
        """The task (a line, circle, pose or waypoints message)."""
        return self.message.task

    @property
    def start_pose(self) -> tuple[float, float, float]:
        """x [m], y [m], phi [rad] of the start, world frame."""
        return _vec3(self.message.start.pose)

    @property
    def start_velocity(self) -> tuple[float, float, float]:
        """v1, v2 [m/s], omega [rad/s] at the start, body frame."""
        return _vec3(self.message.start.velocity)

    @property
    def obstacles(self) -> tuple[Obstacle, ...]:
        """The circular obstacles."""
        return tuple(self.message.obstacles)

    @property
    def limits(self) -> Limits:
        """The request's tightenings of the robot's limits (``Limits.get``)."""
        return self.message.limits

    @property
    def dt(self) -> float:
        """s, the output sampling period."""
        return float(self.message.dt)

    @property
    def intervals(self) -> int:
        """NLP intervals (per waypoint leg: docs/planner.md)."""
        return self.message.intervals

    @property
    def transcription(self) -> str:
        """``multiple_shooting`` or ``collocation``."""
        return self.message.transcription

    @property
    def margin(self) -> float:
        """m of clearance beyond the footprint and the obstacle radius."""
        return float(self.message.margin)

    @property
    def budget(self) -> float | None:
        """s of the planner service's time the sender allows (extension), or None."""
        return None if self.message.budget is None else float(self.message.budget)

    @property
    def client(self) -> str | None:
        """The key of the sender's liveliness token (extension), or None."""
        return self.message.client

    @property
    def version(self) -> int:
        """The contract's version of the message."""
        return self.message.version

    def to_json(self) -> dict:
        """Back to the protocol's JSON (the objective written out, other defaults omitted)."""
        return msgspec.to_builtins(self.message)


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
    task = msg.task
    default_objective: Objective = "track" if task.type in ("line", "circle") else "time"
    objective: Objective = default_objective if msg.objective is UNSET else msg.objective
    if objective == "track" and task.type not in ("line", "circle"):
        raise _invalid("objective", f"'track' follows a line or circle; a {task.type} task has "
                                    "no nominal path (use 'time' or 'energy')")
    request = PlanRequest(msgspec.structs.replace(msg, objective=objective))
    nominal = nominal_duration(task)
    if nominal is not None and nominal / request.dt > MAX_SAMPLES:
        raise _invalid("dt", f"{nominal:g} s at dt = {request.dt:g} s is more than {MAX_SAMPLES} "
                             "samples")
    return request


def _vec3(v) -> tuple[float, float, float]:
    return float(v[0]), float(v[1]), float(v[2])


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
    for key, value in request.limits.given().items():
        if own[key] is not None and value > own[key]:
            raise _invalid(f"limits.{key}", f"{value:g} would loosen the robot's own limit "
                                            f"{own[key]:g}; limits may only tighten")
    reach = robot.body.footprint_radius
    x, y = request.start_pose[0], request.start_pose[1]
    for i, o in enumerate(request.obstacles):
        gap = math.hypot(x - o.center[0], y - o.center[1]) - o.radius - reach
        if gap < 0:
            raise _invalid("start.pose", f"the robot's footprint overlaps obstacle {i} at the "
                                         f"start (by {-gap:.3f} m)")
