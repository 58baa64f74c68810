"""``omniwheel plant``: the simulated robot as a process on Zenoh.

Subscribes to ``<prefix>/<id>/setpoint``, publishes ``<prefix>/<id>/state`` at 100 Hz of
simulated time (``rate_factor`` times the wall clock), holds the liveliness token
``<prefix>/<id>/alive/plant``, and runs the watchdog (:mod:`plant.watchdog`) on its own clock,
the one it publishes in State. Setpoints are taken at the start of the next PID tick
(:class:`plant.receiver.Receiver`, as in the in-process loop); a setpoint is held from its arrival for its ttl clamped to the
robot file's ``limits.setpoint_ttl`` (or plays out its sequence), a stamp further than
``limits.clock_skew`` from the plant's clock is dropped, and an expired hold or "stop now"
brings the wheels to rest at the torque-limited wheel deceleration
(``Model.stop_deceleration``: the stop policy), never by a step. Malformed
setpoints are dropped and counted; the counters answer on ``<prefix>/<id>/stats/plant``.
"""

from __future__ import annotations

import logging
import threading
import time

import numpy as np
import zenoh

from omniwheel.bridge.wire.codec import (STATE_EXPIRED, STATE_SATURATED, CodecError, DropCounter, State,
                          decode_setpoint, encode_state)
from omniwheel.bridge.wire.keys import STATE_PERIOD
from omniwheel.bridge.transport.net import Keys, Trace, payload_bytes, publisher, reply_json
from omniwheel.plant.robot import Robot
from omniwheel.plant.simulator import Plant, PlantState
from omniwheel.plant.receiver import Receiver
from omniwheel.plant.watchdog import watchdog_for

__all__ = ["FleetNode", "PlantNode"]

log = logging.getLogger(__name__)



class PlantNode:
    """The plant process' body: a simulator, a watchdog, a publisher, a clock."""

    def __init__(self, session: zenoh.Session, robot: Robot, robot_id: str = "r1",
                 preset: str = "realistic", seed: int = 0, rate_factor: float = 1.0,
                 prefix: str = "omniwheel", pose=(0.0, 0.0, 0.0), log_arrivals: bool = False):
        """``log_arrivals``: keep every setpoint with the robot time it was taken at
        (``receiver.arrivals``), to replay the run in-process."""
        if not (rate_factor > 0 and np.isfinite(rate_factor)):
            raise ValueError(f"rate factor must be positive, got {rate_factor}")
        self.session = session
        self.robot = robot
        self.keys = Keys(robot_id, prefix)
        self.rate_factor = rate_factor
        self.plant = Plant(robot, preset, seed=seed)
        self.state = self.plant.initial_state(pose)
        self._last_published: PlantState | None = None
        self.watchdog = watchdog_for(robot)
        self.receiver = Receiver(self.watchdog, robot.pid.period, self._taken, log_arrivals)
        self.counter = DropCounter()
        self.trace = Trace(f"plant-{robot_id}")
        self.seq = 0
        self.published = 0
        self.behind_max = 0.0  # s: the furthest the simulation fell behind the wall clock
        self.behind_ticks = 0  # PID ticks computed late (catching up)
        self._stop = threading.Event()
        self._state_pub = publisher(session, self.keys.state, realtime=True)
        self._sub = session.declare_subscriber(self.keys.setpoint, self._on_setpoint)
        self._stats = session.declare_queryable(self.keys.stats("plant"), self._on_stats)
        self._token = session.liveliness().declare_token(self.keys.alive("plant"))

    def _on_setpoint(self, sample) -> None:
        try:
            sp = decode_setpoint(payload_bytes(sample), self.robot.n_wheels)
        except CodecError as err:
            self.counter.drop("setpoint", err.reason)
            return
        except Exception:  # never let a message take the process down
            self.counter.drop("setpoint", "unreadable")
            return
        self.trace(sp.seq, sp.stamp)
        self.receiver.post(sp)

    def _taken(self, sp, reason: str | None) -> None:
        if reason is None:
            self.counter.accept("setpoint")
        else:
            self.counter.drop("setpoint", reason)

    def _on_stats(self, query) -> None:
        doc = {"role": "plant", "id": self.keys.robot_id, "t": self.state.t,
               "published": self.published, "watchdog_expirations": self.watchdog.expirations,
               "seq_jumps": self.watchdog.counts["seq_jump"],
               "setpoint_age": self.watchdog.age(),
               "last_setpoint": self.watchdog.last_taken,
               "behind_max": self.behind_max, "behind_ticks": self.behind_ticks,
               **self.counter.snapshot()}
        reply_json(query, self.keys.stats("plant"), doc)

    def publish(self, engaged: bool) -> None:
        """Publish the current State (flags: the watchdog engaged, a wheel saturated)."""
        flags = (STATE_EXPIRED if engaged else 0) | (
            STATE_SATURATED if np.any(self.state.saturated) else 0)
        # each wheel's mean current since the previous State (a firmware averaging its
        # current readings; identification relies on it: docs/identification.md)
        last = self._last_published if self._last_published is not None else self.state
        msg = State(self.state.pose, self.state.velocity, self.state.measured_speed,
                    self.plant.mean_current(last, self.state), self.state.t, self.seq, flags)
        self._last_published = self.state
        self._state_pub.put(encode_state(msg))
        self.seq = (self.seq + 1) & 0xFFFFFFFF
        self.published += 1

    def run(self, stop: threading.Event | None = None, duration: float | None = None) -> None:
        """Publish at 100 Hz of simulated time until ``stop`` is set (or ``duration`` s of
        simulated time have passed).

        The simulation runs one PID tick ahead of the wall clock: the state of time t is
        published as soon as it is computed, and the command for the tick from t is taken
        at wall time t. A commander that answers within one tick (5 ms) is therefore applied
        from the very sample it answered, as in the in-process loop; a slower one from the
        next tick, as firmware would."""
        tick = self.robot.pid.period
        _run_paced([self], lambda commands: [self.plant.step(self.state, commands[0], tick)],
                   stop or self._stop, duration, self.rate_factor)

    def close(self) -> None:
        """Stop and undeclare everything."""
        self._stop.set()
        self.trace.write()
        for entity in (self._token, self._sub, self._stats, self._state_pub):
            try:
                entity.undeclare()
            except Exception:  # already gone with the session
                pass


