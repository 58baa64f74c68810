"""Ziegler-Nichols and the fine-tuning grid on the wheel-in-air rig."""

from __future__ import annotations

import dataclasses

import casadi as ca
import numpy as np
import pytest

from omniwheel.plant.array_ops import CASADI
from omniwheel.plant.pid import RPM_PER_RAD_S, pid_update
from omniwheel.plant.tuning import PAPER_CHOICE, grid_search, paper_grid, ziegler_nichols
from omniwheel.plant.wheel_air import WheelRig, settling, step_response


@pytest.fixture(scope="module")
def zn(robot):
    return ziegler_nichols(WheelRig.from_robot(robot, "ideal"))


def test_ultimate_gain_is_the_stability_boundary(zn):
    assert zn.decay_below < 0.5  # at 0.95 K the oscillation dies out
    assert zn.growth_above > 2.0  # at 1.05 K it grows
    assert zn.simulated_period_s == pytest.approx(zn.period_s, rel=1e-3)


def test_zn_reproduces_the_papers_gains(zn):
    """The rotor inertia is fitted so that K gives the paper's Kp = 0.6 K = 16.2 (docs/motor.md);
    the period T is then a prediction, and with it the paper's Ki and Kd."""
    kp, ki, kd = zn.paper
    assert kp == pytest.approx(16.2, rel=0.01)
    assert ki == pytest.approx(0.307, rel=0.05)  # measured: 0.319 (+4 %)
    assert kd == pytest.approx(19.5, rel=0.10)  # measured: 21.2 (+8.5 %)
    assert zn.classic[1] == pytest.approx(1.2 * zn.ultimate_gain / zn.period_samples)
    assert zn.period_samples == pytest.approx(zn.period_s / 0.005)


def _reference_step(rig, gains, ticks):
    """The same experiment integrated tick by tick with CVODES and the Coulomb friction
    continuous (the vectorised rig holds it per tick)."""
    x, d = ca.MX.sym("x", 3), ca.MX.sym("d")
    coulomb = rig.coulomb_torque(x[1], CASADI)
    ode = ca.vertcat(*rig.rate(x[0], x[1], d, coulomb, CASADI))
    F = ca.integrator("F", "cvodes", {"x": x, "p": d, "ode": ode}, 0.0, rig.period,
                      {"abstol": 1e-10, "reltol": 1e-10})
    state, S, e_prev, pending, reading_prev = np.zeros(3), 0.0, 0.0, 0.0, 0.0
    speeds = []
    for _ in range(ticks):
        measured = (state[2] - reading_prev) / rig.period * RPM_PER_RAD_S
        reading_prev = state[2]
        out = pid_update(*gains, rig.pwm_max, S, e_prev, 170.0, measured)
        S, e_prev = out.integral, out.error
        applied, pending = pending, out.duty
        state = np.array(F(x0=state, p=applied)["xf"]).ravel()
        speeds.append(state[1] * RPM_PER_RAD_S)
    return np.array(speeds)


def test_exact_tick_discretisation_matches_continuous_integration(robot):
    rig = WheelRig.from_robot(robot, "realistic")
    rig = dataclasses.replace(rig, counts_per_rev=None, speed_noise=0.0)
    ticks = 200
    log = step_response(rig, *PAPER_CHOICE, duration=ticks * rig.period, keep_trace=True)
    ref = _reference_step(rig, PAPER_CHOICE, ticks)
    assert np.max(np.abs(log.tick_speed_rpm[0] - ref)) < 0.5  # r/min; measured 0.22


def test_settling_criterion():
    t = np.arange(6) * 0.1
    y = np.array([
        [0, 150, 168, 171, 169.5, 170],  # enters the 2 % band (166.6..173.4) at 0.2 s
        [0, 150, 168, 175, 169.5, 170],  # leaves it at 0.3 s, back at 0.4 s
        [0, 150, 168, 171, 169.5, 180],  # out at the end: never settled
    ], float)
    t_set, sigma = settling(t, y, 170.0)
    np.testing.assert_allclose(t_set[:2], [0.2, 0.4])
    assert np.isinf(t_set[2]) and np.isnan(sigma[2])
    assert sigma[0] == pytest.approx(np.sqrt(np.mean(np.array([-2, 1, -0.5, 0]) ** 2)))
    assert sigma[1] == pytest.approx(np.sqrt(np.mean(np.array([-0.5, 0]) ** 2)))


def test_full_grid_best_and_paper_choice(robot):
    result = grid_search(WheelRig.from_robot(robot, "realistic"))
    assert result.runs == 41 * 31 * 41 == 52111
    i = result.best_index()
    best = result.t_set[i]
    assert best == np.min(result.t_set)
    ties = result.t_set == best
    assert result.sigma[i] == np.nanmin(result.sigma[ties])
    entry = result.entry(result.index_of(*PAPER_CHOICE))
    assert entry["kp"] == 17.1 and entry["ki"] == 0.16 and entry["kd"] == 19.3
    assert entry["t_set_s"] is not None


def test_grid_equals_single_runs(robot):
    rig = WheelRig.from_robot(robot, "realistic")
    kp, ki, kd = paper_grid()
    pick = np.random.default_rng(7).choice(kp.size, 12, replace=False)
    result = grid_search(rig, kp[pick], ki[pick], kd[pick], chunk=5)
    for j, i in enumerate(pick):
        log = step_response(rig, kp[i], ki[i], kd[i])
        t_set, sigma = settling(log.t, log.speed_rpm, 170.0)
        assert result.t_set[j] == t_set[0]
        assert result.sigma[j] == pytest.approx(sigma[0], rel=1e-9, nan_ok=True)
