"""omniwheel's messages as ROS 2 messages, and back, through ``rosbags`` (its typestore of the
ROS 2 distributions' message definitions, its CDR and its REP 2011 type hashes).

Frames (REP 105): ``<id>/odom`` (the world frame of the robot's pose) and ``<id>/base_link``
(the body: x forward along v1, y to the left along v2, z up). Units are SI, as on omniwheel's
own wire.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from functools import cached_property

import numpy as np
from omniwheel.plant.errors import OmniwheelError

__all__ = ["CommandError", "Ros2Types", "TYPES"]

#: the message types the ros2 process speaks, by role
TYPES = {"odom": "nav_msgs/msg/Odometry", "tf": "tf2_msgs/msg/TFMessage",
         "joint_states": "sensor_msgs/msg/JointState", "plan": "nav_msgs/msg/Path",
         "status": "diagnostic_msgs/msg/DiagnosticStatus",
         "cmd_vel": "geometry_msgs/msg/TwistStamped", "cmd_vel_twist": "geometry_msgs/msg/Twist",
         "goal_pose": "geometry_msgs/msg/PoseStamped"}
HUMBLE_HASH = "TypeHashNotSupported"  # what Humble's rmw_zenoh writes in place of a hash
_ZEROS36 = np.zeros(36)  # a covariance nothing here measures
MAX_COMMAND_BYTES = 1024  # a Twist(Stamped) is under 100 bytes: anything larger is not one


class CommandError(OmniwheelError, ValueError):
    """A command from ROS 2 that does not move the robot: the reason, in a few words (up to
    a colon or a parenthesis: the counter's stable tag; the detail after it)."""

    @property
    def tag(self) -> str:
        """The reason without its detail, for counters."""
        return str(self).split(":")[0].split(" (")[0]


def _stamp(t: float) -> tuple[int, int]:
    sec = math.floor(t)
    return int(sec), int(round((t - sec) * 1e9)) % 1_000_000_000


@dataclass(frozen=True)
class Ros2Types:
    """The message types of ROS 2 distribution ``distro`` (``jazzy``, ``kilted``,
    ``humble``): their hashes, and omniwheel's messages converted to and from them."""

    distro: str = "jazzy"

    @cached_property
    def store(self):
        """The rosbags typestore of the distribution."""
        from rosbags.typesys import Stores, get_typestore

        try:
            return get_typestore(getattr(Stores, f"ROS2_{self.distro.upper()}"))
        except AttributeError:
            raise ValueError(f"unknown ROS 2 distribution {self.distro!r} (jazzy, kilted, "
                             "humble)") from None

    def hash(self, type_name: str) -> str:
        """The type hash its keys and tokens carry (Humble: none)."""
        if self.distro == "humble":
            return HUMBLE_HASH
        return self.store.hash_rihs01(type_name)

    def encode(self, msg, type_name: str) -> bytes:
        """CDR (little-endian, with its encapsulation header)."""
        return bytes(self.store.serialize_cdr(msg, type_name, little_endian=True))

    def fixed_encoder(self, type_name: str):
        """A faster :meth:`encode` for a stream whose messages keep one size (the odometry,
        TF and joint states of one robot: fixed frame names, wheel count): rosbags' own
        serializer into a buffer sized on the first message, without its sizing pass each
        time; a message of another size is encoded by :meth:`encode`."""
        msgdef = self.store.get_msgdef(type_name)
        buffer: list[bytearray] = []

        def encode(msg) -> bytes:
            if not buffer:
                buffer.append(bytearray(4 + msgdef.getsize_cdr(0, msg, self.store)))
                buffer[0][:4] = b"\x00\x01\x00\x00"  # CDR little-endian
            raw = buffer[0]
            try:
                end = msgdef.serialize_cdr_le(memoryview(raw)[4:], 0, msg, self.store)
            except (IndexError, ValueError, struct.error):
                end = -1
            return bytes(raw) if end + 4 == len(raw) else self.encode(msg, type_name)
        return encode

    def decode(self, data: bytes, type_name: str):
        """The message of CDR ``data``; CommandError when it is not one."""
        if len(data) > MAX_COMMAND_BYTES:
            raise CommandError(f"too large: {len(data)} bytes, no {type_name}")
        try:
            return self.store.deserialize_cdr(bytes(data), type_name)
        except Exception as exc:  # noqa: BLE001 (rosbags raises what the bytes make it)
            raise CommandError(f"not a {type_name} ({type(exc).__name__})") from None

    # ------------------------------------------------------------------ to ROS 2

    def _t(self, name: str):
        return self.store.types[name]

    def header(self, t: float, frame: str):
        """A std_msgs/Header at robot time ``t`` [s] in ``frame``."""
        sec, nsec = _stamp(t)
        return self._t("std_msgs/msg/Header")(
            stamp=self._t("builtin_interfaces/msg/Time")(sec=sec, nanosec=nsec), frame_id=frame)

    def _vector(self, x=0.0, y=0.0, z=0.0):
        return self._t("geometry_msgs/msg/Vector3")(x=float(x), y=float(y), z=float(z))

    def _quaternion(self, phi: float):
        return self._t("geometry_msgs/msg/Quaternion")(x=0.0, y=0.0, z=math.sin(phi / 2),
                                                        w=math.cos(phi / 2))

    def pose(self, x: float, y: float, phi: float):
        """A geometry_msgs/Pose in the plane."""
        return self._t("geometry_msgs/msg/Pose")(
            position=self._t("geometry_msgs/msg/Point")(x=float(x), y=float(y), z=0.0),
            orientation=self._quaternion(float(phi)))

    def odometry(self, state, odom: str, base: str, header=None):
        """nav_msgs/Odometry of a State: the pose in ``odom``, the twist in the body frame
        (``base``). Covariances are unknown (zero: nothing here measures them). ``header``:
        the State's, made once for all its messages."""
        zeros = _ZEROS36
        v1, v2, omega = (float(v) for v in state.velocity)
        return self._t("nav_msgs/msg/Odometry")(
            header=header or self.header(state.stamp, odom), child_frame_id=base,
            pose=self._t("geometry_msgs/msg/PoseWithCovariance")(
                pose=self.pose(*state.pose), covariance=zeros),
            twist=self._t("geometry_msgs/msg/TwistWithCovariance")(
                twist=self._t("geometry_msgs/msg/Twist")(linear=self._vector(v1, v2),
                                                         angular=self._vector(z=omega)),
                covariance=zeros))

    def transform(self, state, odom: str, base: str, header=None):
        """tf2_msgs/TFMessage with the one transform ``odom`` -> ``base`` of a State."""
        x, y, phi = (float(v) for v in state.pose)
        stamped = self._t("geometry_msgs/msg/TransformStamped")(
            header=header or self.header(state.stamp, odom), child_frame_id=base,
            transform=self._t("geometry_msgs/msg/Transform")(
                translation=self._vector(x, y), rotation=self._quaternion(phi)))
        return self._t("tf2_msgs/msg/TFMessage")(transforms=[stamped])

    def joint_state(self, state, names, angles, torque_per_amp: float):
        """sensor_msgs/JointState of the wheels: angle [rad] (integrated from their speeds),
        speed [rad/s], torque [N m] from the measured current (NaN where none is)."""
        current = np.asarray(state.wheel_current, float)
        return self._t("sensor_msgs/msg/JointState")(
            header=self.header(state.stamp, ""), name=list(names),
            position=np.asarray(angles, float), velocity=np.asarray(state.wheel_speed, float),
            effort=torque_per_amp * current)

    def path(self, t0: float, poses, odom: str):
        """nav_msgs/Path of a plan's poses (k, 3) starting at robot time ``t0``."""
        stamped = self._t("geometry_msgs/msg/PoseStamped")
        return self._t("nav_msgs/msg/Path")(
            header=self.header(t0, odom),
            poses=[stamped(header=self.header(t0, odom), pose=self.pose(*p)) for p in poses])

    def status(self, doc: dict, robot: str):
        """diagnostic_msgs/DiagnosticStatus of a TrackStatus: level OK while tracking and
        when done, WARN degraded, ERROR aborted; every field of the status as a key/value."""
        kv = self._t("diagnostic_msgs/msg/KeyValue")
        level = {"aborted": 2, "degraded": 1}.get(str(doc.get("state")), 0)
        return self._t("diagnostic_msgs/msg/DiagnosticStatus")(
            level=level, name=f"omniwheel/{robot}/run",
            message=f"{doc.get('state')}" + (f": {doc['reason']}" if doc.get("reason") else ""),
            hardware_id=robot, values=[kv(key=str(k), value=str(v)) for k, v in doc.items()])

    # ------------------------------------------------------------------ from ROS 2

    def body_twist(self, data: bytes, stamped: bool) -> np.ndarray:
        """(v1, v2, omega) of a Twist or TwistStamped command; CommandError when it is none
        or not finite."""
        name = TYPES["cmd_vel" if stamped else "cmd_vel_twist"]
        msg = self.decode(data, name)
        twist = msg.twist if stamped else msg
        v = np.array([twist.linear.x, twist.linear.y, twist.angular.z], float)
        if not np.all(np.isfinite(v)):
            raise CommandError("a twist that is not finite")
        return v

    def goal(self, data: bytes, frame: str) -> tuple[float, float, float]:
        """(x, y, phi) of a PoseStamped goal in ``frame`` (or with no frame); CommandError
        otherwise."""
        msg = self.decode(data, TYPES["goal_pose"])
        if msg.header.frame_id not in ("", frame):
            raise CommandError(f"frame: a goal in {msg.header.frame_id!r}, not {frame!r}")
        p, q = msg.pose.position, msg.pose.orientation
        values = np.array([p.x, p.y, q.x, q.y, q.z, q.w], float)
        if not np.all(np.isfinite(values)) or np.abs(values[:2]).max() > 1e3:
            raise CommandError("a goal that is not a finite pose within 1 km")
        phi = math.atan2(2 * (q.w * q.z + q.x * q.y), 1 - 2 * (q.y ** 2 + q.z ** 2))
        return float(p.x), float(p.y), phi
