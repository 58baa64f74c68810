"""``omniwheel record DIR --ros2``: a robot's traffic as a ROS 2 bag (rosbag2, MCAP storage),
as ``ros2 bag record -s mcap`` writes one: the directory with its ``metadata.yaml`` and one
MCAP file whose channels are the ROS 2 topics (``cdr`` encoding, ``ros2msg`` schemas).

The States become ``/<id>/odom``, ``/tf`` and ``/<id>/joint_states``, the TrackStatuses
``/<id>/omniwheel/status``, each converted as the ros2 process converts them
(``bridge.ros2.messages``); the bag is written by ``rosbags`` (its rosbag2 writer), and reads
back with ``rosbags`` and with ``mcap-ros2-support``. Zenoh's callbacks only queue the raw
bytes; a thread of its own converts and writes, and a queue over its bound drops (counted).
"""

from __future__ import annotations

import json
import queue
import threading
import time
from pathlib import Path

from omniwheel.bridge.ros2.messages import TYPES, Ros2Types, StateStreams
from omniwheel.bridge.wire.codec import CodecError, decode_state
from omniwheel.bridge.wire.keys import Keys
from omniwheel.plant.errors import OmniwheelError

__all__ = ["BagError", "Ros2BagRecorder"]

MAX_QUEUED = 10_000  # messages waiting for the writer; more are dropped (counted)


class BagError(OmniwheelError, ValueError):
    """A bag that cannot be written: the message names the path."""


class Ros2BagRecorder:
    """Records robot ``keys.robot_id``'s streams from a Zenoh session into the ROS 2 bag
    ``path`` (a new directory) until closed."""

    def __init__(self, session, keys: Keys, path: str | Path, robot, distro: str = "jazzy"):
        from rosbags.rosbag2 import StoragePlugin, Writer

        self.keys, self.robot = keys, robot
        self.types = Ros2Types(distro)
        self.path = Path(path)
        try:
            self._writer = Writer(self.path, version=9, storage_plugin=StoragePlugin.MCAP)
            self._writer.open()
        except Exception as exc:  # noqa: BLE001 (rosbags: exists, not writable, ...)
            raise BagError(f"cannot write the bag {self.path}: {exc}") from None
        rid = keys.robot_id
        self.streams = StateStreams(self.types, robot, rid)
        self.frames = self.streams.frames
        topics = {"odom": f"/{rid}/odom", "tf": "/tf", "joint_states": f"/{rid}/joint_states",
                  "status": f"/{rid}/omniwheel/status"}
        self._connections = {name: self._writer.add_connection(
            topic, TYPES[name], typestore=self.types.store) for name, topic in topics.items()}
        self.counts = {name: 0 for name in topics}
        self.dropped: dict[str, int] = {}
        self._queue: queue.Queue = queue.Queue(maxsize=MAX_QUEUED)
        self._thread = threading.Thread(target=self._run, name="ros2-bag", daemon=True)
        self._thread.start()
        self._subs = [session.declare_subscriber(keys.state, self._on("state")),
                      session.declare_subscriber(keys.status, self._on("status"))]

    def _drop(self, why: str) -> None:
        self.dropped[why] = self.dropped.get(why, 0) + 1

    def _on(self, channel: str):
        def callback(sample):
            try:
                self._queue.put_nowait((channel, sample.payload.to_bytes(), time.time_ns()))
            except queue.Full:
                self._drop(f"{channel}:queue_full")
        return callback

    def _run(self) -> None:
        while True:
            item = self._queue.get()
            if item is None:
                return
            channel, data, t_ns = item
            try:
                if channel == "state":
                    self._state(data, t_ns)
                else:
                    self._status(data, t_ns)
            except (CodecError, ValueError, TypeError) as exc:
                self._drop(f"{channel}:{getattr(exc, 'reason', 'malformed')}")

    def _write(self, name: str, data: bytes, t_ns: int) -> None:
        self._writer.write(self._connections[name], t_ns, data)
        self.counts[name] += 1

    def _state(self, data: bytes, t_ns: int) -> None:
        for name, message in self.streams.encode(decode_state(data, self.robot.n_wheels)).items():
            self._write(name, message, t_ns)

    def _status(self, data: bytes, t_ns: int) -> None:
        doc = json.loads(data)
        if not isinstance(doc, dict):
            raise ValueError("not a TrackStatus")
        self._write("status", self.types.encode(self.types.status(doc, self.keys.robot_id),
                                                TYPES["status"]), t_ns)

    def close(self) -> None:
        """Stop recording: what is queued is written, then the bag's index and metadata."""
        for sub in self._subs:
            try:
                sub.undeclare()
            except Exception:
                pass
        self._queue.put(None)
        self._thread.join()
        self._writer.close()
