"""The tracking state machine and the state gate (mpc.tracking), without processes."""

from __future__ import annotations

import math

import numpy as np
import pytest

from omniwheel.bridge.wire.messages import decode_track_request, tolerances_of
from omniwheel.mpc.tracking import RunState, StateGate, Tolerances, TrackRun
from omniwheel.planner import PlanError


def test_a_run_within_its_tolerances_is_done():
    run = TrackRun("a", duration=1.0, t0=10.0)
    for k in range(51):
        run.record(10.0 + 0.02 * k, 0.004, math.radians(0.3))
    assert run.complete(11.0) and not run.complete(10.98)
    assert run.verdict() == (RunState.DONE, "")
    assert run.metrics()["rms_position_error"] == pytest.approx(0.004)


def test_a_run_outside_its_tolerances_is_degraded_and_says_why():
    run = TrackRun("a", duration=1.0, t0=0.0)
    for k in range(51):
        run.record(0.02 * k, 0.012, math.radians(0.7))
    state, reason = run.verdict()
    assert state is RunState.DEGRADED
    assert "RMS position error 12.0 mm above the 10.0 mm tolerance" in reason
    assert "max heading error 0.70 deg above the 0.50 deg tolerance" in reason
    looser = TrackRun("b", 1.0, 0.0, Tolerances(0.02, math.radians(1.0)))
    looser.errors, looser.heading = run.errors, run.heading
    assert looser.verdict()[0] is RunState.DONE


def test_errors_before_the_start_do_not_count_and_no_tick_is_not_done():
    run = TrackRun("a", duration=1.0, t0=5.0)
    assert run.verdict()[0] is RunState.DEGRADED  # nothing measured is not a success
    run.record(4.98, 1.0, 1.0)  # before t0
    assert not run.errors


def test_status_is_due_every_period_and_skips_missed_ones():
    run = TrackRun("a", duration=10.0, t0=0.0)
    due = [t for t in np.arange(0, 1.0, 0.02) if run.status_due(t)]
    np.testing.assert_allclose(due, np.arange(0, 1.0, 0.1), atol=1e-9)
    run.status_due(1.75)  # a late tick: one status, the next on the 0.1 s grid after it
    assert not run.status_due(1.78) and run.status_due(1.8)


@pytest.mark.parametrize("doc, field", [
    ([], "tolerances"), ({"rms": 1}, "tolerances.rms"),
    ({"rms_position_error": -1}, "tolerances.rms_position_error"),
    ({"rms_position_error": True}, "tolerances.rms_position_error"),
    ({"max_heading_error": float("nan")}, "tolerances.max_heading_error"),
    ({"max_heading_error": 0.1, "max_heading_error_deg": 1}, "tolerances.max_heading_error_deg"),
])
def test_bad_tolerances_name_the_field(doc, field):
    with pytest.raises(PlanError) as info:
        decode_track_request({"plan": {}, "tolerances": doc})
    assert info.value.code == "invalid_request" and info.value.field == field
    assert info.value.message.split(":")[0] == field


def test_tolerances_in_degrees_and_defaults():
    assert tolerances_of(decode_track_request(b'{"plan": {}}')) == Tolerances(0.01,
                                                                            math.radians(0.5))
    t = tolerances_of(decode_track_request(
        {"plan": {}, "tolerances": {"rms_position_error": 0.02, "max_heading_error_deg": 2.0}}))
    assert t.max_heading_error == pytest.approx(math.radians(2.0))


def gate():
    return StateGate(max_speed=3.0, max_rate=10.0, clock_rate=1.0, skew=0.25, margin=0.02)


def test_the_gate_believes_a_plausible_stream():
    g = gate()
    for k in range(100):
        assert g.offer(100.0 + 0.01 * k, 0.01 * k, [0.01 * k, 0.0, 0.0]) is None


@pytest.mark.parametrize("stamp, pose, reason", [
    (1e6, [0.1, 0, 0], "clock_jump"),  # far-future stamp
    (0.5, [0.1, 0, 0], "not_newer"),  # replayed / out of order
    (1.01, [5.0, 0, 0], "pose_jump"),  # teleported
    (1.01, [0.1, 0, 2.0], "pose_jump"),  # spun
])
def test_the_gate_drops_implausible_states(stamp, pose, reason):
    g = gate()
    g.offer(101.0, 1.0, [0.1, 0.0, 0.0])
    assert g.offer(101.01, stamp, pose) == reason
    assert g.counts[reason] == 1
    # and the genuine stream goes on being believed
    assert g.offer(101.02, 1.02, [0.1, 0.0, 0.0]) is None


def test_five_forged_far_future_states_change_nothing():
    g = gate()
    g.offer(0.0, 0.0, [0, 0, 0])
    for k in range(5):
        assert g.offer(0.001 * k, 1e9 + k, [100.0, 0, 0]) == "clock_jump"
    assert g.offer(0.01, 0.01, [0.001, 0, 0]) is None


def test_the_gate_reanchors_after_silence():
    """A robot restarted (its clock back at 0) is believed again after ``reanchor`` s."""
    g = gate()
    g.offer(0.0, 50.0, [1.0, 0, 0])
    assert g.offer(0.5, 0.0, [0, 0, 0]) == "not_newer"
    assert g.offer(1.6, 0.01, [0, 0, 0]) is None


def test_gate_bounds_from_the_robot(robot):
    g = StateGate.for_robot(robot)
    # the robot's own top speed along v1 (limit / (1/h)) is well inside the bound
    assert 1.52 < g.max_speed and 32.0 / 4.764 < g.max_rate
    assert g.skew == robot.limits.clock_skew
