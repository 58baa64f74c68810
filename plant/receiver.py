"""A robot's wheels as setpoints reach them: one rule for the plant process and for the
in-process loop.

Setpoints arrive at any moment (a network callback, a serial frame, an in-process MPC) and
are posted to a :class:`Receiver`. At the start of each PID tick the receiver takes what was
posted, in order, on the robot's clock, through the watchdog (:mod:`plant.watchdog`: its
ttl clamp, stamp check and sequence play-out), and the watchdog gives that tick's command.
Taken at tick starts, not in the callback, a setpoint's effect does not depend on where in
a tick's computation it happened to arrive, so a run is replayed exactly from the ticks its
setpoints were taken at (:attr:`Receiver.arrivals`).

The plant process (``bridge.services.plant_node``) drives its simulator with a receiver per robot,
paced by the wall clock; the in-process loop (``mpc.scenario``) with :func:`run_ticks`,
paced by nothing: the same watchdog, the same play-out, the same simulator ticks.
"""

from __future__ import annotations

import threading
from collections import deque
from typing import Callable

import numpy as np
from omniwheel.plant.watchdog import Setpoint, Watchdog

__all__ = ["Receiver", "run_ticks"]


class Receiver:
    """The setpoint inbox of one robot in front of its watchdog.

    Parameters
    ----------
    watchdog : the robot's (``plant.watchdog.watchdog_for``)
    tick : s, the PID period (the watchdog's ramp step)
    on_taken : called with each setpoint and the watchdog's verdict (None: taken, else the
        reason it was dropped), for the owner's counters
    log : keep every setpoint with the robot time it was taken at (:attr:`arrivals`)
    """

    def __init__(self, watchdog: Watchdog, tick: float,
                 on_taken: Callable[[Setpoint, str | None], None] | None = None,
                 log: bool = False):
        self.watchdog = watchdog
        self.tick = float(tick)
        self.on_taken = on_taken
        self._inbox: deque[Setpoint] = deque()
        self._lock = threading.Lock()
        #: (robot time [s], setpoint) of every setpoint taken, when ``log``
        self.arrivals: list[tuple[float, Setpoint]] | None = [] if log else None

    def post(self, sp: Setpoint) -> None:
        """A setpoint arrived (from any thread): the watchdog takes it at the next tick."""
        with self._lock:
            self._inbox.append(sp)

    def command(self, now: float) -> tuple[np.ndarray, bool]:
        """Take what was posted at ``now`` (robot clock, s), then the wheel speeds for the
        tick from ``now`` and whether the watchdog is engaged (ramping to rest)."""
        with self._lock:
            posted = list(self._inbox)
            self._inbox.clear()
        for sp in posted:
            reason = self.watchdog.take(now, sp)
            if self.arrivals is not None:
                self.arrivals.append((now, sp))
            if self.on_taken is not None:
                self.on_taken(sp, reason)
        return self.watchdog.command(now, self.tick)


def run_ticks(plant, state, receiver: Receiver, ticks: int,
              before: Callable[[object], None] | None = None):
    """Advance ``plant`` from ``state`` by ``ticks`` PID ticks behind ``receiver``; each
    tick, ``before(state)`` may post setpoints first (it sees the state of the tick's
    start). Returns the state after the last tick."""
    for _ in range(ticks):
        if before is not None:
            before(state)
        command, _ = receiver.command(state.t)
        state = plant.step(state, command, receiver.tick)
    return state
