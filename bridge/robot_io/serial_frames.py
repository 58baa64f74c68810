"""The frames of the serial link to a real robot's motor controller (docs/serial.md).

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
and a good frame after it is found again; every outcome is counted. The device side
is :mod:`omniwheel.bridge.robot_io.firmware`, the host side :mod:`omniwheel.bridge.robot_io.serial_link`.
"""

from __future__ import annotations

import struct
from collections import Counter
from dataclasses import dataclass

import numpy as np

__all__ = ["DEVICE_TIMEOUT", "Frame", "FrameParser", "MAX_LEN", "START", "TYPE_SEQUENCE",
           "TYPE_SETPOINT", "TYPE_TELEMETRY", "crc16", "decode_sequence_payload",
           "decode_setpoint_payload", "decode_telemetry_payload", "encode_frame",
           "sequence_payload", "setpoint_payload", "telemetry_payload"]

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
    """One frame: start byte, length, sequence, type, payload, CRC (docs/serial.md)."""
    if len(payload) + 1 > MAX_LEN:
        raise ValueError(f"payload of {len(payload)} bytes is too long")
    body = struct.pack("<BHB", len(payload) + 1, seq & 0xFFFF, kind) + payload
    return bytes([START]) + body + struct.pack("<H", crc16(body))


def setpoint_payload(speeds, ttl: float, flags: int = 0) -> bytes:
    """A setpoint frame's payload: flags, ttl [ms], the wheel speeds."""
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
    """A telemetry frame's payload: flags, the robot's clock, wheel speeds and currents."""
    speeds = np.asarray(speeds, dtype="<f4")
    currents = np.asarray(currents, dtype="<f4")
    return struct.pack("<HdB", flags, stamp, speeds.size) + speeds.tobytes() + currents.tobytes()


@dataclass(frozen=True)
class Frame:
    """One decoded frame: its sequence number, type and payload."""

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
    """Flags, stamp, wheel speeds and currents of a telemetry payload; ValueError when
    malformed."""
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
        """The complete frames in the bytes received so far (the rest kept; bad ones counted
        and skipped)."""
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
