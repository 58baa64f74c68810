"""The OSQP MPC: the response model's LQR equivalence, dense reference and fixed pattern;
status gating on both models (the wheel-loop model's own QP: tests/test_wheel_loop.py)."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
import scipy.linalg

from omniwheel.mpc.controller import Mpc, MpcSettings
from omniwheel.mpc.wheel_response import identify_wheel_response
from omniwheel.mpc.prediction import NX
from omniwheel.planner import Trajectory


@pytest.fixture(scope="session")
def response(robot):
    return identify_wheel_response(robot)


def rest_trajectory(n=4, duration=10.0):
    t = np.array([0.0, duration])
    z3, zn = np.zeros((2, 3)), np.zeros((2, n))
    return Trajectory(t, z3, z3, zn, zn)


def test_identified_response_has_unit_gain_and_predicts(response):
    dc = np.linalg.solve(np.eye(3) - response.A1 - response.A2, response.B)
    np.testing.assert_allclose(dc, np.eye(3), atol=1e-12)
    # stable, and 25-step predictions on the realistic plant within what docs/mpc.md states
    poles = np.linalg.eigvals(np.block([[response.A1, response.A2], [np.eye(3), np.zeros((3, 3))]]))
    assert np.max(np.abs(poles)) < 0.9
    assert np.all(response.horizon_rms[:2] < 0.045) and response.horizon_rms[2] < 0.15


def test_first_move_equals_lqr_without_active_constraints(robot, response):
    settings = MpcSettings(eps_abs=1e-9, eps_rel=1e-9, max_iter=20000, model="response")
    mpc = Mpc(robot, settings, response)
    mpc.set_trajectory(rest_trajectory(), 0.0)
    x0 = 0.3 * np.array([0.002, -0.001, 0.004, 0.003, -0.002, 0.01])
    tick = mpc.tick(0.0, x0[:3], x0[3:])
    assert tick.mode == "mpc"
    # the 9-state model at rest is LTI; its LQR with the same weights
    x_ref, r_ref = mpc._reference_inputs(np.zeros(1))
    _, A, B = mpc._linearise(np.zeros((1, NX)), np.zeros((1, robot.n_wheels)))
    A, B = A[0], B[0]
    P = scipy.linalg.solve_discrete_are(A, B, mpc.Q, mpc.R)
    K = np.linalg.solve(mpc.R + B.T @ P @ B, B.T @ P @ A)
    lqr = -K @ np.r_[x0, x0[3:]]  # xi- = xi at the first tick
    assert np.max(np.abs(lqr)) < 0.5 * mpc.wheel_limit  # really no active constraint
    np.testing.assert_allclose(tick.setpoints, lqr, rtol=1e-4, atol=1e-7)


def _dense_reference(P_upper, q, A, l, u):
    """The same QP by qpOASES (through CasADi), a dense active-set method: exact on its
    active set, unlike OSQP's ADMM."""
    H = P_upper + P_upper.T - np.diag(np.diag(P_upper))
    solver = ca.conic("ref", "qpoases", {"h": ca.Sparsity.dense(*H.shape),
                                         "a": ca.Sparsity.dense(*A.shape)},
                      {"printLevel": "none", "error_on_fail": True})
    res = solver(h=H, g=q, a=A, lba=l, uba=u)
    return np.array(res["x"]).ravel()


