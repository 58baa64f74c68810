"""The tracking service's logic, apart from the wire: runs, their verdicts, and which robot
states to believe.

- :class:`TrackRun` follows one run: the errors it measured, when a status is due, when it is
  over, and its honest verdict: ``done`` only within its :class:`Tolerances` (RMS position
  error and max heading error; defaults 1 cm and 0.5 deg), ``degraded`` otherwise, with the
  reason named. ``aborted`` runs say why they stopped.
- :class:`StateGate` drops State messages that cannot be true: stamps that do not move
  forward, or jump further than the clock that elapsed since the last believed state allows,
  and poses that moved further than the robot can in the stamps' interval. Nothing it drops
  is ever used for control or reported in a metric; the drops are counted by reason.

Both are plain classes with the clock passed in (``omniwheel.bridge.services.mpc_node`` and ``omniwheel.bridge.client``
decode, call them and encode); tests drive them without processes.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, field
from enum import Enum

import numpy as np
from omniwheel.plant.angles import wrap_angle

__all__ = ["TICK_STAGES", "RunState", "StateGate", "Tolerances", "TrackRun"]


class RunState(str, Enum):
    """The state of a run, as TrackStatus says it."""

    TRACKING = "tracking"
    DONE = "done"
    DEGRADED = "degraded"
    ABORTED = "aborted"

    @property
    def final(self) -> bool:
        """Whether the run is over (done, degraded or aborted)."""
        return self is not RunState.TRACKING


@dataclass(frozen=True)
class Tolerances:
    """rms_position_error : m; max_heading_error : rad."""

    rms_position_error: float = 0.01
    max_heading_error: float = math.radians(0.5)

    def __post_init__(self):
        for name in ("rms_position_error", "max_heading_error"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"tolerances.{name} must be a positive number, got {value!r}")


TICK_STAGES = ("receive", "wake", "solve", "send")


@dataclass
class TrackRun:
    """One run of a trajectory of ``duration`` s, started at robot time ``t0``."""

    id: str
    duration: float
    t0: float
    tolerances: Tolerances = field(default_factory=Tolerances)
    status_period: float = 0.1
    errors: list = field(default_factory=list)  # m, per tick
    heading: list = field(default_factory=list)  # rad, per tick
    tick_walls: list = field(default_factory=list)  # s of wall time per tick (the node's)
    #: s per tick by stage (the node's): ``receive`` (the State's delivery beyond the fastest
    #: seen), ``wake`` (from its arrival to the tick's start), ``solve``, ``send``
    stages: dict = field(default_factory=lambda: {k: [] for k in TICK_STAGES})
    late_ticks: int = 0  # control periods whose State came after the tick was due
    next_status: float = 0.0
    next_tick: float = 0.0  # robot time the next control tick is due

    def __post_init__(self):
        self.next_status = self.next_tick = self.t0

    def record(self, stamp: float, position_error: float, heading_error: float) -> None:
        """One tick's errors against the reference at robot time ``stamp``."""
        if stamp - self.t0 >= 0:
            self.errors.append(float(position_error))
            self.heading.append(float(abs(heading_error)))

    def status_due(self, stamp: float) -> bool:
        """Whether a status is due at ``stamp`` (10 Hz of robot time); if so, the next one is
        scheduled."""
        if stamp >= self.next_status - 1e-9:
            self.next_status += self.status_period * max(1, math.floor(
                (stamp - self.next_status) / self.status_period + 1.0 + 1e-9))
            return True
        return False

    def complete(self, stamp: float) -> bool:
        """Whether the run's duration has passed at ``stamp``."""
        return stamp - self.t0 >= self.duration - 1e-9

    def metrics(self) -> dict:
        """``rms_position_error`` [m] and ``max_heading_error`` [rad] over the recorded ticks
        (NaN before the first)."""
        if not self.errors:
            return {"rms_position_error": math.nan, "max_heading_error": math.nan}
        e = np.asarray(self.errors)
        return {"rms_position_error": float(np.sqrt(np.mean(e**2))),
                "max_heading_error": float(max(self.heading))}

    def verdict(self) -> tuple[RunState, str]:
        """At the end of the run: ``done`` within the tolerances, else ``degraded`` and why."""
        m, tol = self.metrics(), self.tolerances
        if not self.errors:
            return RunState.DEGRADED, "no tick was measured"
        reasons = []
        if m["rms_position_error"] > tol.rms_position_error:
            reasons.append(f"RMS position error {m['rms_position_error'] * 1e3:.1f} mm above "
                           f"the {tol.rms_position_error * 1e3:.1f} mm tolerance")
        if m["max_heading_error"] > tol.max_heading_error:
            reasons.append(f"max heading error {math.degrees(m['max_heading_error']):.2f} deg "
                           f"above the {math.degrees(tol.max_heading_error):.2f} deg tolerance")
        if reasons:
            return RunState.DEGRADED, "; ".join(reasons)
        return RunState.DONE, ""


class StateGate:
    """Which State messages to believe.

    Parameters
    ----------
    max_speed : m/s, max_rate : rad/s: what the robot can do at all (bounds, not limits)
    clock_rate : robot-clock seconds per wall second (a simulated plant may run faster)
    skew : s, slack on the clock comparison; margin : m and rad, slack on the pose check
    reanchor : s of wall time without a believed state after which the next state is taken
        as the new anchor (a restarted robot), so that a gate never locks itself out
    """

    def __init__(self, max_speed: float, max_rate: float, clock_rate: float = 1.0,
                 skew: float = 0.25, margin: float = 0.02, reanchor: float = 1.0):
        self.max_speed, self.max_rate = float(max_speed), float(max_rate)
        self.clock_rate, self.skew, self.margin = float(clock_rate), float(skew), float(margin)
        self.reanchor = float(reanchor)
        self._last: tuple[float, float, np.ndarray] | None = None  # wall, stamp, pose
        self.counts: Counter = Counter()

    @classmethod
    def for_robot(cls, robot, clock_rate: float = 1.0) -> "StateGate":
        """Bounds from the kinematic matrix: no wheel beyond the speed limit (with 2x slack)."""
        K = robot.kinematic_matrix
        w = robot.limits.wheel_speed
        sv = np.linalg.svd(K[:, :2], compute_uv=False)
        max_speed = 2.0 * math.sqrt(K.shape[0]) * w / sv[-1]
        max_rate = 2.0 * math.sqrt(K.shape[0]) * w / np.linalg.norm(K[:, 2])
        return cls(max_speed, max_rate, clock_rate, robot.limits.clock_skew)

    def offer(self, wall: float, stamp: float, pose) -> str | None:
        """None if the state at robot time ``stamp`` (arrived at wall time ``wall``) is
        believed, else why not (counted)."""
        pose = np.asarray(pose, float)
        last = self._last
        reason = None
        if last is not None and wall - last[0] <= self.reanchor:
            dt = stamp - last[1]
            if dt <= 0:
                reason = "not_newer"
            elif dt > (wall - last[0]) * self.clock_rate + self.skew:
                reason = "clock_jump"
            elif (math.hypot(*(pose[:2] - last[2][:2])) > self.max_speed * dt + self.margin
                  or abs(wrap_angle(pose[2] - last[2][2]))
                  > self.max_rate * dt + self.margin):
                reason = "pose_jump"
        if reason is not None:
            self.counts[reason] += 1
            return reason
        self._last = (wall, float(stamp), pose.copy())
        self.counts["accepted"] += 1
        return None
