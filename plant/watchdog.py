"""The receiver's setpoint watchdog: what a robot does with the wheel speeds it is sent.

Pure logic with the clock passed in, shared by the plant process (``bridge.services.plant_node``) and
the serial firmware emulator (``bridge.robot_io.serial_link``), and the contract a real robot's
firmware implements (docs/serial.md). The rules:

- **The receiver's clock rules.** A setpoint is held from its *arrival* (the receiver's own
  clock), for its ttl clamped to ``ttl_max`` (the robot file's ``limits.setpoint_ttl``,
  default 0.5 s). Nothing the message claims about time extends that.
- A setpoint that carries a stamp (the sender's estimate of the receiver's clock) is dropped
  and counted when the stamp is more than ``skew`` (``limits.clock_skew``, default 0.25 s)
  ahead of or behind the receiver's clock at arrival. A dropped message changes nothing.
- The latest accepted setpoint replaces the held one, whatever its seq: a jumped seq is
  counted (``seq_jump``), never a reason to ignore the messages after it; an exact repeat of
  the held message (same seq and stamp) is dropped as ``duplicate``.
- A setpoint may carry a **sequence**: the wheel speeds for now and for ``k`` further steps of
  ``step`` seconds. Row ``j`` applies from ``origin + j step``, the origin being the stamp
  (once it passed the skew check) or, without one, the arrival; a setpoint that arrives late
  starts at the row due by the receiver's clock. Past the last row (or the clamped ttl from
  arrival, whichever is first) the wheels ramp to rest. A late next setpoint therefore finds
  the wheels still following the plan instead of holding a stale speed.
- "Stop now", an expired hold and no setpoint at all ramp the wheels to rest at ``decel``
  (rad/s^2, the torque-limited deceleration), never by a step.
- **A stop is a floor.** After "stop now", a setpoint sent before it cannot restart the
  wheels: a stamped one whose stamp is not later than the stop's is dropped
  (``before_stop``), and on a link without stamps one whose seq is not after the stop's,
  for ``ttl_max`` after the stop (a sender that restarts its seq from 0 is heard again
  after that).
"""

from __future__ import annotations

import math
import threading
from collections import Counter, deque
from dataclasses import dataclass

import numpy as np
from omniwheel.plant.model import model_for
from omniwheel.plant.robot import Robot

__all__ = ["SETPOINT_STOP", "Setpoint", "Watchdog", "WatchdogLimits", "watchdog_for"]

#: the flag of a setpoint that means "stop now" (ramp to rest)
SETPOINT_STOP = 1 << 0


@dataclass(frozen=True, eq=False)
class Setpoint:
    """A setpoint, as the MPC sends it and the robot takes it (on the wire: Setpoint v1, or
    v2 with a ``sequence``, ``bridge.wire.codec``).

    wheel_speed : (n,) rad/s, from arrival; stamp : s, the sender's estimate of the robot's
    clock when the setpoint applies; ttl : s (the robot clamps it); sequence : (k, n) rad/s,
    row j from arrival + (j + 1) step, or None; step : s between rows."""

    wheel_speed: np.ndarray
    stamp: float
    ttl: float
    seq: int = 0
    flags: int = 0
    sequence: np.ndarray | None = None
    step: float = 0.0

    @property
    def stop(self) -> bool:
        """Whether it says "stop now"."""
        return bool(self.flags & SETPOINT_STOP)