@pytest.mark.parametrize("task", [
    {"type": "line", "heading_deg": 210, "speed": 0.5, "duration": 2.0},
    {"type": "circle", "radius": 0.65, "speed": 1.0, "rotate": True},
])
def test_osqp_agrees_with_a_dense_solve(robot, response, planner, task):
    """Horizon 6, from rest, with a setpoint rate constraint: it is active on the first moves."""
    settings = MpcSettings(horizon=6, eps_abs=1e-9, eps_rel=1e-9, max_iter=50000,
                           rate_limit=1.69, model="response")
    mpc = Mpc(robot, settings, response)
    traj = planner.plan({"task": task})
    mpc.set_trajectory(traj, 0.0)
    for t in (0.0, 0.02, 0.04):
        mpc.tick(t, traj.pose[0], traj.velocity[0])
        P, A = mpc.qp_matrices()
        qp = mpc.last_qp
        ref = _dense_reference(P.toarray(), qp["q"], A.toarray(), qp["l"], qp["u"])
        osqp_x = mpc.solver.solve(raise_error=False).x
        np.testing.assert_allclose(osqp_x, ref, atol=1e-5)
    dr = ref[6 * settings.horizon:].reshape(settings.horizon, -1)
    assert np.any(np.isclose(np.abs(np.diff(dr + mpc._reference_inputs(
        0.04 + np.arange(settings.horizon + 1) * 0.02)[1], axis=0)), mpc.rate_limit, atol=1e-6))


