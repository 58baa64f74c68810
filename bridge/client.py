"""Client side: plan over Zenoh, have it tracked, follow the run.

:func:`track` is what ``omniwheel track`` and ``omniwheel demo`` run: it reads the robot's
state, asks the planner for a plan from there (``<prefix>/<id>/plan``), hands the trajectory to
the MPC (``<prefix>/<id>/track``), follows TrackStatus to the end and records the robot's
path from its State stream.

**A run belongs to the client that started it.** :func:`track` declares a liveliness token
(``<prefix>/<id>/alive/client/<token>``) and names it in the TrackRequest (``client``): the MPC
aborts the run, reason ``client gone``, when the token disappears (the client was killed, or
lost its network). When its ``cancel`` event is set (the command line sets it on SIGINT and
SIGTERM), it cancels its run, waits for the MPC's final status and returns it. ``detach=True``
starts a run that outlives its client, on purpose.

:func:`wait_for_services` waits until the services a command needs have declared their
liveliness tokens, and names the missing one when they do not come.
"""

from __future__ import annotations

import json
import logging
import threading
import time
import uuid
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np
import zenoh

from omniwheel.bridge.wire.codec import CodecError, decode_state, peek_wheels
from omniwheel.bridge.wire.messages import status_problem
from omniwheel.bridge.transport.net import Keys, first_reply, payload_bytes
from omniwheel.mpc.tracking import RunState, StateGate
from omniwheel.planner import PlanError, Trajectory
from omniwheel.plant.errors import OmniwheelError

_FINAL = {s.value for s in RunState if s.final}
#: s to wait after a run's final status for the State of the plan's end
END_WAIT = 1.0
STATUS_SILENCE = 1.0  # s without a status: ask the MPC for the run's outcome
#: s between the MPC's liveliness token going and "MPC gone", while the plant's stays: a
#: router that is lost takes every token at once, the MPC's alone goes when it dies
MPC_GONE_GRACE = 0.3
CANCEL_WAIT = 3.0  # s a cancelling client waits for the MPC's final status
REST_WAIT = 2.0  # s it then waits to see the robot at rest

__all__ = ["MissingService", "RunReport", "WrongRobot", "cancel_run",
           "latest_state", "request_plan", "run_outcome", "start_detached", "start_run", "track",
           "wait_for_services"]

log = logging.getLogger(__name__)


class MissingService(OmniwheelError, ConnectionError):
    """A service a command needs did not appear within the wait (names it)."""


class WrongRobot(OmniwheelError, ValueError):
    """The robot on the wire is not the one the robot file describes (``field``: robot)."""

    field = "robot"


@dataclass
class RunReport:
    """A tracked run as the client saw it.

    run : the MPC's run id; trajectory : the plan tracked; final : the last TrackStatus
    (done, degraded or aborted); path_t (m,) : robot clock [s] of the recorded states;
    path (m, 3) : their poses; t0 : robot clock at the plan's start [s]; dropped : malformed
    or implausible messages by reason; cancelled : the client cancelled the run; at_rest :
    after a cancel, whether the robot was then seen at rest; duration : the run's [s], the
    plan's and ``tail``, the seconds past its end over which a plan that ends moving is
    brought to rest (docs/mpc.md, "The end of a plan")."""

    run: str
    trajectory: Trajectory
    final: dict
    path_t: np.ndarray = field(default_factory=lambda: np.zeros(0))
    path: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    t0: float = 0.0
    dropped: dict = field(default_factory=dict)
    cancelled: bool = False
    at_rest: bool = False
    duration: float | None = None
    tail: float = 0.0

    def __post_init__(self):
        if self.duration is None:
            self.duration = self.trajectory.duration

    @property
    def reference_path(self) -> tuple[np.ndarray, np.ndarray]:
        """The run's reference: times from its start (m,) and poses (m, 3), the plan's
        samples and its tail's (``mpc.reference.Reference.path``)."""
        from omniwheel.mpc.reference import Reference

        return Reference(self.trajectory, 0.0, self.tail).path()

    @property
    def end_pose(self) -> np.ndarray:
        """Where the run's reference ends (x, y, phi), at rest: the plan's end, or its
        tail's."""
        return self.reference_path[1][-1]

    @property
    def ok(self) -> bool:
        """Whether the run ended ``done`` (within its tolerances)."""
        return self.final.get("state") == "done"


