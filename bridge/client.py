"""Client side: plan over Zenoh, have it tracked, follow the run.

:func:`track` is what ``omniwheel track`` and ``omniwheel demo`` run: it reads the robot's
state, asks the planner for a plan from there (``<prefix>/<id>/plan``), hands the trajectory to
the MPC (``<prefix>/<id>/track``), follows TrackStatus to the end and records the robot's
path from its State stream.
"""

from __future__ import annotations

import json
import threading
import time
from dataclasses import dataclass, field

import numpy as np
import zenoh

from bridge.codec import CodecError, decode_state
from bridge.net import Keys, first_reply, payload_bytes
from planner import PlanError, Trajectory

__all__ = ["RunReport", "latest_state", "request_plan", "track"]


@dataclass
class RunReport:
    run: str
    trajectory: Trajectory
    final: dict  # the last TrackStatus (done or aborted)
    path_t: np.ndarray = field(default_factory=lambda: np.zeros(0))  # robot clock, s
    path: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))  # poses
    t0: float = 0.0  # robot clock at the start of the plan

    @property
    def ok(self) -> bool:
        return self.final.get("state") == "done"


def _error(reply) -> PlanError:
    try:
        err = json.loads(reply.err.payload.to_bytes())["error"]
        return PlanError(err.get("code", "solver_failed"), err.get("message", ""),
                         err.get("field"))
    except (ValueError, KeyError, TypeError):
        return PlanError("solver_failed", "unreadable error reply")


def latest_state(session: zenoh.Session, keys: Keys, wheels: int, timeout: float = 5.0,
                 at_rest: bool = False):
    """The robot's next State; with ``at_rest``, the first one at rest (|v| < 1 mm/s and
    |omega| < 1 mrad/s), so that a plan made from it still starts where the robot is."""
    got, box = threading.Event(), {}

    def on_state(sample):
        try:
            st = decode_state(payload_bytes(sample), wheels)
        except CodecError:
            return
        if at_rest and (np.hypot(st.velocity[0], st.velocity[1]) > 1e-3
                        or abs(st.velocity[2]) > 1e-3):
            return
        box["state"] = st
        got.set()

    sub = session.declare_subscriber(keys.state, on_state)
    try:
        if not got.wait(timeout):
            raise PlanError("timeout", f"no state{' at rest' if at_rest else ''} on "
                                       f"{keys.state} within {timeout} s: is the plant (or "
                                       "robot bridge) running?")
    finally:
        sub.undeclare()
    return box["state"]


def request_plan(session, keys: Keys, request: dict, timeout: float = 30.0) -> Trajectory:
    """Ask the planner on ``keys.plan`` for ``request`` (a PlanRequest object); raises
    :class:`planner.PlanError` with the planner's code, or ``timeout`` when none answered."""
    reply = first_reply(session, keys.plan, json.dumps(request).encode(), timeout)
    if reply is None:
        raise PlanError("timeout", f"no planner answered on {keys.plan} within {timeout} s")
    if reply.ok is not None:
        return Trajectory.from_json(reply.ok.payload.to_bytes())
    raise _error(reply)


def track(session: zenoh.Session, keys: Keys, request: dict, wheels: int,
          progress: bool = False, timeout_factor: float = 3.0, on_start=None) -> RunReport:
    """Plan ``request`` from the robot's current state and track it; block until the run ends.

    Raises :class:`planner.PlanError` with PROTOCOL.md's codes (``timeout`` when a service
    does not answer)."""
    request = dict(request)
    state = latest_state(session, keys, wheels, timeout=10.0, at_rest="start" not in request)
    if "start" not in request:
        request["start"] = {"pose": [float(v) for v in state.pose],
                            "velocity": [float(v) for v in state.velocity]}
    traj = request_plan(session, keys, request)
    finals, lock = [], threading.Lock()
    path_t, path = [], []
    done = threading.Event()
    run_box = {"id": None, "last": None}

    def on_status(sample):
        try:
            doc = json.loads(payload_bytes(sample))
        except (ValueError, UnicodeDecodeError):
            return
        if not isinstance(doc, dict) or doc.get("run") != run_box["id"]:
            return
        with lock:
            run_box["last"] = doc
            if doc.get("state") in ("done", "aborted"):
                finals.append(doc)
                done.set()

    def on_state(sample):
        try:
            st = decode_state(payload_bytes(sample), wheels)
        except CodecError:
            return
        with lock:
            path_t.append(st.stamp)
            path.append(st.pose.copy())

    status_sub = session.declare_subscriber(keys.status, on_status)
    state_sub = session.declare_subscriber(keys.state, on_state)
    bar = None
    try:
        reply = None
        for r in session.get(keys.track, payload=json.dumps(
                {"version": 1, "trajectory": traj.to_json()}).encode(), timeout=30.0):
            if r.err is not None:
                raise _error(r)
            reply = json.loads(r.ok.payload.to_bytes())
            break
        if reply is None:
            raise PlanError("timeout", f"no MPC answered on {keys.track}")
        run_box["id"] = reply["run"]
        t_start = float(reply.get("t0", state.stamp))
        if on_start is not None:
            on_start(reply)
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=round(traj.duration, 2), desc=f"run {reply['run']}", unit="s",
                       bar_format="{l_bar}{bar}| {n:.2f}/{total:.2f} s [{elapsed}]")
        deadline = time.monotonic() + 10.0 + timeout_factor * traj.duration
        while not done.wait(0.1):
            if bar is not None and run_box["last"] is not None:
                bar.n = min(round(float(run_box["last"].get("t", 0.0)), 2), bar.total)
                bar.refresh()
            if time.monotonic() > deadline:
                raise PlanError("timeout", f"run {reply['run']} did not finish in time")
        if bar is not None:
            bar.n = bar.total if finals[0].get("state") == "done" else bar.n
            bar.refresh()
    finally:
        if bar is not None:
            bar.close()
        status_sub.undeclare()
        state_sub.undeclare()
    with lock:
        return RunReport(run_box["id"], traj, finals[0], np.array(path_t),
                         np.array(path).reshape(-1, 3), t_start)
