"""The wheel-loop model of the MPC (issue 24 part 2): its models are the plant's physics and
PID loop, its QP is the linearised cost, its setpoints give the planned duties, and in
closed loop it never asks a wheel for more than the wheel has."""

from __future__ import annotations

import dataclasses

import casadi as ca
import numpy as np
import pytest

from omniwheel.mpc.controller import Mpc, MpcSettings
from omniwheel.mpc.scenario import run_closed_loop
from omniwheel.mpc.wheel_loop import SATURATION_LEAD, WheelLoop
from omniwheel.plant.motor import friction_torque, torque_envelope
from omniwheel.plant.pid import RPM_PER_RAD_S
from omniwheel.plant.simulator import Plant


@pytest.fixture(scope="module")
def loop(robot):
    return WheelLoop(robot, 0.02, 25)


def _exact_robot(robot):
    """The robot file's own plant: no spread, no speed noise, an encoder fine enough not to
    quantise: the realistic preset's friction at the file's values."""
    realism = dataclasses.replace(
        robot.realism, spread_resistance=0.0, spread_torque_constant=0.0, spread_friction=0.0,
        speed_noise=0.0)
    return dataclasses.replace(robot, realism=realism, encoder=dataclasses.replace(
        robot.encoder, counts_per_rev=10**9))


def test_the_loop_model_is_the_plants_pid_loop(robot, loop):
    """Random setpoint steps for 2 s: the loop model (PID, duty delay, motors, friction,
    eq. 5), carried along without any correction, stays on the plant of the file's values.
    What differs: the plant integrates with 5 RK4 steps per tick, the model with one
    (measured: 0.1 mm/s and 0.5 mrad/s RMS, error sums within 1.1 % of full duty)."""
    plant = Plant(_exact_robot(robot), "realistic", seed=3)
    state = plant.initial_state()
    z = np.zeros(loop.nz)
    rng = np.random.default_rng(11)
    K = robot.kinematic_matrix
    errors = []
    for k in range(100):
        if k % 10 == 0:
            setpoint = K @ (rng.uniform(-1, 1, 3) * [0.6, 0.6, 2.5])
        state = plant.step(state, setpoint, 0.02)
        loop.z[:], loop.setpoint[:], loop.w[:] = z, setpoint, 0.0
        loop.before[:], loop.late[0], loop.offset[:] = 0.0, 0, 0.0
        loop.loop()
        z = loop.z_next.copy()
        errors.append(state.velocity - z[3:6])
        # the PID's own state too: its error sums agree to 2 % of full duty's worth (in
        # and out of saturation, where the two speeds tip the anti-windup apart)
        pid = robot.pid
        np.testing.assert_allclose(pid.ki * z[loop.nx:loop.nx + loop.n],
                                   pid.ki * state.integral, atol=0.02 * pid.pwm_max)
    rms = np.sqrt(np.mean(np.square(errors), axis=0))
    assert np.all(rms[:2] < 5e-4) and rms[2] < 2.5e-3, rms


def test_rollout_jacobians_are_the_models(robot, loop):
    """Each stage's A and B against central differences of the duty model's step."""
    rng = np.random.default_rng(2)
    loop.x0[:] = np.r_[0.1, -0.2, 0.3, 0.4, -0.1, 0.8, rng.uniform(-1, 1, loop.n)]
    loop.duties[:] = rng.uniform(-0.9, 0.9, loop.duties.shape)
    loop.w[:] = [1e-3, -2e-3, 4e-3]
    loop.rollout()
    xs, A, B = loop.xs.copy(), loop.A.copy(), loop.B.copy()
    duties, w = loop.duties.copy(), loop.w.copy()

    def step(x, d):
        loop.x0[:], loop.duties[:] = x, duties
        loop.duties[0] = d
        loop.rollout()
        return loop.xs[1].copy()

    for j in (0, 7, 24):
        h = 1e-6
        fd_A = np.column_stack([(step(xs[j] + h * e, duties[j]) - step(xs[j] - h * e, duties[j]))
                                / (2 * h) for e in np.eye(loop.nx)])
        fd_B = np.column_stack([(step(xs[j], duties[j] + h * e) - step(xs[j], duties[j] - h * e))
                                / (2 * h) for e in np.eye(loop.n)])
        np.testing.assert_allclose(A[j].T, fd_A, atol=1e-6)
        np.testing.assert_allclose(B[j].T, fd_B, atol=1e-6)
    loop.w[:] = w


