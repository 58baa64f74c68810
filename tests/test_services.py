"""The system over Zenoh: router, plants, planner and MPCs as real processes on loopback.

One deployment (two robots, r1 and r2) serves the module's tests in order; every wait is on
an event with a timeout.
"""

from __future__ import annotations

import json
import time
import math
import threading

import numpy as np
import pytest
import zenoh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from conftest import TWO_LINES, assert_honest, track_at_once

from omniwheel.bridge.client import request_plan, track
from omniwheel.bridge.wire.codec import Setpoint, encode_setpoint
from omniwheel.bridge.transport.net import Keys, zenoh_config
from omniwheel.planner import PlanError, check_trajectory, parse_request

GOAL_RMS, GOAL_HEADING = 0.01, math.radians(0.5)
pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def deployment(free_endpoint, tmp_path_factory):
    from conftest import start_deployment

    sup = start_deployment(free_endpoint, tmp_path_factory, ids=["r1", "r2"])
    yield sup
    codes = sup.stop()
    assert all(c == 0 for c in codes.values()), codes


def stats(session, keys: Keys, role: str) -> dict:
    for reply in session.get(keys.stats(role), timeout=3.0):
        if reply.ok is not None:
            return json.loads(reply.ok.payload.to_bytes())
    raise AssertionError(f"no stats from {role}")


def test_two_robots_at_once_without_cross_talk(deployment, client_session, robot):
    before = {rid: stats(client_session, Keys(rid), "plant")["accepted"].get("setpoint", 0)
              for rid in ("r1", "r2")}
    # this test is about cross talk: its accuracy claim is the RMS error (below), the heading
    # is held to 1 deg (two plants and two MPCs share the two cores)
    reports, errors = track_at_once(lambda rid: client_session, TWO_LINES, robot.n_wheels,
                                    timeout=60, tolerances={"rms_position_error": GOAL_RMS,
                                                            "max_heading_error_deg": 1.0})
    assert not errors, errors
    for rid, report in reports.items():
        assert_honest(report.final)
    # each robot went its own way: r1 along x, r2 along y
    d1 = reports["r1"].path[-1, :2] - reports["r1"].trajectory.pose[0, :2]
    d2 = reports["r2"].path[-1, :2] - reports["r2"].trajectory.pose[0, :2]
    assert abs(d1[0]) > 0.8 and abs(d1[1]) < 0.05
    assert abs(d2[1]) > 0.8 and abs(d2[0]) < 0.05
    # and each plant took its own MPC's setpoints only: at most one per 20 ms tick of its
    # own run (a busy machine skips ticks, never adds them; the other MPC's would double it)
    for rid, report in reports.items():
        got = stats(client_session, Keys(rid), "plant")["accepted"].get("setpoint", 0)
        expected = report.duration / 0.02  # the run's: the plan's and its tail's to rest
        assert 0 < got - before[rid] <= expected + 15


def test_fifty_concurrent_plan_requests_from_five_clients(deployment, client_session, free_endpoint,
                                                          robot, plan_limits):
    sessions = [zenoh.open(zenoh_config([free_endpoint], mode="client")) for _ in range(5)]
    rng = np.random.default_rng(0)
    goals = rng.uniform([-1.5, -1.5, -3], [1.5, 1.5, 3], (50, 3))
    answers, errors = [None] * 50, []

    def ask(i):
        session = sessions[i % 5]
        req = {"task": {"type": "pose", "goal": [float(g) for g in goals[i]]}}
        try:
            answers[i] = (parse_request(req), request_plan(session, Keys("r1"), req, 120.0))
        except Exception as exc:
            errors.append((i, exc))

    threads = [threading.Thread(target=ask, args=(i,)) for i in range(50)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=180)
    for s in sessions:
        s.close()
    assert not errors, (len(errors), errors[:3], stats(client_session, Keys("r1"), "planner"))
    assert all(a is not None for a in answers)
    for req, traj in answers:  # correct, not only answered
        assert not check_trajectory(robot, traj, req, limits=plan_limits(req))
        np.testing.assert_allclose(traj.pose[-1], req.task.goal, atol=1e-3)


bad_bytes = st.one_of(
    st.binary(max_size=120),
    st.binary(min_size=1, max_size=4000),  # oversized
    st.sampled_from([b"", b"\x01", b"\x01\x04"]),
)