def _error(reply) -> PlanError:
    raw = b""
    try:
        raw = reply.err.payload.to_bytes()
        err = json.loads(raw)["error"]
        return PlanError(err.get("code", "solver_failed"), err.get("message", ""),
                         err.get("field"))
    except (ValueError, KeyError, TypeError):
        # not the protocol's error object: Zenoh's own (a timeout, a denied query), quoted
        text = raw[:200].decode("utf-8", "replace")
        return PlanError("solver_failed", f"unreadable error reply: {text!r}")


#: what serves each need: the liveliness roles that do, and who starts one
_SERVICES = {"plant": (("plant", "robot"), "the robot (its plant or robot bridge)",
                       "omniwheel plant --id {id}"),
             "mpc": (("mpc",), "the MPC", "omniwheel mpc --id {id}"),
             "planner": (("planner",), "the planner", "omniwheel planner")}


def wait_for_services(session: zenoh.Session, keys: Keys, needs=("plant", "mpc", "planner"),
                      timeout: float = 30.0, stop: threading.Event | None = None) -> None:
    """Wait until robot ``keys.robot_id``'s services in ``needs`` (``plant``, ``mpc``,
    ``planner``) have declared their liveliness tokens; raise :class:`MissingService`
    naming the first missing one after ``timeout`` s, or KeyboardInterrupt when ``stop``
    is set."""
    deadline = time.monotonic() + timeout
    selector = f"{keys.prefix}/{keys.robot_id}/alive/*"
    while True:
        roles = set()
        for reply in session.liveliness().get(selector, timeout=0.5):
            if reply.ok is not None:
                roles.add(str(reply.ok.key_expr).rsplit("/", 1)[-1])
        missing = [n for n in needs if not roles & set(_SERVICES[n][0])]
        if not missing:
            return
        if stop is not None and stop.is_set():
            raise KeyboardInterrupt
        if time.monotonic() >= deadline:
            roles_of, what, how = _SERVICES[missing[0]]
            raise MissingService(
                f"{what} of robot {keys.robot_id} did not appear within {timeout:g} s (no "
                f"liveliness token {keys.alive(roles_of[0])}): is `omniwheel up` (or `"
                + how.format(id=keys.robot_id) + "`) running?")
        time.sleep(0.2)


def latest_state(session: zenoh.Session, keys: Keys, wheels: int, timeout: float = 5.0,
                 at_rest: bool = False):
    """The robot's next State; with ``at_rest``, the first one at rest (|v| < 1 mm/s and
    |omega| < 1 mrad/s), so that a plan made from it still starts where the robot is.
    Raises :class:`WrongRobot` at once if the robot's states carry another number of wheels
    than ``wheels``, PlanError ``timeout`` if no state comes."""
    got = threading.Event()
    box: dict[str, Any] = {}

    def on_state(sample):
        data = payload_bytes(sample)
        try:
            st = decode_state(data, wheels)
        except CodecError:
            n = peek_wheels(data)
            if n is not None and n != wheels and "wrong" not in box:
                box["wrong"] = n
                got.set()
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
                                       f"{keys.state} within {timeout:g} s: is the plant (or "
                                       "robot bridge) running?")
    finally:
        sub.undeclare()
    if "state" not in box:
        raise WrongRobot(f"the robot on {keys.state} has {box['wrong']} wheels; the robot "
                         f"file has {wheels}: give the robot's own file (--robot FILE)")
    return box["state"]


def request_plan(session, keys: Keys, request: dict, timeout: float = 30.0,
                 key: str | None = None) -> Trajectory:
    """Ask the planner on ``key`` (default ``keys.plan``) for ``request`` (a PlanRequest
    object); raises :class:`planner.PlanError` with the planner's code, or ``timeout`` when
    none answered. The request tells the planner how long this client waits (``budget``,
    unless it sets one) and names a liveliness token held while it waits (``client``): a
    plan this client stops waiting for (timed out, interrupted, killed) is stopped."""
    started = time.monotonic()
    key = key or keys.plan
    request = {"budget": min(timeout, 3600.0), **request}
    token = None
    if "client" not in request:
        request["client"] = keys.client(uuid.uuid4().hex[:16])
        token = session.liveliness().declare_token(request["client"])
    try:
        reply = first_reply(session, key, json.dumps(request).encode(), timeout)
    finally:
        if token is not None:
            token.undeclare()
    if reply is None:
        waited = time.monotonic() - started
        raise PlanError("timeout", f"no planner answered on {key}"
                        + (f" within {timeout:g} s" if waited >= timeout - 0.5 else
                           f" (no planner serves it: asked for {waited:.1f} s)"))
    if reply.ok is not None:
        return Trajectory.from_json(reply.ok.payload.to_bytes())
    raise _error(reply)


