"""The receiver's watchdog (plant.watchdog): its own clock rules, whatever a message claims."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from omniwheel.plant.watchdog import Watchdog, WatchdogLimits

N, LIMIT, DECEL, TICK = 4, 32.0, 84.6, 0.005
SPEEDS = np.array([10.0, -10.0, 5.0, -5.0])


def dog(**limits) -> Watchdog:
    return Watchdog(N, LIMIT, DECEL, WatchdogLimits(**limits))


def run(w: Watchdog, t0: float, t1: float):
    """Commands and engaged flags at every PID tick of [t0, t1)."""
    out = []
    for t in np.arange(t0, t1 - 1e-12, TICK):
        out.append((t, *w.command(t, TICK)))
    return out


def rest_time(w: Watchdog, t0: float, horizon: float = 3.0) -> float:
    """The first tick from t0 at which the command is zero."""
    for t, cmd, _ in run(w, t0, t0 + horizon):
        if np.all(cmd == 0.0):
            return t
    return np.inf


def test_a_setpoint_is_held_for_its_ttl_from_arrival_then_ramps():
    w = dog()
    assert w.offer(1.0, SPEEDS, 0.1, stamp=1.0, seq=1) is None
    ticks = run(w, 1.0, 1.1)
    assert all(np.array_equal(c, SPEEDS) and not e for _, c, e in ticks)
    cmd, engaged = w.command(1.1, TICK)
    assert engaged and np.all(np.abs(cmd) < np.abs(SPEEDS))  # ramping, not a step to zero
    assert np.all(np.abs(SPEEDS - cmd) <= DECEL * TICK + 1e-12)
    # at rest after ttl + |w|/decel
    assert rest_time(w, 1.1) == pytest.approx(1.1 + 10.0 / DECEL, abs=2 * TICK)
    assert w.expirations == 1


def test_a_huge_ttl_is_clamped_to_the_robot_files_maximum():
    """Attack: one setpoint with ttl 3.4e38 must not keep the wheels turning."""
    w = dog(ttl_max=0.5)
    assert w.offer(0.0, SPEEDS, 3.4e38, stamp=0.0, seq=1) is None
    _, engaged = w.command(0.49, TICK)
    assert not engaged
    _, engaged = w.command(0.5, TICK)
    assert engaged
    assert rest_time(w, 0.5) <= 0.5 + 10.0 / DECEL + 2 * TICK


@pytest.mark.parametrize("stamp, reason", [(1e6, "future"), (10.0 + 0.26, "future"),
                                           (10.0 - 0.26, "stale"), (-1e6, "stale")])
def test_stamps_beyond_the_skew_bound_are_dropped_and_counted(stamp, reason):
    w = dog(skew=0.25)
    assert w.offer(10.0, SPEEDS, 0.1, stamp=stamp, seq=1) == reason
    assert w.counts[reason] == 1
    _, engaged = w.command(10.0, TICK)
    assert engaged  # nothing was taken


def test_a_far_future_stamp_never_locks_out_later_valid_setpoints():
    """Attack: one setpoint stamped now + 1e6 s used to lock the plant out until restart."""
    w = dog()
    w.offer(5.0, SPEEDS, 0.1, stamp=5.0 + 1e6, seq=7)
    assert w.offer(5.01, SPEEDS, 0.1, stamp=5.01, seq=8) is None
    cmd, engaged = w.command(5.02, TICK)
    assert not engaged and np.array_equal(cmd, SPEEDS)


def test_a_stamp_ahead_within_the_skew_does_not_extend_the_hold():
    """Attack: stamped 1.5 s ahead with ttl 0.1 s drove the wheels for 1.3 s; within the skew
    bound the hold still ends ttl after arrival, and 1.5 s ahead is dropped."""
    w = dog(skew=0.25)
    assert w.offer(2.0, SPEEDS, 0.1, stamp=3.5, seq=1) == "future"
    assert w.offer(2.0, SPEEDS, 0.1, stamp=2.2, seq=2) is None
    assert not w.command(2.099, TICK)[1]
    assert w.command(2.1, TICK)[1]


def test_jumped_and_replayed_sequence_numbers_lock_nothing_out():
    w = dog()
    assert w.offer(0.0, SPEEDS, 0.1, stamp=0.0, seq=10) is None
    assert w.offer(0.01, SPEEDS, 0.1, stamp=0.01, seq=10 + 30000) is None  # jumped
    assert w.counts["seq_jump"] == 1
    for k in range(1, 101):  # the next valid ones are all taken
        assert w.offer(0.01 + 0.01 * k, SPEEDS * 0.5, 0.1, stamp=0.01 + 0.01 * k,
                       seq=11 + k) is None
    assert w.counts["accepted"] == 102
    # an exact repeat of the held message is a duplicate; an old seq with a new stamp is not
    # a lock either
    assert w.offer(1.01, SPEEDS * 0.5, 0.1, stamp=1.01, seq=111) == "duplicate"
    assert w.offer(1.02, SPEEDS * 0.25, 0.1, stamp=1.02, seq=3) is None
    assert np.array_equal(w.command(1.02, TICK)[0], SPEEDS * 0.25)


def test_a_sequence_plays_out_by_the_receivers_clock_then_ramps():
    w = dog()
    rows = np.array([SPEEDS * 0.8, SPEEDS * 0.6, SPEEDS * 0.4])
    assert w.offer(1.0, SPEEDS, 1.0, stamp=1.0, seq=1, sequence=rows, step=0.02) is None
    expect = {1.0: SPEEDS, 1.015: SPEEDS, 1.02: rows[0], 1.035: rows[0], 1.04: rows[1],
              1.06: rows[2], 1.075: rows[2]}
    for t, speeds in expect.items():
        cmd, engaged = w.command(t, TICK)
        assert not engaged and np.allclose(cmd, speeds), t
    cmd, engaged = w.command(1.08, TICK)  # the end of the sequence comes before the ttl
    assert engaged and np.all(np.abs(cmd) < np.abs(rows[2]))


def test_a_new_setpoint_replaces_a_playing_sequence():
    w = dog()
    w.offer(0.0, SPEEDS, 1.0, seq=1, sequence=np.tile(SPEEDS, (10, 1)), step=0.02)
    w.offer(0.05, -SPEEDS, 0.1, seq=2)
    assert np.array_equal(w.command(0.06, TICK)[0], -SPEEDS)


def test_stop_now_ramps_at_once_and_speeds_are_clamped():
    w = dog()
    w.offer(0.0, np.array([100.0, -100.0, 0.0, 0.0]), 0.4, seq=1)
    cmd, _ = w.command(0.0, TICK)
    assert np.array_equal(cmd, [LIMIT, -LIMIT, 0.0, 0.0])
    w.offer(0.1, SPEEDS, 0.4, seq=2, stop=True)
    cmd, engaged = w.command(0.1, TICK)
    assert engaged and np.abs(cmd[0]) == pytest.approx(LIMIT - DECEL * TICK)


@pytest.mark.parametrize("kwargs, reason", [
    ({"wheel_speed": np.ones(3)}, "wheels"),
    ({"wheel_speed": np.array([np.nan, 0, 0, 0])}, "non_finite"),
    ({"ttl": -0.1}, "ttl"),
    ({"ttl": float("inf")}, "non_finite"),
    ({"sequence": np.ones((2, 4)), "step": 0.0}, "step"),
    ({"stamp": float("nan")}, "non_finite"),
])
def test_malformed_setpoints_change_nothing(kwargs, reason):
    w = dog()
    w.offer(0.0, SPEEDS, 0.4, stamp=0.0, seq=1)
    args = {"wheel_speed": SPEEDS, "ttl": 0.1, **kwargs}
    assert w.offer(0.01, args.pop("wheel_speed"), args.pop("ttl"), seq=2, **args) == reason
    assert np.array_equal(w.command(0.02, TICK)[0], SPEEDS)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(st.floats(-1e9, 1e9), st.floats(0, 3.4e38), st.integers(0, 2**32 - 1),
                          st.floats(-1e3, 1e3)), min_size=1, max_size=8),
       st.floats(0.001, 0.5))
def test_no_message_keeps_wheels_turning_past_the_clamp(messages, gap):
    """Whatever a burst of messages claims (stamps, ttls, seqs), once the sender stops the
    wheels are at rest within the ttl clamp plus the ramp."""
    w = dog(ttl_max=0.5, skew=0.25)
    now = 100.0
    for stamp, ttl, seq, speed in messages:
        w.offer(now, np.full(N, speed), ttl, stamp=stamp, seq=seq)
        w.command(now, TICK)
        now += gap
    last = now - gap
    bound = last + 0.5 + LIMIT / DECEL + 2 * TICK
    assert rest_time(w, last, horizon=2.0) <= bound


def test_limits_are_validated():
    with pytest.raises(ValueError, match="ttl_max"):
        WatchdogLimits(ttl_max=0.0)
    with pytest.raises(ValueError, match="skew"):
        WatchdogLimits(skew=float("nan"))


def test_a_late_sequence_starts_at_the_row_due_by_the_receivers_clock():
    """Rows are timed from the stamp (checked against the skew bound), so a setpoint that
    arrives 45 ms after its stamp plays the row due then, not its first."""
    w = dog(skew=0.25)
    rows = np.array([SPEEDS * k for k in (0.9, 0.8, 0.7, 0.6)])
    assert w.offer(1.045, SPEEDS, 1.0, stamp=1.0, seq=1, sequence=rows, step=0.02) is None
    assert np.allclose(w.command(1.045, TICK)[0], rows[1])  # row 2 of 5: 1.04 <= t < 1.06
    assert np.allclose(w.command(1.06, TICK)[0], rows[2])
    assert np.allclose(w.command(1.095, TICK)[0], rows[3])
    assert w.command(1.1, TICK)[1]  # past stamp + 5 rows: ramping
    # a stamp slightly ahead (within the skew) waits on the first row
    w.offer(2.0, SPEEDS, 1.0, stamp=2.01, seq=2, sequence=rows, step=0.02)
    assert np.allclose(w.command(2.0, TICK)[0], SPEEDS)


def test_a_setpoint_sent_before_a_stop_does_not_restart_the_wheels():
    """Issue 22: replaying the last motion setpoint right after "stop now" restarted the
    wheels for 0.62 s. A stop is a floor: stamped, by the stamp; unstamped, by the seq."""
    w = dog()
    assert w.offer(1.00, SPEEDS, 0.3, stamp=1.00, seq=10) is None
    assert w.offer(1.02, np.zeros(N), 0.1, stamp=1.02, seq=11, stop=True) is None
    assert w.offer(1.03, SPEEDS, 0.3, stamp=1.00, seq=10) == "before_stop"  # the replay
    assert w.offer(1.03, SPEEDS, 0.3, stamp=1.02, seq=12) == "before_stop"  # not later
    assert w.counts["before_stop"] == 2
    commands = [cmd for _, cmd, _ in run(w, 1.03, 1.10)]
    assert all(np.all(np.abs(b) <= np.abs(a)) for a, b in zip(commands, commands[1:]))
    assert w.engaged
    assert w.offer(1.10, SPEEDS, 0.3, stamp=1.09, seq=13) is None  # a new run is heard
    assert not w.command(1.10, TICK)[1]
    # a link without stamps (serial): by the seq, for ttl_max after the stop
    w = dog(ttl_max=0.5)
    assert w.offer(1.00, SPEEDS, 0.3, seq=10) is None
    assert w.offer(1.02, np.zeros(N), 0.1, seq=11, stop=True) is None
    assert w.offer(1.03, SPEEDS, 0.3, seq=10) == "before_stop"
    assert w.offer(1.03, SPEEDS, 0.3, seq=11) == "before_stop"
    assert w.offer(1.04, SPEEDS, 0.3, seq=12) is None
    w.offer(1.05, np.zeros(N), 0.1, seq=13, stop=True)
    assert w.offer(1.60, SPEEDS, 0.3, seq=0) is None  # a sender that restarted, 0.55 s on
