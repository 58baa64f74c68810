"""The JSON messages of the planner, PlanRequest and PlanReply, as msgspec models.

The models are the one description of what the wire accepts: the services decode with them
(msgspec: 1.0 us a PlanRequest and 0.32 ms a 171-sample PlanReply, against 47 us and 1.6 ms
for the hand-written validators they replaced and 6 us and 0.52 ms for pydantic, measured
in one run, BENCHMARKS.md), and docs/schemas/ holds the JSON Schemas exported from them
(:func:`schemas`). A message the models refuse is explained by :func:`explain`, which words
the error as the protocol's error object always has (``must be positive, got -1.0`` at
``task.radius``): what outside clients see did not change with the models.
"""

from __future__ import annotations

import json
import math
import re
import sys
from typing import Annotated, Any, Literal, Optional, Union

import msgspec
from msgspec import UNSET, Meta, Struct, UnsetType, field
from omniwheel.plant.errors import OmniwheelError

__all__ = ["MAX_INTERVALS", "MAX_LAPS", "MAX_OBSTACLES", "MAX_WAYPOINTS", "MessageError",
           "PlanReplyMessage", "PlanRequestMessage", "decode", "explain", "register_wording",
           "schemas"]

MAX_WAYPOINTS = 50
MAX_OBSTACLES = 32
MAX_INTERVALS = 400
MAX_LAPS = 20

_BIG = sys.float_info.max
Finite = Annotated[float, Meta(ge=-_BIG, le=_BIG)]  # NaN and infinities fail both bounds
Positive = Annotated[float, Meta(gt=0, le=_BIG)]
NonNegative = Annotated[float, Meta(ge=0, le=_BIG)]
Vec2 = tuple[Finite, Finite]
Vec3 = tuple[Finite, Finite, Finite]


class _Message(Struct, forbid_unknown_fields=True, omit_defaults=True):
    pass


class _Task(_Message):
    @property
    def type(self) -> str:
        """The task's type: its tag on the wire."""
        return type(self).__struct_config__.tag  # type: ignore[return-value]


class StartMessage(_Message):
    """The start: pose (world frame) and body velocity."""

    pose: Vec3 = (0.0, 0.0, 0.0)  # x [m], y [m], phi [rad], world frame
    velocity: Vec3 = (0.0, 0.0, 0.0)  # v1, v2 [m/s], omega [rad/s], body frame


class LineMessage(_Task, tag="line", tag_field="type"):
    """The paper's line: heading (world, degrees), speed, duration, orientation held."""

    heading_deg: Finite
    speed: Positive  # m/s
    duration: Positive  # s


class CircleMessage(_Task, tag="circle", tag_field="type"):
    """A circle through the start, tangent to the start heading; ``rotate``: one turn per lap."""

    radius: Positive  # m
    speed: Positive  # m/s
    rotate: bool
    laps: Annotated[float, Meta(gt=0, le=MAX_LAPS)] = 1.0
    clockwise: bool = False  # extension


class PoseMessage(_Task, tag="pose", tag_field="type"):
    """Point to point, from rest to rest; ``duration`` (extension) fixes T for the energy
    objective."""

    goal: Vec3  # x [m], y [m], phi [rad]
    duration: Optional[Positive] = None  # extension: fixes T for the energy objective


Waypoint = Annotated[list[Finite], Meta(min_length=2, max_length=3)]


class WaypointsMessage(_Task, tag="waypoints", tag_field="type"):
    """Through the points in order, at rest at the last; a point is (x, y) or (x, y, phi)."""

    points: Annotated[list[Waypoint], Meta(min_length=1, max_length=MAX_WAYPOINTS)]
    duration: Optional[Positive] = None  # extension


TaskMessage = Union[LineMessage, CircleMessage, PoseMessage, WaypointsMessage]
TASKS = {"line": LineMessage, "circle": CircleMessage, "pose": PoseMessage,
         "waypoints": WaypointsMessage}


class ObstacleMessage(_Message):
    """A circular obstacle."""

    center: Vec2  # m, world frame
    radius: Positive  # m
    type: Literal["circle"] = "circle"


