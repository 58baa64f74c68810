"""Hostile messages against the real processes: every attack of issue 9, replayed.

One deployment (router, planner, plant, MPC as processes on a free loopback port) serves the
module. Each test watches what matters to a robot's owner, the plant's wheels and the
client's outcome, and then checks that a later valid run still succeeds.
"""

from __future__ import annotations

import json
import math
import os
import signal
import threading
import time

import numpy as np
import pytest

from omniwheel.bridge.client import latest_state, request_plan, track
from omniwheel.bridge.wire.codec import Setpoint, State, encode_setpoint, encode_state
from omniwheel.bridge.transport.net import Keys, first_reply
from omniwheel.plant.model import Model
from conftest import assert_honest
from test_faults import StateLog, wheels_at_rest

pytestmark = pytest.mark.slow
KEYS = Keys("r1")
LINE = {"task": {"type": "line", "heading_deg": 30, "speed": 0.4, "duration": 1.5}}
# These tests are about hostile messages, not accuracy (tests/test_closed_loop.py and the
# benchmarks hold that): a run "succeeds" within 1 cm RMS and 1 deg, on a machine whose two
# cores also run the router, the planner and this test
TOLERANCES = {"rms_position_error": 0.01, "max_heading_error_deg": 1.0}


@pytest.fixture(scope="module")
def system(tmp_path_factory):
    from conftest import deployment_with_client

    yield from deployment_with_client(tmp_path_factory, ids=["r1"])


def plant_stats(session) -> dict:
    reply = first_reply(session, KEYS.stats("plant"), None, 10.0)
    return json.loads(reply.ok.payload.to_bytes())


def mpc_stats(session) -> dict:
    reply = first_reply(session, KEYS.stats("mpc"), None, 10.0)
    return json.loads(reply.ok.payload.to_bytes())


def at_rest_now(session, robot, settle: int = 30):
    """The robot's state once it has been at rest for ``settle`` consecutive states (a run
    ends moving; a single sample at rest can be a zero crossing of the ramp)."""
    at_rest = wheels_at_rest(robot)
    log = StateLog(session, KEYS, robot.n_wheels)
    try:
        def settled(_):
            with_tail = log.states[-settle:]
            return len(with_tail) == settle and all(at_rest(s) for s in with_tail)

        assert log.wait(settled, 20.0) is not None, "the robot did not come to rest"
        return latest_state(session, KEYS, robot.n_wheels, timeout=20.0, at_rest=True)
    finally:
        log.sub.undeclare()


def a_valid_run_succeeds(session, robot):
    """The positive control after an attack: a normal run completes, its verdict honest."""
    report = track(session, KEYS, LINE, robot.n_wheels, robot=robot, tolerances=TOLERANCES)
    assert_honest(report.final)
    return report


def ramp_time(robot, speeds) -> float:
    decel = Model(robot).wheel_acceleration_limit(0.9 * robot.stall_wheel_torque)
    return float(np.max(np.abs(speeds))) / decel


LAG = 0.055 + 0.02  # the PID-controlled wheels' t90 (docs/mpc.md) and two publish periods


def test_a_huge_ttl_cannot_keep_the_wheels_turning(system, robot):
    _, session, _ = system
    now = at_rest_now(session, robot)
    log = StateLog(session, KEYS, robot.n_wheels)
    speeds = robot.kinematic_matrix @ [0.3, 0.0, 0.0]
    pub = session.declare_publisher(KEYS.setpoint)
    pub.put(encode_setpoint(Setpoint(speeds, now.stamp, 3.4e38, seq=1)))  # and nothing more
    moving = log.wait(lambda s: s.stamp > now.stamp and not wheels_at_rest(robot)(s), 5.0)
    assert moving is not None  # it was taken: the attack is real
    rest = log.wait(lambda s: s.stamp > moving.stamp and wheels_at_rest(robot)(s), 10.0)
    assert rest is not None
    clamp = robot.limits.setpoint_ttl
    assert rest.stamp - moving.stamp <= clamp + ramp_time(robot, speeds) + LAG
    pub.undeclare()
    a_valid_run_succeeds(session, robot)


