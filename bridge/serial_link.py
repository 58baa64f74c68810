"""The serial link to a real robot's motor controller, and its firmware emulation.

Frame (little-endian)::

    0xA5 | len u8 | seq u16 | type u8 | payload (len - 1 bytes) | crc u16
    crc: CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF) over len, seq, type and payload

Types:

* ``0x01`` setpoint (host -> robot): ``flags u16 | ttl_ms u16 | n u8 | n x f32`` wheel speeds
  [rad/s]; flags bit 0: stop now.
* ``0x03`` setpoint sequence (host -> robot): ``flags u16 | ttl_ms u16 | n u8 | step_ms u16 |
  k u8 | (1 + k) x n x f32``: the speeds from arrival, then ``k`` rows, row j from arrival +
  (j + 1) step (version 2 of the Setpoint message, as many rows as fit in a frame).
* ``0x02`` telemetry (robot -> host): ``flags u16 | stamp f64 | n u8 | n x f32`` measured
  wheel speeds [rad/s] ``| n x f32`` motor currents [A]; flags as State's (bit 0: the
  device's own timeout engaged, bit 1: saturated).

Reception (:class:`FrameParser`): scan for 0xA5, read the length, wait for the whole frame,
check the CRC; the device then also requires the payload to be exactly a setpoint for its
wheel count, with finite speeds. A bad CRC, a length out of range or an unknown type drops
the start byte only and the scan resumes one byte later, so a corrupted frame never executes
and a good frame after it is found again; every outcome is counted. The device runs the
receiver's watchdog (:mod:`plant.watchdog`) on its own clock: a setpoint is held from its
arrival for its ttl clamped to the device timeout, a sequence is played out by the device's
clock, and the wheels ramp to rest at its torque limit when nothing valid arrived in time,
whatever the host does. The frame seq is not a lock: a jumped seq is counted and the frames
after it are executed (an exact repeat of the held frame is dropped).
"""

from __future__ import annotations

import logging
import struct
import threading
import time
from collections import Counter
from dataclasses import dataclass

import numpy as np

from omniwheel.plant.model import to_world

__all__ = ["FirmwareEmulator", "FrameParser", "RobotBridge", "TYPE_SEQUENCE", "TYPE_SETPOINT",
           "TYPE_TELEMETRY", "sequence_payload", "crc16", "encode_frame", "setpoint_payload", "telemetry_payload"]

log = logging.getLogger(__name__)

START = 0xA5
TYPE_SETPOINT = 0x01
TYPE_TELEMETRY = 0x02
TYPE_SEQUENCE = 0x03
MAX_LEN = 200  # len byte: type + payload
DEVICE_TIMEOUT = 0.2  # s without a valid setpoint: the device ramps its wheels to rest


def crc16(data: bytes) -> int:
    """CRC-16/CCITT-FALSE."""
    crc = 0xFFFF
    for byte in data:
        crc ^= byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) & 0xFFFF if crc & 0x8000 else (crc << 1) & 0xFFFF
    return crc


def encode_frame(seq: int, kind: int, payload: bytes) -> bytes:
    if len(payload) + 1 > MAX_LEN:
        raise ValueError(f"payload of {len(payload)} bytes is too long")
    body = struct.pack("<BHB", len(payload) + 1, seq & 0xFFFF, kind) + payload
    return bytes([START]) + body + struct.pack("<H", crc16(body))


def setpoint_payload(speeds, ttl: float, flags: int = 0) -> bytes:
    speeds = np.asarray(speeds, dtype="<f4")
    ttl_ms = int(min(max(ttl, 0.0), 65.535) * 1000)
    return struct.pack("<HHB", flags, ttl_ms, speeds.size) + speeds.tobytes()


def sequence_payload(speeds, rows, step: float, ttl: float, flags: int = 0) -> bytes:
    """A 0x03 payload: the speeds from arrival, then as many ``rows`` (k, n) as fit a frame."""
    speeds = np.asarray(speeds, dtype="<f4").reshape(-1)
    rows = np.asarray(rows, dtype="<f4").reshape(-1, speeds.size)
    fit = (MAX_LEN - 1 - 8) // (4 * speeds.size) - 1
    rows = rows[:max(0, min(fit, 255))]
    ttl_ms = int(min(max(ttl, 0.0), 65.535) * 1000)
    step_ms = int(round(min(max(step, 0.001), 65.535) * 1000))
    return (struct.pack("<HHBHB", flags, ttl_ms, speeds.size, step_ms, len(rows))
            + speeds.tobytes() + rows.tobytes())