def _bad_setpoints():
    good = encode_setpoint(Setpoint(np.ones(4), 0.0, 0.1))
    return st.one_of(
        bad_bytes.filter(lambda b: len(b) != len(good)),
        st.integers(1, len(good) - 1).map(lambda k: good[:k]),  # truncated
        st.binary(min_size=1, max_size=64).map(lambda b: good + b),  # oversized
        st.integers(0, 3).map(lambda i: good[:20 + 4 * i] + b"\x00\x00\xc0\x7f"
                              + good[24 + 4 * i:]),  # NaN wheel speed
        st.just(bytes([9]) + good[1:]),  # unknown version
    )


def _bad_json():
    return st.one_of(
        st.binary(max_size=200),
        st.text(max_size=200).map(str.encode),
        st.sampled_from([b"{", b"[]", b"null", b'{"task": {"type": "pose", "goal": [NaN, 0, 0]}}',
                         b'{"version": 1, "plan": 3}', b'{"cancel": "yes"}',
                         json.dumps({"task": {"type": "waypoints",
                                              "points": [[0.1, 0.1]] * 100000}}).encode()]),
    )



def test_a_client_asking_right_after_it_opened_is_answered(deployment, free_endpoint):
    """Client mode goes through the router: no window in which a query reaches nobody."""
    missed = 0
    for _ in range(30):
        session = zenoh.open(zenoh_config([free_endpoint], mode="client"))
        try:
            replies = list(session.get(Keys("r1").stats("planner"), timeout=3.0))
            missed += not any(r.ok is not None for r in replies)
        finally:
            session.close()
    assert missed == 0


def test_a_peer_asking_right_after_it_opened_gets_its_plan(deployment, free_endpoint):
    """A fresh peer has not met the planner yet (the router does not forward between
    peers); request_plan asks again when its query reached no queryable."""
    for i in range(10):
        session = zenoh.open(zenoh_config([free_endpoint], mode="peer"))
        try:
            traj = request_plan(session, Keys("r1"),
                                {"task": {"type": "pose", "goal": [0.2 + 0.05 * i, 0.0, 0.0]}})
        finally:
            session.close()
        assert abs(traj.pose[-1, 0] - (0.2 + 0.05 * i)) < 1e-3


def test_malformed_streams_are_dropped_and_counted(deployment, client_session):
    keys = Keys("r2")
    plant0 = stats(client_session, keys, "plant")["dropped_total"]
    mpc0 = stats(client_session, keys, "mpc")["dropped_total"]
    sent = []

    @settings(max_examples=1500, deadline=None, derandomize=True,
              suppress_health_check=[HealthCheck.function_scoped_fixture,
                                     HealthCheck.too_slow])
    @given(setpoint=_bad_setpoints(), state=bad_bytes)
    def send(setpoint, state):
        client_session.put(keys.setpoint, setpoint)
        client_session.put(keys.state, state)
        client_session.put(keys.status, state)  # TrackStatus readers must shrug this off too
        client_session.put(keys.pose, state)
        sent.append(setpoint)

    send()
    assert len(sent) >= 1000
    # the counters catch up with the last messages within moments
    deadline = time.monotonic() + 10.0
    while True:
        plant = stats(client_session, keys, "plant")["dropped_total"] - plant0
        mpc = stats(client_session, keys, "mpc")["dropped_total"] - mpc0
        if (plant >= len(sent) and mpc >= 1000) or time.monotonic() > deadline:
            break
        time.sleep(0.2)
    assert plant >= len(sent)  # every malformed setpoint was counted
    assert mpc >= 1000  # and the malformed states the MPC saw


