"""The planner's result: a typed trajectory that converts to and from PlanReply JSON exactly.

Samples are at ``t`` (the request's ``dt`` apart, the last at the duration). ``wheel_torque``
at a sample is the torque in effect from that sample on. The exact control of the plan is
piecewise constant on its own grid of NLP intervals; it travels with the trajectory as
``control`` (an extension of PlanReply, ``{"t": [...], "wheel_torque": [[...]]}``: torque
``k`` acts on ``[t[k], t[k+1])``), so that :func:`planner.checker.check_trajectory` can
re-integrate it exactly. A trajectory without it is re-integrated with the samples' torques
held between samples.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from omniwheel.planner.messages import MessageError, PlanReplyMessage, decode

__all__ = ["Control", "SolverStats", "Trajectory"]

Status = Literal["optimal", "limited"]


@dataclass(frozen=True)
class SolverStats:
    """How a plan was solved: the solver, its iterations and times, the transcription."""

    name: str  # the NLP solver: "ipopt"
    iterations: int
    solve_time: float  # s, inside the solver
    build_time: float = 0.0  # s, building the problem structure (0 when cached)
    wall_time: float = 0.0  # s, the whole plan call
    transcription: str = ""
    intervals: int = 0
    warm_start: bool = False
    return_status: str = ""

    def to_json(self) -> dict:
        """The statistics as a JSON object (PlanReply's ``solver``)."""
        return dict(self.__dict__)


@dataclass(frozen=True, eq=False)
class Control:
    """Piecewise-constant wheel torques: ``torque[k]`` acts on ``[t[k], t[k+1])``.

    t : ndarray (N+1,) [s]; torque : ndarray (N, n) [N m]
    """

    t: np.ndarray
    torque: np.ndarray

    def at(self, times) -> np.ndarray:
        """Torque in effect at ``times`` (the last value at and after the end), (m, n)."""
        k = np.searchsorted(self.t, np.asarray(times, float), side="right") - 1
        return self.torque[np.clip(k, 0, len(self.torque) - 1)]


@dataclass(frozen=True, eq=False)
class Trajectory:
    """A planned (or received) trajectory.

    t : (M,) [s]
    pose : (M, 3) x [m], y [m], phi [rad] (world frame, phi unwrapped)
    velocity : (M, 3) v1 [m/s], v2 [m/s], omega [rad/s] (body frame)
    wheel_speed : (M, n) [rad/s]
    wheel_torque : (M, n) [N m]
    """

    t: np.ndarray
    pose: np.ndarray
    velocity: np.ndarray
    wheel_speed: np.ndarray
    wheel_torque: np.ndarray
    status: Status = "optimal"
    notes: tuple[str, ...] = ()
    solver: SolverStats | None = None
    control: Control | None = None
    extra: dict = field(default_factory=dict)  # unknown PlanReply keys, kept for round trips

    @property
    def duration(self) -> float:
        """s, from the first sample to the last."""
        return float(self.t[-1] - self.t[0])

    @property
    def n_wheels(self) -> int:
        """The number of wheels."""
        return self.wheel_speed.shape[1]

    def sample(self, times) -> dict[str, np.ndarray]:
        """States linearly interpolated at ``times`` (clamped to the ends); torques held."""
        times = np.clip(np.asarray(times, float), self.t[0], self.t[-1])
        out = {}
        for name in ("pose", "velocity", "wheel_speed"):
            data = getattr(self, name)
            out[name] = np.column_stack([np.interp(times, self.t, data[:, j])
                                         for j in range(data.shape[1])])
        k = np.clip(np.searchsorted(self.t, times, side="right") - 1, 0, len(self.t) - 1)
        out["wheel_torque"] = self.wheel_torque[k]
        return out

    # ------------------------------------------------------------------ JSON

    def to_json(self) -> dict:
        """PlanReply (docs/protocol.md) with this project's extensions (``notes``, ``control``)."""
        reply = {
            "version": 1,
            "status": self.status,
            "duration": self.duration,
            "t": self.t.tolist(),
            "pose": self.pose.tolist(),
            "velocity": self.velocity.tolist(),
            "wheel_speed": self.wheel_speed.tolist(),
            "wheel_torque": self.wheel_torque.tolist(),
            "notes": list(self.notes),
        }
        if self.solver is not None:
            reply["solver"] = self.solver.to_json()
        if self.control is not None:
            reply["control"] = {"t": self.control.t.tolist(),
                                "wheel_torque": self.control.torque.tolist()}
        reply.update(self.extra)
        return reply

    def dumps(self) -> str:
        """The PlanReply as JSON text."""
        return json.dumps(self.to_json(), allow_nan=False)

    @classmethod
    def from_json(cls, data) -> "Trajectory":
        """Parse a PlanReply (text or decoded). Raises ``ValueError`` naming the bad field."""
        try:
            msg = decode(data, PlanReplyMessage)
        except MessageError as exc:
            if exc.field is None:  # not an object, or not JSON
                what = exc.message if exc.message.startswith("malformed") else \
                    "must be a JSON object"
                raise ValueError(f"trajectory: {what}") from None
            raise ValueError(str(exc)) from None
        t = _array(msg.t, "t", 1)
        m = t.size
        if m < 2 or np.any(np.diff(t) <= 0):
            raise ValueError("t: must hold at least 2 strictly increasing times")
        pose = _array(msg.pose, "pose", 2, (m, 3))
        velocity = _array(msg.velocity, "velocity", 2, (m, 3))
        wheel_speed = _array(msg.wheel_speed, "wheel_speed", 2, (m, None))
        wheel_torque = _array(msg.wheel_torque, "wheel_torque", 2, wheel_speed.shape)
        solver = None
        if isinstance(msg.solver, dict):
            known = SolverStats.__dataclass_fields__
            try:
                solver = SolverStats(**{k: v for k, v in msg.solver.items() if k in known})
            except TypeError as exc:
                raise ValueError(f"solver: {exc}") from None
        control = None
        if msg.control is not None:
            ct = _array(msg.control.t, "control.t", 1)
            torque = _array(msg.control.wheel_torque, "control.wheel_torque", 2,
                            (ct.size - 1, wheel_speed.shape[1]))
            if ct.size < 2 or np.any(np.diff(ct) <= 0):
                raise ValueError("control.t: must be strictly increasing")
            control = Control(ct, torque)
        extra = {"timing": msg.timing} if msg.timing is not None else {}
        return cls(t, pose, velocity, wheel_speed, wheel_torque, msg.status, tuple(msg.notes),
                   solver, control, extra)


def _array(values, where: str, ndim: int, shape=None) -> np.ndarray:
    """A decoded array as NumPy, of ``ndim`` dimensions, ``shape`` (None: any) and finite."""
    try:
        a = np.array(values, dtype=float)
    except ValueError:  # ragged rows
        raise ValueError(f"{where}: must be a {ndim}-d array") from None
    if a.ndim != ndim or (ndim == 2 and a.shape[0] == 0):
        raise ValueError(f"{where}: must be a {ndim}-d array")
    if shape is not None:
        for got, want in zip(a.shape, shape):
            if want is not None and got != want:
                raise ValueError(f"{where}: shape {a.shape} does not match {shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{where}: must be finite")
    return a
