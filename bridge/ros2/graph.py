"""rmw_zenoh's wire format, without a ROS 2 installation: data keys, attachments, graph tokens.

A ROS 2 node started with ``RMW_IMPLEMENTATION=rmw_zenoh_cpp`` (Jazzy and later; Humble with
its backport) talks Zenoh with this layout (ros2/rmw_zenoh, ``docs/design.md`` and
``rmw_zenoh_cpp/src/detail/``: ``liveliness_utils.cpp``, ``attachment_helpers.cpp``,
``qos.cpp``):

* **data** on ``<domain>/<topic without its leading and trailing '/'>/<ros type>/<type
  hash>``, the type as ``pkg::msg::dds_::Name_`` and the hash REP 2011's ``RIHS01_...``
  (Humble: ``TypeHashNotSupported``); the payload CDR, little-endian, with its 4-byte
  encapsulation header;
* every sample with an **attachment**: its sequence number (int64, increasing per
  publisher), its source timestamp [ns] (int64) and its publisher's 16-byte gid, in
  zenoh-ext serialization (33 bytes); a subscriber drops a sample without one;
* the **graph** as liveliness tokens ``@ros2_lv/<domain>/<zid>/<nid>/<eid>/<kind>/<enclave>/
  <namespace>/<node>[/<topic>/<type>/<hash>/<qos>]``: kinds ``NN`` (node), ``MP``
  (publisher), ``MS`` (subscription); '/' written '%', an empty name '%'; the QoS as
  ``qos.cpp`` writes it, each field empty where it is rmw_zenoh's default (reliable,
  volatile, keep last 42, infinite deadline, lifespan and lease, automatic liveliness).
"""

from __future__ import annotations

import hashlib
import struct
from dataclasses import dataclass
from typing import Callable

__all__ = ["ADMIN_SPACE", "Attachment", "Endpoint", "Graph", "Qos", "mangle", "ros_type"]

ADMIN_SPACE = "@ros2_lv"
GID_SIZE = 16
#: rmw's enum values (rmw/types.h) as rmw_zenoh writes them in a token
RELIABLE, BEST_EFFORT = 1, 2
TRANSIENT_LOCAL, VOLATILE = 1, 2
KEEP_LAST = 1
_DEFAULT = {"reliability": RELIABLE, "durability": VOLATILE, "history": KEEP_LAST, "depth": 42}


def mangle(name: str) -> str:
    """A name as a token chunk: '/' as '%' (an empty name, or the root namespace, is '%')."""
    return name.replace("/", "%") or "%"


def ros_type(name: str) -> str:
    """``nav_msgs/msg/Odometry`` as the DDS-style type name of keys and tokens:
    ``nav_msgs::msg::dds_::Odometry_``."""
    package, kind, short = name.split("/")
    return f"{package}::{kind}::dds_::{short}_"


@dataclass(frozen=True)
class Qos:
    """The QoS of an endpoint, as far as a token carries it."""

    reliability: int = RELIABLE
    durability: int = VOLATILE
    depth: int = 10

    def keyexpr(self) -> str:
        """As ``qos.cpp`` ``qos_to_keyexpr`` writes it: reliability:durability:history,depth:
        deadline s,ns:lifespan s,ns:liveliness,lease s,ns, each empty at its default."""
        def own(value, name):
            return "" if value == _DEFAULT[name] else str(value)

        return (f"{own(self.reliability, 'reliability')}:{own(self.durability, 'durability')}:"
                f",{own(self.depth, 'depth')}:,:,:,,")


@dataclass(frozen=True)
class Endpoint:
    """A publisher (``MP``) or subscription (``MS``) of a ROS 2 topic."""

    kind: str  # "MP" | "MS"
    topic: str  # fully qualified: /r1/odom
    type: str  # nav_msgs/msg/Odometry
    type_hash: str  # RIHS01_... (TypeHashNotSupported on Humble)
    qos: Qos = Qos()


