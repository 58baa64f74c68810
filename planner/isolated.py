"""Whole plans in a child process: stopped the moment their time is up or their client goes.

A plan spends its time in C (CasADi's symbolic build, the C compiler, IPOPT, Fatrop) that no
Python thread can interrupt, and threads of one process share one interpreter lock. So the
planner service plans each request in a child process of its worker
(:class:`IsolatedPlanner`): the child keeps its planner (problem structures built, warm)
from one request to the next; the parent watches the clock and the client and, when the
request's time is up or its client has gone, kills the child (the CPU is free at once) and
starts the next one. The child reports each phase it enters, so a request stopped in the
middle is answered with how far it got.
"""

from __future__ import annotations

import math
import threading
import time
from typing import Callable

from omniwheel.planner.child import Child
from omniwheel.planner.options import PlannerOptions
from omniwheel.planner.request import PlanError

__all__ = ["GRACE", "IsolatedPlanner", "PLANNING_NICE", "POLL"]

POLL = 0.05  # s between the parent's looks at the clock and the client
#: niceness the planning processes add to the service's: on cores shared with a control loop
#: (the MPC, the plant), the loop goes first (a plan is seconds of CPU, a tick is due every
#: 20 ms); the budgets leave plans ten times the time they take idle
PLANNING_NICE = 5
#: s the parent allows past a request's budget before it kills the child: the child's own
#: budget checks answer first where they can (between solves, IPOPT's wall-time limit)
GRACE = 0.5


def _serve(conn) -> None:
    """The child: build the planner the parent names (before any request: its models and
    integrators), then plan what the parent sends, report the phases, answer; until the
    pipe closes."""
    from omniwheel.planner.planner import Planner

    planners: dict = {}
    while True:
        try:
            robot, options, data, budget = conn.recv()
        except (EOFError, OSError):
            return
        key = (robot, options)
        planner = planners.get(key)
        if planner is None:
            planner = planners[key] = Planner(robot, options)
        if data is None:  # warm-up only
            continue
        try:
            traj = planner.plan(data, budget=budget,
                                progress=lambda phase: conn.send(("progress", phase)))
            conn.send(("ok", traj.to_json()))
        except PlanError as err:
            conn.send(("error", err.code, err.message, err.field))
        except Exception as exc:  # a bug: named, and the child goes on
            conn.send(("error", "solver_failed", f"internal error: {type(exc).__name__}: {exc}",
                       None))


class IsolatedPlanner:
    """Plans for ``robot`` in a child process that the caller can stop at any moment.
    Thread-safe: one plan at a time per instance (a worker owns one)."""

    def __init__(self, robot, options: PlannerOptions | None = None):
        self.robot = robot
        self.options = options or PlannerOptions()
        self._child = Child(__name__, PLANNING_NICE)
        self._lock = threading.Lock()
        self.stopped = 0  # plans stopped by the clock or a departed client
        self.closing = False  # set by the owner that is stopping: a stopped child is not replaced

    def start(self) -> None:
        """Start the child now and have it build its planner (a few seconds: imports, the
        model's functions), so that no request waits for that."""
        with self._lock:
            self._start()

    def _start(self):
        if self._child.running:
            return self._child.conn
        conn = self._child.start()
        conn.send((self.robot, self.options, None, None))
        return conn

    def plan(self, data: bytes | str, budget: float, latest: float | None = None,
             words: str = "", gone: Callable[[], str | None] = lambda: None) -> dict:
        """The PlanReply document of request ``data`` (JSON), planned within ``budget``
        seconds from the moment the child starts on it (a child still building its planner,
        after a kill, is not the request's time), and by ``latest`` (``time.monotonic()``)
        in any case, ``words`` saying what set it. ``gone``: asked every ``POLL`` s; a
        reason (text) when the request's client has left, and the plan is stopped. Raises
        PlanError: the planner's own, or ``timeout`` (time up, or client gone) saying how far
        the plan got."""
        t0 = time.monotonic()
        deadline = latest if latest is not None else math.inf
        with self._lock:
            conn = self._start()
            phase = "waiting for the planning process"
            try:
                conn.send((self.robot, self.options, data, budget))
                while True:
                    if conn.poll(POLL):
                        reply = conn.recv()
                        if reply[0] != "progress":
                            break
                        if phase.startswith("waiting"):  # the child starts on it now
                            deadline = min(deadline, time.monotonic() + budget)
                        phase = reply[1]
                        continue
                    now = time.monotonic()
                    reason = gone()
                    if reason is None and now <= deadline + GRACE:
                        continue
                    self._stop()
                    raise PlanError("timeout", f"stopped after {now - t0:.1f} s, {phase}: "
                                    + (reason or (words if latest is not None and
                                                  deadline == latest else
                                                  f"the plan's budget of {budget:g} s")
                                       + " is spent"))
            except (EOFError, OSError):
                self._stop()
                raise PlanError("solver_failed", f"the planning process ended while {phase} "
                                                 "(out of memory?)") from None
        if reply[0] == "ok":
            return reply[1]
        _, code, message, field = reply
        raise PlanError(code, message, field)

    def _stop(self) -> None:
        """Kill the child and start its successor (it imports while the worker waits for
        its next request)."""
        self.stopped += 1
        self._child.kill()
        if not self.closing:
            self._start()

    def close(self, wait: float = 0.5) -> None:
        """Stop the child: it ends when its socket closes, or is killed after ``wait`` s (a
        child in the middle of its warm-up or of a plan holds nothing worth waiting for)."""
        self.closing = True
        with self._lock:
            self._child.close(wait)
