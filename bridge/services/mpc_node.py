"""``omniwheel mpc --id r1``: the tracking service of one robot.

- ``<prefix>/<id>/track`` (queryable): a TrackRequest ``{"plan": PlanRequest}`` is planned
  by the planner service (``<prefix>/<id>/plan``; a missing ``start`` is the robot's current
  state), ``{"trajectory": PlanReply}`` is tracked as given (its start must be within 0.1 m
  and 0.2 rad of the robot), ``{"cancel": true}`` stops the run. Replies TrackReply, with
  the extension ``t0``: the robot-clock time the run starts at. Cancel is answered in the
  query's own callback, never behind other work. A request while a run is active or being
  prepared gets ``busy`` unless it says ``"preempt": true``. Preparation is capped
  (``messages.MAX_REQUEST_BYTES``, ``MAX_DURATION``, ``PREPARE_TIMEOUT``) and runs on a worker
  thread that takes the controller's lock only between ticks.
- runs one MPC tick on the believed state sample due at the MPC's period (50 Hz: every
  second sample of the plant's 100 Hz; :class:`mpc.tracking.StateGate` drops implausible
  ones), and publishes a version 2 setpoint: the MPC's predicted wheel speeds for 0.3 s
  from the state's stamp, stamped with it; the robot plays each row at its time by its own
  clock, so however late the setpoint arrives (within the skew bound) the row due is the one
  applied;
- publishes TrackStatus on ``<prefix>/<id>/status`` at 10 Hz while tracking and a final one:
  ``done`` within the request's tolerances (default 1 cm RMS, 0.5 deg), ``degraded``
  outside them, ``aborted`` with the cause (MPC late, plant silent, solver failure, no
  progress, cancelled, preempted, shutdown);
- commands rest ("stop now" setpoints) on cancel, on losing the plant (its liveliness token
  gone, or no believed state for 0.3 s), on solver failure past the MPC's fallbacks, when the
  robot makes no progress (0.3 m behind the reference), and at shutdown.
"""

from __future__ import annotations

import itertools
import json
import logging
import math
import re
import threading
from collections import Counter, deque
import time
import uuid
from typing import Any

import msgspec
import numpy as np
from threadpoolctl import threadpool_limits
from msgspec import UNSET
import zenoh

from omniwheel.bridge.client import request_plan
from omniwheel.bridge.wire.codec import (SETPOINT_STOP, CodecError, DropCounter, Setpoint, State,
                                    decode_state, encode_setpoint)
from omniwheel.bridge.transport.net import GcPauses, Keys, Trace, payload_bytes, publisher, reply_error, reply_json
from omniwheel.mpc.controller import SINGLE_TTL, START_PREVIEW, Mpc, MpcSettings
from omniwheel.bridge.wire.messages import (CLIENT_TOKEN, TrackReplyMessage, TrackRequestMessage,
                                       TrackStatusMessage, decode_track_request,
                                       tolerances_of, wire_doc)
from omniwheel.mpc.reference import Reference
from omniwheel.mpc.tracking import RunState, StateGate, TrackRun
from omniwheel.plant.robot import Robot
from omniwheel.planner import PlanError, Trajectory, parse_request
from omniwheel.plant.angles import wrap_angle

__all__ = ["MpcNode"]

log = logging.getLogger(__name__)

STATE_TIMEOUT = 0.3  # s of wall time without a believed state: the plant is silent
LOOP_LATE = 0.3  # s without a pass of the control loop: the MPC itself was late
NO_PROGRESS = 0.3  # m behind the reference: abort
START_TOLERANCE = (0.1, 0.2)  # m, rad between a given trajectory's start and the robot
MAX_DURATION = 120.0  # s of trajectory one run may last
PREPARE_TIMEOUT = 5.0  # s of wall time a track request's preparation may take
DELAY_WINDOW = 25  # setpoints whose delay the next tick expects (their median)
FRESH = 0.015  # s: a state that arrived this close to the fastest delivery is fresh
FINISHED_KEPT = 32  # final statuses the stats queryable answers with
OWNER_WAIT = 1.0  # s the MPC waits to see a requesting client's liveliness token