def telemetry_payload(speeds, currents, stamp: float, flags: int = 0) -> bytes:
    speeds = np.asarray(speeds, dtype="<f4")
    currents = np.asarray(currents, dtype="<f4")
    return struct.pack("<HdB", flags, stamp, speeds.size) + speeds.tobytes() + currents.tobytes()


@dataclass(frozen=True)
class Frame:
    seq: int
    kind: int
    payload: bytes


def decode_sequence_payload(payload: bytes, wheels: int):
    """(speeds, ttl [s], flags, rows (k, n), step [s]) or ValueError."""
    if len(payload) < 8:
        raise ValueError("short sequence")
    flags, ttl_ms, n, step_ms, k = struct.unpack_from("<HHBHB", payload)
    if n != wheels or len(payload) != 8 + 4 * n * (1 + k):
        raise ValueError("wheel count")
    if step_ms == 0:
        raise ValueError("zero step")
    body = np.frombuffer(payload, dtype="<f4", count=n * (1 + k), offset=8).astype(float)
    if not np.all(np.isfinite(body)):
        raise ValueError("non-finite")
    return body[:n], ttl_ms / 1000.0, flags, body[n:].reshape(k, n), step_ms / 1000.0


def decode_setpoint_payload(payload: bytes, wheels: int):
    """(speeds, ttl [s], flags) or ValueError."""
    if len(payload) < 5:
        raise ValueError("short setpoint")
    flags, ttl_ms, n = struct.unpack_from("<HHB", payload)
    if n != wheels or len(payload) != 5 + 4 * n:
        raise ValueError("wheel count")
    speeds = np.frombuffer(payload, dtype="<f4", count=n, offset=5).astype(float)
    if not np.all(np.isfinite(speeds)):
        raise ValueError("non-finite")
    return speeds, ttl_ms / 1000.0, flags


def decode_telemetry_payload(payload: bytes, wheels: int):
    if len(payload) < 11:
        raise ValueError("short telemetry")
    flags, stamp, n = struct.unpack_from("<HdB", payload)
    if n != wheels or len(payload) != 11 + 8 * n:
        raise ValueError("wheel count")
    tail = np.frombuffer(payload, dtype="<f4", count=2 * n, offset=11).astype(float)
    if not (np.isfinite(stamp) and np.all(np.isfinite(tail[:n]))):
        raise ValueError("non-finite")
    return tail[:n], tail[n:], stamp, flags


class FrameParser:
    """Incremental frame reader with resynchronisation and counters."""

    @staticmethod
    def _valid_frame_after(buf: bytearray) -> int | None:
        i = buf.find(bytes([START]), 1)
        while i >= 0:
            if i + 2 <= len(buf):
                length = buf[i + 1]
                total = 1 + 3 + length + 2
                if 1 <= length <= MAX_LEN and i + total <= len(buf):
                    body = bytes(buf[i + 1:i + total - 2])
                    if struct.unpack_from("<H", buf, i + total - 2)[0] == crc16(body):
                        return i
            i = buf.find(bytes([START]), i + 1)
        return None

    def __init__(self, kinds=(TYPE_SETPOINT, TYPE_TELEMETRY)):
        self.kinds = set(kinds)
        self.buffer = bytearray()
        self.counts: Counter = Counter()

    def feed(self, data: bytes) -> list[Frame]:
        self.buffer += data
        frames = []
        buf = self.buffer
        while True:
            start = buf.find(bytes([START]))
            if start < 0:
                self.counts["skipped_bytes"] += len(buf)
                buf.clear()
                break
            if start:
                self.counts["skipped_bytes"] += start
                del buf[:start]
            if len(buf) < 2:
                break
            length = buf[1]
            if not 1 <= length <= MAX_LEN:
                self.counts["bad_length"] += 1
                del buf[:1]  # resynchronise one byte later
                continue
            total = 1 + 3 + length + 2  # start, len + seq, type + payload, crc
            if len(buf) < total:
                # incomplete: perhaps a corrupted length. If a complete valid frame starts
                # later in the buffer, the head cannot be a frame that ends after it: skip.
                later = self._valid_frame_after(buf)
                if later is None:
                    break
                self.counts["skipped_bytes"] += later
                self.counts["bad_length"] += 1
                del buf[:later]
                continue
            body = bytes(buf[1:total - 2])
            (crc,) = struct.unpack_from("<H", buf, total - 2)
            if crc != crc16(body):
                self.counts["bad_crc"] += 1
                del buf[:1]
                continue
            _, seq, kind = struct.unpack_from("<BHB", body)
            if kind not in self.kinds:
                self.counts["bad_type"] += 1
                del buf[:1]
                continue
            frames.append(Frame(seq, kind, body[4:]))
            self.counts["frames"] += 1
            del buf[:total]
        return frames


