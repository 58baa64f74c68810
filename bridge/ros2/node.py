"""``omniwheel ros2 --id r1``: robot r1 as the ROS 2 node ``/r1/omniwheel``, on the router.

It speaks rmw_zenoh's wire format (``bridge.ros2.graph``) on the deployment's own router, so
a ROS 2 node with ``RMW_IMPLEMENTATION=rmw_zenoh_cpp`` connected to it sees the robot with no
bridge in between (docs/ros2.md):

* publishes ``/r1/odom`` (nav_msgs/Odometry) and ``/tf`` (tf2_msgs/TFMessage, ``r1/odom`` ->
  ``r1/base_link``) and ``/r1/joint_states`` (sensor_msgs/JointState) for every State, and
  ``/r1/omniwheel/status`` (diagnostic_msgs/DiagnosticStatus) for every TrackStatus;
* publishes ``/r1/plan`` (nav_msgs/Path) of every run, whoever started it (asked of the MPC
  when a status names a new run; transient local: a late subscriber gets the last one);
* subscribes ``/r1/goal_pose`` (geometry_msgs/PoseStamped, RViz's 2D Goal Pose): plans a
  pose task from where the robot stands and tracks it, as ``omniwheel track`` would (the
  run is this node's: it ends if the node goes); a new goal cancels the previous run first;
* subscribes ``/r1/cmd_vel`` (geometry_msgs/TwistStamped, or Twist with ``--cmd-vel
  twist``): a body twist, clipped to the robot's wheel speed limit through its kinematic
  matrix, sent as a Setpoint whose ttl is ``cmd_vel_timeout`` (0.5 s): the robot's own
  watchdog stops the wheels when the commands stop. Refused (counted, logged) while the
  MPC runs a track, or when malformed, not finite, stale or from before the robot's clock
  is known.

Nothing a ROS 2 message claims is trusted beyond what this process checks: its size, that it
decodes, that its numbers are finite; the wheels' limits are the robot file's.
"""

from __future__ import annotations

import json
import logging
import math
import queue
import threading
import time
import uuid
from typing import Any, Callable

import numpy as np
import zenoh
from zenoh.ext import CacheConfig, MissDetectionConfig, declare_advanced_publisher
from omniwheel.bridge.ros2.graph import (
    BEST_EFFORT,
    TRANSIENT_LOCAL,
    Attachment,
    Endpoint,
    Graph,
    Qos,
)
from omniwheel.bridge.ros2.messages import TYPES, CommandError, Ros2Types, StateStreams
from omniwheel.bridge.transport.net import Keys, payload_bytes, reply_json
from omniwheel.bridge.wire.codec import CodecError, encode_setpoint, state_numbers
from omniwheel.plant.robot import Robot
from omniwheel.plant.watchdog import Setpoint

__all__ = ["CMD_VEL_TIMEOUT", "Ros2Node"]

log = logging.getLogger(__name__)

#: s a cmd_vel command holds the wheels (the setpoint's ttl), as ros2_control's
#: omni_wheel_drive_controller's ``cmd_vel_timeout``
CMD_VEL_TIMEOUT = 0.5
_ACTIVE = ("tracking",)  # run states during which cmd_vel is refused
ABSURD = 10.0  # a twist asking more than this many times the wheel speed limit is refused
PLAN_WAIT = 5.0  # s to wait for the MPC's answer with a run's path