def run_outcome(session: zenoh.Session, keys: Keys, run: str, timeout: float = 1.0):
    """The final TrackStatus of ``run`` as the MPC keeps it (its stats queryable), or None."""
    try:
        reply = first_reply(session, keys.stats("mpc"), None, timeout, retry_after=())
        if reply is None or reply.ok is None:
            return None
        doc = json.loads(reply.ok.payload.to_bytes()).get("runs", {}).get(run)
    except (ValueError, AttributeError, TypeError, zenoh.ZError):
        return None
    return doc if status_problem(doc) is None and doc.get("state") in _FINAL else None


def cancel_run(session: zenoh.Session, keys: Keys, run: str | None = None,
               timeout: float = 5.0) -> dict:
    """Send a cancel TrackRequest (only of ``run`` when given) and return the MPC's reply
    (``cancelled``: whether a run was cancelled, ``run``: its id)."""
    body: dict[str, Any] = {"version": 1, "cancel": True}
    if run is not None:
        body["run"] = run
    for r in session.get(keys.track, payload=json.dumps(body).encode(), timeout=timeout):
        if r.ok is None:
            raise _error(r)
        return json.loads(r.ok.payload.to_bytes())
    raise PlanError("timeout", f"no MPC answered the cancel on {keys.track} within "
                               f"{timeout:g} s")


class _Follower:
    """The client's view of one run: statuses (checked, counted when malformed), states
    (through the optional :class:`StateGate`) and the final status."""

    def __init__(self, session, keys: Keys, wheels: int, gate: StateGate | None):
        self.keys, self.wheels, self.gate = keys, wheels, gate
        self.lock = threading.Lock()
        self.done = threading.Event()
        self.run: str | None = None
        self.last: dict | None = None
        self.final: dict | None = None
        self.heard = time.monotonic()
        self.path_t: list[float] = []
        self.path: list[np.ndarray] = []
        self.dropped: dict[str, int] = {}
        self.alive: set[str] = set()  # the robot's services' tokens seen now
        self.mpc_lost: float | None = None  # when the MPC's token went (monotonic)
        self._subs = [session.declare_subscriber(keys.status, self._on_status),
                      session.declare_subscriber(keys.state, self._on_state),
                      session.liveliness().declare_subscriber(
                          f"{keys.prefix}/{keys.robot_id}/alive/*", self._on_token,
                          history=True)]

    def _on_token(self, sample) -> None:
        role = str(sample.key_expr).rsplit("/", 1)[-1]
        with self.lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self.alive.add(role)
                if role == "mpc":
                    self.mpc_lost = None
            else:
                self.alive.discard(role)
                if role == "mpc":
                    self.mpc_lost = time.monotonic()

    def mpc_gone(self, now: float) -> bool:
        """Whether the MPC died: its token gone for :data:`MPC_GONE_GRACE` while the plant's
        stays (a lost router takes both)."""
        with self.lock:
            return (self.mpc_lost is not None and now - self.mpc_lost > MPC_GONE_GRACE
                    and "plant" in self.alive)

    def _drop(self, reason: str) -> None:
        with self.lock:
            self.dropped[reason] = self.dropped.get(reason, 0) + 1

    def _on_status(self, sample) -> None:
        try:
            doc = json.loads(payload_bytes(sample))
        except (ValueError, UnicodeDecodeError, RecursionError):
            self._drop("status:malformed")
            return
        problem = status_problem(doc)
        if problem is not None:
            self._drop(f"status:{problem}")
            return
        with self.lock:
            if doc["run"] != self.run:
                return
            self.last = doc
            self.heard = time.monotonic()
        if doc["state"] in _FINAL:
            self.finish(doc)

    def _on_state(self, sample) -> None:
        try:
            st = decode_state(payload_bytes(sample), self.wheels)
        except CodecError as err:
            self._drop(f"state:{err.reason}")
            return
        with self.lock:
            if self.gate is not None:
                reason = self.gate.offer(time.monotonic(), st.stamp, st.pose)
                if reason is not None:
                    self.dropped[f"state:{reason}"] = self.dropped.get(f"state:{reason}", 0) + 1
                    return
            self.path_t.append(st.stamp)
            self.path.append(st.pose.copy())

    def wait_for_stamp(self, stamp: float, timeout: float) -> bool:
        """Wait until a State of robot time ``stamp`` or later is in the path (at most
        ``timeout`` s); whether one is."""
        deadline = time.monotonic() + timeout
        while True:
            with self.lock:
                if self.path_t and self.path_t[-1] >= stamp - 1e-9:
                    return True
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.005)

    def finish(self, doc: dict) -> None:
        """Take ``doc`` as the run's final status (the first one only)."""
        with self.lock:
            if self.final is None:
                self.final = doc
        self.done.set()

    def close(self) -> None:
        for sub in self._subs:
            sub.undeclare()