def _run_paced(nodes: list[PlantNode], step, stop: threading.Event, duration: float | None,
               rate_factor: float) -> None:
    """The plant loop of :meth:`PlantNode.run` for one or several robots on one clock: each PID
    tick, every node's watchdog gives its command, ``step(commands)`` advances the physics and
    returns the new states, every node publishes at 100 Hz; paced by the wall clock."""
    robot = nodes[0].robot
    tick = robot.pid.period
    ticks = max(1, int(round(STATE_PERIOD / tick)))
    next_wall = time.monotonic()
    t0 = nodes[0].state.t
    t_end = None if duration is None else t0 + duration
    engaged = [False] * len(nodes)
    count = 0
    while not stop.is_set() and (t_end is None or nodes[0].state.t < t_end - 1e-9):
        commands = []
        for i, node in enumerate(nodes):
            command, off = node.receiver.command(node.state.t)
            engaged[i] |= off
            commands.append(command)
        for node, state in zip(nodes, step(commands)):
            node.state = state
        count += 1
        if count % ticks == 0:
            for i, node in enumerate(nodes):
                node.publish(engaged[i])
            engaged = [False] * len(nodes)
        next_wall += tick / rate_factor
        delay = next_wall - time.monotonic()
        if delay > 0:
            stop.wait(delay)
        else:
            for node in nodes:
                node.behind_max = max(node.behind_max, -delay)
                node.behind_ticks += 1
            if delay < -0.5:  # far behind (machine suspended): do not catch up
                next_wall = time.monotonic()


class FleetNode:
    """Several simulated robots in one plant process: each robot has its own keys, watchdog,
    counters and liveliness token (a :class:`PlantNode` each, on the wire exactly like one
    plant process per robot), and their physics is stepped together by one
    :class:`~omniwheel.plant.fleet.Fleet` (one native call per PID tick for all)."""

    def __init__(self, session: zenoh.Session, robot: Robot, robot_ids: list[str],
                 preset: str = "realistic", seeds: list[int] | None = None,
                 rate_factor: float = 1.0, prefix: str = "omniwheel"):
        from omniwheel.plant.fleet import Fleet

        if len(set(robot_ids)) != len(robot_ids):
            raise ValueError(f"robot ids must differ: {', '.join(robot_ids)}")
        seeds = list(seeds) if seeds is not None else list(range(len(robot_ids)))
        if len(seeds) != len(robot_ids):
            raise ValueError(f"{len(seeds)} seeds for {len(robot_ids)} robots")
        self.rate_factor = rate_factor
        self.fleet = Fleet(robot, preset, seeds)
        self.nodes = [PlantNode(session, robot, rid, preset, seed, rate_factor, prefix)
                      for rid, seed in zip(robot_ids, seeds)]
        self._stop = threading.Event()

    def run(self, stop: threading.Event | None = None, duration: float | None = None) -> None:
        """Publish every robot at 100 Hz until ``stop`` is set (or ``duration`` s have
        passed)."""
        tick = self.nodes[0].robot.pid.period

        def step(commands):
            return self.fleet.step([n.state for n in self.nodes], np.array(commands), tick)

        _run_paced(self.nodes, step, stop or self._stop, duration, self.rate_factor)

    def close(self) -> None:
        """Stop and close every robot."""
        self._stop.set()
        for node in self.nodes:
            node.close()

