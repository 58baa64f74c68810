"""Identification (plant/identification.py) on plants whose true parameters differ from the
robot file: what it recovers, what the fitted robot is worth, and what it refuses."""

from __future__ import annotations

import dataclasses

import casadi as ca
import numpy as np
import pytest
from omniwheel.mpc.scenario import run_closed_loop
from omniwheel.planner.excitation import excitation
from omniwheel.plant.identification import (
    IdentificationError,
    Measurements,
    identify,
    parameter_names,
)
from omniwheel.plant.model import Model
from omniwheel.plant.simulator import draw_parameters

pytestmark = pytest.mark.slow
SEEDS = (1, 2, 3)
REST = {"task": {"type": "pose", "goal": [0.0, 0.0, 0.0]}}  # the excitation's own start


def true_robot(robot, clean: bool = False):
    """The plant the robot file does not describe: rotor inertia x1.5, friction x2, wheel 2's
    radius -2 %. ``clean``: no per-wheel spread and no measurement noise."""
    motor = dataclasses.replace(robot.motor, rotor_inertia=1.5 * robot.motor.rotor_inertia)
    rz = robot.realism
    rz = dataclasses.replace(rz, friction_coulomb=2 * rz.friction_coulomb,
                             friction_viscous=2 * rz.friction_viscous)
    if clean:
        rz = dataclasses.replace(rz, spread_resistance=0.0, spread_torque_constant=0.0,
                                 spread_friction=0.0, speed_noise=0.0)
    wheels = list(robot.wheels)
    wheels[1] = dataclasses.replace(wheels[1], radius=0.98 * wheels[1].radius)
    return dataclasses.replace(robot, motor=motor, realism=rz, wheels=tuple(wheels))


def truth_of(nominal, true, seed):
    """The true value of every fitted parameter (per wheel, as the plant of ``seed`` draws
    them)."""
    p = draw_parameters(true, "realistic", seed)
    out = {"rotor_inertia": true.motor.rotor_inertia, "body_mass": true.body.mass,
           "body_inertia": true.body.inertia}
    for k in range(nominal.n_wheels):
        out[f"torque_constant_{k + 1}"] = p[1, k]
        out[f"friction_coulomb_{k + 1}"] = p[2, k]
        out[f"friction_viscous_{k + 1}"] = p[3, k]
        out[f"radius_scale_{k + 1}"] = true.wheels[k].radius / nominal.wheels[k].radius
    return out


@pytest.fixture(scope="module")
def manoeuvre(robot, planner):
    return excitation(planner)


_RUNS: dict = {}


def excitation_run(robot, manoeuvre, plant_robot, seed):
    """The excitation tracked in-process on ``plant_robot`` (seed ``seed``), as a recording
    would hold it; each (plant, seed) simulated once per session (34 s of MPC and plant)."""
    key = (repr(plant_robot), seed)
    if key not in _RUNS:
        run = run_closed_loop(robot, REST, trajectory=manoeuvre, plant_robot=plant_robot,
                              sample_period=0.01, seed=seed)
        _RUNS[key] = Measurements.from_states(run.samples)
    return _RUNS[key]


_FITS: dict = {}


def fit_of(robot, manoeuvre, plant_robot, seed):
    """``identify`` of :func:`excitation_run`, once per (plant, seed)."""
    key = (repr(plant_robot), seed)
    if key not in _FITS:
        _FITS[key] = identify(robot, excitation_run(robot, manoeuvre, plant_robot, seed))
    return _FITS[key]


def test_the_manoeuvre_keeps_the_limits_and_returns_home(robot, manoeuvre):
    assert 30.0 <= manoeuvre.duration <= 50.0
    assert np.max(np.abs(manoeuvre.wheel_speed)) <= robot.limits.wheel_speed
    assert np.max(np.abs(manoeuvre.wheel_torque)) <= robot.wheel_torque_limit
    np.testing.assert_allclose(manoeuvre.pose[-1], [0.0, 0.0, 0.0], atol=1e-6)
    # every wheel turns both ways, fast, and the body turns both ways
    assert np.all(manoeuvre.wheel_speed.max(axis=0) > 15) and np.all(
        manoeuvre.wheel_speed.min(axis=0) < -15)
    assert manoeuvre.velocity[:, 2].max() > 3 and manoeuvre.velocity[:, 2].min() < -3