def _start_run(session, keys: Keys, traj: Trajectory, tolerances, owner: str | None) -> dict:
    """Send the TrackRequest of ``traj`` and return the MPC's TrackReply."""
    body: dict[str, Any] = {"version": 1, "trajectory": traj.to_json()}
    if tolerances is not None:
        body["tolerances"] = tolerances
    if owner is not None:
        body["client"] = owner
    else:
        body["detach"] = True
    for r in session.get(keys.track, payload=json.dumps(body).encode(), timeout=30.0):
        if r.ok is None:
            raise _error(r)
        try:
            reply = json.loads(r.ok.payload.to_bytes())
            if not isinstance(reply, dict) or not isinstance(reply.get("run"), str):
                raise ValueError
        except (ValueError, UnicodeDecodeError):
            raise PlanError("solver_failed", "unreadable TrackReply from the MPC") from None
        return reply
    raise PlanError("timeout", f"no MPC answered on {keys.track}")


def _follow(session, keys: Keys, f: _Follower, run: str, lasts: float, deadline: float,
            cancel: threading.Event | None, on_progress) -> bool | None:
    """Wait for the end of the run (``lasts`` s long); when the client cancelled it, whether
    the robot was seen at rest after (else None). A final status missed (a router restart, say) is asked of the
    MPC."""
    asked = 0.0
    while not f.done.wait(0.1):
        if on_progress is not None and f.last is not None:
            on_progress(float(f.last.get("t", 0.0)), lasts)
        now = time.monotonic()
        if cancel is not None and cancel.is_set():
            return _cancel_and_wait(session, keys, f, run)
        if f.mpc_gone(now):
            f.finish({"version": 1, "run": run, "state": "aborted",
                      "reason": f"MPC gone: its liveliness token {keys.alive('mpc')} "
                                "disappeared during the run (the robot's watchdog stops "
                                "the wheels)"})
            break
        if now - f.heard > STATUS_SILENCE and now - asked > STATUS_SILENCE:
            asked = now  # statuses stopped (router restart, MPC gone): ask for the outcome
            outcome = run_outcome(session, keys, run)
            if outcome is not None:
                f.finish(outcome)
                break
        if now > deadline:
            silent = now - f.heard
            raise PlanError("timeout", f"run {run} did not finish in time" + (
                f": no status for {silent:.1f} s and the MPC did not answer (router lost, "
                "or the MPC is gone)" if silent > STATUS_SILENCE else ""))
    return None


def _cancel_and_wait(session, keys: Keys, f: _Follower, run: str) -> bool:
    """Cancel ``run``, wait for its final status (from the stream, else the stats) and for
    the robot at rest; returns whether it was seen at rest within :data:`REST_WAIT`."""
    log.info("cancelling run %s", run)
    try:
        cancel_run(session, keys, run, timeout=CANCEL_WAIT)
    except PlanError as err:
        log.warning("cancel of run %s: %s", run, err.message)
    if not f.done.wait(CANCEL_WAIT):
        outcome = run_outcome(session, keys, run)
        f.finish(outcome if outcome is not None else {
            "version": 1, "run": run, "state": "aborted",
            "reason": "cancelled (the MPC did not confirm: no final status)"})
    try:
        latest_state(session, keys, f.wheels, timeout=REST_WAIT, at_rest=True)
    except (PlanError, WrongRobot):
        log.warning("run %s cancelled, but the robot was not seen at rest within %g s", run,
                    REST_WAIT)
        return False
    log.info("run %s cancelled; the robot is at rest", run)
    return True


def _plan_from_here(session, keys: Keys, request: dict, wheels: int,
                    trajectory: Trajectory | None):
    """(plan, state): ``request`` planned from the robot's current state (at rest unless the
    request gives its start), or ``trajectory`` as given (from rest)."""
    request = dict(request)
    state = latest_state(session, keys, wheels, timeout=10.0,
                         at_rest="start" not in request or trajectory is not None)
    if trajectory is not None:
        return trajectory, state
    if "start" not in request:
        request["start"] = {"pose": [float(v) for v in state.pose],
                            "velocity": [float(v) for v in state.velocity]}
    traj = request_plan(session, keys, request)
    s = traj.solver
    log.info("plan received: %s, %.2f s%s", traj.status, traj.duration,
             f" ({s.name}, {s.iterations} iterations, {s.wall_time:.2f} s)" if s else "")
    return traj, state