@dataclass(frozen=True)
class WatchdogLimits:
    """ttl_max : s, longest hold of one setpoint; skew : s, largest accepted difference between
    a setpoint's stamp and the receiver's clock at arrival."""

    ttl_max: float = 0.5
    skew: float = 0.25

    def __post_init__(self):
        for name in ("ttl_max", "skew"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be positive and finite, got {value!r}")


@dataclass(frozen=True, eq=False)
class _Hold:
    rows: np.ndarray  # (k + 1, n) rad/s
    step: float  # s between rows
    arrival: float  # s, receiver clock
    origin: float  # s, receiver clock: when row 0 applies
    until: float  # s, receiver clock
    seq: int | None
    stamp: float | None


class Watchdog:
    """The setpoint holder of one robot.

    Parameters
    ----------
    n : wheels; wheel_limit : rad/s, the clamp on every commanded speed
    decel : rad/s^2, the ramp to rest; limits : :class:`WatchdogLimits`

    ``offer(now, ...)`` at each arrival, ``command(now, dt)`` at each control tick; both are
    thread-safe. ``counts`` holds the drop and event counters by reason.
    """

    def __init__(self, n: int, wheel_limit: float, decel: float,
                 limits: WatchdogLimits | None = None):
        if not (decel > 0 and math.isfinite(decel)):
            raise ValueError(f"decel must be positive, got {decel!r}")
        self.n = n
        self.wheel_limit = float(wheel_limit)
        self.decel = float(decel)
        self.limits = limits or WatchdogLimits()
        self._lock = threading.Lock()
        self._hold: _Hold | None = None
        self._command = np.zeros(n)
        self._engaged = True
        self._stop_floor: tuple[float | None, int | None, float] | None = None  # stamp, seq, at
        #: the last setpoint taken: its arrival on this clock, stamp and seq (None before)
        self.last_taken: dict | None = None
        self.expirations = 0
        self.counts: Counter = Counter()
        self.ages: deque = deque(maxlen=200)  # s, arrival minus stamp of accepted setpoints

    def offer(self, now: float, wheel_speed, ttl: float, *, stamp: float | None = None,
              seq: int | None = None, stop: bool = False, sequence=None,
              step: float = 0.0) -> str | None:
        """Take a setpoint that arrived at ``now`` (receiver clock, s). Returns None when taken,
        else the reason it was dropped (counted in ``counts``).

        wheel_speed : (n,) rad/s for now; ttl : s as sent (clamped here);
        stamp : s, the sender's stamp in the receiver's clock, or None where the link has
        none; sequence : (k, n) rad/s for the ``k`` steps of ``step`` s after the first."""
        rows = np.asarray(wheel_speed, float).reshape(1, -1)
        if sequence is not None and len(sequence):
            rows = np.vstack([rows, np.asarray(sequence, float).reshape(-1, rows.shape[1])])
        reason = self._check(now, rows, ttl, stamp, step)
        with self._lock:
            if reason is None and self._hold is not None and seq is not None \
                    and seq == self._hold.seq and stamp == self._hold.stamp:
                reason = "duplicate"
            if reason is None and not stop and self._before_stop(now, stamp, seq):
                reason = "before_stop"
            if reason is not None:
                self.counts[reason] += 1
                return reason
            if seq is not None and self._hold is not None and self._hold.seq is not None \
                    and seq != (self._hold.seq + 1) & 0xFFFFFFFF:
                self.counts["seq_jump"] += 1
            if stop:
                self.counts["stop"] += 1
                self._hold = None
                self._stop_floor = (stamp, seq, now)
                return None
            if stamp is not None:
                self.ages.append(now - stamp)
            until = now + min(ttl, self.limits.ttl_max)
            origin = now if stamp is None else float(stamp)
            if len(rows) > 1:
                until = min(until, origin + len(rows) * step)
            self._hold = _Hold(rows, step, now, origin, until, seq, stamp)
            self.last_taken = {"arrival": now, "stamp": stamp, "seq": seq, "until": until}
            self.counts["accepted"] += 1
            return None

    def _before_stop(self, now: float, stamp: float | None, seq: int | None) -> bool:
        """Whether a motion setpoint was sent before the last "stop now" (module doc)."""
        if self._stop_floor is None:
            return False
        stop_stamp, stop_seq, at = self._stop_floor
        if stamp is not None and stop_stamp is not None:
            return stamp <= stop_stamp
        if seq is not None and stop_seq is not None and now < at + self.limits.ttl_max:
            return not 0 < (seq - stop_seq) & 0xFFFFFFFF < 0x80000000
        return False

    def take(self, now: float, sp: Setpoint) -> str | None:
        """:meth:`offer` of a stamped :class:`Setpoint` that arrived at ``now``."""
        return self.offer(now, sp.wheel_speed, sp.ttl, stamp=sp.stamp, seq=sp.seq,
                          stop=sp.stop, sequence=sp.sequence, step=sp.step)

    def _check(self, now, rows, ttl, stamp, step) -> str | None:
        if rows.shape[1] != self.n:
            return "wheels"
        if not (np.all(np.isfinite(rows)) and math.isfinite(ttl) and math.isfinite(now)):
            return "non_finite"
        if ttl < 0:
            return "ttl"
        if len(rows) > 1 and not (math.isfinite(step) and step > 0):
            return "step"
        if stamp is not None:
            if not math.isfinite(stamp):
                return "non_finite"
            if stamp - now > self.limits.skew:
                return "future"
            if now - stamp > self.limits.skew:
                return "stale"
        return None

    def command(self, now: float, dt: float) -> tuple[np.ndarray, bool]:
        """The wheel speeds to apply over the next ``dt`` from ``now`` (receiver clock), and
        whether the watchdog is engaged (ramping to rest)."""
        with self._lock:
            hold = self._hold
            if hold is not None and hold.arrival - 1e-9 <= now < hold.until:
                j = 0 if len(hold.rows) == 1 else min(max(0, int(math.floor(
                    (now - hold.origin) / hold.step + 1e-9))), len(hold.rows) - 1)
                self._command = np.clip(hold.rows[j], -self.wheel_limit, self.wheel_limit)
                engaged = False
            else:
                if hold is not None and now >= hold.until:
                    self._hold = None
                step = self.decel * dt
                self._command = self._command - np.clip(self._command, -step, step)
                engaged = True
            if engaged and not self._engaged:
                self.expirations += 1
            self._engaged = engaged
            return self._command.copy(), engaged

    def age(self) -> dict:
        """How late setpoints arrive on this clock: median and 90th percentile of arrival
        minus stamp over the last 200 stamped ones [s] (None before any). A commander that
        stamps with the State it answered learns from it the delay its setpoints meet."""
        with self._lock:
            ages = np.array(self.ages)
        if ages.size == 0:
            return {"median": None, "p90": None}
        return {"median": float(np.median(ages)), "p90": float(np.percentile(ages, 90))}

    @property
    def engaged(self) -> bool:
        """Whether the wheels are ramping to rest (no setpoint in force)."""
        with self._lock:
            return self._engaged


def watchdog_for(robot: Robot, ttl_max: float | None = None) -> Watchdog:
    """The robot's watchdog: its wheel speed clamp, ttl clamp (the robot file's, or the
    shorter ``ttl_max``) and skew bound from the robot file, the stop policy's ramp
    (``Model.stop_deceleration``)."""
    decel = model_for(robot).stop_deceleration
    clamp = robot.limits.setpoint_ttl if ttl_max is None else min(ttl_max,
                                                                 robot.limits.setpoint_ttl)
    return Watchdog(robot.n_wheels, robot.limits.wheel_speed, decel,
                    WatchdogLimits(clamp, robot.limits.clock_skew))
