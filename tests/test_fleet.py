"""The fleet steps its robots with the numbers each Plant alone gives, bit for bit."""

from __future__ import annotations

import numpy as np
import pytest

from omniwheel.plant.fleet import Fleet
from omniwheel.plant.simulator import Plant


@pytest.mark.parametrize("preset", ["ideal", "realistic"])
def test_a_fleet_is_its_plants_bit_for_bit(robot, preset):
    seeds = [0, 3, 7]
    fleet = Fleet(robot, preset, seeds)
    plants = [Plant(robot, preset, seed=s) for s in seeds]
    rng = np.random.default_rng(1)
    poses = [(0.1 * i, -0.2 * i, 0.3 * i) for i in range(3)]
    together = fleet.initial_states(poses)
    alone = [p.initial_state(q) for p, q in zip(plants, poses)]
    for _ in range(25):  # 0.5 s in 20 ms steps, random setpoints per robot
        sp = rng.uniform(-25, 25, (3, robot.n_wheels))
        together = fleet.step(together, sp, 0.02)
        alone = [p.step(s, sp[i], 0.02) for i, (p, s) in enumerate(zip(plants, alone))]
    for a, b in zip(together, alone):
        assert a == b  # same t, tick and state vector, exactly
    assert not np.array_equal(together[0].x, together[1].x)  # the seeds do differ


def test_a_fleet_refuses_what_does_not_fit(robot):
    fleet = Fleet(robot, "ideal", [0, 1])
    states = fleet.initial_states()
    with pytest.raises(ValueError, match=r"shape \(2, 4\)"):
        fleet.step(states, np.zeros(4), 0.01)
    with pytest.raises(ValueError, match="finite"):
        fleet.step(states, np.full((2, 4), np.nan), 0.01)
    with pytest.raises(ValueError, match="multiple of the PID period"):
        fleet.step(states, np.zeros((2, 4)), 0.007)
    later = fleet.step(states, np.zeros((2, 4)), 0.01)
    with pytest.raises(ValueError, match="one clock"):
        fleet.step([states[0], later[1]], np.zeros((2, 4)), 0.01)
    with pytest.raises(ValueError, match="at least one"):
        Fleet(robot, "ideal", [])


@pytest.mark.slow
def test_one_plant_process_serves_two_robots_over_zenoh(tmp_path_factory, robot):
    """`omniwheel up --fleet`: one plant process simulates r1 and r2 together; on the wire each
    is its own robot, and each tracks its own line at the same time as the other."""
    from conftest import TWO_LINES, assert_honest, deployment_with_client, track_at_once

    gen = deployment_with_client(tmp_path_factory, ids=["r1", "r2"], fleet=True)
    sup, session, _ = next(gen)
    try:
        assert "plant" in sup.children and "plant-r1" not in sup.children
        reports, errors = track_at_once(lambda rid: session, TWO_LINES, robot.n_wheels,
                                        timeout=60, tolerances={"rms_position_error": 0.01,
                                                                "max_heading_error_deg": 1.0})
        assert not errors, errors
        for rid, report in reports.items():
            assert_honest(report.final)
        d1 = reports["r1"].path[-1, :2] - reports["r1"].trajectory.pose[0, :2]
        d2 = reports["r2"].path[-1, :2] - reports["r2"].trajectory.pose[0, :2]
        assert abs(d1[0]) > 0.8 and abs(d1[1]) < 0.05  # r1 along x
        assert abs(d2[1]) > 0.8 and abs(d2[0]) < 0.05  # r2 along y
    finally:
        gen.close()