class FirmwareEmulator:
    """``omniwheel plant --serial DEV``: the robot's firmware on the far end of the link.

    Reads setpoint frames, applies only valid ones to the simulated wheels, stops them after
    :data:`DEVICE_TIMEOUT` without one, sends telemetry at 100 Hz. ``executed`` records every
    setpoint it acted on (seq, speeds) for tests."""

    def __init__(self, port, robot, preset: str = "realistic", seed: int = 0,
                 rate_factor: float = 1.0):
        from omniwheel.bridge.plant_node import PUBLISH_PERIOD, make_watchdog
        from omniwheel.plant.simulator import Plant

        self.port = port
        self.robot = robot
        self.n = robot.n_wheels
        self.plant = Plant(robot, preset, seed=seed)
        self.state = self.plant.initial_state()
        self.period = PUBLISH_PERIOD
        self.rate_factor = rate_factor
        self.watchdog = make_watchdog(robot, ttl_max=DEVICE_TIMEOUT)
        self.parser = FrameParser(kinds=(TYPE_SETPOINT, TYPE_SEQUENCE))
        self.counts: Counter = Counter()
        self.executed: list[tuple[int, np.ndarray]] = []
        self._seq = 0

    def _read(self) -> None:
        waiting = self.port.in_waiting
        if not waiting:
            return
        for frame in self.parser.feed(self.port.read(waiting)):
            rows, step = None, 0.0
            try:
                if frame.kind == TYPE_SEQUENCE:
                    speeds, ttl, flags, rows, step = decode_sequence_payload(frame.payload,
                                                                             self.n)
                else:
                    speeds, ttl, flags = decode_setpoint_payload(frame.payload, self.n)
            except ValueError:
                self.counts["bad_setpoint"] += 1
                continue
            # the device judges age by its own clock at arrival: the frame carries no stamp
            reason = self.watchdog.offer(self.state.t, speeds, ttl, seq=frame.seq,
                                         stop=bool(flags & 1), sequence=rows, step=step)
            if reason is not None:
                self.counts[reason] += 1
                continue
            self.executed.append((frame.seq, speeds.copy()))
            self.counts["setpoints"] += 1

    def step(self) -> None:
        self._read()
        command, engaged = self.watchdog.command(self.state.t, self.period)
        self.state = self.plant.step(self.state, command, self.period)
        flags = (1 if engaged else 0) | (2 if np.any(self.state.saturated) else 0)
        payload = telemetry_payload(self.state.measured_speed, self.state.current,
                                    self.state.t, flags)
        self.port.write(encode_frame(self._seq, TYPE_TELEMETRY, payload))
        self._seq += 1

    def run(self, stop: threading.Event) -> None:
        next_wall = time.monotonic()
        while not stop.is_set():
            self.step()
            next_wall += self.period / self.rate_factor
            delay = next_wall - time.monotonic()
            if delay > 0:
                stop.wait(delay)
            elif delay < -0.5:
                next_wall = time.monotonic()