@dataclass(frozen=True)
class Graph:
    """One ROS 2 node as rmw_zenoh presents it: ``namespace``/``name`` on ``domain``, its
    session's ``zid``."""

    zid: str
    namespace: str  # /r1
    name: str  # omniwheel
    domain: int = 0
    enclave: str = "/"
    node_id: int = 0

    def _node_part(self, entity_id: int, kind: str) -> str:
        return "/".join([ADMIN_SPACE, str(self.domain), self.zid, str(self.node_id),
                         str(entity_id), kind, mangle(self.enclave), mangle(self.namespace),
                         mangle(self.name)])

    def node_token(self) -> str:
        """The node's liveliness token (``NN``; its entity id is its node id)."""
        return self._node_part(self.node_id, "NN")

    def endpoint_token(self, entity_id: int, ep: Endpoint) -> str:
        """An endpoint's liveliness token."""
        return "/".join([self._node_part(entity_id, ep.kind), mangle(ep.topic),
                         ros_type(ep.type), ep.type_hash, ep.qos.keyexpr()])

    def data_key(self, ep: Endpoint) -> str:
        """The key its samples travel on."""
        return f"{self.domain}/{ep.topic.strip('/')}/{ros_type(ep.type)}/{ep.type_hash}"

    def any_hash_key(self, ep: Endpoint) -> str:
        """Its data key with any type hash: a subscription takes Jazzy's and Humble's
        publishers alike (the payload is checked, not the hash)."""
        return f"{self.domain}/{ep.topic.strip('/')}/{ros_type(ep.type)}/*"

    @staticmethod
    def gid(token: str) -> bytes:
        """An endpoint's 16-byte gid: a hash of its token, as rmw_zenoh derives its own
        (rmw_zenoh uses XXH3-128; any 16 bytes unique to the endpoint serve a subscriber)."""
        return hashlib.blake2b(token.encode(), digest_size=GID_SIZE).digest()


@dataclass(frozen=True)
class Attachment:
    """A sample's attachment: sequence number, source timestamp [ns], publisher gid."""

    seq: int
    stamp_ns: int
    gid: bytes

    def encode(self) -> bytes:
        """zenoh-ext serialization of (int64, int64, 16 bytes): 33 bytes."""
        from zenoh.ext import Int64, z_serialize

        return z_serialize((Int64(self.seq), Int64(self.stamp_ns), bytes(self.gid))).to_bytes()

    @staticmethod
    def packer(gid: bytes) -> Callable[[int, int], bytes]:
        """``pack(seq, stamp_ns)``: :meth:`encode`'s bytes for a publisher of ``gid``, a
        tenth of its cost (a State is three samples): zenoh-ext's layout of the tuple (two
        little-endian int64, the gid's length as one LEB128 byte, the gid), checked here
        against zenoh-ext itself."""
        head, tail = struct.Struct("<qq"), bytes([len(gid)]) + bytes(gid)
        if len(gid) >= 128 or head.pack(-2, 1 << 40) + tail != Attachment(
                -2, 1 << 40, gid).encode():
            raise ValueError("zenoh-ext's serialization is not the layout packed here")
        return lambda seq, stamp_ns: head.pack(seq, stamp_ns) + tail

    @classmethod
    def decode(cls, data: bytes) -> "Attachment":
        """The attachment of ``data``; ValueError when it is not one."""
        from zenoh import ZBytes
        from zenoh.ext import Int64, ZDeserializeError, z_deserialize

        try:
            seq, stamp, gid = z_deserialize(tuple[Int64, Int64, bytes], ZBytes(bytes(data)))
        except (ZDeserializeError, TypeError, ValueError) as exc:
            raise ValueError(f"not an rmw_zenoh attachment ({exc})") from None
        if len(gid) != GID_SIZE:
            raise ValueError(f"a gid of {len(gid)} bytes, not {GID_SIZE}")
        return cls(int(seq), int(stamp), bytes(gid))