def test_duty_for_is_the_motor_law(robot, loop):
    """At rest no torque needs no duty; the torque of full duty at a speed (the motor's
    envelope, less the gearbox friction) needs full duty."""
    n = robot.n_wheels
    np.testing.assert_allclose(loop.duty_for(np.zeros(n), np.zeros(n)), 0.0, atol=1e-12)
    speed = np.array([3.0, -10.0, 20.0, 30.0])
    coulomb, viscous = robot.wheel_friction
    top = torque_envelope(robot.motor_parameters, speed)[1] - friction_torque(
        speed, coulomb, viscous, robot.realism.friction_smoothing)
    np.testing.assert_allclose(loop.duty_for(top, speed), 1.0, atol=1e-9)


@pytest.fixture(scope="module")
def circle_mpc(robot, planner):
    mpc = Mpc(robot, MpcSettings(eps_abs=1e-8, eps_rel=1e-8, max_iter=20000))
    traj = planner.plan({"task": {"type": "circle", "radius": 0.65, "speed": 1.0,
                                  "rotate": True}})
    mpc.set_trajectory(traj, 0.0)
    return mpc


def _dense_box_solve(H, g, lower, upper):
    """``min dd' H dd + 2 g' dd`` in a box, by qpOASES (an active-set method)."""
    solver = ca.conic("ref", "qpoases", {"h": ca.Sparsity.dense(*H.shape),
                                         "a": ca.Sparsity.dense(0, H.shape[0])},
                      {"printLevel": "none", "error_on_fail": True})
    res = solver(h=2 * H, g=2 * g, lbx=lower, ubx=upper)
    return np.array(res["x"]).ravel()


def test_the_condensed_qp_is_the_linearised_cost_and_osqp_solves_it(robot, circle_mpc):
    """Off the path: the QP's quadratic in the duties' deviations equals the cost of the
    stage-by-stage linearisation (A, B of the rollout) for any deviation, and OSQP's
    solution is the dense active-set solution of it."""
    mpc = circle_mpc
    loop_tick, s = mpc._loop, mpc.settings
    rng = np.random.default_rng(7)
    N, n = mpc.N, mpc.n
    for k in (5, 40, 90):
        t = 0.02 * k
        pose, vel = mpc.reference.states([t])
        tick = mpc.tick(t, pose[0] + rng.normal(0, 0.01, 3), vel[0] + rng.normal(0, 0.05, 3))
        assert tick.mode == "mpc", tick
        wheels, qp = loop_tick.wheels, mpc.last_qp
        pose_ref, xi_ref = mpc.reference.grid(t, s.dt, N + 1)
        y_ref = np.hstack([pose_ref[1:], xi_ref[1:]])
        d_ff = loop_tick.feedforward_duties(t, mpc.reference)
        in_effect = loop_tick.z[wheels.nx + 2 * n:wheels.nx + 3 * n]
        W = loop_tick.weights.reshape(N, 6)

        def cost(dd):
            dx, total = np.zeros(wheels.nx), 0.0
            d = wheels.duties + dd
            for j in range(N):
                dx = wheels.A[j].T @ dx + wheels.B[j].T @ dd[j]
                e = wheels.xs[j + 1, :6] + dx[:6] - y_ref[j]
                total += e @ (W[j] * e)
            total += s.duty_weight * np.sum((d - d_ff) ** 2)
            change = np.diff(np.vstack([in_effect, d]), axis=0)
            return total + s.duty_rate_weight * np.sum(change ** 2)

        zero = cost(np.zeros((N, n)))
        for _ in range(3):
            dd = rng.normal(0, 0.05, (N, n))
            quadratic = dd.ravel() @ qp["H"] @ dd.ravel() + 2 * qp["g"] @ dd.ravel()
            assert cost(dd) - zero == pytest.approx(quadratic, rel=1e-8, abs=1e-8)
        ref = _dense_box_solve(qp["H"], qp["g"], qp["l"], qp["u"])
        result = loop_tick.solver.solve(raise_error=False)

        def f(x):
            return x @ qp["H"] @ x + 2 * qp["g"] @ x

        assert f(result.x) == pytest.approx(f(ref), rel=1e-9)
        # x to what OSQP's dual residual allows on this strongly convex QP
        smallest = 2 * np.linalg.eigvalsh(qp["H"])[0]
        np.testing.assert_allclose(result.x, ref, atol=2 * result.info.dual_res / smallest
                                   + 1e-8)


