"""The JSON messages of tracking, TrackRequest, TrackReply and TrackStatus, as msgspec models
(the planner's, PlanRequest and PlanReply, are in :mod:`omniwheel.planner.messages`), and the
JSON Schemas of all of them (docs/schemas/, :func:`write_schemas`).

The MPC decodes every TrackRequest with :func:`decode_track_request`; ``omniwheel track``
checks every TrackStatus with :func:`status_problem`. Errors are worded as the protocol
always has: what outside clients see did not change with the models.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Annotated, Any, Literal, Optional, Union

import msgspec
from msgspec import Meta, Struct, UnsetType

from omniwheel.mpc.tracking import Tolerances
from omniwheel.planner.messages import (Positive, MessageError, decode, register_wording)
from omniwheel.planner.messages import schemas as plan_schemas
from omniwheel.planner.request import PlanError

__all__ = ["CLIENT_TOKEN", "MAX_REQUEST_BYTES", "TolerancesMessage", "TrackReplyMessage", "TrackRequestMessage",
           "TrackStatusMessage", "decode_track_request", "schemas", "status_problem",
           "tolerances_of", "wire_doc", "write_schemas"]

MAX_REQUEST_BYTES = 4 << 20  # a TrackRequest, at most


class TolerancesMessage(Struct, forbid_unknown_fields=True):
    """What a run must meet to end ``done`` (extension); heading in rad or in deg."""

    rms_position_error: Optional[Positive] = None  # m
    max_heading_error: Optional[Positive] = None  # rad
    max_heading_error_deg: Optional[Positive] = None  # deg


#: a client's liveliness token name (the last chunk of ``<prefix>/<id>/alive/client/<token>``)
CLIENT_TOKEN = r"[A-Za-z0-9_-]{1,64}"


class TrackRequestMessage(Struct, forbid_unknown_fields=True):
    """TrackRequest (docs/protocol.md): one of ``plan``, ``trajectory`` or ``cancel``."""

    version: Literal[1] = 1
    plan: Union[Any, UnsetType] = msgspec.UNSET  # a PlanRequest (its errors name its fields)
    trajectory: Union[Any, UnsetType] = msgspec.UNSET  # a PlanReply
    cancel: bool = False
    preempt: bool = False  # extension
    tolerances: Optional[TolerancesMessage] = None  # extension
    # extension: the key of the client's liveliness token; the run ends when it goes
    client: Optional[str] = None
    detach: bool = False  # extension: the run outlives its client, on purpose
    run: Optional[str] = None  # extension, with cancel: only this run


class TrackReplyMessage(Struct):
    """TrackReply: a run accepted (its id, duration and robot-clock start), or a cancel's
    answer."""

    version: Literal[1]
    run: Optional[str]
    accepted: bool
    duration: Optional[float] = None  # s, of the run: the plan and its tail to rest
    t0: Optional[float] = None  # extension: robot-clock start of the run, s
    tail: Optional[float] = None  # extension: s of the run past the plan's end, to rest
    cancelled: Optional[bool] = None  # extension: the reply to a cancel


Number = Annotated[float, Meta(ge=-1.7976931348623157e308, le=1.7976931348623157e308)]


class TrackStatusMessage(Struct, kw_only=True):
    """TrackStatus: 10 Hz while tracking, and a final one (done, degraded or aborted)."""

    version: int = 1
    run: str
    state: Literal["tracking", "done", "degraded", "aborted"]
    t: Optional[Number] = None  # s, robot clock
    position_error: Optional[Number] = None  # m, against the plan
    heading_error: Optional[Number] = None  # rad
    reason: str = ""
    rms_position_error: Optional[Number] = None  # m, final messages
    max_heading_error: Optional[Number] = None  # rad, final messages
    tolerances: Optional[dict[str, Any]] = None  # extension, final messages


def wire_doc(msg: Struct) -> dict:
    """The JSON object a service sends for ``msg``: the model's fields in its order, an
    optional field that is None or empty left out (a required one always written, null
    included), as docs/protocol.md shows the messages."""
    required = {f.name for f in msgspec.structs.fields(msg) if f.required}
    doc = {}
    for name in msg.__struct_fields__:
        value = getattr(msg, name)
        if name in required or not (value is None or value is msgspec.UNSET or value == ""):
            doc[name] = msgspec.to_builtins(value)
    return doc


def _tolerance(name):
    return lambda v: f"{name}: must be a positive number, got {v!r}"


register_wording(TrackRequestMessage, {
    "<unknown>": lambda name: "unknown field",
    "version": lambda v: f"unsupported version {v!r}",
    "cancel": lambda v: "cancel must be true or false",
    "preempt": lambda v: "preempt must be true or false",
    "detach": lambda v: "detach must be true or false",
    "client": lambda v: "client must be the key of a liveliness token (a string)",
    "run": lambda v: "run must be a run id (a string)",
    "tolerances": lambda v: "tolerances: must be an object",
    **{f"tolerances.{k}": _tolerance(f"tolerances.{k}")
       for k in TolerancesMessage.__struct_fields__},
})


def decode_track_request(data) -> TrackRequestMessage:
    """A TrackRequest from the wire (bytes) or decoded; PlanError ``invalid_request`` naming
    the field."""
    if isinstance(data, (bytes, bytearray, memoryview)) and len(data) > MAX_REQUEST_BYTES:
        raise PlanError("invalid_request", f"a TrackRequest is at most {MAX_REQUEST_BYTES} "
                                           f"bytes, got {len(data)}")
    try:
        msg = decode(data, TrackRequestMessage)
    except MessageError as exc:
        if exc.field is None:
            message = exc.message if exc.message.startswith("malformed") else \
                "a TrackRequest is a JSON object"
            raise PlanError("invalid_request", message) from None
        if exc.field.startswith("tolerances.") and exc.field.count(".") == 1 \
                and exc.message == "unknown field":
            raise PlanError("invalid_request", f"{exc.field}: unknown field", exc.field) from None
        raise PlanError("invalid_request", exc.message, exc.field) from None
    if msg.client is not None and msg.detach:
        raise PlanError("invalid_request", "a run either belongs to a client or is "
                                           "detached: give client or detach, not both",
                        "detach")
    if msg.run is not None and not msg.cancel:
        raise PlanError("invalid_request", "run names the run to cancel: only with cancel",
                        "run")
    tol = msg.tolerances
    if tol is not None and tol.max_heading_error is not None \
            and tol.max_heading_error_deg is not None:
        field = "tolerances.max_heading_error_deg"
        raise PlanError("invalid_request", f"{field}: give the heading in rad or in deg, not "
                                           "both", field)
    return msg


def tolerances_of(msg: TrackRequestMessage) -> Tolerances:
    """The run's tolerances: the request's, the defaults (1 cm RMS, 0.5 deg) where it gives
    none."""
    t = msg.tolerances
    if t is None:
        return Tolerances()
    values = {}
    if t.rms_position_error is not None:
        values["rms_position_error"] = float(t.rms_position_error)
    if t.max_heading_error is not None:
        values["max_heading_error"] = float(t.max_heading_error)
    elif t.max_heading_error_deg is not None:
        values["max_heading_error"] = math.radians(t.max_heading_error_deg)
    return Tolerances(**values)


def status_problem(doc) -> str | None:
    """None if ``doc`` (decoded JSON) is a well-formed TrackStatus, else the name of what is
    wrong with it (the client's drop counter): a field, or ``final metrics``."""
    if not isinstance(doc, dict):
        return "not an object"
    try:
        msg = msgspec.convert(doc, TrackStatusMessage)
    except msgspec.ValidationError as exc:
        text = str(exc)
        if "`$." in text:
            return text.split("`$.")[1].split("`")[0].split(".")[0].split("[")[0]
        missing = text.split("`")[1] if text.startswith("Object missing") else "run"
        return missing
    if msg.state != "tracking" and (msg.rms_position_error is None
                                    or msg.max_heading_error is None):
        return "final metrics"
    return None


def schemas() -> dict[str, dict]:
    """JSON Schema (2020-12) of every JSON message, by file name (docs/schemas/)."""
    out = plan_schemas()
    track = _schema(TrackRequestMessage, "TrackRequest")
    props = track["$defs"]["TrackRequestMessage"]["properties"]
    props["plan"] = {"$ref": "plan-request.schema.json"}
    props["trajectory"] = {"$ref": "plan-reply.schema.json"}
    out["track-request.schema.json"] = track
    out["track-reply.schema.json"] = _schema(TrackReplyMessage, "TrackReply")
    out["track-status.schema.json"] = _schema(TrackStatusMessage, "TrackStatus")
    return out


def _schema(model, title: str) -> dict:
    return {"$schema": "https://json-schema.org/draft/2020-12/schema", "title": title,
            **msgspec.json.schema(model)}


def write_schemas(folder: str | Path) -> list[Path]:
    """Write :func:`schemas` into ``folder`` (``python -m omniwheel.bridge.wire.messages DIR``)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    written = []
    for name, doc in schemas().items():
        path = folder / name
        path.write_text(json.dumps(doc, indent=2, sort_keys=True) + "\n")
        written.append(path)
    return written


if __name__ == "__main__":  # pragma: no cover
    import sys

    for p in write_schemas(sys.argv[1] if len(sys.argv) > 1 else "docs/schemas"):
        print(p)
