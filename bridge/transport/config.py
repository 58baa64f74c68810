"""The typed configuration of each process: built once, at the edge (``bridge/cli`` turns the
command line into these; a test or a library user builds them directly), and all that the
network code and the services take. Nothing below ``cli/`` sees the command line.

A :class:`SessionConfig` says how a process reaches Zenoh; ``bridge.transport.net.session_conf``
turns it into the ``zenoh.Config`` (in one place), ``bridge.transport.net.open_session`` opens it.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["MpcConfig", "PlannerConfig", "PlantConfig", "Ros2Config", "SessionConfig"]


@dataclass(frozen=True)
class SessionConfig:
    """How a process reaches Zenoh.

    connect, listen : endpoints (``tcp/127.0.0.1:7447``); without ``connect`` a peer or
        client connects to the default endpoint (``bridge.wire.keys.default_endpoint``)
    zenoh_file : a Zenoh configuration file to start from (unsecured sessions only)
    secure : the directory of a secured deployment (``omniwheel secure init``): the session
        is a client of its router with the credentials of ``role`` (for ``robot``)
    insecure : allow listening beyond loopback without authentication
    prefix : the key space's first chunk
    role, robot : the identity of a secured session (``bridge.deployment.access.ROLES``)
    """

    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    zenoh_file: str | None = None
    secure: str | None = None
    insecure: bool = False
    prefix: str = "omniwheel"
    role: str = "observer"
    robot: str | None = None

    def __post_init__(self):
        object.__setattr__(self, "connect", tuple(self.connect))
        object.__setattr__(self, "listen", tuple(self.listen))
        if self.secure and self.zenoh_file:
            raise ValueError("a secured session takes its whole configuration from its "
                             "deployment directory: it takes no Zenoh configuration file")

    @property
    def identity(self):
        """The :class:`bridge.deployment.access.Identity` a secured session acts as."""
        from omniwheel.bridge.deployment.access import Identity

        return Identity(self.role, self.robot)


@dataclass(frozen=True)
class PlantConfig:
    """``omniwheel plant``: one simulated robot, or a fleet of them in one process (seeds
    counting up from ``seed``); ``nice``: the niceness it asks for (None: unchanged)."""

    session: SessionConfig
    id: str = "r1"
    preset: str = "realistic"
    seed: int = 0
    rate_factor: float = 1.0
    fleet: tuple[str, ...] = ()
    nice: int | None = None


@dataclass(frozen=True)
class PlannerConfig:
    """``omniwheel planner``: the planner service of robot ``id`` with ``workers`` threads."""

    session: SessionConfig
    id: str = "r1"
    workers: int = 2


@dataclass(frozen=True)
class MpcConfig:
    """``omniwheel mpc``: the MPC of robot ``id`` at the plant's ``rate_factor``."""

    session: SessionConfig
    id: str = "r1"
    rate_factor: float = 1.0
    nice: int | None = None


@dataclass(frozen=True)
class Ros2Config:
    """``omniwheel ros2``: robot ``id`` as the ROS 2 node ``/<id>/omniwheel`` on ROS 2
    ``domain`` in the wire format of ``distro``'s rmw_zenoh (``bridge.ros2``)."""

    session: SessionConfig
    id: str = "r1"
    domain: int = 0
    distro: str = "jazzy"
    stamped: bool = True  # cmd_vel is TwistStamped (Jazzy's controllers), else Twist
    cmd_vel_timeout: float = 0.5