def test_the_first_setpoint_gives_the_planned_duty(robot, circle_mpc):
    """The loop model, from this tick's estimate under the setpoint sent, averages each
    wheel's planned duty over the period (Newton's method on the first setpoint) where the
    plan keeps off the duty limit; a wheel planned at its limit is sent further ahead."""
    mpc = circle_mpc
    loop_tick = mpc._loop
    wheels = loop_tick.wheels
    checked = 0
    for k in range(100, 130):
        t = 0.02 * k
        pose, vel = mpc.reference.states([t])
        tick = mpc.tick(t, pose[0], vel[0])
        duties = loop_tick._duties[0]
        wheels.z[:], wheels.setpoint[:], wheels.w[:] = loop_tick.z, tick.setpoints, loop_tick.w
        wheels.before[:], wheels.late[0], wheels.offset[:] = loop_tick._before, 0, loop_tick.d
        wheels.loop()
        free = np.abs(duties) < mpc.settings.duty_limit - 0.08
        np.testing.assert_allclose(wheels.mean_duty[free], duties[free], atol=2e-3)
        speed = robot.kinematic_matrix @ vel[0]
        limited = ~free
        assert np.all(np.sign(tick.setpoints - speed)[limited] == np.sign(duties[limited]))
        checked += int(free.sum())
    assert checked > 40  # the circle at speed keeps most wheels inside the limit


@pytest.mark.slow
def test_the_wheel_loop_never_asks_a_wheel_for_more_than_it_has(robot, planner):
    """The time-optimal waypoints on the plant seed where the response model once missed
    the heading goal (0.71 deg): its setpoints run ahead of their wheels by 10 rad/s and
    more (wheels at their voltage limit, which its linear model does not know); the
    wheel-loop model's stay within the PID's own saturation lead plus
    :data:`SATURATION_LEAD` (and a rad/s of the prediction's error) of the wheel's speed over
    the period, and its heading is the closer (measured: 0.19 against 0.41 deg)."""
    request = {"task": {"type": "waypoints", "points": [
        [0.6, 0.3], [1.2, 0.0, 1.5708], [0.6, -0.3, 3.1416]]},
        "obstacles": [{"type": "circle", "center": [0.9, 0.55], "radius": 0.1}]}
    traj = planner.plan(request)
    leads, headings = {}, {}
    for model in ("wheel_loop", "response"):
        run = run_closed_loop(robot, request, seed=2, trajectory=traj,
                              mpc=Mpc(robot, MpcSettings(model=model)), sample_period=0.02)
        speed = run.samples["wheel_speed"]  # measured at each period's end
        mid = 0.5 * (speed[:-1] + speed[1:])  # over the period a setpoint holds
        leads[model] = np.abs(run.setpoints[1:] - mid).max()
        headings[model] = run.metrics()["max_heading_error_deg"]
    pid = robot.pid
    saturating = (pid.pwm_max + pid.ki * 2000) / pid.kp / RPM_PER_RAD_S  # an error sum of 2000
    assert leads["response"] > 10.0
    assert leads["wheel_loop"] < saturating + SATURATION_LEAD + 1.0, leads
    assert headings["wheel_loop"] <= 0.5 and headings["wheel_loop"] < headings["response"], \
        headings