def test_parametric_eq5_is_eq5_of_the_changed_robot(robot):
    """The symbols identification fits enter eq. 5 exactly as a robot file with those values
    would: compared with the Model of the changed robot."""
    changed = true_robot(robot)
    model, other = Model(robot), Model(changed)
    inertia, scale = ca.SX.sym("I", 4), ca.SX.sym("s", 4)
    xi, tau = ca.SX.sym("xi", 3), ca.SX.sym("tau", 4)
    f = ca.Function("f", [xi, tau, inertia, scale],
                    [model.dynamics(xi, tau, inertia, scale), model.wheel_speeds(xi, scale)])
    scales = np.array([w.radius for w in changed.wheels]) / [w.radius for w in robot.wheels]
    rng = np.random.default_rng(0)
    for _ in range(10):
        x, u = rng.normal(size=3), rng.normal(size=4)
        rate, speeds = f(x, u, changed.wheel_inertias, scales)
        np.testing.assert_allclose(np.array(rate).ravel(),
                                   np.array(other.dynamics_fn(x, u)).ravel(), rtol=1e-12)
        np.testing.assert_allclose(np.array(speeds).ravel(), other.kinematic_matrix @ x,
                                   rtol=1e-12)


def test_a_clean_plant_is_recovered_within_its_intervals(robot, manoeuvre):
    """Without spread and noise (the encoder's quantisation stays) the estimates are off by
    what the intervals say, up to the factor correlated residuals make them optimistic by
    (2.3 at most, measured on this run: docs/identification.md), and within 2 %."""
    true = true_robot(robot, clean=True)
    fit = identify(robot, excitation_run(robot, manoeuvre, true, seed=0))
    truth = truth_of(robot, true, 0)
    for name, estimate in fit.estimates.items():
        assert abs(estimate.value - truth[name]) <= 3 * estimate.ci95, name
        assert estimate.value == pytest.approx(truth[name], rel=0.02), name


@pytest.mark.parametrize("seed", SEEDS)
def test_recovers_the_true_parameters(robot, manoeuvre, seed):
    """The issue's goal: inertia and radius within 3 %, friction within 10 %, on a realistic
    plant (per-wheel spreads, encoder quantisation, noise) of three seeds."""
    true = true_robot(robot)
    fit = fit_of(robot, manoeuvre, true, seed)
    truth = truth_of(robot, true, seed)
    assert set(fit.estimates) == set(parameter_names(robot.n_wheels))
    est = {k: e.value for k, e in fit.estimates.items()}
    assert est["rotor_inertia"] == pytest.approx(truth["rotor_inertia"], rel=0.03)
    for k in range(1, robot.n_wheels + 1):
        # a 2 % change is within 3 % of the nominal too: the scale must land on the truth
        assert abs(est[f"radius_scale_{k}"] - truth[f"radius_scale_{k}"]) < 0.005, k
        assert est[f"torque_constant_{k}"] == pytest.approx(truth[f"torque_constant_{k}"],
                                                            rel=0.03)
        for part in ("coulomb", "viscous"):
            name = f"friction_{part}_{k}"
            assert est[name] == pytest.approx(truth[name], rel=0.10), name
    # and the intervals are not empty claims: each names a positive width
    assert all(e.ci95 > 0 for e in fit.estimates.values())


def test_lost_states_do_not_move_the_estimates(robot, manoeuvre):
    """A recording made on a busy machine loses states (runs of up to five, measured). The
    interval across a lost one must not be fitted with the next state's mean current: here
    runs of 1 to 5 states are cut out at 60 places of a realistic run, and the estimates stay
    where the whole run puts them: each within the whole run's 95 % interval (0.37 of it at
    most, measured: 5 % fewer samples), and all within 3 % of the truth (0.9 % measured).
    (Fitted across the gaps, a viscous friction's standard deviation went to 41 % on a
    recording of the suite and the fit was refused; it refuses this cut run too.)"""
    true = true_robot(robot)
    whole = fit_of(robot, manoeuvre, true, SEEDS[0])
    data = excitation_run(robot, manoeuvre, true, SEEDS[0])
    rng = np.random.default_rng(7)
    lost = np.zeros(data.t.size, bool)
    for start in rng.choice(np.arange(10, data.t.size - 10), size=60, replace=False):
        lost[start:start + rng.integers(1, 6)] = True
    cut = Measurements(data.t[~lost], data.velocity[~lost], data.wheel_speed[~lost],
                       data.wheel_current[~lost])
    fit = identify(robot, cut)
    truth = truth_of(robot, true, SEEDS[0])
    for name, estimate in fit.estimates.items():
        reference = whole.estimates[name]
        assert abs(estimate.value - reference.value) <= reference.ci95, name
        assert estimate.value == pytest.approx(truth[name], rel=0.03), name


