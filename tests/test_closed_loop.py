"""The paper's experiments in closed loop on the realistic plant, and a torque fault.

Margins: the issue's goals (max heading error 0.5 deg, RMS position error 1 cm against the
plan). With the wheel-loop model, the time-optimal plans on seeds 0-11 in-process: 0.21 deg
and 5.3 mm at worst (issue 24, BENCHMARKS.md, docs/mpc.md).
"""

from __future__ import annotations

import numpy as np
import pytest

from omniwheel.mpc.controller import Mpc, MpcSettings
from omniwheel.mpc.experiments import SCENARIOS
from omniwheel.mpc.wheel_response import identify_wheel_response
from omniwheel.mpc.scenario import Fault, run_closed_loop, run_open_loop
from omniwheel.planner import parse_request


@pytest.fixture(scope="module")
def mpc(robot):
    return Mpc(robot)


@pytest.fixture(scope="module")
def response_mpc(robot):
    """Issue 4's design (``model="response"``), kept as the baseline."""
    return Mpc(robot, MpcSettings(model="response"), identify_wheel_response(robot))


@pytest.mark.slow
@pytest.mark.parametrize("name", list(SCENARIOS))
def test_paper_scenario_tracks_in_closed_loop(robot, planner, mpc, name):
    request = parse_request(SCENARIOS[name])
    traj = planner.plan(request)
    closed = run_closed_loop(robot, request, seed=1, planner=planner, mpc=mpc, trajectory=traj)
    opened = run_open_loop(robot, request, seed=1, trajectory=traj)
    c, o = closed.metrics(), opened.metrics()
    assert c["max_heading_error_deg"] <= 0.5
    assert c["rms_position_error_m"] <= 0.01
    assert closed.mpc_stats()["failures"] == 0
    # the open loop shows the paper's effect: it is the worse of the two on position
    assert o["rms_position_error_m"] > 2 * c["rms_position_error_m"]
    if name == "circle_with_rotation":
        assert o["max_heading_error_deg"] > 5.0


def test_a_circle_that_ends_at_speed_is_tracked_to_rest(robot, planner, mpc):
    """The paper's circle (``track`` objective) ends at 1 m/s: the run goes on over its
    planned tail to rest, tracked like the rest of it (no hard stop outside the reference).
    Without the tail the run ended with the robot at full speed, and the MPC's stop braked it
    untracked (4 to 11.5 mm off the circle, BENCHMARKS.md)."""
    request = parse_request(SCENARIOS["circle_with_rotation"])
    traj = planner.plan(request)
    assert np.hypot(*traj.velocity[-1, :2]) > 0.9
    run = run_closed_loop(robot, request, seed=2, planner=planner, mpc=mpc, trajectory=traj)
    tail = mpc.rest_tail(traj)
    assert tail > 0.3 and run.t[-1] == pytest.approx(traj.duration + tail, abs=0.02)
    m = run.metrics()
    assert m["rms_position_error_m"] <= 0.01 and m["max_heading_error_deg"] <= 0.5
    # at the run's end the robot is at rest where the reference rests, on the circle (as
    # much at rest as at the end of a time-optimal pose plan: up to 0.05 m/s and 0.19 rad/s
    # while the PIDs settle, measured; without the tail it ended at 1 m/s and 1.5 rad/s)
    assert np.hypot(*run.velocity[-1, :2]) < 0.05 and abs(run.velocity[-1, 2]) < 0.2
    assert m["final_position_error_m"] < 0.005
    past = run.t > traj.duration
    assert np.max(run.position_error[past]) < 0.01


def test_wheel_speeds_and_rates_stay_inside_the_limits(robot, planner, mpc):
    request = parse_request(SCENARIOS["circle_with_rotation"])
    run = run_closed_loop(robot, request, seed=2, planner=planner, mpc=mpc)
    # strictly inside the plant's clamp, by the MPC's own speed fraction
    assert np.max(np.abs(run.setpoints)) <= mpc.wheel_limit + 1e-9 < robot.limits.wheel_speed
    # and never outside the planner's, which is inside the MPC's
    assert np.max(np.abs(run.trajectory.wheel_speed)) <= planner.limits().wheel_speed + 1e-6
    assert planner.limits().wheel_speed < mpc.wheel_limit