class LimitsMessage(_Message):
    """Limits that may only tighten the robot's own."""

    wheel_speed: Union[Positive, UnsetType] = UNSET  # rad/s
    wheel_torque: Union[Positive, UnsetType] = UNSET  # N m
    body_speed: Union[Positive, UnsetType] = UNSET  # m/s
    body_acceleration: Union[Positive, UnsetType] = UNSET  # m/s^2

    def given(self) -> dict[str, float]:
        """The limits the request sets, by name."""
        return {name: float(getattr(self, name)) for name in self.__struct_fields__
                if getattr(self, name) is not UNSET}

    def get(self, name: str) -> float | None:
        """Limit ``name`` if the request sets it, else None (the robot's own holds)."""
        value = getattr(self, name)
        return None if value is UNSET else float(value)


class PlanRequestMessage(_Message):
    """PlanRequest (docs/protocol.md). Every field but ``task`` is optional."""

    task: TaskMessage
    version: Literal[1] = 1
    start: StartMessage = field(default_factory=StartMessage)
    # default: track for line and circle, time otherwise
    objective: Union[Literal["time", "energy", "track"], UnsetType] = UNSET
    obstacles: Annotated[list[ObstacleMessage], Meta(max_length=MAX_OBSTACLES)] = []
    limits: LimitsMessage = field(default_factory=LimitsMessage)
    dt: Positive = 0.01  # s, output sampling period
    intervals: Annotated[int, Meta(ge=4, le=MAX_INTERVALS)] = 100  # extension
    transcription: Literal["multiple_shooting", "collocation"] = "multiple_shooting"  # ext.
    margin: NonNegative = 0.05  # extension: m beyond footprint and obstacle radius
    #: extension: s of the planner service's time the sender allows, from the request's
    #: arrival (its wait in the queue included): at most its lane's budget
    budget: Optional[Annotated[float, Meta(gt=0, le=3600)]] = None
    #: extension: the key of a liveliness token the sender holds while it waits (under
    #: ``<prefix>/<id>/alive/client/``): when it goes, the planner stops the plan
    client: Optional[str] = None


class ControlMessage(Struct):
    """The plan's own control: torques piecewise constant on its grid ``t`` (PlanReply
    extension)."""

    t: list[float]  # s, the plan's own grid
    wheel_torque: list[list[float]]  # N m, torque k on [t[k], t[k+1])


class PlanReplyMessage(Struct):
    """PlanReply (docs/protocol.md): samples at ``t``; extension fields are kept as given."""

    t: list[float]  # s
    pose: list[list[float]]  # (m, 3): x, y [m], phi [rad]
    velocity: list[list[float]]  # (m, 3): v1, v2 [m/s], omega [rad/s]
    wheel_speed: list[list[float]]  # (m, n) rad/s
    wheel_torque: list[list[float]]  # (m, n) N m
    version: Literal[1] = 1
    status: Literal["optimal", "limited"] = "optimal"
    duration: Any = None  # s; the receiver takes the duration from ``t``
    notes: list[str] = []
    solver: Any = None  # an object of solver statistics; anything else is ignored
    control: Optional[ControlMessage] = None
    timing: Optional[dict[str, Any]] = None  # extension


def schemas() -> dict[str, dict]:
    """JSON Schema (2020-12) of each message, by file name (docs/schemas/)."""
    return {"plan-request.schema.json": _schema(PlanRequestMessage, "PlanRequest"),
            "plan-reply.schema.json": _schema(PlanReplyMessage, "PlanReply")}


def _schema(model, title: str) -> dict:
    doc = msgspec.json.schema(model)
    return {"$schema": "https://json-schema.org/draft/2020-12/schema", "title": title, **doc}


# ----------------------------------------------------------------------------- decoding


class MessageError(OmniwheelError, ValueError):
    """A message the models refuse: ``field`` (dotted, ``task.points[1]``, or None for the
    whole message) and the message as the protocol words it."""

    def __init__(self, field: str | None, message: str):
        self.field = field
        self.message = message
        super().__init__(f"{field}: {message}" if field else message)