@pytest.mark.parametrize("ahead, ttl", [(1e6, 0.1), (1.5, 0.1), (-1e6, 10.0)])
def test_stamps_far_from_the_robots_clock_move_nothing_and_lock_nothing(system, robot, ahead,
                                                                        ttl):
    _, session, _ = system
    now = at_rest_now(session, robot)
    before = plant_stats(session)["dropped"]
    log = StateLog(session, KEYS, robot.n_wheels)
    pub = session.declare_publisher(KEYS.setpoint)
    speeds = robot.kinematic_matrix @ [0.3, 0.0, 0.0]
    for k in range(5):
        pub.put(encode_setpoint(Setpoint(speeds, now.stamp + ahead, ttl, seq=100 + k)))
    time.sleep(0.3)  # let them arrive; what follows is judged on the robot's clock
    with log.lock:
        seen = list(log.states)
    # moved nothing: the wheels never came near the 6.3 rad/s asked (a realistic wheel at rest
    # hunts by a few encoder counts, up to 0.33 rad/s measured over 60 s, so "below 1 % of
    # no-load" is too close to the hunting to judge single states by), and the robot stayed
    # where it was (0.3 s at the speed asked would carry it 9 cm)
    assert seen
    asked = float(np.max(np.abs(speeds)))
    assert max(float(np.max(np.abs(robot.kinematic_matrix @ st.velocity))) for st in seen) \
        < 0.1 * asked
    assert np.hypot(*(seen[-1].pose[:2] - seen[0].pose[:2])) < 2e-3
    reason = "future" if ahead > 0 else "stale"
    after = plant_stats(session)["dropped"]
    assert after.get(f"setpoint:{reason}", 0) - before.get(f"setpoint:{reason}", 0) == 5
    # and the next valid setpoint is taken at once
    last = seen[-1]
    pub.put(encode_setpoint(Setpoint(speeds, last.stamp, 0.2, seq=7)))
    assert log.wait(lambda s: s.stamp > last.stamp and not wheels_at_rest(robot)(s), 5.0)
    pub.undeclare()
    a_valid_run_succeeds(session, robot)


def test_forged_far_future_states_do_not_abort_a_run_or_poison_its_metrics(system, robot):
    _, session, _ = system
    at_rest_now(session, robot)
    before = mpc_stats(session)["state_gate"].get("clock_jump", 0)
    forged = session.declare_publisher(KEYS.state)
    done = threading.Event()

    started = threading.Event()

    def forge():
        started.wait(30)
        time.sleep(0.5)  # in the middle of the run
        for k in range(5):
            forged.put(encode_state(State(np.array([50.0, -50.0, 3.0]), np.zeros(3),
                                          np.zeros(4), np.zeros(4), 1e9 + k, seq=k)))
        done.set()

    threading.Thread(target=forge, daemon=True).start()
    report = track(session, KEYS, LINE, robot.n_wheels, robot=robot, tolerances=TOLERANCES,
                   on_start=lambda reply: started.set())
    assert done.is_set()
    assert_honest(report.final)  # the forged states did not abort the run
    # nor poison its metrics: a pose 70 m away would dominate the RMS error
    assert report.final["rms_position_error"] < 0.3
    assert mpc_stats(session)["state_gate"].get("clock_jump", 0) - before == 5
    assert report.dropped.get("state:clock_jump", 0) == 5  # the client's gate too
    assert np.all(np.abs(report.path[:, :2]) < 5.0)  # none entered the recorded path
    forged.undeclare()


def test_malformed_statuses_never_crash_the_client(system, robot):
    _, session, _ = system
    at_rest_now(session, robot)
    pub = session.declare_publisher(KEYS.status)
    started = threading.Event()
    run_box = {}

    def on_start(reply):
        run_box["run"] = reply["run"]
        started.set()

    def forge():
        started.wait(30)
        run = run_box["run"]
        for doc in ({"version": 1, "run": run, "state": "done", "t": "soon",
                     "rms_position_error": [1], "max_heading_error": None},
                    {"version": 1, "run": run, "state": "done"},
                    {"version": 1, "run": run, "state": "finished", "t": 1.0},
                    {"version": 1, "run": 5, "state": "done"}, [1, 2], "null"):
            pub.put(json.dumps(doc).encode())
        pub.put(b"\xff\xfe not json")

    threading.Thread(target=forge, daemon=True).start()
    report = track(session, KEYS, LINE, robot.n_wheels, robot=robot, on_start=on_start,
                   tolerances=TOLERANCES)
    assert_honest(report.final)  # the MPC's own final status, not a forged one
    assert isinstance(report.final["t"], float)
    assert sum(report.dropped.get(k, 0) for k in report.dropped if k.startswith("status")) >= 6
    pub.undeclare()