@settings(max_examples=150, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(payload=_bad_json())
def test_malformed_queries_get_error_objects(deployment, client_session, payload):
    keys = Keys("r2")
    for key in (keys.plan, keys.track):
        replies = list(client_session.get(key, payload=payload, timeout=30.0))
        assert len(replies) == 1
        r = replies[0]
        if r.ok is not None:  # a payload that happens to be a valid request
            continue
        err = json.loads(r.err.payload.to_bytes())["error"]
        assert err["code"] in ("invalid_request", "infeasible", "solver_failed", "timeout",
                               "busy")
        assert isinstance(err["message"], str)


def test_after_the_garbage_every_service_still_answers(deployment, client_session, robot):
    keys = Keys("r2")
    planner = stats(client_session, keys, "planner")
    assert planner["errors"].get("invalid_request", 0) >= 100
    request = {"task": {"type": "line", "heading_deg": 30, "speed": 0.5, "duration": 2.0}}
    report = track(client_session, keys, request, robot.n_wheels)
    assert_honest(report.final)


def test_bad_track_requests_name_the_field(deployment, client_session):
    keys = Keys("r1")
    cases = [
        ({"version": 1}, "plan"),
        ({"version": 1, "plan": {"task": {"type": "circle", "radius": -1, "speed": 1,
                                          "rotate": True}}}, "plan.task.radius"),
        ({"version": 1, "colour": 1}, "colour"),
        ({"version": 2, "cancel": True}, "version"),
        # a run's owner (extension): a live token of this robot's client key space, or none
        ({"version": 1, "plan": {"task": {"type": "pose", "goal": [0.1, 0, 0]}},
          "client": "omniwheel/r1/alive/client/nobody-holds-this"}, "client"),
        ({"version": 1, "plan": {"task": {"type": "pose", "goal": [0.1, 0, 0]}},
          "client": "omniwheel/r1/alive/mpc"}, "client"),
        ({"version": 1, "plan": {"task": {"type": "pose", "goal": [0.1, 0, 0]}},
          "client": "omniwheel/r2/alive/client/x"}, "client"),
        ({"version": 1, "plan": {"task": {"type": "pose", "goal": [0.1, 0, 0]}},
          "client": "omniwheel/r1/alive/client/x", "detach": True}, "detach"),
        ({"version": 1, "plan": {"task": {"type": "pose", "goal": [0.1, 0, 0]}},
          "run": "abc"}, "run"),
    ]
    for doc, field in cases:
        (reply,) = list(client_session.get(keys.track, payload=json.dumps(doc).encode(),
                                           timeout=30.0))
        err = json.loads(reply.err.payload.to_bytes())["error"]
        assert err["code"] == "invalid_request" and err.get("field") == field, err


def test_a_trajectory_far_from_the_robot_is_refused(deployment, client_session):
    keys = Keys("r1")
    traj = request_plan(client_session, keys, {
        "task": {"type": "pose", "goal": [5.0, 5.0, 0.0]}, "start": {"pose": [4.0, 4.0, 0.0]}})
    (reply,) = list(client_session.get(keys.track, payload=json.dumps(
        {"version": 1, "trajectory": traj.to_json()}).encode(), timeout=30.0))
    err = json.loads(reply.err.payload.to_bytes())["error"]
    assert err["code"] == "invalid_request" and err["field"] == "trajectory.pose"
    with pytest.raises(PlanError) as info:
        request_plan(client_session, keys, {"task": {"type": "pose", "goal": [1, 0, 0]},
                                             "obstacles": [{"type": "circle",
                                                            "center": [1, 0], "radius": 0.3}]})
    assert info.value.code == "infeasible"


def test_a_cancel_names_its_run_and_cancels_no_other(deployment, client_session, robot):
    """``{"cancel": true, "run": id}`` (extension) cancels that run only: a client whose run
    is over cannot stop the next client's run by cancelling its own."""
    from omniwheel.bridge.client import cancel_run

    keys = Keys("r2")
    seen = {}

    def on_start(reply):
        seen["other"] = cancel_run(client_session, keys, "not-this-run")
        seen["own"] = cancel_run(client_session, keys, reply["run"])

    report = track(client_session, keys, {"task": {"type": "line", "heading_deg": 0,
                                                   "speed": 0.5, "duration": 2.0}},
                   robot.n_wheels, on_start=on_start)
    assert seen["other"] == {"version": 1, "run": None, "accepted": True, "cancelled": False}
    assert seen["own"]["run"] == report.run and seen["own"]["cancelled"] is True
    assert report.final["state"] == "aborted" and report.final["reason"] == "cancelled"


def test_a_plan_that_ends_moving_runs_on_to_rest(deployment, client_session, robot):
    """Part 3 of issue 24 over Zenoh: a line of the ``track`` objective ends at its speed;
    the TrackReply's duration is the plan's and its tail's (``tail``, extension), the run's
    path (``run/plan``) goes on to rest, and the robot's own path follows it past the plan's
    end (untracked, the stop at the run's end braked it within 0.18 m of the 1 m/s circle's
    end; the tail of this 0.5 m/s line is 0.09 m long)."""
    from omniwheel.bridge.transport.net import first_reply

    keys = Keys("r1")
    seen = {}

    def on_start(reply):
        seen["reply"] = reply
        answer = first_reply(client_session, keys.run_plan, None, 5.0)
        seen["plan"] = json.loads(answer.ok.payload.to_bytes())

    line = {"task": {"type": "line", "heading_deg": 0, "speed": 0.5, "duration": 1.0},
            "objective": "track"}
    report = track(client_session, keys, line, robot.n_wheels, on_start=on_start, robot=robot)
    assert_honest(report.final)
    traj, reply, plan = report.trajectory, seen["reply"], seen["plan"]
    assert np.hypot(*traj.velocity[-1, :2]) > 0.45  # the plan ends at speed
    assert reply["tail"] > 0.05
    assert reply["duration"] == pytest.approx(traj.duration + reply["tail"], abs=1e-9)
    assert plan["run"] == report.run and plan["t"][-1] == pytest.approx(reply["duration"])
    phi, (v1, v2) = traj.pose[-1, 2], traj.velocity[-1, :2]
    along = np.array([np.cos(phi) * v1 - np.sin(phi) * v2, np.sin(phi) * v1 + np.cos(phi) * v2])
    along /= np.linalg.norm(along)  # the direction the plan ends moving in (world)
    ahead = (np.array(plan["pose"])[-1, :2] - traj.pose[-1, :2]) @ along
    assert ahead == pytest.approx(0.5 * np.hypot(v1, v2) * reply["tail"], rel=0.05)
    if report.final["state"] != "aborted":
        # the robot went on along the line past the plan's end, as the tail does
        past = report.path[report.path_t > report.t0 + traj.duration]
        assert (past[-1, :2] - traj.pose[-1, :2]) @ along > 0.6 * ahead
        assert report.path_t[-1] >= report.t0 + reply["duration"] - 1e-9


def test_the_mpc_keeps_each_runs_tick_times_by_stage(deployment, client_session, robot):
    """Issue 24's measurement: a finished run's record in the MPC's stats has its ticks'
    times by stage, one of each per tick it ran (receive may lack the first: no delivery
    seen before it), none negative, the solve stage being the tick's own wall time."""
    from omniwheel.bridge.client import track
    from omniwheel.mpc.tracking import TICK_STAGES

    report = track(client_session, Keys("r1"), {"task": {"type": "pose",
                                                         "goal": [0.2, 0.0, 0.0]}},
                   robot.n_wheels)
    doc = None
    for _ in range(50):  # kept just after the final status went out
        doc = stats(client_session, Keys("r1"), "mpc")["runs"].get(report.run)
        if doc is not None:
            break
        time.sleep(0.1)
    assert doc is not None, "the MPC kept no record of the run"
    stages, ticks = doc["tick_stages"], doc["tick_wall"]["count"]
    assert set(stages) == set(TICK_STAGES) and ticks > 10
    for name in ("wake", "solve", "send"):
        assert stages[name]["count"] == ticks, (name, stages[name], ticks)
    assert ticks - 1 <= stages["receive"]["count"] <= ticks
    for name, spread in stages.items():
        assert 0.0 <= spread["median"] <= spread["p99"] <= spread["max"], (name, spread)
    assert stages["solve"]["median"] == pytest.approx(doc["tick_wall"]["median"])
    assert isinstance(doc["late_ticks"], int) and doc["late_ticks"] >= 0
    # the client's path reaches the plan's end (the State the MPC ended on is published
    # before the final status, and may be taken after it): a final error is measured there
    assert report.path_t[-1] >= report.t0 + report.trajectory.duration - 1e-9


def _may_raise_priority() -> bool:
    import subprocess
    import sys

    probe = "import os; os.setpriority(os.PRIO_PROCESS, 0, -1)"
    return subprocess.run([sys.executable, "-c", probe], capture_output=True).returncode == 0


@pytest.mark.skipif(not _may_raise_priority(), reason="this user may not lower a niceness")
def test_every_thread_on_the_control_path_runs_ahead_of_other_work(one_deployment):
    """Issue 24: a State crosses the router to the MPC, a setpoint crosses it back to the
    plant, so the router's threads run at the control processes' niceness as the MPC's do;
    the plant,
    the robot's stand-in, is real-time where permitted; the planner is not on the path."""
    import os

    from omniwheel.bridge.services.processes import CONTROL_NICE

    sup, _ = one_deployment

    def threads(name):
        pid = sup.children[name].pid
        return [int(t) for t in os.listdir(f"/proc/{pid}/task")]

    for name in ("router", "mpc-r1"):
        nices = {os.getpriority(os.PRIO_PROCESS, t) for t in threads(name)}
        assert nices == {CONTROL_NICE}, (name, nices)
    plant = [(os.sched_getscheduler(t), os.getpriority(os.PRIO_PROCESS, t))
             for t in threads("plant-r1")]
    assert all(policy == os.SCHED_FIFO for policy, _ in plant) or \
        all(nice == CONTROL_NICE for _, nice in plant), plant
    ours = os.getpriority(os.PRIO_PROCESS, 0)  # what a process this test starts inherits
    assert {os.getpriority(os.PRIO_PROCESS, t) for t in threads("planner")} == {ours}