_DECODERS: dict[type, msgspec.json.Decoder] = {}


def decode(data, model):
    """``data`` (JSON text, bytes, or an already decoded object) as ``model``; raises
    :class:`MessageError` worded by :func:`explain`."""
    try:
        if isinstance(data, (bytes, bytearray, memoryview, str)):
            decoder = _DECODERS.get(model)
            if decoder is None:
                decoder = _DECODERS[model] = msgspec.json.Decoder(model)
            return decoder.decode(data)
        data = _plain(data)
        return msgspec.convert(data, model)
    except (msgspec.ValidationError, msgspec.DecodeError) as exc:
        raise explain(exc, data, model) from None


def _plain(obj):
    """Python callers' objects as JSON would give them: NumPy scalars and arrays, tuples and
    subclasses of float and int become plain lists, floats and ints (msgspec is strict)."""
    if isinstance(obj, dict):
        return {k: _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    if isinstance(obj, bool) or obj is None or type(obj) in (int, float, str):
        return obj
    if hasattr(obj, "tolist"):  # numpy scalar or array
        return _plain(obj.tolist())
    if isinstance(obj, float):
        return float(obj)
    if isinstance(obj, int):
        return int(obj)
    return obj


def _raw(data):
    """The message as Python objects, for wording an error (never on the fast path)."""
    if isinstance(data, (bytes, bytearray, memoryview)):
        try:
            data = bytes(data).decode("utf-8")
        except UnicodeDecodeError:
            raise MessageError(None, "request is not UTF-8 text") from None
    if isinstance(data, str):
        try:
            return json.loads(data, parse_constant=_reject_constant)
        except MessageError:
            raise
        except (json.JSONDecodeError, RecursionError) as exc:
            raise MessageError(None, f"malformed JSON: {exc}") from None
    return data


def _reject_constant(name):
    raise MessageError(None, f"malformed JSON: {name} is not a number")


_PATH = re.compile(r"^(?P<what>.*?)(?: - at `\$(?P<path>[^`]*)`)?$", re.S)
_STEP = re.compile(r"\.([A-Za-z_][A-Za-z0-9_]*)|\[(\d+)\]")


def _steps(path: str) -> list[str | int]:
    return [m.group(1) if m.group(1) is not None else int(m.group(2))
            for m in _STEP.finditer(path)]


def _dotted(steps) -> str | None:
    out = ""
    for s in steps:
        out += f"[{s}]" if isinstance(s, int) else (f".{s}" if out else s)
    return out or None


def _at(raw, steps):
    for s in steps:
        try:
            raw = raw[s]
        except (KeyError, IndexError, TypeError):
            return None
    return raw


def _kind(value) -> str:
    return type(value).__name__


def explain(exc: Exception, data, model) -> MessageError:
    """The protocol's wording of why ``model`` refused ``data``: the field it names and what
    is wrong with it, read from msgspec's error and the offending value."""
    raw = _raw(data)  # a malformed text is its own explanation
    if not isinstance(raw, dict):
        return MessageError(None, f"must be an object, got {_kind(raw)}")
    m = _PATH.match(str(exc))
    what, steps = (m.group("what"), _steps(m.group("path") or "")) if m else (str(exc), [])
    if what.startswith("Object missing required field"):
        name = what.split("`")[1]
        if model is PlanRequestMessage and steps == ["task"] and name == "type":
            # a union reads its tag first; the protocol names a field no task has before that
            every = {"type", *(f for m in TASKS.values() for f in m.__struct_fields__)}
            stray = [k for k in _at(raw, steps) or {} if k not in every]
            if stray:
                return _unknown(model, raw, steps, stray[0])
        return MessageError(_dotted([*steps, name]), "missing required field")
    if what.startswith("Object contains unknown field"):
        name = what.split("`")[1]
        custom = _EXPLAIN.get(model, {}).get("<unknown>")
        if custom is not None:
            return MessageError(_dotted([*steps, name]), custom(name))
        return _unknown(model, raw, steps, name)
    where = _dotted(steps)
    if model is PlanReplyMessage:  # a reply's arrays are named whole: "pose: must be ..."
        first = next((i for i, s in enumerate(steps) if isinstance(s, int)), len(steps))
        where = _dotted(steps[:first])
    value = _at(raw, steps)
    explain_field = _EXPLAIN.get(model, {})
    # an array's length is judged before its entries (msgspec reads the entries first)
    for cut in range(len(steps) - 1, -1, -1):
        if not isinstance(steps[cut], int):
            continue
        parent = _pattern(steps[:cut])
        bounds = _LENGTHS.get(model, {}).get(parent)
        items = _at(raw, steps[:cut])
        if bounds and isinstance(items, list) and not bounds[0] <= len(items) <= bounds[1]:
            return MessageError(_dotted(steps[:cut]) if model is not PlanReplyMessage
                                else where, explain_field[parent](items))
    key = _pattern(steps)
    if key in explain_field:
        return MessageError(where, explain_field[key](value))
    if what.startswith("Expected `object`"):
        return MessageError(where, f"must be an object, got {_kind(value)}")
    return MessageError(where, _number(value))


def _pattern(steps) -> str:
    """A path with its indices replaced by ``[]``: ``task.points[3][1]`` -> ``task.points[][]``."""
    return "".join("[]" if isinstance(s, int) else f".{s}" for s in steps).lstrip(".")


def _unknown(model, raw, steps, name) -> MessageError:
    where = _dotted([*steps, name])
    if model is PlanRequestMessage and steps == ["task"]:
        kind = _at(raw, ["task", "type"])
        every = sorted({"type", *(f for m in TASKS.values() for f in m.__struct_fields__)})
        if kind in TASKS and name in every:
            return MessageError(where, f"not a field of a {kind} task")
        return MessageError(where, f"unknown field (expected one of: {', '.join(every)})")
    struct = _struct_at(model, steps)
    allowed = sorted(struct.__struct_fields__) if struct is not None else []
    return MessageError(where, f"unknown field (expected one of: {', '.join(allowed)})")


def _struct_at(model, steps):
    """The Struct type at ``steps`` of ``model`` (through lists and optionals)."""
    t: Any = model
    for s in steps:
        if isinstance(s, int):
            continue
        hints = msgspec.structs.fields(t) if isinstance(t, type) and issubclass(t, Struct) \
            else ()
        found = next((f.type for f in hints if f.name == s), None)
        if found is None:
            return None
        t = _unwrap(found)
    return t if isinstance(t, type) and issubclass(t, Struct) else None


def _unwrap(t):
    """Optional[X], list[X], Annotated[X, ...] -> X (the Struct inside, if any)."""
    if getattr(t, "__metadata__", None) is not None:  # Annotated
        return _unwrap(t.__origin__)
    for a in getattr(t, "__args__", ()):
        if isinstance(a, type) and issubclass(a, Struct):
            return a
        inner = _unwrap(a)
        if isinstance(inner, type) and issubclass(inner, Struct):
            return inner
    return t


# ----------------------------------------------------------------------------- wording


def _number(value, *, positive=True, non_negative=False) -> str:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return f"must be a number, got {_kind(value)}"
    value = float(value)
    if not math.isfinite(value):
        return f"must be finite, got {value}"
    if non_negative:
        return f"must be non-negative, got {value}"
    return f"must be positive, got {value}"


def _finite(value) -> str:
    return _number(value)  # a finite-only field fails only on type or finiteness


def _vector(size):
    def word(value) -> str:
        if not isinstance(value, list):
            return f"must be an array of {size} numbers"
        return f"must have {size} entries, got {len(value)}"
    return word


def _bool(value) -> str:
    return f"must be true or false, got {_kind(value)}"


def _laps(value) -> str:
    msg = _number(value)
    if msg.startswith("must be positive") and float(value) > 0:
        return f"at most {MAX_LAPS} laps, got {float(value)}"
    return msg


def _task_type(value) -> str:
    return f"unknown task type {value!r} (expected one of: {', '.join(TASKS)})"


def _points(value) -> str:
    if isinstance(value, list) and len(value) > MAX_WAYPOINTS:
        return f"at most {MAX_WAYPOINTS} waypoints, got {len(value)}"
    return "must be a non-empty array of [x, y] or [x, y, phi]"


def _obstacles(value) -> str:
    if isinstance(value, list):
        return f"at most {MAX_OBSTACLES} obstacles, got {len(value)}"
    return "must be an array"


_REQUEST_WORDS = {
    "version": lambda v: f"unsupported version {v!r} (this service speaks 1)",
    "task.type": _task_type,
    "task.heading_deg": _finite,
    "task.laps": _laps,
    "task.rotate": _bool,
    "task.clockwise": _bool,
    "task.goal": _vector(3),
    "task.goal[]": _finite,
    "task.points": _points,
    "task.points[]": lambda v: "must be [x, y] or [x, y, phi]",
    "task.points[][]": _finite,
    "start.pose": _vector(3),
    "start.pose[]": _finite,
    "start.velocity": _vector(3),
    "start.velocity[]": _finite,
    "objective": lambda v: f"must be 'time', 'energy' or 'track', got {v!r}",
    "obstacles": _obstacles,
    "obstacles[].type": lambda v: f"unknown obstacle type {v!r} (expected 'circle')",
    "obstacles[].center": _vector(2),
    "obstacles[].center[]": _finite,
    "intervals": lambda v: f"must be an integer in 4..{MAX_INTERVALS}, got {v!r}",
    "transcription": lambda v: f"must be 'multiple_shooting' or 'collocation', got {v!r}",
    "margin": lambda v: _number(v, non_negative=True),
    "budget": lambda v: f"must be a number of seconds in (0, 3600], got {v!r}",
    "client": lambda v: "client must be the key of a liveliness token (a string)",
}

_REPLY_ARRAYS = {"t": "must be an array of numbers", "pose": "must be an array of numbers",
                 "velocity": "must be an array of numbers",
                 "wheel_speed": "must be an array of numbers",
                 "wheel_torque": "must be an array of numbers",
                 "control.t": "must be an array of numbers",
                 "control.wheel_torque": "must be an array of numbers"}
_REPLY_WORDS: dict[str, Any] = {
    **{k: (lambda msg: lambda v: msg)(m) for k, m in _REPLY_ARRAYS.items()},
    **{f"{k}[]": (lambda msg: lambda v: msg)(m) for k, m in _REPLY_ARRAYS.items()},
    **{f"{k}[][]": (lambda msg: lambda v: msg)(m) for k, m in _REPLY_ARRAYS.items()},
    "version": lambda v: f"unsupported {v!r}",
    "status": lambda v: f"must be 'optimal' or 'limited', got {v!r}",
    "notes": lambda v: "must be an array of strings",
    "notes[]": lambda v: "must be an array of strings",
    "control": lambda v: "must be an object",
}

#: arrays whose length the protocol judges before their entries: (shortest, longest)
_LENGTHS: dict[type, dict[str, tuple[int, int]]] = {PlanRequestMessage: {
    "task.goal": (3, 3), "start.pose": (3, 3), "start.velocity": (3, 3),
    "obstacles[].center": (2, 2), "task.points[]": (2, 3), "task.points": (1, MAX_WAYPOINTS),
    "obstacles": (0, MAX_OBSTACLES)}}

_EXPLAIN: dict[type, dict[str, Any]] = {PlanRequestMessage: _REQUEST_WORDS,
                                          PlanReplyMessage: _REPLY_WORDS}


def register_wording(model: type, words: dict[str, Any]) -> None:
    """How :func:`explain` words the errors of ``model``: by field pattern
    (``tolerances.rms_position_error``, ``points[]``), a function of the offending value to
    the message; ``"<unknown>"``: of an unknown field's name."""
    _EXPLAIN[model] = words
