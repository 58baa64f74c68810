"""``omniwheel mpc --id r1``: the tracking service of one robot.

- ``<prefix>/<id>/track`` (queryable): a TrackRequest ``{"plan": PlanRequest}`` is planned
  by the planner service (``<prefix>/<id>/plan``; a missing ``start`` is the robot's current
  state), ``{"trajectory": PlanReply}`` is tracked as given (its start must be within 0.1 m
  and 0.2 rad of the robot), ``{"cancel": true}`` stops the run. Replies TrackReply, with
  the extension ``t0``: the robot-clock time the run starts at.
- runs one MPC tick on the state sample due at the MPC's period (50 Hz: every second
  sample of the plant's 100 Hz), stamps the setpoint with that sample's stamp (the robot's
  clock) and a ttl of 0.1 s, and publishes it (congestion control drop, express, real-time
  priority);
- publishes TrackStatus on ``<prefix>/<id>/status`` at 10 Hz while tracking and a final one
  (``done`` or ``aborted``, with ``rms_position_error`` and ``max_heading_error``);
- commands rest ("stop now" setpoints) on cancel, on losing the plant (its liveliness token
  gone, or no state for 0.3 s), on solver failure past the MPC's fallback tolerance, when the
  robot makes no progress (0.3 m behind the reference), and at shutdown.
"""

from __future__ import annotations

import json
import logging
import math
import queue
import threading
import time
import uuid

import numpy as np
import zenoh

from bridge.client import request_plan
from bridge.codec import SETPOINT_STOP, CodecError, DropCounter, Setpoint, decode_state, \
    encode_setpoint
from bridge.net import Keys, Trace, payload_bytes, publisher, reply_error, reply_json
from mpc.controller import Mpc, MpcSettings
from plant.robot import Robot
from planner import PlanError, Trajectory, parse_request

__all__ = ["MpcNode"]

log = logging.getLogger(__name__)

SETPOINT_TTL = 0.1  # s
STATE_TIMEOUT = 0.3  # s of wall time without a state sample: the plant is lost
NO_PROGRESS = 0.3  # m behind the reference: abort
START_TOLERANCE = (0.1, 0.2)  # m, rad between a given trajectory's start and the robot


class _Run:
    def __init__(self, run_id: str, trajectory: Trajectory, t0: float):
        self.id = run_id
        self.trajectory = trajectory
        self.t0 = t0
        self.next_tick = t0
        self.next_status = t0
        self.errors: list[float] = []
        self.heading: list[float] = []