def test_the_fitted_robot_tracks_at_least_twice_as_well(robot, planner, manoeuvre):
    """A time-optimal plan of the fitted robot, tracked on the true plant, against the same
    task planned and controlled with the robot file."""
    true = true_robot(robot)
    fit = fit_of(robot, manoeuvre, true, 1)
    task = {"task": {"type": "pose", "goal": [1.0, -0.5, -1.5]}}
    nominal = run_closed_loop(robot, task, plant_robot=true, seed=11, planner=planner)
    fitted = run_closed_loop(fit.robot, task, plant_robot=true, seed=11)
    rms_nominal = nominal.metrics()["rms_position_error_m"]
    rms_fitted = fitted.metrics()["rms_position_error_m"]
    assert rms_fitted * 2 <= rms_nominal, (rms_fitted, rms_nominal)
    assert rms_fitted < 0.01


def test_refuses_what_it_cannot_fit(robot, manoeuvre):
    data = excitation_run(robot, manoeuvre, true_robot(robot), seed=1)
    short = Measurements(*(a[:300] for a in (data.t, data.velocity, data.wheel_speed,
                                             data.wheel_current)))
    with pytest.raises(IdentificationError, match="too short"):
        identify(robot, short)
    blind = dataclasses.replace(data, wheel_current=np.full_like(data.wheel_current, np.nan))
    with pytest.raises(IdentificationError, match="no motor currents"):
        identify(robot, blind)
    # velocities that are odometry (a robot bridge without an external pose source): the
    # radii are refused; without them, the quantised wheel speeds make the velocities too
    # noisy for the dynamics over 10 ms intervals, and that is said too, by name
    K = robot.kinematic_matrix
    odometry = dataclasses.replace(
        data, velocity=np.linalg.lstsq(K, data.wheel_speed.T, rcond=None)[0].T)
    with pytest.raises(IdentificationError, match="odometry"):
        identify(robot, odometry)
    with pytest.raises(IdentificationError, match="does not determine .*body_mass"):
        identify(robot, odometry, fix_radius=True)
    # a robot standing still for 10 s: nothing is excited
    k = 1000
    still = Measurements(np.arange(k) * 0.01, np.zeros((k, 3)),
                         np.random.default_rng(0).normal(0, 0.05, (k, 4)), np.zeros((k, 4)))
    with pytest.raises(IdentificationError, match="does not (excite|determine)"):
        identify(robot, still)
    # only the first 8 s (forward and back along x, a quarter turn): the friction's two parts
    # are not told apart on every wheel, or the inertia from the torque constant
    part = int(np.searchsorted(data.t, 8.0))
    partial = Measurements(*(a[:part] for a in (data.t, data.velocity, data.wheel_speed,
                                                data.wheel_current)))
    try:
        fit = identify(robot, partial)
    except IdentificationError as exc:
        assert any(name in str(exc) for name in parameter_names(robot.n_wheels))
    else:  # determined after all: then its intervals must be wider than the full run's
        full = fit_of(robot, manoeuvre, true_robot(robot), 1)
        assert fit.estimates["rotor_inertia"].ci95 > full.estimates["rotor_inertia"].ci95




def test_hostile_measurements_are_refused_by_name(robot, manoeuvre):
    """Issue 22: 1e300 velocities or 1e30 currents (an SVD that did not converge), two
    states 6 s apart (CasADi's "Degenerate map operation"), and a robot standing still with
    exact zeros (refused as "odometry") were tracebacks or the wrong reason."""
    data = excitation_run(robot, manoeuvre, true_robot(robot), seed=1)
    fast = data.velocity.copy()
    fast[42, 0] = 1e300
    with pytest.raises(IdentificationError, match="state 42 .* velocity 1e\\+300"):
        identify(robot, dataclasses.replace(data, velocity=fast))
    amps = data.wheel_current.copy()
    amps[7, 2] = 1e30
    with pytest.raises(IdentificationError, match="state 7 .* wheel_current"):
        identify(robot, dataclasses.replace(data, wheel_current=amps))
    apart = Measurements(np.array([0.0, 6.0]), data.velocity[:2], data.wheel_speed[:2],
                         data.wheel_current[:2])
    with pytest.raises(IdentificationError, match="too short|intervals"):
        identify(robot, apart)
    sparse = Measurements(*(a[::100] for a in (data.t, data.velocity, data.wheel_speed,
                                               data.wheel_current)))
    with pytest.raises(IdentificationError, match="intervals"):
        identify(robot, sparse)
    k = 1000
    zeros = Measurements(np.arange(k) * 0.01, np.zeros((k, 3)), np.zeros((k, 4)),
                         np.zeros((k, 4)))
    with pytest.raises(IdentificationError, match="did not move"):
        identify(robot, zeros)
