"""The omniwheel robot model of Kilin et al. (2017), written once as CasADi expressions.

Everything that needs the physics derives from this module: the planner transcribes
:meth:`Model.dynamics`, the MPC linearises it, the plant integrates it. Numerical evaluation
goes through the compiled ``casadi.Function`` objects built here from the same expressions.

State and input conventions (body frame ``O e1 e2``)::

    pose = (x [m], y [m], phi [rad])            world frame
    xi   = (v1 [m/s], v2 [m/s], omega [rad/s])   body-frame quasi-velocities
    tau  = (M_1 .. M_n) [N m]                    torques on the wheel axles
    psi_dot = (psi_dot_1 .. psi_dot_n) [rad/s]  wheel speeds

Eq. 3 (no slip along the roller axis): ``psi_dot_i = -(v + omega J r_i, alpha_i) / (s_i h_i)``.

Eq. 5, with ``m`` the total mass, ``r_c`` the centre of mass, ``mu_i = M_i / (s_i h_i)``::

    (Gamma + m E) v' + m omega' (J r_c + R) + m omega J (v + omega J r_c) = -sum mu_i alpha_i
    I_hat omega' + m (J r_c + R, v') + m omega (v, r_c)             = -sum mu_i (J r_i, alpha_i)
    Gamma = sum I_i / (s_i^2 h_i^2) alpha_i (x) alpha_i
    R     = 1/m sum I_i / (s_i^2 h_i^2) (J r_i, alpha_i) alpha_i
    I_hat = I + sum I_i / (s_i^2 h_i^2) (J r_i, alpha_i)^2

The paper prints ``h_i`` (not ``h_i^2``) in ``I_hat``; only ``h_i^2`` is dimensionally
consistent and follows from the kinetic energy (``tests/test_model.py`` checks that the mass
matrix is the Hessian of the kinetic energy and that energy is conserved with zero torque).
"""

from __future__ import annotations

from functools import cached_property, lru_cache
from typing import Any, Callable

import casadi as ca
import numpy as np
from omniwheel.plant.robot import Robot

__all__ = ["J", "STOP_TORQUE_FRACTION", "Model", "kinematic_matrix", "model_for", "rk4",
           "to_body", "to_world"]

#: Rotation by +90 degrees: ``J r`` is ``omega x r`` for unit ``omega`` about the vertical.
J = np.array([[0.0, -1.0], [1.0, 0.0]])

#: The stop policy: wheels ramp to rest (and setpoints change at most) at the wheel
#: acceleration this share of the stall torque on every wheel gives along the hardest body
#: axis (:attr:`Model.stop_deceleration`), so the motors can always follow the ramp.
STOP_TORQUE_FRACTION = 0.9

_SYMBOLIC = (ca.SX, ca.MX, ca.DM)


def to_world(phi: Any, v: Any) -> Any:
    """Body-frame planar vector ``v = (v1, v2)`` in the world frame: ``R(phi) v``.

    CasADi symbols give a CasADi column; NumPy arrays broadcast (``phi`` of shape (N,) with
    ``v`` of shape (2, N) rotates N vectors) and give an array of shape (2, ...)."""
    if isinstance(phi, _SYMBOLIC) or isinstance(v, _SYMBOLIC):
        c, s = ca.cos(phi), ca.sin(phi)
        return ca.vertcat(c * v[0] - s * v[1], s * v[0] + c * v[1])
    c, s = np.cos(phi), np.sin(phi)
    return np.stack([c * v[0] - s * v[1], s * v[0] + c * v[1]])


def to_body(phi: Any, v: Any) -> Any:
    """World-frame planar vector ``v`` in the body frame at heading ``phi``: ``R(phi)^T v``."""
    return to_world(-phi, v)


