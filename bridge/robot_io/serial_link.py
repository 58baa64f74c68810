"""The host side of the serial link: a real robot's motor controller on Zenoh
(``omniwheel robot-bridge serial``). Frames: :mod:`omniwheel.bridge.robot_io.serial_frames`; the device
side: :mod:`omniwheel.bridge.robot_io.firmware`."""

from __future__ import annotations

import logging
import threading

import numpy as np

from omniwheel.bridge.robot_io.serial_frames import (TYPE_SEQUENCE, TYPE_SETPOINT, TYPE_TELEMETRY,
                                            FrameParser, decode_telemetry_payload, encode_frame,
                                            sequence_payload, setpoint_payload)
from omniwheel.plant.model import to_world

__all__ = ["RobotBridge"]

log = logging.getLogger(__name__)


class RobotBridge:
    """``omniwheel robot-bridge serial``: a robot behind a serial link, on Zenoh.

    Forwards valid Setpoint messages as setpoint frames; publishes State from telemetry:
    wheel speeds and currents as measured, body velocity from them by eq. 3's least-squares
    inverse, pose by integrating it (odometry) or, with ``external_pose``, the latest pose
    published on ``<prefix>/<id>/pose`` (motion capture: 3 x f64, x, y, phi)."""

    def __init__(self, session, port, robot, robot_id: str = "r1", prefix: str = "omniwheel",
                 external_pose: bool = False):
        from omniwheel.bridge.wire.codec import DropCounter
        from omniwheel.bridge.transport.net import Keys, publisher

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
        self._external: np.ndarray | None = None
        self._last_stamp: float | None = None
        self._seq_out = 0
        self._seq_state = 0
        self._write_lock = threading.Lock()
        self._state_pub = publisher(session, self.keys.state, realtime=True)
        self._sub = session.declare_subscriber(self.keys.setpoint, self._on_setpoint)
        self._pose_sub = session.declare_subscriber(self.keys.pose, self._on_pose)
        self._token = session.liveliness().declare_token(self.keys.alive("robot"))

    def _on_setpoint(self, sample) -> None:
        from omniwheel.bridge.wire.codec import CodecError, decode_setpoint
        from omniwheel.bridge.transport.net import payload_bytes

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
        if rows is not None and len(rows) and last is not None and last > sp.stamp:
            # frames carry no stamp, so the device times rows from arrival: drop the rows
            # already due by its clock
            due = np.vstack([speeds, rows])[min(int((last - sp.stamp) / sp.step + 1e-9),
                                                len(rows)):]
            speeds, rows = due[0], due[1:]
        self.send(speeds, sp.ttl, sp.flags, rows, sp.step)

    def _on_pose(self, sample) -> None:
        from omniwheel.bridge.transport.net import payload_bytes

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
        """One setpoint (with a sequence, a sequence frame) to the controller."""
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
        from omniwheel.bridge.wire.codec import State, encode_state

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
        """Poll the port until ``stop`` is set."""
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
