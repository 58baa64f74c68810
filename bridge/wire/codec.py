"""The binary streams of docs/protocol.md: little-endian, packed, no padding.

Setpoint (commander -> robot), version 1 (docs/protocol.md, accepted exactly as version 1 defines it)::

    u8 version | u8 n | u16 flags | u32 seq | f64 stamp | f32 ttl | n x f32 wheel_speed
    flags bit 0: stop now

Setpoint version 2 (this project's extension): version 1's fields, then a short sequence of
future wheel speeds at a fixed step, which the robot plays out by its own clock::

    u8 version=2 | u8 n | u16 flags | u32 seq | f64 stamp | f32 ttl | f32 step | u8 k |
    n x f32 wheel_speed | k x n x f32 sequence (row j: the speeds from arrival + (j+1) step)

State (robot -> everyone)::

    u8 version | u8 n | u16 flags | u32 seq | f64 stamp | 3 x f64 pose | 3 x f64 velocity |
    n x f32 wheel_speed | n x f32 wheel_current
    flags bit 0: setpoint expired (watchdog engaged); bit 1: saturated

A receiver drops any message whose length does not match its header, whose version it does
not know, or that holds a non-finite number where a finite one is required:
:func:`decode_setpoint` and :func:`decode_state` raise :class:`CodecError` naming why, and
:class:`DropCounter` counts drops by reason.
"""

from __future__ import annotations

import math
import struct
import threading
from collections import Counter
from dataclasses import dataclass

import numpy as np
from omniwheel.plant.errors import OmniwheelError
from omniwheel.plant.watchdog import SETPOINT_STOP, Setpoint

__all__ = [
    "VERSION", "SETPOINT_SEQUENCE_VERSION", "SETPOINT_STOP", "STATE_EXPIRED", "STATE_SATURATED",
    "CodecError", "DropCounter", "Setpoint", "State",
    "decode_setpoint", "decode_state", "encode_setpoint", "encode_state", "peek_wheels",
    "state_numbers",
]

VERSION = 1
SETPOINT_SEQUENCE_VERSION = 2
MAX_SEQUENCE = 50  # rows of a version 2 setpoint
MAX_STEP = 1.0  # s
STATE_EXPIRED = 1 << 0
STATE_SATURATED = 1 << 1

_SETPOINT_HEAD = struct.Struct("<BBHIdf")  # 20 bytes
_SETPOINT2_HEAD = struct.Struct("<BBHIdffB")  # 25 bytes
_STATE_HEAD = struct.Struct("<BBHId6d")  # 16 + 48 bytes
MAX_WHEELS = 255


class CodecError(OmniwheelError, ValueError):
    """A message that must be dropped; ``reason`` is a short stable tag for counters."""

    def __init__(self, reason: str, detail: str):
        self.reason = reason
        super().__init__(f"{reason}: {detail}")


def _unpack_head(data: bytes, head: struct.Struct, per_wheel: int, wheels: int | None,
                 version: int = VERSION) -> tuple:
    """The header fields of a message whose header is ``head`` and which carries
    ``per_wheel`` bytes per wheel; raises :class:`CodecError` on a truncated message, an
    unknown version, a length that does not match ``n`` or an ``n`` that is not ``wheels``."""
    if len(data) < head.size:
        raise CodecError("truncated", f"{len(data)} bytes, the header alone is {head.size}")
    fields = head.unpack_from(data)
    n = fields[1]
    if fields[0] != version:
        raise CodecError("version", f"unknown version {fields[0]}")
    if head is _SETPOINT2_HEAD:
        k = fields[-1]
        if k > MAX_SEQUENCE:
            raise CodecError("sequence", f"{k} sequence rows, at most {MAX_SEQUENCE}")
        per_wheel *= 1 + k
    if len(data) != head.size + per_wheel * n:
        raise CodecError("length", f"{len(data)} bytes for n = {n}")
    if wheels is not None and n != wheels:
        raise CodecError("wheels", f"n = {n}, this robot has {wheels} wheels")
    return fields