def rk4(f: Callable[..., Any], y: Any, h: Any, *args: Any, steps: int = 1) -> Any:
    """``steps`` classical Runge-Kutta steps of ``y' = f(y, *args)`` over ``h`` in all, with
    ``args`` held: the one integrator of the project (plant, planner shooting, propagation).
    Works on CasADi expressions and on NumPy arrays alike."""
    dt = h / steps
    for _ in range(steps):
        k1 = f(y, *args)
        k2 = f(y + 0.5 * dt * k1, *args)
        k3 = f(y + 0.5 * dt * k2, *args)
        k4 = f(y + dt * k3, *args)
        y = y + (dt / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)
    return y


class Model:
    """Eq. 3 kinematics and eq. 5 dynamics of one robot, as CasADi expressions and functions.

    The expression builders (:meth:`wheel_speeds`, :meth:`dynamics`, :meth:`pose_rate`,
    :meth:`kinetic_energy`) accept CasADi SX or MX arguments, so a caller can embed them in
    its own graph (collocation, multiple shooting, the plant's integrator). The ``*_fn``
    attributes are compiled functions of the same expressions for numerical evaluation.
    """

    def __init__(self, robot: Robot):
        self.robot = robot
        self.n = robot.n_wheels
        w = robot.wheels
        self._r = [np.array(wi.position) for wi in w]
        self._alpha = [np.array(wi.roller) for wi in w]
        self._sh = np.array([wi.s * wi.radius for wi in w])  # s_i h_i [m]
        self._inertia = robot.wheel_inertias  # I_i [kg m^2]
        self.mass = robot.total_mass
        m_i = np.array([wi.mass for wi in w])
        self.com = (robot.body.mass * np.array(robot.body.com) + (m_i[:, None] * self._r).sum(0)) / (
            self.mass
        )  # r_c [m]
        # I = I_0 + sum (m_i r_i^2 + I~_i), the total moment of inertia about O (no wheel spin).
        self.rotational_inertia = robot.body.inertia + sum(
            wi.mass * float(r @ r) + wi.diametral_inertia for wi, r in zip(w, self._r)
        )

        xi = ca.SX.sym("xi", 3)
        tau = ca.SX.sym("tau", self.n)
        pose = ca.SX.sym("pose", 3)
        psi_dot = ca.SX.sym("psi_dot", self.n)
        self.wheel_speeds_fn = ca.Function(
            "wheel_speeds", [xi], [self.wheel_speeds(xi)], ["xi"], ["psi_dot"]
        )
        self.body_velocity_fn = ca.Function(
            "body_velocity", [psi_dot], [self.body_velocity(psi_dot)], ["psi_dot"], ["xi"]
        )
        self.dynamics_fn = ca.Function(
            "eq5", [xi, tau], [self.dynamics(xi, tau)], ["xi", "tau"], ["xi_dot"]
        )
        self.pose_rate_fn = ca.Function(
            "pose_rate", [pose, xi], [self.pose_rate(pose, xi)], ["pose", "xi"], ["pose_dot"]
        )
        self.kinetic_energy_fn = ca.Function(
            "kinetic_energy", [xi], [self.kinetic_energy(xi)], ["xi"], ["T"]
        )
        state = ca.vertcat(pose, xi)
        self.ode_fn = ca.Function(
            "ode",
            [state, tau],
            [ca.vertcat(self.pose_rate(pose, xi), self.dynamics(xi, tau))],
            ["x", "tau"],
            ["x_dot"],
        )

    # ------------------------------------------------------------------ eq. 3

    def _scaled_sh(self, radius_scale):
        """``s_i h_i`` [m] with each wheel's radius scaled (None: the robot's own)."""
        if radius_scale is None:
            return list(self._sh)
        return [sh * radius_scale[i] for i, sh in enumerate(self._sh)]

    def wheel_speeds(self, xi, radius_scale=None):
        """Eq. 3: wheel speeds psi_dot [rad/s], shape (n,), from xi = (v1, v2, omega).

        ``radius_scale`` (n,), optional, may be symbolic: each wheel's radius as a multiple of
        the robot file's (identification fits it)."""
        v = xi[0:2]
        omega = xi[2]
        rows = []
        for r, alpha, sh in zip(self._r, self._alpha, self._scaled_sh(radius_scale)):
            contact = v + omega * ca.DM(J @ r)  # v + omega J r_i
            rows.append(-ca.dot(contact, ca.DM(alpha)) / sh)
        return ca.vertcat(*rows)

    def body_velocity(self, psi_dot):
        """Least-squares inverse of eq. 3: xi minimising |K xi - psi_dot|, shape (3,)."""
        K = ca.DM(self.kinematic_matrix)
        return ca.solve(K.T @ K, K.T @ psi_dot)

    @cached_property
    def kinematic_matrix(self) -> np.ndarray:
        """K = d psi_dot / d xi, shape (n, 3): eq. 3 is linear, so psi_dot = K xi exactly."""
        xi = ca.SX.sym("xi", 3)
        return np.array(ca.evalf(ca.jacobian(self.wheel_speeds(xi), xi)))

    # ------------------------------------------------------------------ eq. 5

    def _body(self, body):
        """Total mass [kg], centre of mass (2,) [m] and moment of inertia about O [kg m^2]:
        the robot file's, or of the platform's mass and inertia ``body`` = (m_0, I_0)
        (numbers or CasADi symbols: identification fits them) with the file's wheels."""
        if body is None:
            return self.mass, ca.DM(self.com), self.rotational_inertia
        m0, i0 = body
        w = self.robot.wheels
        wheels_mass = sum(wi.mass for wi in w)
        moment = sum(wi.mass * ca.DM(r) for wi, r in zip(w, self._r))
        mass = m0 + wheels_mass
        com = (m0 * ca.DM(self.robot.body.com) + moment) / mass
        inertia = i0 + sum(wi.mass * float(r @ r) + wi.diametral_inertia
                           for wi, r in zip(w, self._r))
        return mass, com, inertia

    def _eq5_terms(self, sh, inertia, i_hat=None):
        """Gamma (2x2), m R (2,), I_hat: the wheel-inertia terms of eq. 5, from each wheel's
        ``s_i h_i`` [m] and axial inertia ``I_i`` [kg m^2] (numbers, or CasADi symbols), on
        top of the moment of inertia ``i_hat`` (default the robot's, no wheel spin)."""
        gamma = ca.DM.zeros(2, 2)
        m_R = ca.DM.zeros(2)
        i_hat = self.rotational_inertia if i_hat is None else i_hat
        for r, alpha, sh_i, inertia_i in zip(self._r, self._alpha, sh, inertia):
            weight = inertia_i / sh_i**2  # I_i / (s_i^2 h_i^2), h_i squared (see module doc)
            jr_alpha = float((J @ r) @ alpha)
            gamma = gamma + weight * ca.DM(np.outer(alpha, alpha))
            m_R = m_R + weight * jr_alpha * ca.DM(alpha)
            i_hat = i_hat + weight * jr_alpha**2
        return gamma, m_R, i_hat

    def mass_matrix_of(self, wheel_inertia=None, radius_scale=None, body=None):
        """Eq. 5's mass matrix (3, 3) [kg, kg m, kg m^2] with the wheels' axial inertias
        ``wheel_inertia`` (n,) [kg m^2, rotor reflected included], radius scales and the
        platform's mass and inertia ``body`` = (m_0, I_0) (each optional, numbers or CasADi
        symbols): a CasADi matrix."""
        inertia = self._inertia if wheel_inertia is None else [
            wheel_inertia[i] for i in range(self.n)]
        mass, com, base = self._body(body)
        gamma, m_R, i_hat = self._eq5_terms(self._scaled_sh(radius_scale), inertia, base)
        coupling = mass * (ca.DM(J) @ com) + m_R  # m (J r_c + R)
        return ca.blockcat([[gamma + mass * ca.DM.eye(2), coupling],
                            [coupling.T, i_hat]])

    @cached_property
    def mass_matrix(self) -> np.ndarray:
        """Constant mass matrix of eq. 5 in xi, shape (3, 3) [kg, kg m, kg m^2]."""
        return np.array(ca.evalf(self.mass_matrix_of()))

    @cached_property
    def _mass_matrix_inverse(self) -> np.ndarray:
        return np.linalg.inv(self.mass_matrix)

    def dynamics(self, xi, tau, wheel_inertia=None, radius_scale=None, body=None):
        """Eq. 5: xi_dot, shape (3,), from xi and the wheel axle torques tau [N m], shape (n,).

        ``wheel_inertia`` (n,) [kg m^2], ``radius_scale`` (n,) and ``body`` (the platform's
        mass m_0 [kg] and inertia I_0 [kg m^2]), optional and possibly symbolic, replace the
        robot file's wheel inertias (rotor included), radii and platform: the same equations
        with other parameters (identification fits them). Without them the mass matrix is
        the constant :attr:`mass_matrix`, inverted once."""
        v = xi[0:2]
        omega = xi[2]
        m, rc, _ = self._body(body)
        Jm = ca.DM(J)
        # Right-hand sides: -sum mu_i alpha_i and -sum mu_i (J r_i, alpha_i), mu_i = M_i/(s_i h_i)
        force = ca.DM.zeros(2)
        moment = 0
        for i, (r, alpha, sh) in enumerate(zip(self._r, self._alpha,
                                               self._scaled_sh(radius_scale))):
            mu = tau[i] / sh
            force = force - mu * ca.DM(alpha)
            moment = moment - mu * float((J @ r) @ alpha)
        # Velocity-dependent terms: m omega J (v + omega J r_c) and m omega (v, r_c).
        bias_v = m * omega * (Jm @ (v + omega * (Jm @ rc)))
        bias_omega = m * omega * ca.dot(v, rc)
        rhs = ca.vertcat(force - bias_v, moment - bias_omega)
        if wheel_inertia is None and radius_scale is None and body is None:
            return ca.DM(self._mass_matrix_inverse) @ rhs
        return ca.solve(self.mass_matrix_of(wheel_inertia, radius_scale, body), rhs)

    def wheel_acceleration_limit(self, torque) -> float:
        """Largest wheel acceleration [rad/s^2] that ``torque`` [N m] on every wheel (one, or
        each wheel's, shape (n,)) gives along the hardest body axis (v1, v2 or omega): the
        rate at which any wheel-speed change is safely followable. Used to ramp setpoints (MPC, watchdog, stop)."""
        K = self.kinematic_matrix
        accel = []
        for axis in range(3):
            tau = torque * np.sign(K[:, axis])
            xi_dot = np.linalg.solve(self.mass_matrix, K.T @ tau)
            accel.append(np.max(np.abs(K @ xi_dot)))
        return float(min(accel))

    @cached_property
    def stop_deceleration(self) -> float:
        """The stop policy's wheel deceleration [rad/s^2]: :meth:`wheel_acceleration_limit` at
        :data:`STOP_TORQUE_FRACTION` of each wheel's own stall torque. The watchdog ramps to
        rest at it; the MPC's setpoints change at most this fast."""
        return self.wheel_acceleration_limit(STOP_TORQUE_FRACTION * self.robot.stall_wheel_torques)

    #: the frame rotations and the integrator, as methods of the one model object as well
    to_world = staticmethod(to_world)
    to_body = staticmethod(to_body)
    integrate = staticmethod(rk4)

    @staticmethod
    def pose_rate(pose, xi):
        """World-frame pose rate (x_dot, y_dot, phi_dot), shape (3,)."""
        return ca.vertcat(to_world(pose[2], xi[0:2]), xi[2])

    @staticmethod
    def body_acceleration(xi, xi_dot):
        """Acceleration of the body origin in the body frame (2,), from the quasi-velocities
        and their rates: ``v' + omega J v`` (the frame turns under ``v``)."""
        if isinstance(xi, _SYMBOLIC) or isinstance(xi_dot, _SYMBOLIC):
            return ca.vertcat(xi_dot[0] - xi[2] * xi[1], xi_dot[1] + xi[2] * xi[0])
        return np.stack([xi_dot[0] - xi[2] * xi[1], xi_dot[1] + xi[2] * xi[0]])

    # ------------------------------------------------------------------ export

    def export_dynamics(self, check_points: int = 32, seed: int = 0) -> dict:
        """Eq. 5 as plain numbers, for tools that cannot load this package (the benchmark
        peers run in venvs of their own, with other CasADi versions that cannot read a
        serialised function of this one).

        Eq. 5 is linear in the torques and a homogeneous quadratic in the velocities, so
        ``xi_dot_i = (B tau)_i + 1/2 xi^T Q_i xi`` exactly, with ``B`` (3 x n) and ``Q_i``
        (3 x 3) the constant derivatives of :meth:`dynamics`. The export is checked against
        :meth:`dynamics` at ``check_points`` random states and torques before it is returned
        (ValueError if it does not reproduce them to 1e-12 relative). Pose rate:
        :meth:`pose_rate`. Wheel speeds: ``kinematic_matrix @ xi``."""
        xi = ca.SX.sym("xi", 3)
        tau = ca.SX.sym("tau", self.n)
        rate = self.dynamics(xi, tau)
        B = np.array(ca.evalf(ca.substitute(ca.jacobian(rate, tau), xi, ca.DM.zeros(3))))
        Q = np.stack([np.array(ca.evalf(ca.substitute(ca.hessian(rate[i], xi)[0], tau,
                                                      ca.DM.zeros(self.n))))
                      for i in range(3)])
        rng = np.random.default_rng(seed)
        for _ in range(check_points):
            x = rng.normal(size=3) * [1.0, 1.0, 5.0]
            u = rng.normal(size=self.n)
            want = np.array(self.dynamics_fn(x, u)).ravel()
            got = B @ u + 0.5 * np.einsum("j,ijk,k->i", x, Q, x)
            if np.max(np.abs(got - want)) > 1e-12 * max(1.0, np.max(np.abs(want))):
                raise ValueError("eq. 5 of this robot is not linear in tau and quadratic in xi")
        return {"format": "omniwheel-eq5/1", "n_wheels": self.n,
                "input_matrix": B.tolist(), "quadratic": Q.tolist(),
                "kinematic_matrix": self.kinematic_matrix.tolist()}

    # ------------------------------------------------------------------ energy

    def kinetic_energy(self, xi):
        """Kinetic energy [J] from the paper's T_0 + sum T_i with psi_dot from eq. 3.

        Independent of eq. 5's coefficients: the tests use it as the oracle for the mass matrix.
        """
        v = xi[0:2]
        omega = xi[2]
        body = self.robot.body
        Jm = ca.DM(J)
        T = 0.5 * body.mass * ca.dot(v, v) + 0.5 * body.inertia * omega**2
        T += body.mass * omega * ca.dot(Jm @ ca.DM(body.com), v)
        psi_dot = self.wheel_speeds(xi)
        for i, (wheel, r) in enumerate(zip(self.robot.wheels, self._r)):
            u = v + omega * ca.DM(J @ r)
            T += 0.5 * wheel.mass * ca.dot(u, u)
            T += 0.5 * self._inertia[i] * psi_dot[i] ** 2
            T += 0.5 * wheel.diametral_inertia * omega**2
        return T


def model_for(robot: Robot) -> Model:
    """The one :class:`Model` of ``robot`` (robots are frozen and hashable): built once, shared
    by the plant, planner, checker, MPC and services (thread-safe)."""
    from omniwheel.plant.compiled import SYMBOLIC_LOCK

    with SYMBOLIC_LOCK:
        return _model_for(robot)


@lru_cache(maxsize=64)
def _model_for(robot: Robot) -> Model:
    return Model(robot)


def kinematic_matrix(robot: Robot) -> np.ndarray:
    """K of eq. 3 for ``robot``, shape (n, 3): psi_dot = K @ (v1, v2, omega)."""
    return model_for(robot).kinematic_matrix
