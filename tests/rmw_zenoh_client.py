"""A stand-in for a ROS 2 node on rmw_zenoh, written from rmw_zenoh's documentation
(ros2/rmw_zenoh ``docs/design.md``; the token layout of ``liveliness_utils.cpp``, the
attachment of ``attachment_helpers.cpp``), not from omniwheel's code: it imports nothing of
``omniwheel.bridge.ros2``. CDR and type hashes come from ``rosbags``, an independent
implementation of ROS 2's message definitions.

    graph = RosGraph(session)          # every entity of domain 0, from liveliness tokens
    sub = RosSubscriber(session, "/r1/odom", "nav_msgs/msg/Odometry")
    pub = RosPublisher(session, "/r1/cmd_vel", "geometry_msgs/msg/TwistStamped")
"""

from __future__ import annotations

import os
import struct
import threading
import time
from dataclasses import dataclass

from rosbags.typesys import Stores, get_typestore

STORE = get_typestore(Stores.ROS2_JAZZY)


def dds_type(name: str) -> str:
    pkg, kind, short = name.split("/")
    return f"{pkg}::{kind}::dds_::{short}_"


def data_key(topic: str, type_name: str, domain: int = 0) -> str:
    return f"{domain}/{topic.strip('/')}/{dds_type(type_name)}/{STORE.hash_rihs01(type_name)}"


@dataclass(frozen=True)
class Entity:
    """One liveliness token of the ROS 2 graph, read back."""

    domain: int
    zid: str
    nid: str
    eid: str
    kind: str
    enclave: str
    namespace: str
    node: str
    topic: str | None = None
    type: str | None = None
    type_hash: str | None = None
    qos: str | None = None


def parse_token(key: str) -> Entity:
    parts = key.split("/")
    assert parts[0] == "@ros2_lv" and len(parts) in (9, 13), key
    assert all(parts), f"an empty chunk in {key}"
    demangled = [p.replace("%", "/") for p in parts]
    topic = demangled[9:13] if len(parts) == 13 else [None] * 4
    return Entity(int(parts[1]), parts[2], parts[3], parts[4], parts[5], demangled[6],
                  demangled[7], demangled[8], topic[0], parts[10] if topic[1] else None,
                  parts[11] if topic[2] else None, parts[12] if topic[3] else None)


class RosGraph:
    """The entities of a domain as their liveliness tokens say."""

    def __init__(self, session, domain: int = 0):
        self.entities: dict[str, Entity] = {}
        self._lock = threading.Lock()
        self._sub = session.liveliness().declare_subscriber(f"@ros2_lv/{domain}/**",
                                                            self._on, history=True)

    def _on(self, sample) -> None:
        import zenoh

        key = str(sample.key_expr)
        with self._lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self.entities[key] = parse_token(key)
            else:
                self.entities.pop(key, None)

    def of_kind(self, kind: str) -> list[Entity]:
        with self._lock:
            return [e for e in self.entities.values() if e.kind == kind]

    def close(self) -> None:
        self._sub.undeclare()


def attachment(seq: int, stamp_ns: int, gid: bytes) -> bytes:
    """(int64 seq, int64 source timestamp, uint8 16 + 16 gid bytes), little-endian."""
    return struct.pack("<qqB16s", seq, stamp_ns, 16, gid)


def read_attachment(data: bytes) -> tuple[int, int, bytes]:
    assert len(data) == 33 and data[16] == 16, data.hex()
    seq, stamp, _, gid = struct.unpack("<qqB16s", data)
    return seq, stamp, gid


class RosSubscriber:
    """Samples of one topic: (attachment, message) as they came."""

    def __init__(self, session, topic: str, type_name: str):
        self.type = type_name
        self.samples: list = []
        self._lock = threading.Lock()
        self._sub = session.declare_subscriber(data_key(topic, type_name), self._on)

    def _on(self, sample) -> None:
        att = None if sample.attachment is None else read_attachment(sample.attachment.to_bytes())
        msg = STORE.deserialize_cdr(sample.payload.to_bytes(), self.type)
        with self._lock:
            self.samples.append((att, msg, time.monotonic()))

    def taken(self) -> list:
        with self._lock:
            return list(self.samples)

    def close(self) -> None:
        self._sub.undeclare()