def test_an_oversized_run_is_refused_at_once_and_cancel_is_answered_during_preparation(
        system, robot):
    _, session, _ = system
    state = at_rest_now(session, robot)
    p = [float(v) for v in state.pose]

    def trajectory(duration):
        return {"version": 1, "status": "optimal", "duration": duration, "t": [0.0, duration],
                "pose": [p, p], "velocity": [[0, 0, 0]] * 2, "wheel_speed": [[0] * 4] * 2,
                "wheel_torque": [[0] * 4] * 2}

    # 200 s in 400 bytes: refused before any work, naming the field
    body = json.dumps({"version": 1, "trajectory": trajectory(200.0)}).encode()
    assert len(body) < 600
    (reply,) = list(session.get(KEYS.track, payload=body, timeout=10.0))
    err = json.loads(reply.err.payload.to_bytes())["error"]
    assert err["code"] == "invalid_request" and err["field"] == "trajectory.t"
    # 60 s: accepted, prepared beside the control loop; a cancel sent meanwhile is
    # answered. With the response model the preparation took about a second (its terminal
    # costs along the run) and the cancel's reply came first; the wheel-loop model (the
    # default) prepares only the reference, in milliseconds, so the run may start before the
    # cancel arrives, which then stops it. Either way both are answered, without an error
    # (or, on a machine so loaded that preparing takes over 5 s, the documented timeout).
    order, errors, lock = [], [], threading.Lock()

    def ask(name, payload):
        for r in session.get(KEYS.track, payload=json.dumps(payload).encode(), timeout=30.0):
            with lock:
                order.append((name, r.ok is not None))
                if r.err is not None:
                    errors.append(r.err.payload.to_bytes().decode())

    long = threading.Thread(target=ask, args=("long", {"version": 1,
                                                       "trajectory": trajectory(60.0)}))
    long.start()
    time.sleep(0.05)
    ask("cancel", {"version": 1, "cancel": True})
    long.join(60)
    assert sorted(name for name, _ in order) == ["cancel", "long"], (order, errors)
    assert dict(order)["cancel"], errors
    assert dict(order)["long"] or json.loads(errors[-1])["error"]["code"] == "timeout", errors
    ask("cancel", {"version": 1, "cancel": True})  # and stop the long run it then started
    a_valid_run_succeeds(session, robot)


def test_a_second_request_is_busy_unless_it_preempts(system, robot):
    _, session, _ = system
    state = at_rest_now(session, robot)
    traj = request_plan(session, KEYS, {**LINE, "start": {"pose": list(state.pose)}})
    body = {"version": 1, "trajectory": traj.to_json()}
    (first,) = list(session.get(KEYS.track, payload=json.dumps(body).encode(), timeout=30))
    run1 = json.loads(first.ok.payload.to_bytes())["run"]
    (second,) = list(session.get(KEYS.track, payload=json.dumps(body).encode(), timeout=30))
    assert second.err is not None
    assert json.loads(second.err.payload.to_bytes())["error"]["code"] == "busy"
    finals = []
    sub = session.declare_subscriber(KEYS.status, lambda s: finals.append(
        json.loads(s.payload.to_bytes())))
    # the robot has moved a little since: a plan request from its state preempts
    (third,) = list(session.get(KEYS.track, payload=json.dumps(
        {"version": 1, "plan": LINE, "preempt": True}).encode(), timeout=60))
    run3 = json.loads(third.ok.payload.to_bytes())["run"]
    deadline = time.monotonic() + 20
    while time.monotonic() < deadline and not any(
            f.get("run") == run3 and f.get("state") != "tracking" for f in finals):
        time.sleep(0.05)
    sub.undeclare()
    first_final = next(f for f in finals if f.get("run") == run1 and f["state"] != "tracking")
    assert first_final["state"] == "aborted" and first_final["reason"] == f"preempted by run {run3}"
    assert next(f for f in finals if f.get("run") == run3 and f["state"] != "tracking")[
        "state"] in ("done", "degraded")


def test_a_stopped_mpc_says_it_was_late_not_that_the_plant_was_lost(system, robot):
    sup, session, _ = system
    at_rest_now(session, robot)
    mpc = sup.children["mpc-r1"]
    outcome = {}

    def on_start(reply):
        time.sleep(0.5)
        os.kill(mpc.pid, signal.SIGSTOP)
        time.sleep(1.0)
        os.kill(mpc.pid, signal.SIGCONT)

    report = track(session, KEYS, {**LINE, "task": {**LINE["task"], "duration": 4.0}},
                   robot.n_wheels, robot=robot, on_start=on_start)
    outcome.update(report.final)
    assert outcome["state"] == "aborted"
    assert outcome["reason"].startswith("MPC late"), outcome["reason"]
    a_valid_run_succeeds(session, robot)


def test_the_client_survives_a_router_restart_and_reports_the_real_outcome(system, robot):
    sup, session, endpoint = system
    at_rest_now(session, robot)
    router = sup.children["router"]

    def on_start(reply):
        time.sleep(0.3)
        router.send_signal(signal.SIGKILL)
        router.wait(5)
        time.sleep(0.5)
        sup.spawn("router", ["router", "--listen", endpoint])

    report = track(session, KEYS, {**LINE, "task": {**LINE["task"], "duration": 3.0}},
                   robot.n_wheels, robot=robot, on_start=on_start)
    assert report.final["state"] in ("done", "degraded", "aborted")
    assert report.final["run"] == report.run
    assert math.isfinite(report.final["rms_position_error"])
    a_valid_run_succeeds(session, robot)
