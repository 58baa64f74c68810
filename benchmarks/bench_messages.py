"""Message validation speed (issue 11): the msgspec models the services decode with, against
pydantic models of the same messages and the hand-written validators they replaced, in one
run. Also what the command line costs to start.

    .venv/bin/pip install pydantic     # optional: the pydantic column
    .venv/bin/python benchmarks/bench_messages.py
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Annotated, Literal, Optional

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from _stats import machine, repeat, summary, write  # noqa: E402

import legacy_request  # noqa: E402  the validator the models replaced, kept as a test oracle
from omniwheel import Planner, Trajectory, load_robot, parse_request  # noqa: E402

REQUEST = json.dumps({
    "version": 1, "start": {"pose": [0, 0, 0], "velocity": [0, 0, 0]},
    "task": {"type": "pose", "goal": [1.0, 0.5, 0.3]}, "objective": "time",
    "obstacles": [{"type": "circle", "center": [0.5, 0.2], "radius": 0.1}],
    "limits": {"wheel_speed": 30.0}, "dt": 0.01}).encode()


def legacy_reply(data: bytes) -> None:
    """The PlanReply parsing before the models: json.loads, then NumPy and checks per field."""
    doc = json.loads(data)
    t = np.array(doc["t"], dtype=float)
    if t.size < 2 or np.any(np.diff(t) <= 0):
        raise ValueError("t")
    for key in ("pose", "velocity", "wheel_speed", "wheel_torque"):
        a = np.array(doc[key], dtype=float)
        if a.ndim != 2 or a.shape[0] != t.size or not np.all(np.isfinite(a)):
            raise ValueError(key)
    if doc.get("status", "optimal") not in ("optimal", "limited"):
        raise ValueError("status")


def pydantic_models():
    try:
        import pydantic
    except ImportError:
        return None
    PF = Annotated[float, pydantic.Field(gt=0, allow_inf_nan=False)]
    F = Annotated[float, pydantic.Field(allow_inf_nan=False)]

    class Base(pydantic.BaseModel):
        model_config = pydantic.ConfigDict(extra="forbid", strict=True)

    class Start(Base):
        pose: tuple[F, F, F] = (0.0, 0.0, 0.0)
        velocity: tuple[F, F, F] = (0.0, 0.0, 0.0)

    class Pose(Base):
        type: Literal["pose"]
        goal: tuple[F, F, F]
        duration: Optional[PF] = None

    class Obstacle(Base):
        center: tuple[F, F]
        radius: PF
        type: Literal["circle"] = "circle"

    class Limits(Base):
        wheel_speed: Optional[PF] = None
        wheel_torque: Optional[PF] = None

    class Request(Base):
        task: Pose
        version: Literal[1] = 1
        start: Start = Start()
        objective: Optional[Literal["time", "energy", "track"]] = None
        obstacles: list[Obstacle] = []
        limits: Limits = Limits()
        dt: PF = 0.01

    class Reply(pydantic.BaseModel):
        t: list[F]
        pose: list[list[F]]
        velocity: list[list[F]]
        wheel_speed: list[list[F]]
        wheel_torque: list[list[F]]
        status: Literal["optimal", "limited"] = "optimal"

    return Request, Reply


def per_call(fn, n: int) -> dict:
    """Per-call times [us] over 9 batches of ``n`` calls."""
    return summary([1e6 * t / n for t in repeat(lambda: [fn() for _ in range(n)], 9)])


def cli_start(args: list[str]) -> dict:
    exe = [sys.executable, "-m", "omniwheel", *args]
    return summary(repeat(lambda: subprocess.run(exe, capture_output=True, check=True), 7))


def main() -> None:
    robot = load_robot()
    traj = Planner(robot).plan(parse_request(REQUEST))
    reply = json.dumps(traj.to_json()).encode()
    from omniwheel.planner.messages import PlanReplyMessage, PlanRequestMessage, decode

    rows = {
        "request: hand validator (before)": per_call(
            lambda: legacy_request.parse_request(REQUEST), 2000),
        "request: msgspec model": per_call(lambda: decode(REQUEST, PlanRequestMessage), 2000),
        "request: parse_request (model + typed request)": per_call(
            lambda: parse_request(REQUEST), 2000),
        "reply: hand parsing (before)": per_call(lambda: legacy_reply(reply), 100),
        "reply: msgspec model": per_call(lambda: decode(reply, PlanReplyMessage), 100),
        "reply: Trajectory.from_json (model + arrays)": per_call(
            lambda: Trajectory.from_json(reply), 100),
    }
    models = pydantic_models()
    if models is not None:
        Request, Reply = models
        rows["request: pydantic model"] = per_call(lambda: Request.model_validate_json(REQUEST),
                                                   2000)
        rows["reply: pydantic model"] = per_call(lambda: Reply.model_validate_json(reply), 100)
    starts = {"python -c pass": summary(repeat(
        lambda: subprocess.run([sys.executable, "-c", "pass"], check=True), 7)),
        "omniwheel --version": cli_start(["--version"]),
        "omniwheel robot show": cli_start(["robot", "show"])}
    result = {"machine": machine(), "reply_bytes": len(reply), "reply_samples": len(traj.t),
              "validation_us": rows, "cli_start_s": starts}
    write("messages", result)
    print(f"| message, decoder | median [us] | IQR [us] |  ({len(reply)} B reply, "
          f"{len(traj.t)} samples)")
    for name, s in rows.items():
        print(f"| {name} | {s['median']:.1f} | {s['q1']:.1f} to {s['q3']:.1f} |")
    for name, s in starts.items():
        print(f"| {name} | {1e3 * s['median']:.0f} ms | {1e3 * s['min']:.0f} to "
              f"{1e3 * s['max']:.0f} ms |")


if __name__ == "__main__":
    main()
