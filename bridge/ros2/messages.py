"""omniwheel's messages as ROS 2 messages, and back, through ``rosbags`` (its typestore of the
ROS 2 distributions' message definitions, its CDR and its REP 2011 type hashes).

Frames (REP 105): ``<id>/odom`` (the world frame of the robot's pose) and ``<id>/base_link``
(the body: x forward along v1, y to the left along v2, z up). Units are SI, as on omniwheel's
own wire.
"""

from __future__ import annotations

import math
import operator
import struct
import threading
from dataclasses import dataclass
from functools import cached_property, partial

import numpy as np
from omniwheel.plant.errors import OmniwheelError

__all__ = ["CommandError", "Ros2Types", "StateStreams", "Template", "TYPES"]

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
    """(sec, nanosec) of ``t`` [s], nanoseconds rounded (6.9999999999 is 7 s, 0 ns)."""
    sec, nsec = divmod(round(t * 1e9), 1_000_000_000)
    return int(sec), int(nsec)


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
        return self._header(*_stamp(t), frame)

    def _header(self, sec: int, nsec: int, frame: str):
        return self._t("std_msgs/msg/Header")(
            stamp=self._t("builtin_interfaces/msg/Time")(sec=sec, nanosec=nsec), frame_id=frame)

    def _vector(self, x=0.0, y=0.0, z=0.0):
        return self._t("geometry_msgs/msg/Vector3")(x=float(x), y=float(y), z=float(z))

    def _rotation(self, qz: float, qw: float):
        """The quaternion of a turn about z (``qz``, ``qw``: sin and cos of half of it)."""
        return self._t("geometry_msgs/msg/Quaternion")(x=0.0, y=0.0, z=qz, w=qw)

    def _planar(self, x: float, y: float, qz: float, qw: float):
        return self._t("geometry_msgs/msg/Pose")(
            position=self._t("geometry_msgs/msg/Point")(x=x, y=y, z=0.0),
            orientation=self._rotation(qz, qw))

    def pose(self, x: float, y: float, phi: float):
        """A geometry_msgs/Pose in the plane."""
        phi = float(phi)
        return self._planar(float(x), float(y), math.sin(phi / 2), math.cos(phi / 2))

    # The State's three messages, each from its numbers: ``*_values(state)`` gives them in
    # the order the builder takes them, so that a Template (below) encodes the same message

    @staticmethod
    def odometry_values(stamp: float, pose, velocity) -> tuple:
        """(sec, nanosec, x, y, qz, qw, v1, v2, omega) of a State's odometry."""
        x, y, phi = map(float, pose)
        v1, v2, omega = map(float, velocity)
        return (*_stamp(stamp), x, y, math.sin(phi / 2), math.cos(phi / 2), v1, v2, omega)

    def odometry_of(self, odom: str, base: str, sec, nsec, x, y, qz, qw, v1, v2, omega):
        """nav_msgs/Odometry: the pose in ``odom``, the twist in the body frame (``base``).
        Covariances are unknown (zero: nothing here measures them)."""
        t = self._t
        return t("nav_msgs/msg/Odometry")(
            header=self._header(sec, nsec, odom), child_frame_id=base,
            pose=t("geometry_msgs/msg/PoseWithCovariance")(pose=self._planar(x, y, qz, qw),
                                                           covariance=_ZEROS36),
            twist=t("geometry_msgs/msg/TwistWithCovariance")(
                twist=t("geometry_msgs/msg/Twist")(linear=self._vector(v1, v2),
                                                   angular=self._vector(z=omega)),
                covariance=_ZEROS36))

    def odometry(self, state, odom: str, base: str):
        """nav_msgs/Odometry of a State (:meth:`odometry_of`)."""
        return self.odometry_of(odom, base, *self.odometry_values(state.stamp, state.pose,
                                                                  state.velocity))

    @staticmethod
    def transform_values(stamp: float, pose) -> tuple:
        """(sec, nanosec, x, y, qz, qw) of a State's transform: its odometry's first six."""
        return Ros2Types.odometry_values(stamp, pose, (0.0, 0.0, 0.0))[:6]

    def transform_of(self, odom: str, base: str, sec, nsec, x, y, qz, qw):
        """tf2_msgs/TFMessage with the one transform ``odom`` -> ``base``."""
        t = self._t
        stamped = t("geometry_msgs/msg/TransformStamped")(
            header=self._header(sec, nsec, odom), child_frame_id=base,
            transform=t("geometry_msgs/msg/Transform")(
                translation=self._vector(x, y),
                rotation=self._rotation(qz, qw)))
        return t("tf2_msgs/msg/TFMessage")(transforms=[stamped])

    def transform(self, state, odom: str, base: str):
        """tf2_msgs/TFMessage of a State (:meth:`transform_of`)."""
        return self.transform_of(odom, base, *self.transform_values(state.stamp, state.pose))

    @staticmethod
    def joint_values(stamp: float, angles, speeds, currents, torque_per_amp) -> tuple:
        """(sec, nanosec, angles..., speeds..., torques...) of a State's joint states: angle
        [rad] (``angles``, integrated from the speeds), speed [rad/s], torque [N m] from the
        measured current (NaN where none is) and each wheel's torque per ampere [N m/A] (one
        for all, or a tuple of one per wheel)."""
        per_amp = torque_per_amp if isinstance(torque_per_amp, tuple) \
            else (torque_per_amp,) * len(currents)
        return (*_stamp(stamp), *map(float, angles), *map(float, speeds),
                *(float(k) * float(c) for k, c in zip(per_amp, currents)))

    def joint_state_of(self, names, sec, nsec, *values):
        """sensor_msgs/JointState of the wheels ``names``: ``values`` their angles, speeds,
        torques."""
        n = len(names)
        v = np.array(values, float)
        return self._t("sensor_msgs/msg/JointState")(
            header=self._header(sec, nsec, ""), name=list(names), position=v[:n],
            velocity=v[n:2 * n], effort=v[2 * n:3 * n])

    def joint_state(self, state, names, angles, torque_per_amp):
        """sensor_msgs/JointState of a State (:meth:`joint_state_of`)."""
        return self.joint_state_of(names, *self.joint_values(
            state.stamp, angles, state.wheel_speed, state.wheel_current, torque_per_amp))

    def path(self, times, poses, odom: str):
        """nav_msgs/Path of a plan's poses (k, 3), each stamped with its robot time
        (``times``: k of them, or one for all); the header has the first."""
        stamped = self._t("geometry_msgs/msg/PoseStamped")
        times = np.broadcast_to(np.asarray(times, float), (len(poses),))
        return self._t("nav_msgs/msg/Path")(
            header=self.header(float(times[0]) if len(times) else 0.0, odom),
            poses=[stamped(header=self.header(float(t), odom), pose=self.pose(*p))
                   for t, p in zip(times, poses)])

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