def test_recovers_from_a_20_percent_torque_loss(robot, planner, mpc):
    """Wheel 1 loses 20 % of its torque for 1 s in the middle of the circle with rotation.
    Open loop the wheel PIDs absorb most of it, yet it shifts the end; closed loop, the MPC (and its disturbance
    observer) keeps the goal margins through it and after it."""
    request = parse_request(SCENARIOS["circle_with_rotation"])
    traj = planner.plan(request)
    fault = Fault(wheel=0, scale=0.8, start=1.5, duration=1.0)
    open_hit = run_open_loop(robot, request, seed=0, trajectory=traj, fault=fault)
    open_clean = run_open_loop(robot, request, seed=0, trajectory=traj)
    shift = np.hypot(*(open_hit.pose[-1, :2] - open_clean.pose[-1, :2]))
    assert shift > 0.003  # the fault matters: it moves the open-loop end by 5.8 mm
    hit = run_closed_loop(robot, request, seed=0, planner=planner, mpc=mpc, trajectory=traj,
                          fault=fault)
    m = hit.metrics()
    assert m["rms_position_error_m"] < 0.01 and m["final_position_error_m"] < 0.01
    assert m["max_heading_error_deg"] < 0.5
    after = hit.t >= 2.5
    assert np.max(hit.position_error[after]) < 0.01
    assert hit.mpc_stats()["failures"] == 0


def test_tolerates_the_actuation_delay_of_a_real_robot(robot, planner, mpc):
    """A setpoint applied at the robot's next PID tick, 5 ms after the sample it answers (the
    delay over a network): the circle with rotation still tracks within 1 cm RMS."""
    request = parse_request(SCENARIOS["circle_with_rotation"])
    run = run_closed_loop(robot, request, seed=1, planner=planner, mpc=mpc, delay=0.005)
    assert run.metrics()["rms_position_error_m"] < 0.01  # measured 2.5-4 mm
    assert run.mpc_stats()["failures"] == 0


# Time-optimal plans, which drive the motors at the edge of the planner's envelope: the
# tracking reserve (docs/planner.md) and the MPC's tuning (docs/mpc.md) exist for these.
TIME_OPTIMAL = {
    "pose_two_obstacles": {"task": {"type": "pose", "goal": [2.0, 0.5, 1.0]},
                           "obstacles": [{"type": "circle", "center": [1.0, 0.2], "radius": 0.25},
                                         {"type": "circle", "center": [1.6, 0.9],
                                          "radius": 0.2}]},
    "waypoints_past_a_post": {"task": {"type": "waypoints", "points": [
        [0.6, 0.3], [1.2, 0.0, 1.5708], [0.6, -0.3, 3.1416]]},
        "obstacles": [{"type": "circle", "center": [0.9, 0.55], "radius": 0.1}]},
}


@pytest.fixture(scope="module")
def time_optimal_runs(robot, planner):
    """Each time-optimal plan tracked on plant seeds 0-2 with the MPC's defaults."""
    mpc = Mpc(robot)  # the defaults, as the MPC service runs them
    out = {}
    for name, doc in TIME_OPTIMAL.items():
        request = parse_request(doc)
        traj = planner.plan(request)
        assert request.objective == "time" and traj.status == "optimal"
        for seed in (0, 1, 2):
            run = run_closed_loop(robot, request, seed=seed, mpc=mpc, trajectory=traj)
            out[name, seed] = (run, run.metrics())
    return mpc, out


CASES = [(name, seed) for name in TIME_OPTIMAL for seed in (0, 1, 2)]


@pytest.mark.slow
@pytest.mark.parametrize("name, seed", CASES)
def test_time_optimal_plans_track_within_a_centimetre(time_optimal_runs, name, seed):
    mpc, runs = time_optimal_runs
    run, m = runs[name, seed]
    assert m["rms_position_error_m"] <= 0.01, m
    assert run.mpc_stats()["failures"] == 0
    # the plan kept its reserve: no setpoint beyond the MPC's share of the speed limit
    assert np.max(np.abs(run.setpoints)) <= mpc.wheel_limit + 1e-9


@pytest.mark.slow
@pytest.mark.parametrize("name, seed", CASES)
def test_time_optimal_plans_track_within_half_a_degree(time_optimal_runs, name, seed):
    _, runs = time_optimal_runs
    assert runs[name, seed][1]["max_heading_error_deg"] <= 0.5, runs[name, seed][1]


def test_plans_without_the_friction_in_their_envelope_leave_no_room_for_feedback(robot):
    """The failure this reserve mends, kept as a regression: the same minimum-time pose
    planned as if the gearbox had no friction tracks at several times the error."""
    import dataclasses

    from omniwheel.planner import Planner, PlannerOptions

    frictionless = dataclasses.replace(robot, realism=dataclasses.replace(
        robot.realism, friction_coulomb=0.0, friction_viscous=0.0))
    request = parse_request(TIME_OPTIMAL["pose_two_obstacles"])
    naive = Planner(frictionless, PlannerOptions(supply_fraction=1.0)).plan(request)
    ours = Planner(robot).plan(request)
    assert ours.duration > naive.duration  # the reserve costs time ...
    mpc = Mpc(robot)
    bad = run_closed_loop(robot, request, seed=0, mpc=mpc, trajectory=naive).metrics()
    good = run_closed_loop(robot, request, seed=0, mpc=mpc, trajectory=ours).metrics()
    # ... and buys accuracy
    assert bad["rms_position_error_m"] > 2 * good["rms_position_error_m"]