class Ros2Node:
    """Robot ``robot_id`` of a deployment, presented as the ROS 2 node ``/<id>/omniwheel``."""

    def __init__(self, session: zenoh.Session, robot: Robot, robot_id: str = "r1",
                 prefix: str = "omniwheel", domain: int = 0, distro: str = "jazzy",
                 stamped: bool = True, cmd_vel_timeout: float = CMD_VEL_TIMEOUT):
        self.session, self.robot = session, robot
        self.keys = Keys(robot_id, prefix)
        self.types = Ros2Types(distro)
        self.graph = Graph(str(session.zid()), f"/{robot_id}", "omniwheel", domain)
        self.stamped, self.cmd_vel_timeout = stamped, cmd_vel_timeout
        self.streams = StateStreams(self.types, robot, robot_id)
        self.frames = self.streams.frames
        self._lock = threading.Lock()
        self._last_state: tuple[float, float] | None = None  # (robot stamp, monotonic)
        self._phi = 0.0  # the robot's heading in the latest State (goals turn the short way)
        self._run_state: str | None = None
        self._seq: dict[str, int] = {}
        self.stats: dict[str, Any] = {"published": {}, "cmd_vel": {"accepted": 0},
                                      "goals": {"accepted": 0, "started": 0, "failed": {}},
                                      "dropped": {}}
        ours = {
            "odom": Endpoint("MP", f"/{robot_id}/odom", TYPES["odom"],
                             self.types.hash(TYPES["odom"])),
            "tf": Endpoint("MP", "/tf", TYPES["tf"], self.types.hash(TYPES["tf"]),
                           Qos(depth=100)),
            "joint_states": Endpoint("MP", f"/{robot_id}/joint_states", TYPES["joint_states"],
                                     self.types.hash(TYPES["joint_states"])),
            "status": Endpoint("MP", f"/{robot_id}/omniwheel/status", TYPES["status"],
                               self.types.hash(TYPES["status"])),
            # transient local: a late RViz still gets the run's path
            "plan": Endpoint("MP", f"/{robot_id}/plan", TYPES["plan"],
                             self.types.hash(TYPES["plan"]),
                             Qos(durability=TRANSIENT_LOCAL, depth=1)),
        }
        command = TYPES["cmd_vel" if stamped else "cmd_vel_twist"]
        self.cmd_vel = Endpoint("MS", f"/{robot_id}/cmd_vel", command,
                                self.types.hash(command), Qos(reliability=BEST_EFFORT))
        self.goal_pose = Endpoint("MS", f"/{robot_id}/goal_pose", TYPES["goal_pose"],
                                  self.types.hash(TYPES["goal_pose"]), Qos(depth=1))
        self.endpoints = ours
        # rosbags builds a type's serializer at its first message: here, not in a run
        self.types.encode(self.types.status({"state": "tracking"}, robot_id), TYPES["status"])
        self.types.encode(self.types.path([0.0, 0.1], np.zeros((2, 3)), self.frames[0]),
                          TYPES["plan"])
        self._declare_graph(session, ours)
        # the runs this node starts belong to it: the MPC ends them when this token goes
        self.owner = self.keys.client(f"ros2-{uuid.uuid4().hex[:12]}")
        self._tokens.append(session.liveliness().declare_token(self.owner))
        self._goals: queue.Queue = queue.Queue(maxsize=1)  # the latest goal only
        self._goal_lock = threading.Lock()
        self._run: str | None = None
        self._stop = threading.Event()
        self._goal_worker = threading.Thread(target=self._pursue_goals, name="ros2-goals",
                                             daemon=True)
        self._goal_worker.start()
        self._plan_runs: queue.Queue = queue.Queue(maxsize=4)  # runs whose path to publish
        self._asked_run: str | None = None
        self._plan_worker = threading.Thread(target=self._publish_plans, name="ros2-plans",
                                             daemon=True)
        self._plan_worker.start()
        self._setpoints = session.declare_publisher(self.keys.setpoint)
        self._subs = [
            session.declare_subscriber(self.keys.state, self._on_state),
            session.declare_subscriber(self.keys.status, self._on_status),
            session.declare_subscriber(self.graph.any_hash_key(self.cmd_vel), self._on_cmd_vel),
            session.declare_subscriber(self.graph.any_hash_key(self.goal_pose), self._on_goal),
        ]
        self._stats_q = session.declare_queryable(self.keys.stats("ros2"), self._on_stats)
        self._token = session.liveliness().declare_token(self.keys.alive("ros2"))

    def _declare_graph(self, session, ours: dict[str, Endpoint]) -> None:
        """The node's token, a publisher and a token per published topic (the plan's an
        advanced publisher, with its history queryable), the subscriptions' tokens."""
        self._tokens = [session.liveliness().declare_token(self.graph.node_token())]
        self._publishers: dict[str, tuple[Any, Callable[[int, int], bytes], Endpoint]] = {}
        for k, (name, ep) in enumerate(ours.items(), start=1):
            token = self.graph.endpoint_token(k, ep)
            self._tokens.append(session.liveliness().declare_token(token))
            key = self.graph.data_key(ep)
            publisher = session.declare_publisher(key) if name != "plan" else \
                declare_advanced_publisher(  # sequence numbers: no timestamping needed
                    session, key, cache=CacheConfig(max_samples=1), publisher_detection=True,
                    sample_miss_detection=MissDetectionConfig(heartbeat=None,
                                                              sporadic_heartbeat=None))
            self._publishers[name] = (publisher, Attachment.packer(Graph.gid(token)), ep)
        # the plan's last sample for a late transient-local subscription: rmw_zenoh's
        # AdvancedSubscriber asks the advanced publisher's cache; the publication-cache form
        # (rmw_zenoh's first Jazzy releases) asks ``<zid>/<data key>``, answered here
        self._last_plan: tuple[bytes, bytes] | None = None  # (payload, attachment)
        self._plan_history = session.declare_queryable(
            f"{session.zid()}/{self.graph.data_key(ours['plan'])}", self._on_plan_history)
        for k, ep in enumerate((self.cmd_vel, self.goal_pose), start=len(ours) + 1):
            self._tokens.append(session.liveliness().declare_token(
                self.graph.endpoint_token(k, ep)))

    # ------------------------------------------------------------------ out

    def _count(self, group: str, key: str) -> None:
        with self._lock:
            self.stats[group][key] = self.stats[group].get(key, 0) + 1

    def _publish(self, name: str, msg, stamp_ns: int) -> None:
        """``msg`` (a rosbags message) on stream ``name``."""
        try:
            data = self.types.encode(msg, self._publishers[name][2].type)
        except Exception:  # a bug: said (a Zenoh callback would swallow it), and counted
            log.exception("cannot encode a %s", self._publishers[name][2].type)
            self._count("dropped", f"{name}:unencodable")
            return
        self._put(name, data, stamp_ns)

    def _put(self, name: str, data: bytes, stamp_ns: int) -> None:
        publisher, attachment, _ = self._publishers[name]
        with self._lock:  # 1, 2, 3... per publisher: a subscriber counts a gap as lost
            seq = self._seq[name] = self._seq.get(name, 0) + 1
            published = self.stats["published"]
            published[name] = published.get(name, 0) + 1
            extra = attachment(seq, stamp_ns)
            if name == "plan":
                self._last_plan = (data, extra)
        publisher.put(data, attachment=extra)

    def _on_plan_history(self, query) -> None:
        with self._lock:
            last = self._last_plan
        if last is not None:
            try:
                query.reply(self.graph.data_key(self.endpoints["plan"]), last[0],
                            attachment=last[1])
            except Exception as exc:  # a query that takes no reply on the data key
                log.info("plan history not sent: %s", exc)
        query.drop()

    def _on_state(self, sample) -> None:
        try:
            stamp, pose, velocity, speeds, currents, _, _ = state_numbers(
                payload_bytes(sample), self.robot.n_wheels)
        except CodecError as exc:
            self._count("dropped", f"state:{exc.reason}")
            return
        with self._lock:
            self._last_state = (stamp, time.monotonic())
            self._phi = pose[2]
        try:
            messages = self.streams.encode_numbers(stamp, pose, velocity, speeds, currents)
        except Exception:  # a bug: said (a Zenoh callback would swallow it), and counted
            log.exception("cannot encode a State's ROS 2 messages")
            self._count("dropped", "state:unencodable")
            return
        stamp_ns = time.time_ns()
        for name, data in messages.items():
            self._put(name, data, stamp_ns)

    def _on_status(self, sample) -> None:
        try:
            doc = json.loads(payload_bytes(sample))
            if not isinstance(doc, dict):
                raise ValueError
        except ValueError:
            self._count("dropped", "status:malformed")
            return
        with self._lock:
            self._run_state = str(doc.get("state"))
        self._publish("status", self.types.status(doc, self.keys.robot_id), time.time_ns())
        run = doc.get("run")
        if doc.get("state") == "tracking" and isinstance(run, str) and run != self._asked_run:
            self._asked_run = run  # the path of a run, once: asked of the MPC
            try:
                self._plan_runs.put_nowait(run)
            except queue.Full:
                self._count("dropped", "plan:queue_full")

    # ------------------------------------------------------------------ in

    def _robot_clock(self) -> float | None:
        """The robot's clock now, from the latest State (None before one came)."""
        with self._lock:
            if self._last_state is None:
                return None
            stamp, at = self._last_state
        return stamp + (time.monotonic() - at)

    def _taken(self, topic: str, sample, read):
        """``read(payload)`` of a command from ROS 2, or None when it is refused: counted
        (``dropped``, ``<topic>:<reason>``) and logged. A sample without an rmw_zenoh
        attachment is refused before it is read."""
        try:
            if sample.attachment is None:
                raise CommandError("no attachment (rmw_zenoh sends one with every sample)")
            try:
                Attachment.decode(sample.attachment.to_bytes())
            except ValueError as exc:
                raise CommandError(f"not an rmw_zenoh attachment ({exc})") from None
            return read(payload_bytes(sample))
        except CommandError as exc:
            self._count("dropped", f"{topic}:{exc.tag}")
            log.info("%s refused: %s", topic, exc)
            return None

    def _on_cmd_vel(self, sample) -> None:
        command = self._taken("cmd_vel", sample, self._command)
        if command is not None:
            speeds, clock = command
            self._setpoints.put(encode_setpoint(Setpoint(speeds, clock, self.cmd_vel_timeout)))
            self._count("cmd_vel", "accepted")

    def _command(self, data: bytes) -> tuple[np.ndarray, float]:
        """(wheel speeds, robot clock) of a cmd_vel payload; CommandError when refused."""
        twist = self.types.body_twist(data, self.stamped)
        with self._lock:
            running = self._run_state in _ACTIVE
        if running:
            raise CommandError("a tracking run is active")
        clock = self._robot_clock()
        if clock is None:
            raise CommandError("no State yet: the robot's clock is not known")
        return self.wheel_speeds(twist), clock

    def wheel_speeds(self, twist: np.ndarray) -> np.ndarray:
        """Wheel speeds [rad/s] of body twist (v1, v2, omega) through the robot's kinematic
        matrix, scaled down as a whole (its direction kept) to the wheel speed limit.
        CommandError for a twist that asks over ``ABSURD`` times the limit (no operator's
        command: a unit error, or an attack)."""
        speeds = self.robot.kinematic_matrix @ np.asarray(twist, float)
        peak = float(np.max(np.abs(speeds)))
        limit = self.robot.limits.wheel_speed
        if peak > ABSURD * limit:
            raise CommandError(f"absurd: wheel speeds of {peak:.3g} rad/s, over {ABSURD} "
                               f"times the limit of {limit:g}")
        return speeds * (limit / peak) if peak > limit else speeds

    def _on_goal(self, sample) -> None:
        """A goal pose (RViz's 2D Goal Pose): checked here, planned and tracked by the goal
        worker; a newer goal replaces one not yet taken."""
        goal = self._taken("goal_pose", sample, lambda data: self.types.goal(data,
                                                                          self.frames[0]))
        if goal is None:
            return
        x, y, yaw = goal
        with self._lock:
            phi = self._phi + math.remainder(yaw - self._phi, math.tau)  # the short way
        self._offer_goal((x, y, phi))
        with self._lock:
            self.stats["goals"]["accepted"] += 1

    def _offer_goal(self, goal) -> None:
        """Give the worker ``goal`` in place of one it has not taken yet (None: stop)."""
        with self._goal_lock:
            try:
                self._goals.get_nowait()
            except queue.Empty:
                pass
            self._goals.put_nowait(goal)

    def _pursue_goals(self) -> None:
        """Plan each goal from where the robot stands and track it, as ``omniwheel track``
        would; a new goal first cancels the run of the previous one (the wheels to rest)."""
        from omniwheel.bridge.client import cancel_run, start_run
        from omniwheel.plant.errors import OmniwheelError

        while True:
            goal = self._goals.get()  # blocks: no wake-ups while no goal comes
            if goal is None or self._stop.is_set():
                return
            try:
                if self._run is not None:
                    cancel_run(self.session, self.keys, self._run)
                    self._run = None
                reply, traj = start_run(self.session, self.keys,
                                        {"task": {"type": "pose", "goal": list(goal)}},
                                        self.robot.n_wheels, self.owner)
            except OmniwheelError as exc:
                code = getattr(exc, "code", type(exc).__name__)
                with self._lock:
                    failed = self.stats["goals"]["failed"]
                    failed[code] = failed.get(code, 0) + 1
                log.warning("goal %s not tracked: %s", goal, exc)
                continue
            self._run = reply["run"]
            with self._lock:
                self.stats["goals"]["started"] += 1

    def _publish_plans(self) -> None:
        """The path of each run the statuses name, asked of the MPC (whoever started the
        run) and published once on /<id>/plan, each pose stamped with its robot time."""
        from omniwheel.bridge.transport.net import first_reply

        while True:
            run = self._plan_runs.get()
            if run is None or self._stop.is_set():
                return
            try:
                reply = first_reply(self.session, self.keys.run_plan, None, PLAN_WAIT)
                doc = json.loads(payload_bytes(reply.ok)) if reply is not None and reply.ok \
                    else None
                if not isinstance(doc, dict) or doc.get("run") != run:
                    self._count("dropped", "plan:not_answered")
                    continue
                t0 = float(doc["t0"])
                t = np.asarray(doc["t"], float)
                poses = np.asarray(doc["pose"], float).reshape(len(t), 3)
                if not (np.all(np.isfinite(poses)) and np.all(np.isfinite(t))):
                    raise ValueError("not finite")
            except (ValueError, TypeError, KeyError):
                self._count("dropped", "plan:malformed")
                continue
            self._publish("plan", self.types.path(t0 + t, poses, self.frames[0]),
                          time.time_ns())

    def _on_stats(self, query) -> None:
        with self._lock:
            doc = {"role": "ros2", **json.loads(json.dumps(self.stats))}
        reply_json(query, self.keys.stats("ros2"), doc)

    def close(self) -> None:
        """Stop pursuing goals (a run this node started ends with its token: client gone),
        undeclare everything."""
        self._stop.set()
        self._offer_goal(None)  # wakes the worker, which ends
        try:
            self._plan_runs.put_nowait(None)
        except queue.Full:
            pass
        self._goal_worker.join(timeout=2.0)
        self._plan_worker.join(timeout=PLAN_WAIT + 1.0)
        entities: list[Any] = [*self._subs, self._stats_q, self._token, self._setpoints,
                               self._plan_history,
                               *(p for p, _, _ in self._publishers.values()), *self._tokens]
        for entity in entities:
            try:
                entity.undeclare()
            except Exception:
                pass