@dataclass(frozen=True, eq=False)
class State:
    """A State message (docs/protocol.md), decoded."""

    pose: np.ndarray  # (3,) x, y [m], phi [rad], world
    velocity: np.ndarray  # (3,) v1, v2 [m/s], omega [rad/s], body
    wheel_speed: np.ndarray  # (n,) rad/s
    wheel_current: np.ndarray  # (n,) A, NaN where not measured
    stamp: float  # s, robot (or simulation) clock
    seq: int = 0
    flags: int = 0

    @property
    def expired(self) -> bool:
        """Whether the robot's watchdog was ramping to rest."""
        return bool(self.flags & STATE_EXPIRED)

    @property
    def saturated(self) -> bool:
        """Whether a wheel's PID was saturated."""
        return bool(self.flags & STATE_SATURATED)


def _check_u(value: int, bits: int, name: str) -> int:
    value = int(value)
    if not 0 <= value < (1 << bits):
        raise ValueError(f"{name} must fit in {bits} bits, got {value}")
    return value


def encode_setpoint(sp: Setpoint) -> bytes:
    """Version 1 without a sequence (exactly version 1's layout), version 2 with one."""
    speeds = np.asarray(sp.wheel_speed, dtype="<f4").reshape(-1)
    if not 1 <= speeds.size <= MAX_WHEELS:
        raise ValueError(f"a setpoint carries 1..{MAX_WHEELS} wheels, got {speeds.size}")
    if not (np.all(np.isfinite(speeds)) and math.isfinite(sp.stamp) and math.isfinite(sp.ttl)):
        raise ValueError("setpoint values must be finite")
    fields = (speeds.size, _check_u(sp.flags, 16, "flags"), _check_u(sp.seq, 32, "seq"),
              float(sp.stamp), float(sp.ttl))
    if sp.sequence is None or len(sp.sequence) == 0:
        return _SETPOINT_HEAD.pack(VERSION, *fields) + speeds.tobytes()
    rows = np.asarray(sp.sequence, dtype="<f4").reshape(-1, speeds.size)
    if len(rows) > MAX_SEQUENCE:
        raise ValueError(f"a setpoint sequence has at most {MAX_SEQUENCE} rows, got {len(rows)}")
    if not (np.all(np.isfinite(rows)) and 0 < sp.step <= MAX_STEP):
        raise ValueError(f"sequence values must be finite and step in (0, {MAX_STEP}] s")
    head = _SETPOINT2_HEAD.pack(SETPOINT_SEQUENCE_VERSION, *fields, float(sp.step), len(rows))
    return head + speeds.tobytes() + rows.tobytes()


def decode_setpoint(data: bytes, wheels: int | None = None) -> Setpoint:
    """Parse a Setpoint of version 1 or 2; ``wheels``: the receiver's wheel count (a mismatch
    is a drop)."""
    data = bytes(data)
    if data[:1] == bytes([SETPOINT_SEQUENCE_VERSION]):
        _, n, flags, seq, stamp, ttl, step, k = _unpack_head(
            data, _SETPOINT2_HEAD, 4, wheels, SETPOINT_SEQUENCE_VERSION)
        body = np.frombuffer(data, dtype="<f4", count=n * (1 + k),
                             offset=_SETPOINT2_HEAD.size).astype(float)
        speeds, rows = body[:n], body[n:].reshape(k, n)
        if not (math.isfinite(step) and np.all(np.isfinite(rows))):
            raise CodecError("non_finite", "a sequence step or speed is not finite")
        if k and not 0 < step <= MAX_STEP:
            raise CodecError("step", f"sequence step {step} s outside (0, {MAX_STEP}]")
    else:
        _, n, flags, seq, stamp, ttl = _unpack_head(data, _SETPOINT_HEAD, 4, wheels)
        speeds = np.frombuffer(data, dtype="<f4", count=n,
                               offset=_SETPOINT_HEAD.size).astype(float)
        rows, step = None, 0.0
    if not (math.isfinite(stamp) and math.isfinite(ttl) and np.all(np.isfinite(speeds))):
        raise CodecError("non_finite", "a stamp, ttl or wheel speed is not finite")
    if ttl < 0:
        raise CodecError("ttl", f"negative ttl {ttl}")
    return Setpoint(speeds, stamp, ttl, seq, flags, rows, step)


