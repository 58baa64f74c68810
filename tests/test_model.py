"""Eq. 5: mass matrix from the kinetic energy, energy conservation, power balance, Jacobians.

These settle the h_i versus h_i^2 question of eq. 5 as printed: with h_i^2 the mass matrix is
the Hessian of the paper's kinetic energy and the physical energy is conserved with zero
torque; the printed h_i is neither (and is not even dimensionally a moment of inertia).
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from omniwheel.plant.model import J, Model
from omniwheel.plant.motor import friction_torque
from omniwheel.plant.array_ops import CASADI
from omniwheel.plant.robot import robot_from_dict


@pytest.fixture
def lopsided(table):
    """An asymmetric robot: moved wheels, mixed radii and inertias, offset centre of mass,
    so that every coupling term of eq. 5 (R, r_c) is non-zero."""
    table["body"]["com"] = [0.03, -0.02]
    table["wheels"][0]["position"] = [0.15, -0.05]
    table["wheels"][1]["radius"] = 0.04
    table["wheels"][2]["axial_inertia"] = 1.2e-3
    table["wheels"][3]["roller"] = [-0.9, 0.4]
    table["wheels"][3]["mass"] = 0.5
    return Model(robot_from_dict(table))


def _hessian_of_energy(model):
    xi = ca.SX.sym("xi", 3)
    return np.array(ca.evalf(ca.hessian(model.kinetic_energy(xi), xi)[0]))


@pytest.mark.parametrize("which", ["paper", "lopsided"])
def test_mass_matrix_is_the_hessian_of_the_kinetic_energy(model, lopsided, which):
    m = model if which == "paper" else lopsided
    np.testing.assert_allclose(m.mass_matrix, _hessian_of_energy(m), rtol=1e-12, atol=1e-12)


def test_lopsided_robot_exercises_every_coupling_term(lopsided):
    M = lopsided.mass_matrix
    assert np.all(np.abs(M[:2, 2]) > 1e-3)  # m (J r_c + R) != 0
    assert np.linalg.norm(lopsided.com) > 1e-3


def _integrate(model, rhs, xi0, duration, samples):
    xi = ca.MX.sym("xi", 3)
    t = np.linspace(0.0, duration, samples)
    F = ca.integrator("F", "cvodes", {"x": xi, "ode": rhs(xi)}, 0.0, t[1:],
                      {"abstol": 1e-13, "reltol": 1e-12})
    out = np.array(F(x0=xi0)["xf"]).T
    return np.vstack([xi0, out])


def _energy(model, traj):
    return np.array([float(model.kinetic_energy_fn(x)) for x in traj])


@pytest.mark.parametrize("with_com_offset", [False, True])
def test_energy_is_conserved_with_zero_torque(table, with_com_offset):
    table["wheels"][0]["position"] = [0.15, -0.05]  # break the symmetry
    table["wheels"][3]["roller"] = [-0.9, 0.4]
    if with_com_offset:
        table["body"]["com"] = [0.03, -0.02]
    model = Model(robot_from_dict(table))
    zero = ca.DM.zeros(model.n)
    traj = _integrate(model, lambda xi: model.dynamics(xi, zero), [0.4, -0.3, 2.0], 5.0, 101)
    T = _energy(model, traj)
    assert np.max(np.abs(T - T[0])) / T[0] < 1e-9
    assert np.ptp(traj[:, 2]) > 1e-3  # something actually happened: omega changed


def test_printed_h_instead_of_h_squared_breaks_energy_conservation(lopsided):
    """Eq. 5 as printed: I_hat = I + sum I_i/(s_i^2 h_i) (J r_i, alpha_i)^2."""
    m = lopsided
    i_hat_printed = m.rotational_inertia
    for wheel, inertia in zip(m.robot.wheels, m.robot.wheel_inertias):
        jr_alpha = float((J @ np.array(wheel.position)) @ np.array(wheel.roller))
        i_hat_printed += inertia / (wheel.s**2 * wheel.radius) * jr_alpha**2
    M_printed = m.mass_matrix.copy()
    M_printed[2, 2] = i_hat_printed
    zero = ca.DM.zeros(m.n)
    # same bias and forces, the printed inertia: xi_dot = M_p^-1 (M xi_dot_model)
    printed = lambda xi: ca.solve(ca.DM(M_printed), ca.DM(m.mass_matrix) @ m.dynamics(xi, zero))
    xi0 = [0.4, -0.3, 2.0]
    T_ok = _energy(m, _integrate(m, lambda xi: m.dynamics(xi, zero), xi0, 5.0, 51))
    T_printed = _energy(m, _integrate(m, printed, xi0, 5.0, 51))
    assert np.max(np.abs(T_ok - T_ok[0])) / T_ok[0] < 1e-9
    assert np.max(np.abs(T_printed - T_printed[0])) / T_printed[0] > 1e-3


def test_energy_never_increases_with_gearbox_friction(lopsided):
    m = lopsided
    rz = m.robot.realism
    friction = lambda xi: -friction_torque(m.wheel_speeds(xi), rz.friction_coulomb,
                                           rz.friction_viscous, rz.friction_smoothing, CASADI)
    traj = _integrate(m, lambda xi: m.dynamics(xi, friction(xi)), [0.6, 0.2, -1.5], 3.0, 301)
    T = _energy(m, traj)
    assert np.all(np.diff(T) <= 1e-12 * T[0])
    assert T[-1] < 0.5 * T[0]  # friction did dissipate


def test_power_balance(lopsided):
    """dT/dt along eq. 5 equals the power of the wheel torques, tau . psi_dot, for any state:
    checks the signs of the mu_i terms and that the velocity terms do no work."""
    m = lopsided
    xi = ca.SX.sym("xi", 3)
    grad = ca.Function("g", [xi], [ca.gradient(m.kinetic_energy(xi), xi)])
    rng = np.random.default_rng(3)
    for _ in range(20):
        x = rng.normal(size=3)
        tau = rng.normal(size=m.n)
        xi_dot = np.array(m.dynamics_fn(x, tau)).ravel()
        power = float(np.array(grad(x)).ravel() @ xi_dot)
        assert power == pytest.approx(tau @ (m.kinematic_matrix @ x), rel=1e-10, abs=1e-12)


def _central_difference(f, x, h=1e-6):
    x = np.asarray(x, float)
    cols = []
    for i in range(x.size):
        e = np.zeros_like(x)
        e[i] = h
        cols.append((f(x + e) - f(x - e)) / (2 * h))
    return np.column_stack(cols)


def test_ode_jacobians_match_finite_differences(lopsided):
    m = lopsided
    x, tau = ca.SX.sym("x", 6), ca.SX.sym("tau", m.n)
    f = m.ode_fn(x, tau)
    jac = ca.Function("jacobians", [x, tau], [ca.jacobian(f, x), ca.jacobian(f, tau)])
    rng = np.random.default_rng(4)
    for _ in range(10):
        x0, u0 = rng.normal(size=6), rng.normal(size=m.n)
        Jx, Ju = (np.array(a) for a in jac(x0, u0))
        fd_x = _central_difference(lambda z: np.array(m.ode_fn(z, u0)).ravel(), x0)
        fd_u = _central_difference(lambda z: np.array(m.ode_fn(x0, z)).ravel(), u0)
        np.testing.assert_allclose(Jx, fd_x, rtol=1e-6, atol=1e-7)
        np.testing.assert_allclose(Ju, fd_u, rtol=1e-6, atol=1e-7)


def test_plant_rate_jacobians_match_finite_differences(realistic_plant):
    """The plant's continuous dynamics (eq. 5 + motors + friction), the MPC's linearisation."""
    p = realistic_plant
    n = p.n
    y, d = ca.SX.sym("y", 6 + 2 * n), ca.SX.sym("d", n)
    f = p.rate(y, d, ca.DM(p.params))
    fun = ca.Function("f", [y, d], [f])
    jac = ca.Function("jacobians", [y, d], [ca.jacobian(f, y), ca.jacobian(f, d)])
    rng = np.random.default_rng(5)
    for _ in range(10):
        y0 = rng.normal(size=6 + 2 * n)
        d0 = rng.uniform(-1, 1, n)
        Jy, Jd = (np.array(a) for a in jac(y0, d0))
        fd_y = _central_difference(lambda z: np.array(fun(z, d0)).ravel(), y0)
        fd_d = _central_difference(lambda z: np.array(fun(y0, z)).ravel(), d0)
        np.testing.assert_allclose(Jy, fd_y, rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(Jd, fd_d, rtol=1e-6, atol=1e-6)


def test_translation_from_rest_follows_virtual_work(model):
    """Equal torques in the v1 pattern (+,-,-,+) from rest accelerate purely along e1."""
    tau = 0.1 * np.array([1.0, -1.0, -1.0, 1.0])
    a = np.array(model.dynamics_fn([0, 0, 0], tau)).ravel()
    K = model.kinematic_matrix
    np.testing.assert_allclose(a, np.linalg.solve(model.mass_matrix, K.T @ tau), rtol=1e-12,
                               atol=1e-15)
    assert a[0] > 0 and abs(a[1]) < 1e-12 and abs(a[2]) < 1e-12


@pytest.mark.parametrize("which", ["paper", "lopsided"])
def test_exported_dynamics_reproduce_eq5(model, lopsided, which):
    """The plain-number export (what the benchmark peers build eq. 5 from) gives the model's
    rates at states and torques it was not checked at, lopsided robot included."""
    m = model if which == "paper" else lopsided
    e = m.export_dynamics()
    B, Q = np.array(e["input_matrix"]), np.array(e["quadratic"])
    assert B.shape == (3, m.n) and Q.shape == (3, 3, 3)
    np.testing.assert_array_equal(np.array(e["kinematic_matrix"]), m.kinematic_matrix)
    rng = np.random.default_rng(7)
    for _ in range(20):
        xi, tau = rng.normal(size=3) * [2.0, 2.0, 9.0], rng.normal(size=m.n) * 2
        want = np.array(m.dynamics_fn(xi, tau)).ravel()
        got = B @ tau + 0.5 * np.einsum("j,ijk,k->i", xi, Q, xi)
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)
    if which == "lopsided":  # the offset centre of mass makes the quadratic part non-zero
        assert np.max(np.abs(Q)) > 1e-3