def start_detached(session: zenoh.Session, keys: Keys, request: dict, wheels: int,
                   tolerances: dict | None = None) -> tuple[dict, Trajectory]:
    """Plan ``request`` from where the robot stands and start a run that outlives this
    client (``"detach": true``); returns (TrackReply, plan) without following the run.
    Stop it with :func:`cancel_run`."""
    return start_run(session, keys, request, wheels, None, tolerances)


def start_run(session: zenoh.Session, keys: Keys, request: dict, wheels: int,
              owner: str | None, tolerances: dict | None = None) -> tuple[dict, Trajectory]:
    """Plan ``request`` from where the robot stands (at rest) and start its run, owned by
    the liveliness token ``owner`` the caller holds (the MPC ends the run when it goes), or
    detached when None; returns (TrackReply, plan) without following the run."""
    traj, _ = _plan_from_here(session, keys, request, wheels, None)
    reply = _start_run(session, keys, traj, tolerances, owner)
    log.info("run %s started%s (%.2f s)", reply["run"], "" if owner else " detached",
             traj.duration)
    return reply, traj


def track(session: zenoh.Session, keys: Keys, request: dict, wheels: int,
          on_progress: Callable[[float, float], None] | None = None,
          timeout_factor: float = 3.0, on_start=None, robot=None,
          tolerances: dict | None = None, recorder=None,
          trajectory: Trajectory | None = None, cancel: threading.Event | None = None,
          detach: bool = False) -> RunReport:
    """Plan ``request`` from the robot's current state and track it; block until the run ends.

    Status messages that are malformed are dropped and counted, never trusted; a final status
    missed (a router restart, say) is asked of the MPC. With ``robot``, robot states are
    passed through :class:`mpc.tracking.StateGate` before they enter the recorded path.
    With ``recorder`` (a :class:`bridge.recording.Recorder`, subscribed before the call), the
    plan and the TrackReply go into its file too. With ``trajectory``, that is tracked as it
    is (no plan asked; it must start where the robot is, at rest). ``on_progress(t, total)``
    is called with the run's time [s] as statuses come.

    The run belongs to this client (module doc) unless ``detach``; when ``cancel`` is set,
    the run is cancelled and the report returned with the MPC's final status
    (``cancelled`` true); set before a run started, it raises KeyboardInterrupt.
    Raises :class:`planner.PlanError` with the protocol's codes (``timeout`` when a service
    does not answer)."""
    traj, state = _plan_from_here(session, keys, request, wheels, trajectory)
    if cancel is not None and cancel.is_set():
        raise KeyboardInterrupt
    if recorder is not None:
        recorder.plan(traj.to_json())
    token = None
    if not detach:
        owner = keys.client(uuid.uuid4().hex[:16])
        token = session.liveliness().declare_token(owner)
    f = _Follower(session, keys, wheels, StateGate.for_robot(robot) if robot is not None
                  else None)
    try:
        reply = _start_run(session, keys, traj, tolerances, None if detach else owner)
        run = f.run = reply["run"]
        # the run's duration: the plan's and, for one that ends moving, its tail to rest
        lasts = float(reply.get("duration") or traj.duration)
        log.info("run %s started (%.2f s%s)", run, lasts, ", detached" if detach else "")
        if recorder is not None:
            recorder.track_reply(reply)
        if on_start is not None:
            on_start(reply)
        deadline = time.monotonic() + 10.0 + timeout_factor * lasts
        rest = _follow(session, keys, f, run, lasts, deadline, cancel, on_progress)
        if rest is None and reply.get("t0") is not None:
            # the State of the run's end: published before the final status, it may be
            # taken after it (two subscribers, two threads); without it the path ends early
            f.wait_for_stamp(float(reply["t0"]) + lasts, END_WAIT)
    finally:
        f.close()
        if token is not None:
            token.undeclare()
    assert f.final is not None
    log.info("run %s: %s%s", run, f.final["state"],
             f" ({f.final['reason']})" if f.final.get("reason") else "")
    with f.lock:
        return RunReport(run, traj, f.final, np.array(f.path_t),
                         np.array(f.path).reshape(-1, 3),
                         float(reply.get("t0", state.stamp)), dict(f.dropped),
                         cancelled=rest is not None, at_rest=bool(rest), duration=lasts,
                         tail=float(reply.get("tail") or 0.0))