def encode_state(st: State) -> bytes:
    """The binary State of ``st``; ValueError when it cannot be encoded."""
    speeds = np.asarray(st.wheel_speed, dtype="<f4").reshape(-1)
    currents = np.asarray(st.wheel_current, dtype="<f4").reshape(-1)
    if not 1 <= speeds.size <= MAX_WHEELS or currents.size != speeds.size:
        raise ValueError("wheel_speed and wheel_current must have the same 1..255 entries")
    pose = np.asarray(st.pose, float).reshape(3)
    vel = np.asarray(st.velocity, float).reshape(3)
    if not (np.all(np.isfinite(pose)) and np.all(np.isfinite(vel))
            and np.all(np.isfinite(speeds)) and math.isfinite(st.stamp)):
        raise ValueError("state values must be finite (currents may be NaN)")
    head = _STATE_HEAD.pack(VERSION, speeds.size, _check_u(st.flags, 16, "flags"),
                            _check_u(st.seq, 32, "seq"), float(st.stamp), *pose, *vel)
    return head + speeds.tobytes() + currents.tobytes()


def peek_wheels(data: bytes) -> int | None:
    """The wheel count ``n`` a State (version 1) declares when its length matches it: a
    well-formed state of a robot with that many wheels; else None."""
    data = bytes(data)
    try:
        if data[:1] == bytes([VERSION]) and len(data) >= _STATE_HEAD.size \
                and len(data) == _STATE_HEAD.size + 8 * data[1]:
            return data[1]
    except IndexError:
        return None
    return None


def state_numbers(data: bytes, wheels: int | None = None) -> tuple:
    """A binary State's numbers as Python values, with :func:`decode_state`'s checks and
    without numpy: ``(stamp, pose, velocity, wheel_speed, wheel_current, seq, flags)``, the
    vectors as tuples. For a process that only passes the numbers on (the ros2 process, at
    every State: numpy's small-array calls cost it 1.5 % of a core, BENCHMARKS.md)."""
    data = bytes(data)
    _, n, flags, seq, *numbers = _unpack_head(data, _STATE_HEAD, 8, wheels)
    tail = struct.unpack_from(f"<{2 * n}f", data, _STATE_HEAD.size)
    if not all(map(math.isfinite, numbers)) or not all(map(math.isfinite, tail[:n])):
        raise CodecError("non_finite", "stamp, pose, velocity or a wheel speed is not finite")
    return (numbers[0], tuple(numbers[1:4]), tuple(numbers[4:7]), tail[:n], tail[n:], seq,
            flags)


def decode_state(data: bytes, wheels: int | None = None) -> State:
    """A binary State; :class:`CodecError` (with a reason for counters) when malformed."""
    stamp, pose, vel, speeds, currents, seq, flags = state_numbers(data, wheels)
    return State(np.array(pose), np.array(vel), np.array(speeds), np.array(currents), stamp,
                 seq, flags)


class DropCounter:
    """Thread-safe counts of accepted and dropped messages, per key and reason."""

    def __init__(self):
        self._lock = threading.Lock()
        self.accepted: Counter = Counter()
        self.dropped: Counter = Counter()

    def accept(self, key: str) -> None:
        """Count an accepted message of ``key``."""
        with self._lock:
            self.accepted[key] += 1

    def drop(self, key: str, reason: str) -> None:
        """Count a dropped message of ``key`` for ``reason``."""
        with self._lock:
            self.dropped[f"{key}:{reason}"] += 1

    def snapshot(self) -> dict:
        """The counts so far, accepted and dropped by key and reason."""
        with self._lock:
            return {"accepted": dict(self.accepted), "dropped": dict(self.dropped),
                    "dropped_total": sum(self.dropped.values())}