class MpcNode:
    def __init__(self, session: zenoh.Session, robot: Robot, robot_id: str = "r1",
                 prefix: str = "omniwheel", settings: MpcSettings | None = None,
                 plan_timeout: float = 30.0):
        self.session = session
        self.robot = robot
        self.keys = Keys(robot_id, prefix)
        self.mpc = Mpc(robot, settings)
        self.dt = self.mpc.settings.dt
        self.plan_timeout = plan_timeout
        self.counter = DropCounter()
        self._lock = threading.Lock()
        self._new_state = threading.Condition(self._lock)
        self._latest = None  # (State, wall time)
        self._consumed_seq = None
        self._run: _Run | None = None
        self._plant_alive = False
        self._stop = threading.Event()
        self._seq = 0
        self._requests: queue.Queue = queue.Queue(maxsize=32)
        self.finished: list[dict] = []
        self.trace = Trace(f"mpc-{robot_id}")
        self._sp_pub = publisher(session, self.keys.setpoint, realtime=True)
        self._status_pub = publisher(session, self.keys.status)
        self._state_sub = session.declare_subscriber(self.keys.state, self._on_state)
        self._live_sub = session.liveliness().declare_subscriber(
            f"{self.keys.prefix}/{self.keys.robot_id}/alive/*", self._on_liveliness, history=True)
        self._track_q = session.declare_queryable(self.keys.track, self._on_track)
        self._stats_q = session.declare_queryable(self.keys.stats("mpc"), self._on_stats)
        self._token = session.liveliness().declare_token(self.keys.alive("mpc"))
        self._control = threading.Thread(target=self._control_loop, name="mpc-control",
                                         daemon=True)
        self._worker = threading.Thread(target=self._request_loop, name="mpc-requests",
                                        daemon=True)
        self._control.start()
        self._worker.start()

    # ------------------------------------------------------------------ inputs

    def _on_state(self, sample) -> None:
        try:
            st = decode_state(payload_bytes(sample), self.robot.n_wheels)
        except CodecError as err:
            self.counter.drop("state", err.reason)
            return
        except Exception:
            self.counter.drop("state", "unreadable")
            return
        self.counter.accept("state")
        with self._new_state:
            self._latest = (st, time.monotonic())
            self._new_state.notify()

    def _on_liveliness(self, sample) -> None:
        role = str(sample.key_expr).rsplit("/", 1)[-1]
        if role in ("plant", "robot"):
            alive = sample.kind == zenoh.SampleKind.PUT
            self._plant_alive = alive
            if not alive:
                with self._new_state:
                    self._new_state.notify()

    def _on_stats(self, query) -> None:
        with self._lock:
            run = self._run.id if self._run else None
        reply_json(query, self.keys.stats("mpc"), {"role": "mpc", "run": run,
                                                   "finished": len(self.finished),
                                                   **self.counter.snapshot()})

    def _on_track(self, query) -> None:
        try:
            self._requests.put_nowait(query)
        except queue.Full:
            reply_error(query, "busy", "too many track requests queued")
            query.drop()

    # ------------------------------------------------------------------ requests

    def _request_loop(self) -> None:
        while not self._stop.is_set():
            try:
                query = self._requests.get(timeout=0.2)
            except queue.Empty:
                continue
            try:
                self._serve_track(query)
            except PlanError as err:
                reply_error(query, err.code, err.message, err.field)
            except Exception as exc:
                log.exception("track request failed")
                reply_error(query, "solver_failed", f"internal error: {exc}")
            finally:
                try:
                    query.drop()
                except Exception:
                    pass

    def _serve_track(self, query) -> None:
        data = payload_bytes(query)
        try:
            doc = json.loads(data.decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as exc:
            raise PlanError("invalid_request", f"malformed JSON: {exc}") from None
        if not isinstance(doc, dict):
            raise PlanError("invalid_request", "a TrackRequest is a JSON object")
        unknown = set(doc) - {"version", "plan", "trajectory", "cancel"}
        if unknown:
            raise PlanError("invalid_request", "unknown field", sorted(unknown)[0])
        if doc.get("version", 1) != 1:
            raise PlanError("invalid_request", f"unsupported version {doc.get('version')!r}",
                            "version")
        if doc.get("cancel") is True:
            run = self._abort("cancelled")
            reply_json(query, self.keys.track, {"version": 1, "run": run, "accepted": True,
                                                "cancelled": True})
            return
        if ("plan" in doc) == ("trajectory" in doc):
            raise PlanError("invalid_request", "a TrackRequest holds exactly one of plan, "
                                               "trajectory or cancel", "plan")
        state = self._current_state()
        if state is None:
            raise PlanError("infeasible", "no state from the robot: is the plant running?")
        if "plan" in doc:
            traj = self._plan(doc["plan"], state)
        else:
            try:
                traj = Trajectory.from_json(doc["trajectory"])
            except ValueError as exc:
                raise PlanError("invalid_request", str(exc), "trajectory") from None
            if traj.n_wheels != self.robot.n_wheels:
                raise PlanError("invalid_request", "the trajectory is for another robot",
                                "trajectory.wheel_speed")
            gap = float(np.hypot(*(traj.pose[0, :2] - state.pose[:2])))
            turn = abs(math.remainder(traj.pose[0, 2] - state.pose[2], 2 * math.pi))
            if gap > START_TOLERANCE[0] or turn > START_TOLERANCE[1]:
                raise PlanError("invalid_request", f"the trajectory starts {gap:.3f} m and "
                                                   f"{turn:.3f} rad from the robot",
                                "trajectory.pose")
        run_id = uuid.uuid4().hex[:12]
        t0 = self._start(run_id, traj, state)
        reply_json(query, self.keys.track, {"version": 1, "run": run_id, "accepted": True,
                                            "duration": traj.duration, "t0": t0})

    def _plan(self, plan: dict, state) -> Trajectory:
        if not isinstance(plan, dict):
            raise PlanError("invalid_request", "plan must be a PlanRequest object", "plan")
        plan = dict(plan)
        if "start" not in plan:
            plan["start"] = {"pose": [float(v) for v in state.pose],
                             "velocity": [float(v) for v in state.velocity]}
        try:
            parse_request(plan)  # answer bad requests here, with the field named
        except PlanError as err:
            err.field = f"plan.{err.field}" if err.field else "plan"
            raise
        try:
            return request_plan(self.session, self.keys, plan, self.plan_timeout)
        except PlanError as err:
            if err.field:  # the planner names a field of the PlanRequest: here it is in "plan"
                err.field = f"plan.{err.field}"
            raise

    def _current_state(self):
        with self._lock:
            return None if self._latest is None else self._latest[0]

    def _start(self, run_id: str, traj: Trajectory, state) -> None:
        with self._lock:
            previous = self._run
        if previous is not None:
            self._abort(f"replaced by run {run_id}")
        # the heavy part (Riccati costs along the trajectory) before the clock starts
        self.mpc.set_trajectory(traj, 0.0)
        with self._lock:
            latest = self._latest[0] if self._latest is not None else state
            t0 = latest.stamp + self.dt
            lim = self.robot.limits.wheel_speed
            self.mpc.reset(last_sent=np.clip(latest.wheel_speed, -lim, lim))
            self.mpc.retime(t0)
            self._run = _Run(run_id, traj, t0)
        return t0

    # ------------------------------------------------------------------ control

    def _control_loop(self) -> None:
        while not self._stop.is_set():
            with self._new_state:
                self._new_state.wait(timeout=0.05)
                latest = self._latest
                run = self._run
            if run is None or latest is None:
                continue
            state, wall = latest
            if not self._plant_alive:
                self._abort("lost the plant: its liveliness token is gone")
                continue
            if time.monotonic() - wall > STATE_TIMEOUT:
                self._abort(f"lost the plant: no state for {STATE_TIMEOUT} s")
                continue
            if state.seq == self._consumed_seq or state.stamp < run.next_tick - 1e-6:
                continue
            self._consumed_seq = state.seq
            self._tick(run, state)

    def _tick(self, run: _Run, state) -> None:
        with self._lock:
            if self._run is not run:
                return
            tick = self.mpc.tick(state.stamp, state.pose, state.velocity)
            ref_pose, _ = self.mpc.reference.states([state.stamp])
        run.next_tick += self.dt * math.floor((state.stamp - run.next_tick) / self.dt + 1.0 + 1e-9)
        self._send(tick.setpoints, state.stamp)
        err = float(np.hypot(*(state.pose[:2] - ref_pose[0, :2])))
        head = float(abs(math.remainder(state.pose[2] - ref_pose[0, 2], 2 * math.pi)))
        t_run = state.stamp - run.t0
        if t_run >= 0:
            run.errors.append(err)
            run.heading.append(head)
        if tick.mode == "rest":
            self._abort(f"MPC: {tick.reason}")
            return
        if err > NO_PROGRESS:
            self._abort(f"no progress: {err:.3f} m behind the reference")
            return
        if t_run >= run.trajectory.duration - 1e-9:
            self._finish(run, "done", "")
            return
        if state.stamp >= run.next_status - 1e-9:
            run.next_status += 0.1
            self._status(run, "tracking", t_run, err, head)

    def _send(self, speeds, stamp: float, flags: int = 0) -> None:
        sp = Setpoint(np.asarray(speeds, float), stamp, SETPOINT_TTL, self._seq, flags)
        self._seq = (self._seq + 1) & 0xFFFFFFFF
        data = encode_setpoint(sp)
        self.trace(sp.seq, stamp)
        self._sp_pub.put(data)

    def _status(self, run: _Run, state: str, t: float, err: float, head: float,
                reason: str = "", final: bool = False) -> None:
        doc = {"version": 1, "run": run.id, "state": state, "t": float(t),
               "position_error": float(err), "heading_error": float(head)}
        if reason:
            doc["reason"] = reason
        if final:
            e = np.array(run.errors or [err])
            doc["rms_position_error"] = float(np.sqrt(np.mean(e**2)))
            doc["max_heading_error"] = float(max(run.heading or [head]))
        self._status_pub.put(json.dumps(doc).encode())
        if final:
            self.finished.append(doc)

    def _rest(self) -> None:
        state = self._current_state()
        stamp = state.stamp if state is not None else 0.0
        for _ in range(3):  # best effort: the stream drops under congestion
            self._send(np.zeros(self.robot.n_wheels), stamp, SETPOINT_STOP)

    def _finish(self, run: _Run, state: str, reason: str) -> None:
        with self._lock:
            if self._run is not run:
                return
            self._run = None
            self.mpc.stop()
        self._rest()
        err = run.errors[-1] if run.errors else 0.0
        head = run.heading[-1] if run.heading else 0.0
        latest = self._current_state()
        t = (latest.stamp - run.t0) if latest is not None else 0.0
        self._status(run, state, t, err, head, reason, final=True)

    def _abort(self, reason: str) -> str | None:
        with self._lock:
            run = self._run
        if run is None:
            self._rest()
            return None
        self._finish(run, "aborted", reason)
        return run.id

    def close(self) -> None:
        """Command rest and leave: within a second."""
        self._abort("shutdown")
        self._stop.set()
        with self._new_state:
            self._new_state.notify_all()
        self._control.join(timeout=0.5)
        self.trace.write()
        for entity in (self._token, self._track_q, self._stats_q, self._live_sub,
                       self._state_sub, self._status_pub, self._sp_pub):
            try:
                entity.undeclare()
            except Exception:
                pass