class RobotBridge:
    """``omniwheel robot-bridge serial``: a robot behind a serial link, on Zenoh.

    Forwards valid Setpoint messages as setpoint frames; publishes State from telemetry:
    wheel speeds and currents as measured, body velocity from them by eq. 3's least-squares
    inverse, pose by integrating it (odometry) or, with ``external_pose``, the latest pose
    published on ``<prefix>/<id>/pose`` (motion capture: 3 x f64, x, y, phi)."""

    def __init__(self, session, port, robot, robot_id: str = "r1", prefix: str = "omniwheel",
                 external_pose: bool = False):
        from omniwheel.bridge.codec import DropCounter
        from omniwheel.bridge.net import Keys, publisher

        self.session = session
        self.port = port
        self.robot = robot
        self.n = robot.n_wheels
        self.keys = Keys(robot_id, prefix)
        self.K_pinv = np.linalg.pinv(robot.kinematic_matrix)
        self.parser = FrameParser(kinds=(TYPE_TELEMETRY,))
        self.counter = DropCounter()
        self.external_pose = external_pose
        self.pose = np.zeros(3)
        self._external = None
        self._last_stamp = None
        self._seq_out = 0
        self._seq_state = 0
        self._write_lock = threading.Lock()
        self._state_pub = publisher(session, self.keys.state, realtime=True)
        self._sub = session.declare_subscriber(self.keys.setpoint, self._on_setpoint)
        self._pose_sub = session.declare_subscriber(self.keys.pose, self._on_pose)
        self._token = session.liveliness().declare_token(self.keys.alive("robot"))

    def _on_setpoint(self, sample) -> None:
        from omniwheel.bridge.codec import CodecError, decode_setpoint
        from omniwheel.bridge.net import payload_bytes

        try:
            sp = decode_setpoint(payload_bytes(sample), self.n)
        except CodecError as err:
            self.counter.drop("setpoint", err.reason)
            return
        # the device has no stamp to judge: the bridge drops what its clock (the latest
        # telemetry stamp, the device's) says is too old or too far ahead, before it moves
        # a wheel; the device still clamps the ttl and times out on its own
        last, skew = self._last_stamp, self.robot.limits.clock_skew
        if not sp.stop and (last is None or abs(sp.stamp - last) > skew):
            self.counter.drop("setpoint", "no_clock" if last is None else
                              ("future" if sp.stamp > last else "stale"))
            return
        self.counter.accept("setpoint")
        speeds, rows = sp.wheel_speed, sp.sequence
        if rows is not None and len(rows) and last > sp.stamp:
            # frames carry no stamp, so the device times rows from arrival: drop the rows
            # already due by its clock
            due = np.vstack([speeds, rows])[min(int((last - sp.stamp) / sp.step + 1e-9),
                                                len(rows)):]
            speeds, rows = due[0], due[1:]
        self.send(speeds, sp.ttl, sp.flags, rows, sp.step)

    def _on_pose(self, sample) -> None:
        from omniwheel.bridge.net import payload_bytes

        data = payload_bytes(sample)
        if len(data) != 24:
            self.counter.drop("pose", "length")
            return
        pose = np.frombuffer(data, dtype="<f8")
        if not np.all(np.isfinite(pose)):
            self.counter.drop("pose", "non_finite")
            return
        self.counter.accept("pose")
        self._external = pose.copy()

    def send(self, speeds, ttl: float, flags: int = 0, sequence=None, step: float = 0.0) -> None:
        if sequence is not None and len(sequence):
            frame = encode_frame(self._seq_out, TYPE_SEQUENCE,
                                 sequence_payload(speeds, sequence, step, ttl, flags))
        else:
            frame = encode_frame(self._seq_out, TYPE_SETPOINT,
                                 setpoint_payload(speeds, ttl, flags))
        self._seq_out += 1
        with self._write_lock:
            self.port.write(frame)

    def poll(self) -> int:
        """Read what arrived; publish a State per telemetry frame. Returns the count."""
        from omniwheel.bridge.codec import State, encode_state

        waiting = self.port.in_waiting
        if not waiting:
            return 0
        count = 0
        for frame in self.parser.feed(self.port.read(waiting)):
            try:
                speeds, currents, stamp, flags = decode_telemetry_payload(frame.payload, self.n)
            except ValueError:
                self.counter.drop("telemetry", "payload")
                continue
            xi = self.K_pinv @ speeds
            if self._last_stamp is not None and stamp > self._last_stamp:
                dt = stamp - self._last_stamp
                phi = self.pose[2] + 0.5 * dt * xi[2]
                self.pose = self.pose + dt * np.r_[to_world(phi, xi[0:2]), xi[2]]
            self._last_stamp = stamp
            pose = self._external if (self.external_pose and self._external is not None) \
                else self.pose
            self._state_pub.put(encode_state(State(pose, xi, speeds, currents, stamp,
                                                   self._seq_state, flags)))
            self._seq_state += 1
            count += 1
        return count

    def run(self, stop: threading.Event) -> None:
        while not stop.is_set():
            if not self.poll():
                stop.wait(0.002)

    def close(self) -> None:
        """Stop the wheels, then leave."""
        try:
            self.send(np.zeros(self.n), 0.0, 1)
        except Exception:
            pass
        for entity in (self._token, self._sub, self._pose_sub, self._state_pub):
            try:
                entity.undeclare()
            except Exception:
                pass