def test_sparsity_pattern_never_changes(robot, response, planner):
    mpc = Mpc(robot, MpcSettings(model="response"), response)
    traj = planner.plan({"task": {"type": "circle", "radius": 0.65, "speed": 1.0,
                                  "rotate": True}})
    mpc.set_trajectory(traj, 0.0)
    indices, indptr = mpc.qp.A_indices.copy(), mpc.qp.A_indptr.copy()
    p_indices, p_indptr = mpc.qp.P_indices.copy(), mpc.qp.P_indptr.copy()
    rng = np.random.default_rng(0)
    for k in range(40):
        t = 0.1 * k
        pose, vel = mpc.reference.states([t])
        mpc.tick(t, pose[0] + rng.normal(0, 0.01, 3), vel[0] + rng.normal(0, 0.05, 3))
        P, A = mpc.qp_matrices()
        np.testing.assert_array_equal(A.indices, indices)
        np.testing.assert_array_equal(A.indptr, indptr)
        np.testing.assert_array_equal(P.indices, p_indices)
        np.testing.assert_array_equal(P.indptr, p_indptr)
        # and the pattern holds every entry of this tick's Jacobians: rebuild the dynamics
        # blocks densely from them and compare (along the tick's own reference, which the
        # compiled assembly computes; the general lookup agrees with it to rounding)
        x_ref, r_ref = mpc._assembly.x_ref.copy(), mpc._assembly.r_ref.copy()
        times = t + np.arange(mpc.N + 1) * mpc.settings.dt
        x_gen, r_gen = mpc._reference_inputs(times)
        np.testing.assert_allclose(x_ref, x_gen, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(r_ref, r_gen, rtol=1e-12, atol=1e-12)
        _, Aj, Bj = mpc._linearise(x_ref[:-1], r_ref)
        dense = A.toarray()
        for j in range(1, mpc.N):
            np.testing.assert_array_equal(dense[6 * j:6 * j + 6, 6 * (j - 1):6 * j], -Aj[j, :6, :6])
        for j in range(mpc.N):
            cols = slice(6 * mpc.N + 4 * j, 6 * mpc.N + 4 * j + 4)
            np.testing.assert_array_equal(dense[6 * j:6 * j + 6, cols], -Bj[j, :6, :])


MODELS = ["wheel_loop", "response"]


def _line_mpc(robot, response, planner, model="response", **settings):
    mpc = Mpc(robot, MpcSettings(model=model, **settings), response)
    traj = planner.plan({"task": {"type": "line", "heading_deg": 30, "speed": 0.5,
                                  "duration": 2.0}})
    mpc.set_trajectory(traj, 0.0)
    return mpc, traj


def _run_ticks(mpc, traj, start, count):
    out = []
    for k in range(count):
        t = start + 0.02 * k
        pose, vel = mpc.reference.states([t])
        out.append(mpc.tick(t, pose[0], vel[0]))
    return out


@pytest.mark.parametrize("model", MODELS)
def test_gating_on_max_iter_falls_back_then_stops(robot, response, planner, model):
    mpc, traj = _line_mpc(robot, response, planner, model)
    good = _run_ticks(mpc, traj, 0.0, 20)
    assert all(t.mode == "mpc" for t in good)
    plan = mpc._accepted["r"].copy()
    # one ADMM iteration, and tolerances no iterate meets, not even OSQP's "inaccurate"
    # (the wheel-loop model's box-constrained QP can meet its own after one)
    mpc.update_solver_settings(max_iter=1, eps_abs=1e-14, eps_rel=1e-14)
    bad, loop_states = [], []
    for k in range(25):  # the wheel-loop model's estimate after each tick, kept
        bad += _run_ticks(mpc, traj, 0.4 + 0.02 * k, 1)
        loop_states.append(None if mpc._loop is None else (mpc._loop.z.copy(),
                                                           mpc._loop.d.copy()))
    fallback = [t for t in bad if t.mode == "fallback"]
    rest = [t for t in bad if t.mode == "rest"]
    feedforward = [t for t in bad if t.mode == "feedforward"]
    assert len(fallback) == 12  # 0.02 .. 0.24 s after the last good solution (at 0.38 s)
    assert "maximum iterations" in fallback[0].reason and "previous solution" in fallback[0].reason
    np.testing.assert_allclose(fallback[1].setpoints, plan[2], atol=1e-12)
    # then the plan's feedforward, up to 0.75 s after the last good solution
    assert len(feedforward) == 13 and "feedforward" in feedforward[0].reason
    if model == "response":
        ff = mpc._reference_inputs(np.array([feedforward[0].t, feedforward[0].t + 0.02]))[1][0]
    else:  # the setpoints of the plan's duties at the plan's wheel speeds, from the loop
        latest = mpc._loop.z, mpc._loop.d  # the estimates of that tick
        mpc._loop.z, mpc._loop.d = loop_states[bad.index(feedforward[0])]
        ff = mpc._loop.feedforward_setpoints(feedforward[0].t, mpc.reference)
        mpc._loop.z, mpc._loop.d = latest
    np.testing.assert_allclose(feedforward[0].setpoints, ff, atol=1e-12)
    assert np.max(np.abs(ff - robot.kinematic_matrix @ mpc.reference.states(
        [feedforward[0].t + 0.01])[1][0])) < 3.0  # near the plan's wheel speeds
    more = _run_ticks(mpc, traj, 0.9, 30)
    rest = [t for t in more if t.mode == "rest"]
    assert rest and "bringing the wheels to rest" in rest[0].reason
    assert rest[0].t == pytest.approx(0.38 + 0.76) and "0.760 s" in rest[0].reason
    # at rest mode the setpoints fall to zero at the torque-limited rate, never faster
    sent = np.array([more[more.index(rest[0]) - 1].setpoints] + [t.setpoints for t in rest])
    assert np.all(np.abs(np.diff(sent, axis=0)) <= mpc.stop_rate + 1e-9)
    np.testing.assert_allclose(more[-1].setpoints, 0.0, atol=1e-12)
    mpc.update_solver_settings(max_iter=400, eps_abs=mpc.settings.eps_abs,
                               eps_rel=mpc.settings.eps_rel)
    assert _run_ticks(mpc, traj, 2.1, 1)[0].mode == "mpc"  # and it recovers


@pytest.mark.parametrize("model", MODELS)
def test_a_failure_on_the_first_tick_brings_the_wheels_to_rest(robot, response, planner,
                                                              model):
    mpc, traj = _line_mpc(robot, response, planner, model)
    mpc.update_solver_settings(max_iter=1, eps_abs=1e-14, eps_rel=1e-14)
    ticks = _run_ticks(mpc, traj, 0.0, 3)
    assert [t.mode for t in ticks] == ["rest"] * 3  # no solution yet: no feedforward either
    assert all(np.all(t.setpoints == 0.0) for t in ticks)


def test_gating_on_an_infeasible_bound(robot, response, planner):
    mpc, traj = _line_mpc(robot, response, planner)
    _run_ticks(mpc, traj, 0.0, 5)
    mpc.rate_limit = -1.0  # lower above upper: no QP can be solved
    ticks = _run_ticks(mpc, traj, 0.1, 50)
    assert ticks[0].mode == "fallback" and "lower bound above upper" in ticks[0].reason
    assert ticks[-1].mode == "rest"
    assert all(np.all(np.isfinite(t.setpoints)) for t in ticks)


@pytest.mark.parametrize("model", MODELS)
def test_non_finite_measurement_is_a_failure(robot, response, planner, model):
    mpc, traj = _line_mpc(robot, response, planner, model)
    tick = mpc.tick(0.0, [np.nan, 0, 0], [0, 0, 0])
    assert tick.mode == "rest" and "not finite" in tick.reason


@pytest.mark.parametrize("model", MODELS)
def test_time_limit_status_is_gated(robot, response, planner, model):
    mpc, traj = _line_mpc(robot, response, planner, model, time_limit=1e-7)
    ticks = _run_ticks(mpc, traj, 0.0, 3)
    assert all(t.mode != "mpc" or t.status == "solved" for t in ticks)
    assert any("time limit" in t.status for t in ticks)


def test_reference_grid_is_the_interpolated_reference(planner):
    """The horizon's strided lookup (``Reference.grid``) gives what the general lookup gives,
    inside the trajectory, across its end and before its start, at the MPC's period and at
    one that is not a whole number of samples."""
    from omniwheel.mpc.reference import Reference

    traj = planner.plan({"task": {"type": "circle", "radius": 0.65, "speed": 1.0,
                                  "rotate": True}})
    ref = Reference(traj, 2.0)
    rng = np.random.default_rng(5)
    starts = np.r_[rng.uniform(2.0, 2.0 + traj.duration, 40), 1.9, 2.0,
                   2.0 + traj.duration - 0.3]
    for start in starts:
        for step, count in ((0.02, 27), (0.01, 12), (0.015, 9)):
            fast = ref.grid(start, step, count)
            slow = ref.states(start + step * np.arange(count))
            for a, b in zip(fast, slow):
                np.testing.assert_allclose(a, b, rtol=0, atol=1e-12)


def test_a_plan_that_ends_moving_comes_to_rest_along_its_last_arc(robot, response, planner):
    """The circle of the ``track`` objective ends at full speed; its reference goes on along
    the same circle with the twist ramped down (:meth:`Mpc.rest_tail`) and stops at ``end``;
    a plan that ends at rest has no tail."""
    from omniwheel.mpc.controller import TAIL_DECELERATION
    from omniwheel.mpc.reference import Reference
    from omniwheel.plant.model import model_for

    traj = planner.plan({"task": {"type": "circle", "radius": 0.65, "speed": 1.0,
                                  "rotate": True}})
    mpc = Mpc(robot, response=response)
    tail = mpc.rest_tail(traj)
    fastest = np.max(np.abs(robot.kinematic_matrix @ traj.velocity[-1]))
    assert fastest > 20.0  # the plan does end at speed
    assert tail == pytest.approx(1.5 * fastest / (TAIL_DECELERATION
                                                  * model_for(robot).stop_deceleration))
    ref = Reference(traj, 1.0, tail)
    assert ref.end == pytest.approx(traj.duration + tail)
    P = traj.pose[:, :2]
    cx, cy, c = np.linalg.lstsq(np.c_[2 * P, np.ones(len(P))], (P**2).sum(1), rcond=None)[0]
    radius = np.sqrt(c + cx**2 + cy**2)
    assert radius == pytest.approx(0.65, abs=1e-3)
    times = 1.0 + traj.duration + np.linspace(0.0, tail + 0.5, 200)
    pose, xi = ref.states(times)
    # on the circle, the speed and the turn rate falling to zero along a smoothstep
    np.testing.assert_allclose(np.hypot(pose[:, 0] - cx, pose[:, 1] - cy), radius, atol=1e-4)
    x = np.clip((times - 1.0 - traj.duration) / tail, 0.0, 1.0)
    scale = 1.0 - 3.0 * x**2 + 2.0 * x**3
    np.testing.assert_allclose(xi[:, 2], scale * traj.velocity[-1, 2], rtol=1e-12)
    np.testing.assert_allclose(np.hypot(xi[:, 0], xi[:, 1]),
                               scale * np.hypot(*traj.velocity[-1, :2]), rtol=1e-12)
    # the pose is the integral of that twist (a finite-difference check) and rests after end
    world = np.diff(pose, axis=0) / np.diff(times)[:, None]
    mid = 0.5 * (xi[1:] + xi[:-1])
    phi = 0.5 * (pose[1:, 2] + pose[:-1, 2])
    v_world = np.c_[np.cos(phi) * mid[:, 0] - np.sin(phi) * mid[:, 1],
                    np.sin(phi) * mid[:, 0] + np.cos(phi) * mid[:, 1], mid[:, 2]]
    # (from the first step on: the tail's direction is the circle's tangent, 8 mrad from the
    # plan's last sample, which bends off in its last interval)
    np.testing.assert_allclose(world[1:], v_world[1:], atol=2e-3)
    rest = times > 1.0 + ref.end
    np.testing.assert_allclose(pose[rest], np.broadcast_to(pose[rest][0], pose[rest].shape),
                               atol=1e-12)
    # the path a run follows ends there, the plan's samples first
    t, poses = ref.path()
    np.testing.assert_array_equal(poses[:len(traj.t)], ref.pose)
    assert t[-1] == pytest.approx(ref.end) and np.all(np.diff(t) > 0)
    np.testing.assert_allclose(poses[-1], ref.states([1.0 + ref.end])[0][0], atol=1e-12)
    # without rotation the heading holds and the reference stays on the circle too (a
    # constant body twist would leave it along the tangent: 89 mm over this tail)
    fixed = planner.plan({"task": {"type": "circle", "radius": 0.65, "speed": 1.0,
                                    "rotate": False}})
    ref = Reference(fixed, 0.0, mpc.rest_tail(fixed))
    P = fixed.pose[:, :2]
    cx, cy, c = np.linalg.lstsq(np.c_[2 * P, np.ones(len(P))], (P**2).sum(1), rcond=None)[0]
    pose, xi = ref.states(fixed.duration + np.linspace(0.0, ref.tail + 0.5, 200))
    r = np.hypot(pose[:, 0] - cx, pose[:, 1] - cy)  # the plan ends 0.11 mm off its circle
    assert abs(r[0] - 0.65) < 2e-4
    np.testing.assert_allclose(r, r[0], atol=5e-5)
    np.testing.assert_allclose(pose[:, 2], fixed.pose[-1, 2], atol=5e-4)  # ends at -1 mrad/s
    assert np.linalg.norm(xi[-1]) == 0.0
    # a pose task ends at rest: no tail, and the reference holds the end
    still = planner.plan({"task": {"type": "pose", "goal": [0.5, 0.2, 0.3]}})
    assert mpc.rest_tail(still) == 0.0
    with pytest.raises(ValueError, match="tail"):
        Reference(traj, 0.0, -1.0)


def test_the_tick_fills_the_qp_as_the_layout_says(robot, response, planner):
    """The scattered Jacobians (``QpLayout.A_data``) are the listed entries in OSQP's order,
    and the cached P data is the layout's for the tick's terminal cost."""
    from omniwheel.mpc.qp import QpLayout

    layout = QpLayout(7, 4, np.eye(9), np.eye(4))
    rng = np.random.default_rng(2)
    A, B = rng.normal(size=(7, 9, 9)), rng.normal(size=(7, 9, 4))
    listed = np.concatenate([np.ones(42), -A[1:, :6, :6].ravel(), -A[2:, :6, 6:9].ravel(),
                             -B[:, :6, :].ravel(), layout._A_fixed])
    np.testing.assert_array_equal(layout.A_data(A, B), listed[layout.A_perm])
    traj = planner.plan({"task": {"type": "line", "heading_deg": 0, "speed": 0.4,
                                  "duration": 1.0}})
    mpc = Mpc(robot, MpcSettings(model="response"), response)
    mpc.set_trajectory(traj, 0.0)
    for k in range(12):
        mpc.tick(0.02 * k, traj.pose[0], traj.velocity[0])
        index = min(k // 5, len(mpc._terminal) - 1)
        np.testing.assert_array_equal(mpc.last_qp["P"], mpc.qp.P_data(mpc._terminal[index]))


def test_the_compiled_tick_builds_the_qp_of_the_formulas(robot, response, planner):
    """The assembly (mpc/tick_function.py) against the QP written out in NumPy from the
    linearisation: dynamics right-hand side with the measured state, setpoint and rate
    bounds, linear cost, matrix values; with a rate limit, a disturbance, off the path."""
    mpc = Mpc(robot, MpcSettings(rate_limit=2.0, model="response"), response)
    traj = planner.plan({"task": {"type": "circle", "radius": 0.65, "speed": 1.0,
                                  "rotate": True}})
    mpc.set_trajectory(traj, 0.0)
    rng = np.random.default_rng(4)
    N, n = mpc.N, mpc.n
    for k in range(15):
        t = 0.02 * k
        pose, vel = mpc.reference.states([t])
        mpc.disturbance = rng.normal(0, 0.02, 3)
        mpc._predicted = None  # keep the disturbance as set
        sent = mpc._last_sent.copy()
        tick = mpc.tick(t, pose[0] + rng.normal(0, 0.01, 3), vel[0] + rng.normal(0, 0.05, 3))
        asm, qp = mpc._assembly, mpc.last_qp
        x_ref, r_ref = mpc._reference_inputs(t + np.arange(N + 1) * mpc.settings.dt)
        F, A, B = mpc._linearise(x_ref[:-1], r_ref)
        dx0 = asm.x0 - x_ref[0]
        rhs = (F - x_ref[1:])[:, :6].copy()
        rhs[0] += A[0, :6, :] @ dx0
        rhs[1] += A[1, :6, 6:9] @ dx0[3:6]
        lim, rate = mpc.wheel_limit, mpc.rate_limit
        last = np.clip(sent, -lim, lim)
        diff = (r_ref[:-1] - r_ref[1:]).ravel()
        lower = np.r_[rhs.ravel(), -lim - r_ref.ravel(), last - rate - r_ref[0], diff - rate]
        upper = np.r_[rhs.ravel(), lim - r_ref.ravel(), last + rate - r_ref[0], diff + rate]
        q = np.r_[np.zeros(6 * N), (r_ref @ (2 * mpc.settings.consistency_weight
                                             * mpc.null.T)).ravel()]
        tol = {"rtol": 1e-10, "atol": 1e-10}
        np.testing.assert_allclose(qp["l"], lower, **tol)
        np.testing.assert_allclose(qp["u"], upper, **tol)
        np.testing.assert_allclose(qp["q"], q, **tol)
        np.testing.assert_allclose(qp["A"], mpc.qp.A_data(A, B), **tol)
        assert tick.mode == "mpc"
        assert n == r_ref.shape[1]


def test_the_soft_envelope_rows_are_the_torques_of_the_predicted_motion(robot, response,
                                                                        planner):
    """Issue 24 part 2's variant (``envelope_weight`` > 0): for any QP point, each stage's
    envelope rows are the least-norm wheel torques of its predicted acceleration (eq. 5's
    mass matrix and velocity terms at the reference) plus its internal torque, and each
    wheel's back-EMF share at the stage's mean speed, less or plus the stage's slack; their
    bounds are each wheel's envelope about the reference, stage 0 from the measured
    velocity; the slacks are bounded below by 0 and cost what the settings say."""
    from omniwheel.planner.limits import limits_for
    from omniwheel.plant.model import Model

    settings = MpcSettings(envelope_weight=700.0, envelope_quadratic=50.0, model="response")
    mpc = Mpc(robot, settings, response)
    traj = planner.plan({"task": {"type": "pose", "goal": [1.0, 0.4, 0.8]}})
    mpc.set_trajectory(traj, 0.0)
    N, n, dt = mpc.N, mpc.n, settings.dt
    body, K = Model(robot), robot.kinematic_matrix
    M = body.mass_matrix
    lim = limits_for(robot, None, 1.0)
    null = mpc.qp.envelope.null
    np.testing.assert_allclose(K.T @ null, 0.0, atol=1e-12)
    rng = np.random.default_rng(8)
    for k in (3, 20, 45):
        t = 0.02 * k
        pose, vel = mpc.reference.states([t])
        measured = vel[0] + rng.normal(0, 0.05, 3)
        tick = mpc.tick(t, pose[0], measured)
        assert tick.mode == "mpc", tick
        qp = mpc.last_qp
        _, A = mpc.qp.matrices(qp["P"], qp["A"])
        z = rng.normal(size=mpc.nz)
        x_ref = mpc._assembly.x_ref
        dxi = z[:6 * N].reshape(N, 6)[:, 3:6]  # the velocities' deviations, stages 1..N
        start = np.vstack([measured, x_ref[1:N, 3:6]])
        slack = z[6 * N + n * N:6 * N + n * N + N]
        internal = z[6 * N + n * N + N:].reshape(N, -1)
        rows = (A @ z)[mpc.qp.m_env:mpc.qp.m_env + 2 * n * N].reshape(N, 2, n)
        lower = qp["l"][mpc.qp.m_env:].copy()
        upper = qp["u"][mpc.qp.m_env:].copy()
        for j in range(N):
            # A z: the rows' part in the deviations (xi_0 is measured, no variable)
            before = np.zeros(3) if j == 0 else dxi[j - 1]
            accel = (dxi[j] - before) / dt
            torque = K @ np.linalg.solve(K.T @ K, M @ accel) + null @ internal[j]
            row = torque + lim.envelope_slope * (K @ (0.5 * (dxi[j] + before)))
            np.testing.assert_allclose(rows[j, 0], row - slack[j], atol=1e-8)
            np.testing.assert_allclose(rows[j, 1], row + slack[j], atol=1e-8)
            # the bounds: the envelope about the reference's own row
            ref_accel = (x_ref[j + 1, 3:6] - start[j]) / dt
            bias = -M @ np.array(body.dynamics_fn(start[j], np.zeros(n))).ravel()
            c = (K @ np.linalg.solve(K.T @ K, M @ ref_accel + bias)
                 + lim.envelope_slope * (K @ (0.5 * (x_ref[j + 1, 3:6] + start[j]))))
            block = slice(2 * n * j, 2 * n * (j + 1))
            np.testing.assert_allclose(upper[block][:n], lim.torque_envelope - c, atol=1e-8)
            np.testing.assert_allclose(lower[block][n:], -lim.torque_envelope - c, atol=1e-8)
            assert np.all(np.isinf(lower[block][:n])) and np.all(np.isinf(upper[block][n:]))
        assert np.all(lower[2 * n * N:] == 0.0) and np.all(np.isinf(upper[2 * n * N:]))
        q = qp["q"][6 * N + n * N:]
        np.testing.assert_array_equal(q[:N], 700.0)
        np.testing.assert_array_equal(q[N:], 0.0)