# ---------------------------------------------------------------------- encoding fast


def _sentinel(kind: str, i: int):
    """The ``i``-th placeholder of a number of struct ``kind``: bit patterns a message's
    own bytes do not hold (checked)."""
    if kind == "d":
        return struct.unpack("<d", struct.pack("<Q", 0x7A3C_5E00_0000_005A + (i << 12)))[0]
    return 0x5EED_0000 + i


class Template:
    """rosbags' CDR of one message, its numbers left as holes: for a stream whose messages
    differ in numbers only (one robot's odometry: its frames and wheel count fixed), a
    message is a copy of the bytes with its numbers written in: 3 us, where rosbags'
    serializer takes 10 to 20 (BENCHMARKS.md). ``build(*values)`` makes the message from its
    numbers, ``kinds`` their struct codes (``d`` float64, ``i`` int32, ``I`` uint32). Where
    each number lies is found by encoding placeholders, so the layout is rosbags' alone."""

    def __init__(self, types: "Ros2Types", type_name: str, build, kinds: str):
        self.type_name, self.kinds = type_name, kinds
        placeholders = [_sentinel(k, i) for i, k in enumerate(kinds)]
        raw = types.encode(build(*placeholders), type_name)
        holes = []
        for i, (kind, value) in enumerate(zip(kinds, placeholders)):
            mark = struct.pack("<" + kind, value)
            at = raw.find(mark)
            if at < 0 or raw.find(mark, at + 1) >= 0:
                raise ValueError(f"{type_name}: number {i} is not in its CDR once")
            holes.append((at, kind, i))
        holes.sort()
        self._in_order = operator.itemgetter(*[i for _, _, i in holes])
        # runs of adjacent holes: one pack_into each, on a slice of the numbers in order
        runs: list[list] = []
        for k, (at, kind, _) in enumerate(holes):
            if runs and runs[-1][0] + struct.calcsize("<" + runs[-1][1]) == at:
                runs[-1][1] += kind
            else:
                runs.append([at, kind, k])
        self._runs = [(at, struct.Struct("<" + kinds).pack_into, k, k + len(kinds))
                      for at, kinds, k in runs]
        self._raw = raw

    def encode(self, *values) -> bytes:
        """The message of these numbers, in ``build``'s order."""
        buf = bytearray(self._raw)
        ordered = self._in_order(values)
        for at, pack_into, first, end in self._runs:
            pack_into(buf, at, *ordered[first:end])
        return bytes(buf)


