"""The key space and rates of the wire contract (docs/protocol.md), without Zenoh: the command
line validates robot ids and builds keys before any session exists."""

from __future__ import annotations

import os
from dataclasses import dataclass

__all__ = ["DEFAULT_ENDPOINT", "DEFAULT_PREFIX", "ENDPOINT_VARIABLE", "Keys", "STATE_PERIOD",
           "default_endpoint"]

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"  # where ``omniwheel router`` listens by default
#: the environment variable that moves the default endpoint of every command (a second
#: deployment on one machine, a test on a free port): docs/cli.md
ENDPOINT_VARIABLE = "OMNIWHEEL_ENDPOINT"


def default_endpoint() -> str:
    """Where the router listens and every process connects unless told otherwise:
    ``$OMNIWHEEL_ENDPOINT``, else ``tcp/127.0.0.1:7447``."""
    return os.environ.get(ENDPOINT_VARIABLE) or DEFAULT_ENDPOINT
DEFAULT_PREFIX = "omniwheel"
STATE_PERIOD = 0.01  # s between State messages (100 Hz) of the robot's clock


@dataclass(frozen=True)
class Keys:
    """The key space of the wire contract (docs/protocol.md) for robot ``robot_id`` (``*`` matches every robot)."""

    robot_id: str
    prefix: str = DEFAULT_PREFIX

    def __post_init__(self):
        bad = set("/*?#$ ") & set(self.robot_id) - ({"*"} if self.robot_id == "*" else set())
        if not self.robot_id or bad:
            raise ValueError(f"robot id {self.robot_id!r} must be a non-empty name without "
                             "/, *, ?, #, $ or spaces")

    def _k(self, name: str) -> str:
        return f"{self.prefix}/{self.robot_id}/{name}"

    plan = property(lambda self: self._k("plan"))
    track = property(lambda self: self._k("track"))
    status = property(lambda self: self._k("status"))
    setpoint = property(lambda self: self._k("setpoint"))
    state = property(lambda self: self._k("state"))
    pose = property(lambda self: self._k("pose"))  # extension: external pose source
    #: extension: the MPCs' own plan requests, served before one-off ones (only the
    #: controller role may ask there in a secured deployment)
    plan_mpc = property(lambda self: self._k("plan/mpc"))
    #: extension: the active run's planned poses, asked of the MPC (the ros2 process'
    #: /<id>/plan of every run, whoever started it)
    run_plan = property(lambda self: self._k("run/plan"))

    def plan_as(self, name: str) -> str:
        """Extension: the plan lane of identity ``name`` (a secured router lets only that
        identity ask there): its requests are served in turn with other identities'."""
        return self._k(f"plan/as/{name}")

    def alive(self, role: str) -> str:
        """The liveliness token of ``role`` (plant, mpc, planner, ...)."""
        return self._k(f"alive/{role}")

    def client(self, token: str) -> str:
        """The liveliness token of a client that owns a run (extension, docs/protocol.md)."""
        return self._k(f"alive/client/{token}")

    def stats(self, role: str) -> str:  # extension: counters of a process, JSON
        """The queryable of ``role``'s counters (extension)."""
        return self._k(f"stats/{role}")