class OwnerWatch:
    """The liveliness token of the client that owns a run: ``alive`` is set once it has
    been seen, ``gone`` once it disappeared (then ``on_gone()`` is called, from Zenoh's
    thread: it only wakes the control loop, which aborts the run)."""

    def __init__(self, session: zenoh.Session, key: str, on_gone):
        self.key = key
        self.alive = threading.Event()
        self.gone = False
        self._on_gone = on_gone
        self._sub = session.liveliness().declare_subscriber(key, self._on, history=True)

    def _on(self, sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            self.alive.set()
        elif self.alive.is_set():
            self.gone = True
            self._on_gone()

    def close(self) -> None:
        """Stop watching."""
        try:
            self._sub.undeclare()
        except Exception:  # already gone with the session
            pass


def _spread(values: list) -> dict:
    """Median, p99 and max [s] of a run's stage times (zeros when it had none)."""
    v = np.array(values) if values else np.zeros(1)
    return {"count": len(values), "median": float(np.median(v)),
            "p99": float(np.percentile(v, 99)), "max": float(np.max(v))}


class MpcNode:
    """The MPC service of one robot: TrackRequests in, setpoints out at 50 Hz, statuses at 10
    Hz (module doc)."""

    def __init__(self, session: zenoh.Session, robot: Robot, robot_id: str = "r1",
                 prefix: str = "omniwheel", settings: MpcSettings | None = None,
                 plan_timeout: float = 30.0, clock_rate: float = 1.0):
        self.session = session
        self.robot = robot
        self.keys = Keys(robot_id, prefix)
        # a tick's linear algebra is small matrices: BLAS threads beside the control loop
        # only contend with it for the cores (measured in-process with two busy processes:
        # tick median 5.5 ms and p99 21 ms with OpenBLAS's threads, 1.7 and 6.6 ms without)
        self._blas = threadpool_limits(limits=1, user_api="blas")
        self.mpc = Mpc(robot, settings)
        self.dt = self.mpc.settings.dt
        self.plan_timeout = plan_timeout
        self.clock_rate = clock_rate
        self.counter = DropCounter()
        self.gate = StateGate.for_robot(robot, clock_rate)
        self._lock = threading.Lock()
        self._new_state = threading.Condition(self._lock)
        self._latest: tuple[State, float] | None = None  # latest believed state, wall time
        self._consumed_seq: int | None = None
        self._run: TrackRun | None = None
        self._owner: OwnerWatch | None = None  # the active run's client, when it has one
        self._preparing = False
        self._plant_alive = False
        self._stop = threading.Event()
        self._seq = 0
        self._pending: tuple[Any, TrackRequestMessage] | None = None  # for the worker
        self._work = threading.Condition()
        self.finished: deque = deque(maxlen=FINISHED_KEPT)
        self.late_ticks = 0
        self.modes: Counter = Counter()  # ticks by MpcTick.mode
        self.delays: deque = deque(maxlen=5000)  # s, measured state-to-setpoint delay
        self._offsets: deque = deque(maxlen=200)  # wall - stamp / rate of believed states
        self.send_gaps: deque = deque(maxlen=5000)  # s of wall time between a run's setpoints
        self._last_send: float | None = None
        self.tick_walls: deque = deque(maxlen=5000)  # s of wall time per tick of a run
        self.gc_pauses = GcPauses()
        self.trace = Trace(f"mpc-{robot_id}")
        self._sp_pub = publisher(session, self.keys.setpoint, realtime=True)
        self._status_pub = publisher(session, self.keys.status)
        self._state_sub = session.declare_subscriber(self.keys.state, self._on_state)
        self._live_sub = session.liveliness().declare_subscriber(
            f"{self.keys.prefix}/{self.keys.robot_id}/alive/*", self._on_liveliness, history=True)
        self._track_q = session.declare_queryable(self.keys.track, self._on_track)
        self._stats_q = session.declare_queryable(self.keys.stats("mpc"), self._on_stats)
        self._run_plan: tuple[str, float, Reference] | None = None  # (run, t0, reference)
        self._plan_q = session.declare_queryable(self.keys.run_plan, self._on_run_plan)
        self._token = session.liveliness().declare_token(self.keys.alive("mpc"))
        self._control = threading.Thread(target=self._control_loop, name="mpc-control",
                                         daemon=True)
        self._worker = threading.Thread(target=self._request_loop, name="mpc-requests",
                                        daemon=True)
        self._control.start()
        self._worker.start()

    # ------------------------------------------------------------------ inputs

    def _on_state(self, sample) -> None:
        wall = time.monotonic()
        try:
            st = decode_state(payload_bytes(sample), self.robot.n_wheels)
        except CodecError as err:
            self.counter.drop("state", err.reason)
            return
        except Exception:
            self.counter.drop("state", "unreadable")
            return
        with self._new_state:
            reason = self.gate.offer(wall, st.stamp, st.pose)
            if reason is not None:
                self.counter.drop("state", reason)
                return
            self.counter.accept("state")
            self._latest = (st, wall)
            self._offsets.append(wall - st.stamp / self.clock_rate)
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
            delays = np.array(self.delays) if self.delays else np.zeros(1)
            gaps = np.array(self.send_gaps) if self.send_gaps else np.zeros(1)
            walls = np.array(self.tick_walls) if self.tick_walls else np.zeros(1)
        reply_json(query, self.keys.stats("mpc"), {
            "role": "mpc", "run": run, "finished": len(self.finished),
            "runs": {doc["run"]: doc for doc in list(self.finished)},
            "late_ticks": self.late_ticks, "tick_modes": dict(self.modes),
            "state_gate": dict(self.gate.counts),
            "delay_median": float(np.median(delays)), "delay_max": float(np.max(delays)),
            "send_gap_p99": float(np.percentile(gaps, 99)), "send_gap_max": float(np.max(gaps)),
            "tick_wall_p99": float(np.percentile(walls, 99)), "tick_wall_max": float(np.max(walls)),
            "gc": self.gc_pauses.snapshot(),
            **self.counter.snapshot()})

    def _on_run_plan(self, query) -> None:
        """Extension (docs/protocol.md): the active run's id, start (robot time) and planned
        poses; ``"run": null`` when none is active."""
        with self._lock:
            active = self._run_plan if self._run is not None else None
        doc: dict = {"version": 1, "run": None}
        if active is not None:
            run, t0, reference = active
            t, pose = reference.path()
            doc = {"version": 1, "run": run, "t0": t0, "t": t.tolist(), "pose": pose.tolist()}
        reply_json(query, self.keys.run_plan, doc)

    def _on_track(self, query) -> None:
        """Answer at once what needs no work (malformed, cancel, busy); hand the rest to the
        worker."""
        try:
            msg = decode_track_request(payload_bytes(query))
            if msg.cancel:
                run = self._cancel(msg.run)
                reply_json(query, self.keys.track, wire_doc(TrackReplyMessage(
                    1, run, True, cancelled=msg.run is None or run is not None)))
                return
            with self._work:
                with self._lock:
                    active = self._run is not None
                if (self._preparing or self._pending is not None
                        or (active and not msg.preempt)):
                    raise PlanError("busy", "a run is active or being prepared; cancel it, or "
                                            "send the request with \"preempt\": true")
                self._preparing = True
                self._pending = (query, msg)
                self._work.notify()
                return  # the worker replies
        except PlanError as err:
            reply_error(query, err.code, err.message, err.field)
        except Exception as exc:  # never let a request take the service down
            log.exception("track request failed")
            reply_error(query, "solver_failed", f"internal error: {exc}")
        query.drop()

    # ------------------------------------------------------------------ requests

    def _request_loop(self) -> None:
        while not self._stop.is_set():
            with self._work:
                if self._pending is None:
                    self._work.wait(timeout=0.2)
                    continue
                query, msg = self._pending
                self._pending = None
            try:
                self._serve_track(query, msg)
            except PlanError as err:
                reply_error(query, err.code, err.message, err.field)
            except Exception as exc:
                log.exception("track request failed")
                reply_error(query, "solver_failed", f"internal error: {exc}")
            finally:
                with self._work:
                    self._preparing = False
                try:
                    query.drop()
                except Exception:
                    pass

    def _serve_track(self, query, msg: TrackRequestMessage) -> None:
        if (msg.plan is UNSET) == (msg.trajectory is UNSET):
            raise PlanError("invalid_request", "a TrackRequest holds exactly one of plan, "
                                               "trajectory or cancel", "plan")
        tolerances = tolerances_of(msg)
        owner = self._watch_owner(msg.client) if msg.client is not None else None
        try:
            self._prepare_and_start(query, msg, tolerances, owner)
        except BaseException:
            if owner is not None:
                owner.close()
            raise

    def _watch_owner(self, key: str) -> "OwnerWatch":
        """Watch the liveliness token ``key`` of the client that asks for a run; refuse a
        key outside ``<prefix>/<id>/alive/client/`` or a token that is not alive."""
        prefix = self.keys.client("")
        token = key[len(prefix):] if key.startswith(prefix) else ""
        if not re.fullmatch(CLIENT_TOKEN, token):
            raise PlanError("invalid_request", f"client must be a liveliness token key "
                                               f"{prefix}<token> (letters, digits, _ or -), "
                                               f"got {key[:80]!r}", "client")
        watch = OwnerWatch(self.session, key, self._wake)
        if not watch.alive.wait(OWNER_WAIT):
            watch.close()
            raise PlanError("invalid_request", f"the client's liveliness token {key} is not "
                                               "alive: declare it before asking for a run "
                                               "(on a secured router, the operator's role "
                                               "must allow it: rerun `omniwheel secure init "
                                               "DIR`)", "client")
        return watch

    def _wake(self) -> None:
        with self._new_state:
            self._new_state.notify()

    def _prepare_and_start(self, query, msg: TrackRequestMessage, tolerances,
                           owner: "OwnerWatch | None") -> None:
        state = self._current_state()
        if state is None:
            raise PlanError("infeasible", "no state from the robot: is the plant running?")
        if msg.plan is not UNSET:
            traj = self._plan(msg.plan, state)
        else:
            try:
                traj = Trajectory.from_json(msg.trajectory)
            except ValueError as exc:
                raise PlanError("invalid_request", str(exc), "trajectory") from None
            if traj.n_wheels != self.robot.n_wheels:
                raise PlanError("invalid_request", "the trajectory is for another robot",
                                "trajectory.wheel_speed")
            gap = float(np.hypot(*(traj.pose[0, :2] - state.pose[:2])))
            turn = abs(wrap_angle(traj.pose[0, 2] - state.pose[2]))
            if gap > START_TOLERANCE[0] or turn > START_TOLERANCE[1]:
                raise PlanError("invalid_request", f"the trajectory starts {gap:.3f} m and "
                                                   f"{turn:.3f} rad from the robot",
                                "trajectory.pose")
        if not traj.duration <= MAX_DURATION:
            raise PlanError("invalid_request", f"the trajectory lasts {traj.duration:.1f} s; a "
                                               f"run lasts at most {MAX_DURATION:g} s",
                            "trajectory.t")
        try:  # the heavy part, between ticks of a running run
            prepared = self.mpc.prepare(traj, self._lock,
                                        time.monotonic() + PREPARE_TIMEOUT)
        except TimeoutError as exc:
            raise PlanError("timeout", str(exc)) from None
        if owner is not None and owner.gone:
            raise PlanError("invalid_request", "the client went away (its liveliness token "
                                               "is gone) before its run started", "client")
        run_id = uuid.uuid4().hex[:12]
        t0 = self._start(run_id, traj, prepared, tolerances, owner)
        reference = prepared[0]
        reply_json(query, self.keys.track, wire_doc(TrackReplyMessage(
            1, run_id, True, duration=reference.end, t0=t0, tail=reference.tail)))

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
            # the MPCs' lane: never queued behind one-off plan requests
            return request_plan(self.session, self.keys, plan, self.plan_timeout,
                                self.keys.plan_mpc)
        except PlanError as err:
            if err.field:  # the planner names a field of the PlanRequest: here it is in "plan"
                err.field = f"plan.{err.field}"
            raise

    def _current_state(self):
        with self._lock:
            return None if self._latest is None else self._latest[0]

    def _fresh_state(self, timeout: float = 1.0) -> None:
        """Wait (at most ``timeout``) for a state that arrived as fast as the fastest seen:
        after a preparation (which holds the interpreter for long stretches) the states
        received meanwhile may be a backlog, and a run started from a stale one would start
        its clock in the robot's past."""
        deadline = time.monotonic() + timeout
        with self._new_state:
            while True:
                if self._latest is not None and self._offsets:
                    st, wall = self._latest
                    lag = (wall - st.stamp / self.clock_rate) - min(self._offsets)
                    if lag <= FRESH and time.monotonic() - wall <= FRESH:
                        return
                left = deadline - time.monotonic()
                if left <= 0:
                    return
                self._new_state.wait(left)

    def _start(self, run_id: str, traj: Trajectory, prepared, tolerances,
               owner: "OwnerWatch | None" = None) -> float:
        with self._lock:
            previous = self._run
        if previous is not None:
            self._abort(f"preempted by run {run_id}", rest=False)
        self._fresh_state()
        with self._lock:
            assert self._latest is not None  # _fresh_state waited for one
            latest = self._latest[0]
            # the first tick is the next state's, START_PREVIEW periods before the plan
            t0 = latest.stamp + (1 + START_PREVIEW) * self.dt
            lim = self.mpc.wheel_limit
            self.mpc.install(prepared, t0)
            self.mpc.reset(last_sent=np.clip(latest.wheel_speed, -lim, lim))
            self._run = TrackRun(run_id, prepared[0].end, t0, tolerances)
            self._run.next_tick = t0 - START_PREVIEW * self.dt
            self._run_plan = (run_id, t0, prepared[0])
            self._owner = owner
            self._last_send = None
            self._loop_wall = time.monotonic()
        return t0

    # ------------------------------------------------------------------ control

    def _control_loop(self) -> None:
        self._loop_wall = time.monotonic()
        while not self._stop.is_set():
            with self._new_state:
                self._new_state.wait(timeout=0.05)
                latest = self._latest
                run = self._run
            now = time.monotonic()
            gap, self._loop_wall = now - self._loop_wall, now
            if run is None or latest is None:
                continue
            state, wall = latest
            if gap > LOOP_LATE:
                self._abort(f"MPC late: its control loop did not run for {gap:.2f} s (the "
                            "machine is overloaded or the process was stopped)")
                continue
            if not self._plant_alive:
                self._abort("plant silent: its liveliness token is gone")
                continue
            owner = self._owner
            if owner is not None and owner.gone:
                self._abort(f"client gone: its liveliness token {owner.key} disappeared "
                            "(the client was stopped or lost its network)")
                continue
            if now - wall > STATE_TIMEOUT:
                dropped = sum(v for k, v in self.gate.counts.items() if k != "accepted")
                self._abort(f"plant silent: no believed state for {now - wall:.2f} s"
                            + (f" ({dropped} implausible states dropped)" if dropped else ""))
                continue
            if state.seq == self._consumed_seq or state.stamp < run.next_tick - 1e-6:
                continue
            self._consumed_seq = state.seq
            self._tick(run, state, wall)

    def _tick(self, run: TrackRun, state, arrived: float) -> None:
        w0 = time.perf_counter()
        woke = time.monotonic()
        with self._lock:
            if self._run is not run:
                return
            fastest = min(self._offsets) if self._offsets else None
            tick = self.mpc.tick(state.stamp, state.pose, state.velocity,
                                 self._expected_delay())
            reference = self.mpc.reference
            assert reference is not None  # the run's trajectory is installed
            ref_pose, _ = reference.states([state.stamp])
            sp = self.mpc.setpoint(tick, state.stamp, self._seq)
        self.modes[tick.mode.value] += 1
        wall = time.perf_counter() - w0
        self.tick_walls.append(wall)
        run.tick_walls.append(wall)
        due = run.next_tick
        missed = math.floor((state.stamp - due) / self.dt + 1e-9)
        if missed > 0:
            self.late_ticks += missed
            run.late_ticks += missed
        run.next_tick = due + self.dt * (missed + 1)
        w1 = time.perf_counter()
        self._send_plan(sp, fastest)
        stages = run.stages
        if fastest is not None:
            stages["receive"].append(arrived - state.stamp / self.clock_rate - fastest)
        stages["wake"].append(woke - arrived)
        stages["solve"].append(wall)
        stages["send"].append(time.perf_counter() - w1)
        err = float(np.hypot(*(state.pose[:2] - ref_pose[0, :2])))
        head = float(abs(wrap_angle(state.pose[2] - ref_pose[0, 2])))
        run.record(state.stamp, err, head)
        t_run = state.stamp - run.t0
        if tick.mode == "rest":
            self._abort(f"MPC: {tick.reason}")
            return
        if err > NO_PROGRESS:
            self._abort(f"no progress: {err:.3f} m behind the reference")
            return
        if run.complete(state.stamp):
            verdict, reason = run.verdict()
            self._finish(run, verdict, reason)
            return
        if run.status_due(state.stamp):
            self._status(run, RunState.TRACKING, t_run, err, head)

    def _expected_delay(self) -> float:
        """The robot-clock time from a state's stamp until its setpoint arrives, as this
        node measured it over its last :data:`DELAY_WINDOW` setpoints (their median; 0
        before any): the MPC plays the previous sequence until then (``Mpc.tick``)."""
        if not self.delays:
            return 0.0
        recent = list(itertools.islice(reversed(self.delays), DELAY_WINDOW))
        return float(np.median(recent))

    def _delay(self, stamp: float, offset: float | None) -> float:
        """The robot-clock time from ``stamp`` until a setpoint sent now arrives: the wall
        clock now against ``offset``, the smallest recent wall-minus-stamp offset of believed
        states (the fastest delivery seen; None: none yet), in [0, 0.2] s."""
        if offset is None:
            return 0.0
        d = (time.monotonic() - offset) * self.clock_rate - stamp
        return min(max(d, 0.0), 0.2)

    def _send_plan(self, sp: Setpoint, fastest: float | None) -> None:
        """Send this tick's setpoint (``Mpc.setpoint``: with a sequence when the MPC has a
        plan), noting how late it will arrive on the robot's clock (``fastest``: the tick's
        fastest delivery seen, :meth:`_delay`)."""
        if sp.sequence is not None:
            self.delays.append(self._delay(sp.stamp, fastest))
            now = time.monotonic()
            if self._last_send is not None:
                self.send_gaps.append(now - self._last_send)
            self._last_send = now
        self._put(sp)

    def _send(self, speeds, stamp: float, ttl: float, flags: int = 0) -> None:
        self._put(Setpoint(np.asarray(speeds, float), stamp, ttl, self._seq, flags))

    def _put(self, sp: Setpoint) -> None:
        self._seq = (self._seq + 1) & 0xFFFFFFFF
        self.trace(sp.seq, sp.stamp)
        self._sp_pub.put(encode_setpoint(sp))

    def _status(self, run: TrackRun, state: RunState, t: float, err: float, head: float,
                reason: str = "", final: bool = False) -> None:
        msg = TrackStatusMessage(run=run.id, state=state.value, t=float(t),
                                 position_error=float(err), heading_error=float(head),
                                 reason=reason)
        if final:
            m = run.metrics()
            msg = msgspec.structs.replace(
                msg, rms_position_error=m["rms_position_error"] if run.errors else float(err),
                max_heading_error=m["max_heading_error"] if run.errors else float(head),
                tolerances={"rms_position_error": run.tolerances.rms_position_error,
                            "max_heading_error": run.tolerances.max_heading_error})
        doc = wire_doc(msg)
        if final:
            # kept before it goes out: a client that asks the stats on the final status
            # finds the record (it missed it once, asking in between); the stats' copy also
            # says how long this run's ticks took (not on the wire)
            walls = np.array(run.tick_walls) if run.tick_walls else np.zeros(1)
            self.finished.append({**doc, "tick_wall": {
                "count": len(run.tick_walls), "median": float(np.median(walls)),
                "p99": float(np.percentile(walls, 99)), "max": float(np.max(walls))},
                "tick_stages": {name: _spread(values) for name, values in run.stages.items()},
                "late_ticks": run.late_ticks})
        self._status_pub.put(json.dumps(doc).encode())

    def _rest(self) -> None:
        state = self._current_state()
        stamp = state.stamp if state is not None else 0.0
        for _ in range(3):  # best effort: the stream drops under congestion
            self._send(np.zeros(self.robot.n_wheels), stamp, SINGLE_TTL, SETPOINT_STOP)

    def _finish(self, run: TrackRun, state: RunState, reason: str, rest: bool = True) -> None:
        with self._lock:
            if self._run is not run:
                return
            self._run = None
            owner, self._owner = self._owner, None
            self.mpc.stop()
        if owner is not None:
            owner.close()
        if rest:
            self._rest()
        err = run.errors[-1] if run.errors else 0.0
        head = run.heading[-1] if run.heading else 0.0
        latest = self._current_state()
        t = (latest.stamp - run.t0) if latest is not None else 0.0
        self._status(run, state, t, err, head, reason, final=True)

    def _cancel(self, run_id: str | None) -> str | None:
        """Cancel the active run (only if it is ``run_id``, when given); its id, or None."""
        if run_id is None:
            return self._abort("cancelled")
        with self._lock:
            run = self._run
        if run is None or run.id != run_id:
            return None
        self._finish(run, RunState.ABORTED, "cancelled")
        return run.id

    def _abort(self, reason: str, rest: bool = True) -> str | None:
        with self._lock:
            run = self._run
        if run is None:
            if rest:
                self._rest()
            return None
        self._finish(run, RunState.ABORTED, reason, rest)
        return run.id

    def close(self) -> None:
        """Command rest and leave: within a second."""
        self._abort("shutdown")
        self._stop.set()
        with self._new_state:
            self._new_state.notify_all()
        with self._work:
            self._work.notify_all()
        self._control.join(timeout=0.5)
        self.gc_pauses.close()
        self.trace.write()
        for entity in (self._token, self._track_q, self._stats_q, self._plan_q, self._live_sub,
                       self._state_sub, self._status_pub, self._sp_pub):
            try:
                entity.undeclare()
            except Exception:
                pass