class RosPublisher:
    """A publisher of one topic, announced in the graph as rmw_zenoh announces one."""

    def __init__(self, session, topic: str, type_name: str, node: str = "teleop"):
        self.type = type_name
        self.gid = os.urandom(16)
        self._seq = 0
        zid = str(session.zid())
        qos = "2::,1:,:,:,,"  # best effort, keep last 1
        self._tokens = [session.liveliness().declare_token(
            f"@ros2_lv/0/{zid}/7/7/NN/%/%/{node}"), session.liveliness().declare_token(
            f"@ros2_lv/0/{zid}/7/8/MP/%/%/{node}/{topic.replace('/', '%')}/"
            f"{dds_type(type_name)}/{STORE.hash_rihs01(type_name)}/{qos}")]
        import zenoh

        # delivered whatever the load (a test counts what arrives): blocking, not dropping
        self._pub = session.declare_publisher(data_key(topic, type_name),
                                              congestion_control=zenoh.CongestionControl.BLOCK)

    def wait_matched(self, timeout: float = 10.0) -> None:
        """Until the router routes this publisher to a subscriber (as ``ros2 topic pub -w``
        waits): a put before that may reach a router that has not yet taken the
        subscriber's declaration, and is lost. AssertionError after ``timeout`` s."""
        end = time.monotonic() + timeout
        while not self._pub.matching_status.matching:
            if time.monotonic() > end:
                raise AssertionError(f"no subscriber matched {self.type} within {timeout} s")
            time.sleep(0.01)

    def put(self, msg=None, raw: bytes | None = None, with_attachment: bool = True) -> None:
        self._seq += 1
        data = raw if raw is not None else bytes(STORE.serialize_cdr(msg, self.type))
        kw = {"attachment": attachment(self._seq, time.time_ns(), self.gid)} \
            if with_attachment else {}
        self._pub.put(data, **kw)

    def close(self) -> None:
        self._pub.undeclare()
        for t in self._tokens:
            t.undeclare()


def twist_stamped(vx: float, vy: float, wz: float, frame: str = "r1/base_link"):
    T = STORE.types
    now = time.time()
    return T["geometry_msgs/msg/TwistStamped"](
        header=T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](
            sec=int(now), nanosec=int((now % 1) * 1e9)), frame_id=frame),
        twist=T["geometry_msgs/msg/Twist"](
            linear=T["geometry_msgs/msg/Vector3"](x=vx, y=vy, z=0.0),
            angular=T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=wz)))


def late_history(session, topic: str, type_name: str, timeout: float = 5.0) -> list:
    """What a TRANSIENT_LOCAL subscription that joins late gets, both ways rmw_zenoh has
    asked (docs/design.md, rmw_subscription_data.cpp): the publication-cache query of its
    first Jazzy releases, ``*/<topic keyexpr>`` accepting replies on any key; and the
    AdvancedSubscriber with history of the later ones. Returns
    ``[(form, attachment, message)]``."""
    import zenoh
    from zenoh.ext import HistoryConfig, declare_advanced_subscriber

    key = data_key(topic, type_name)
    out = []
    for reply in session.get(f"*/{key}", accept_replies=zenoh.ReplyKeyExpr.ANY,
                             consolidation=zenoh.ConsolidationMode.NONE, timeout=timeout):
        if reply.ok is not None and str(reply.ok.key_expr) == key:
            att = reply.ok.attachment
            out.append(("publication cache", None if att is None else
                        read_attachment(att.to_bytes()),
                        STORE.deserialize_cdr(reply.ok.payload.to_bytes(), type_name)))
    got = threading.Event()
    samples = []

    def on(sample):
        att = sample.attachment
        samples.append(("advanced", None if att is None else read_attachment(att.to_bytes()),
                        STORE.deserialize_cdr(sample.payload.to_bytes(), type_name)))
        got.set()
    sub = declare_advanced_subscriber(session, key, on,
                                      history=HistoryConfig(detect_late_publishers=True))
    got.wait(timeout)
    sub.undeclare()
    return out + samples