class StateStreams:
    """A robot's States as its three ROS 2 streams, CDR-encoded: ``/<id>/odom``, ``/tf``
    (``<id>/odom`` -> ``<id>/base_link``) and ``/<id>/joint_states`` (the robot file's wheel
    names; angles integrated from consecutive States' speeds). Shared by the ros2 process
    and ``record --ros2``. Thread-safe."""

    NAMES = ("odom", "tf", "joint_states")

    def __init__(self, types: Ros2Types, robot, robot_id: str):
        from omniwheel.plant.motor import torque_per_amp

        self.types = types
        self.frames = odom, base = (f"{robot_id}/odom", f"{robot_id}/base_link")
        self.names = [w.name for w in robot.wheels]
        self.torque_per_amp = tuple(float(k) for k in torque_per_amp(robot.motor_parameters))
        n = len(self.names)
        self._templates = {
            "odom": Template(types, TYPES["odom"], partial(types.odometry_of, odom, base),
                             "iI" + "d" * 7),
            "tf": Template(types, TYPES["tf"], partial(types.transform_of, odom, base),
                           "iI" + "d" * 4),
            "joint_states": Template(types, TYPES["joint_states"],
                                     partial(types.joint_state_of, self.names),
                                     "iI" + "d" * 3 * n)}
        self._lock = threading.Lock()
        self._angles = [0.0] * n
        self._last_stamp: float | None = None

    def angles(self, stamp: float, speeds) -> list[float]:
        """The wheel angles [rad] at ``stamp``: the State's ``speeds`` integrated since the
        previous State (a gap of a second or more, or a stamp not after it, adds nothing)."""
        with self._lock:
            last, self._last_stamp = self._last_stamp, stamp
            if last is not None and 0 < stamp - last < 1.0:
                dt = stamp - last
                self._angles = [a + dt * float(w) for a, w in zip(self._angles, speeds)]
            return self._angles

    def encode(self, state) -> dict[str, bytes]:
        """The three messages of a State, by stream name."""
        return self.encode_numbers(state.stamp, state.pose, state.velocity, state.wheel_speed,
                                   state.wheel_current)

    def encode_numbers(self, stamp: float, pose, velocity, speeds, currents) -> dict[str, bytes]:
        """The three messages of a State given as its numbers (``codec.state_numbers``)."""
        t = self._templates
        odometry = self.types.odometry_values(stamp, pose, velocity)
        return {"odom": t["odom"].encode(*odometry),
                "tf": t["tf"].encode(*odometry[:6]),
                "joint_states": t["joint_states"].encode(*self.types.joint_values(
                    stamp, self.angles(stamp, speeds), speeds, currents, self.torque_per_amp))}