def test_the_loop_model_plays_the_setpoint_before_until_the_new_one_arrives(robot, loop):
    """A setpoint that arrives ``late`` PID ticks into the period: those ticks play the one
    before. Arriving at the period's end, it changes nothing this period; the robot takes a
    setpoint at its next PID tick after arrival."""
    rng = np.random.default_rng(4)
    z = np.r_[0.0, 0.0, 0.2, 0.3, -0.1, 0.5, rng.uniform(-1, 1, loop.n),
              rng.uniform(-300, 300, loop.n), rng.uniform(-5, 5, loop.n),
              rng.uniform(-0.5, 0.5, loop.n), robot.kinematic_matrix @ [0.3, -0.1, 0.5]]
    before, new = rng.uniform(-10, 10, loop.n), rng.uniform(-10, 10, loop.n)

    def period(setpoint, previous, late):
        loop.z[:], loop.setpoint[:], loop.w[:] = z, setpoint, 0.0
        loop.before[:], loop.late[0], loop.offset[:] = previous, late, 0.0
        loop.loop()
        return loop.z_next.copy(), loop.mean_duty.copy(), loop.duty_slope.copy()

    on_time = period(new, before, 0)
    all_late = period(new, before, loop.ticks)
    np.testing.assert_array_equal(all_late[0], period(before, new, 0)[0])
    np.testing.assert_array_equal(all_late[2], 0.0)  # the new setpoint: no effect yet
    half = period(new, before, 2)
    assert not np.allclose(half[0], on_time[0]) and not np.allclose(half[0], all_late[0])
    assert [loop.late_ticks(d) for d in (0.0, 1e-3, 0.005, 0.0051, 0.012, 1.0)] == \
        [0, 1, 1, 2, 3, 4]


def test_the_mpc_knows_what_the_robot_plays_before_its_setpoint_arrives(robot, planner):
    """After a tick that sent a sequence, the next period starts on its next row; after a
    tick that sent one setpoint (a fallback), on that setpoint."""
    mpc = Mpc(robot)
    traj = planner.plan({"task": {"type": "line", "heading_deg": 30, "speed": 0.5,
                                  "duration": 2.0}})
    mpc.set_trajectory(traj, 0.0)
    pose, vel = mpc.reference.states([0.0])
    tick = mpc.tick(0.0, pose[0], vel[0], delay=0.004)
    assert tick.mode == "mpc" and mpc._loop._late == 1
    rows = mpc.planned_setpoints.copy()
    np.testing.assert_array_equal(mpc._playing(0.02), rows[1])
    np.testing.assert_array_equal(mpc._playing(0.06), rows[3])
    mpc.update_solver_settings(max_iter=1, eps_abs=1e-14, eps_rel=1e-14)
    pose, vel = mpc.reference.states([0.02])
    tick = mpc.tick(0.02, pose[0], vel[0], delay=0.004)
    assert tick.mode == "fallback"
    np.testing.assert_array_equal(mpc._loop._before, rows[1])  # what played this period
    np.testing.assert_array_equal(mpc._playing(0.04), tick.setpoints)


def test_bad_numbers_give_a_named_failure_not_a_crash(robot, planner):
    """A delay that is not a positive finite number counts as none; a reference the rollout cannot
    follow (a NaN in the plan's torques) is a failure that says so, OSQP not called, and
    the wheels come to rest (no solution yet in the run)."""
    mpc = Mpc(robot)
    traj = planner.plan({"task": {"type": "line", "heading_deg": 30, "speed": 0.5,
                                  "duration": 2.0}})
    mpc.set_trajectory(traj, 0.0)
    pose, vel = mpc.reference.states([0.0])
    for delay in (float("nan"), -1.0, float("inf")):
        assert mpc.tick(0.0, pose[0], vel[0], delay=delay).mode == "mpc"
        assert mpc._loop._late == 0
    bad = dataclasses.replace(traj, wheel_torque=np.full_like(traj.wheel_torque, np.nan),
                              control=None)
    mpc.set_trajectory(bad, 0.0)
    mpc.reset()
    tick = mpc.tick(0.0, pose[0], vel[0])
    assert tick.mode == "rest" and "non-finite QP data" in tick.reason, tick
    assert np.all(np.isfinite(tick.setpoints))
