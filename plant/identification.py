"""The robot's parameters fitted to what it did: nonlinear least squares on eq. 5.

    data = Measurements(t, velocity, wheel_speed, wheel_current)   # e.g. from a recording
    fit = identify(robot, data)
    fit.table()                    # each estimate, its 95 % interval, against the robot file
    fitted = fit.robot             # a Robot with the estimates: plan and track with it

The model is the project's one model: :meth:`omniwheel.plant.model.Model.dynamics` with the
wheel inertias and radii as symbols, the motor torque of :mod:`omniwheel.plant.motor` with the
torque constant as a symbol, and its gearbox friction law, never a copy. Fitted:

=====================  ====================================================================
``rotor_inertia``      J at the motor shaft [kg m^2] (reflected: J i^2 on each wheel axle)
``torque_constant``    C_m [N m/A] (the wheel torque is eta i C_m I)
``friction_coulomb``   the Coulomb part of the gearbox friction at the wheel [N m]
``friction_viscous``   its viscous part [N m s/rad]
``radius_scale_<k>``   wheel k's radius as a multiple of the robot file's
``body_mass``          the platform's mass m_0 [kg]
``body_inertia``       the platform's moment of inertia I_0 about O [kg m^2]
=====================  ====================================================================

Currents, wheel speeds and velocities determine eq. 5 only up to one common factor (every
inertia, torque constant and friction scaled alike moves the robot alike): the fit holds the
wheels' mean torque constant at the robot file's (an anchor row in the least squares) and
fits the platform, or, with ``fix_body``, holds the platform at the file's and fits the
torque constants' scale (docs/identification.md).

What is measured, per State: the body velocity ``xi`` (an external pose source, or the
simulator), the wheel speeds and the motor currents. Two groups of residuals:

* kinematic, per sample: measured wheel speeds against eq. 3 of ``xi`` with the radii scaled;
* dynamic, per interval between samples: the measured ``xi`` at the interval's end against
  eq. 5 integrated from its start (RK4, four steps), driven by the interval's mean motor
  currents (what a State carries: the plant, and the firmware this project describes,
  average the current over the State period; an instantaneous sample every 10 ms misses the
  5 ms PWM steps and biases the inertia by 20 % and more, measured) less the friction at
  the model's wheel speeds.

Each group is weighted by its own residual RMS (a first fit, then the weighted one), so the
estimates do not depend on how the units compare. Solved by Levenberg-Marquardt on the
residuals and their Jacobian, both CasADi functions mapped over the samples. The 95 %
intervals are 1.96 standard deviations from the Gauss-Newton covariance, ``s^2 (J^T J)^-1``;
they assume independent residuals, which samples 10 ms apart are not quite, so read them as
optimistic. A parameter the recording does not determine (its relative standard deviation
over :data:`MAX_RELATIVE_STD`, or a near-singular Jacobian) is an
:class:`IdentificationError` that names it, as is a recording too short or without currents.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import casadi as ca
import numpy as np
from omniwheel.plant.model import Model, rk4
from omniwheel.plant.motor import friction_torque, torque_per_amp
from omniwheel.plant.array_ops import CASADI
from omniwheel.plant.robot import Robot
from omniwheel.plant.errors import OmniwheelError

__all__ = ["Estimate", "Fit", "IdentificationError", "MAX_RELATIVE_STD", "MIN_DURATION",
           "FIT_RUN", "MAX_FIT_STATES", "MIN_INTERVALS", "MIN_MOTION", "ODOMETRY_MATCH",
           "PLAUSIBLE",
           "Measurements", "identify", "parameter_names"]

#: s of samples a fit needs at least
MIN_DURATION = 5.0
#: a parameter whose standard deviation exceeds this share of its value is not identified
MAX_RELATIVE_STD = 0.25
#: RMS [m/s, rad/s] under which recorded velocities are taken for odometry: the wheel
#: speeds' own noise puts measured velocities some 1e-2 away from odometry
ODOMETRY_MATCH = 1e-4
#: at least this many intervals between consecutive states (no lost state between) to fit
MIN_INTERVALS = 100
#: RMS body velocity [m/s, rad/s] under which a recording is of a robot that did not move
MIN_MOTION = 1e-3
#: the most states one fit takes (a fit's memory and time grow with them: measured in
#: BENCHMARKS.md, issue 22); a longer recording is fitted on runs of :data:`FIT_RUN`
#: consecutive states spread evenly over all of it (``omniwheel identify`` says how many)
MAX_FIT_STATES = 20_000
#: weight of the anchor's row (the wheels' mean torque constant held at the file's) against
#: the weighted residuals, each of about unit size
ANCHOR_WEIGHT = 1e3
FIT_RUN = 500
#: magnitudes past which a sample is not a measurement of a robot (m/s or rad/s, rad/s, A)
PLAUSIBLE = {"velocity": 100.0, "wheel_speed": 1e4, "wheel_current": 1e3}
_SUBSTEPS = 4
#: an interval longer than this many of the recording's median state periods spans a lost
#: state, and is not used: a State carries the mean current over its own period only, so the
#: current over the lost one is unknown (one 50 ms gap, four states lost on a busy machine,
#: fitted with the next state's current, put a residual 50 times the typical into the fit and
#: took a viscous friction's standard deviation from 4 % to 41 %, measured)
_GAP_PERIODS = 1.5


def _gap(t: np.ndarray) -> float:
    """s: the longest interval between samples that spans no lost state."""
    return _GAP_PERIODS * float(np.median(np.diff(t)))


class IdentificationError(OmniwheelError, ValueError):
    """The recording cannot determine what was asked; the message says which and why."""


@dataclass(frozen=True)
class Measurements:
    """Samples of a run, in time order.

    t : (k,) s, the robot's clock; velocity : (k, 3) body velocity (v1, v2 [m/s], omega
    [rad/s]); wheel_speed : (k, n) measured [rad/s]; wheel_current : (k, n) motor currents,
    each the mean since the previous sample [A]
    """

    t: np.ndarray
    velocity: np.ndarray
    wheel_speed: np.ndarray
    wheel_current: np.ndarray

    @classmethod
    def from_states(cls, states: dict) -> "Measurements":
        """From ``Recording.states()`` (or any dict with those keys)."""
        return cls(np.asarray(states["t"], float), np.asarray(states["velocity"], float),
                   np.asarray(states["wheel_speed"], float),
                   np.asarray(states["wheel_current"], float))


@dataclass(frozen=True)
class Estimate:
    """One fitted parameter: its value, the robot file's, the 95 % confidence half-width and
    the unit."""

    name: str
    value: float
    nominal: float  # the robot file's
    ci95: float  # half width of the 95 % interval
    unit: str

    @property
    def relative_change(self) -> float:
        """The fitted value relative to the robot file's, minus one (NaN where the file has
        0)."""
        return self.value / self.nominal - 1.0 if self.nominal else math.nan


@dataclass
class Fit:
    """An identification: the estimates, the fitted robot, the residuals."""

    estimates: dict[str, Estimate]
    robot: Robot
    residual_rms: dict[str, np.ndarray]  # per group: kinematic (n,) rad/s, dynamic (3,)
    samples: int
    duration: float
    iterations: int
    notes: list[str] = field(default_factory=list)
    # for plots, per sample: the measured velocity and the model's run free over windows of
    # SIMULATION_WINDOW s from it; measured wheel speeds and eq. 3 of the velocity
    t: np.ndarray | None = None
    measured_velocity: np.ndarray | None = None
    predicted_velocity: np.ndarray | None = None
    measured_wheel_speed: np.ndarray | None = None
    predicted_wheel_speed: np.ndarray | None = None

    def table(self) -> list[dict]:
        """One row per parameter (name, value, ci95, nominal, relative change, unit), for
        JSON and the CLI's table."""
        return [{"name": e.name, "value": e.value, "ci95": e.ci95, "nominal": e.nominal,
                 "relative_change": e.relative_change, "unit": e.unit}
                for e in self.estimates.values()]


_GROUPS = ("rotor_inertia", "torque_constant", "friction_coulomb", "friction_viscous",
           "radius_scale", "body_mass", "body_inertia")
_PER_WHEEL_ALWAYS = {"radius_scale"}
_ONE_ALWAYS = {"rotor_inertia", "body_mass", "body_inertia"}


def _layout(n: int, per_wheel: bool) -> dict[str, slice]:
    """Where each group of parameters sits in the parameter vector."""
    out, start = {}, 0
    for group in _GROUPS:
        size = n if group in _PER_WHEEL_ALWAYS or (per_wheel and group not in _ONE_ALWAYS) \
            else 1
        out[group] = slice(start, start + size)
        start += size
    return out


def parameter_names(n: int, per_wheel: bool = True) -> list[str]:
    """The fitted parameters' names: a group's name, with ``_<wheel>`` where it is per wheel."""
    names = []
    for group, sl in _layout(n, per_wheel).items():
        size = sl.stop - sl.start
        names += [group] if size == 1 else [f"{group}_{k + 1}" for k in range(size)]
    return names


_UNITS = {"rotor_inertia": "kg m^2", "torque_constant": "N m/A", "friction_coulomb": "N m",
          "friction_viscous": "N m s/rad", "radius_scale": "", "body_mass": "kg",
          "body_inertia": "kg m^2"}


def _group_values(robot: Robot, typical: bool = False) -> dict[str, np.ndarray]:
    """Each group's robot-file value per wheel, shape (n,); ``typical``: a value of the right
    size where the file has 0 (an ideal robot)."""
    n = robot.n_wheels
    coulomb, viscous = robot.wheel_friction
    values = {"rotor_inertia": robot.rotor_inertias,
              "torque_constant": robot.motor_parameters.torque_constant,
              "friction_coulomb": coulomb, "friction_viscous": viscous,
              "radius_scale": np.ones(n), "body_mass": np.array([robot.body.mass]),
              "body_inertia": np.array([robot.body.inertia])}
    if typical:
        defaults = {"rotor_inertia": 6e-6, "torque_constant": 0.01,
                    "friction_coulomb": 0.045, "friction_viscous": 0.00125}
        values = {k: np.where(v > 0, v, defaults.get(k, 1.0)) for k, v in values.items()}
    return {k: np.asarray(v, float) for k, v in values.items()}


def _vector(robot: Robot, layout: dict[str, slice], typical: bool = False) -> np.ndarray:
    """The parameter vector of ``layout`` at the robot file's values: a group with one value
    for every wheel takes the wheels' mean."""
    values = _group_values(robot, typical)
    theta = np.zeros(max(sl.stop for sl in layout.values()))
    for group, sl in layout.items():
        v = values[group]
        theta[sl] = v if sl.stop - sl.start == v.size else np.mean(v)
    return theta


class _Residuals:
    """The residual functions of one robot, built once: per sample and per interval."""

    def __init__(self, robot: Robot, layout: dict[str, slice]):
        n = self.n = robot.n_wheels
        model = Model(robot)
        self.model = model
        theta = ca.SX.sym("theta", max(sl.stop for sl in layout.values()))

        def group(name):  # (n,) of the group: a per-wheel group, or one value for every wheel
            part = theta[layout[name]]
            return part if part.numel() == n else ca.repmat(part, n, 1)

        rotor = theta[layout["rotor_inertia"]]
        c_m, coulomb, viscous = (group(g) for g in ("torque_constant", "friction_coulomb",
                                                    "friction_viscous"))
        scale = group("radius_scale")
        motor = robot.motor
        inertia = ca.vertcat(*[w.axial_inertia + motor.reflected_rotor_inertia(rotor)
                               for w in robot.wheels])
        mp = dataclasses.replace(robot.motor_parameters, torque_constant=c_m)
        gain = torque_per_amp(mp)
        smoothing = robot.realism.friction_smoothing

        xi = ca.SX.sym("xi", 3)
        current = ca.SX.sym("current", n)
        psi_dot = model.wheel_speeds(xi, scale)
        tau = gain * current - friction_torque(psi_dot, coulomb, viscous, smoothing, CASADI)
        body = (theta[layout["body_mass"]], theta[layout["body_inertia"]])
        rate = ca.Function("rate", [xi, current, theta],
                           [model.dynamics(xi, tau, inertia, scale, body)])

        # one interval: from xi_0 over h with the interval's mean current (the torque is
        # linear in the current, so its mean is what moves the robot)
        xi0, xi1 = ca.SX.sym("xi0", 3), ca.SX.sym("xi1", 3)
        mean_current = ca.SX.sym("mean_current", n)
        h = ca.SX.sym("h")
        end = rk4(rate, xi0, h, mean_current, theta, steps=_SUBSTEPS)
        dyn = xi1 - end
        self.dynamic = ca.Function("dynamic", [theta, xi0, xi1, mean_current, h],
                                   [dyn, ca.jacobian(dyn, theta), end])
        measured = ca.SX.sym("measured", n)
        kin = measured - psi_dot
        self.kinematic = ca.Function("kinematic", [theta, xi, measured],
                                     [kin, ca.jacobian(kin, theta), psi_dot])

    def evaluate(self, theta, data):
        """Residuals (unweighted) and Jacobians: kinematic (k, n), (k*n, p); dynamic (m, 3),
        (m*3, p); and the predictions."""
        X, W, I, H = data
        m = H.size
        kin = self._mapped("kinematic", X.shape[0])
        dyn = self._mapped("dynamic", m)
        r_k, J_k, psi = kin(theta, X.T, W.T)
        r_d, J_d, end = dyn(theta, X[:-1][self._keep].T, X[1:][self._keep].T,
                            I[1:][self._keep].T, H)
        p = theta.size
        # a mapped Jacobian is (rows, samples * p): sample j's block in columns j*p..
        return (np.array(r_k).T, np.array(J_k).reshape(self.n, -1, p)
                .transpose(1, 0, 2).reshape(-1, p),
                np.array(r_d).T, np.array(J_d).reshape(3, -1, p)
                .transpose(1, 0, 2).reshape(-1, p),
                np.array(psi).T, np.array(end).T)

    def _mapped(self, name, count):
        key = (name, count)
        cache = self.__dict__.setdefault("_maps", {})
        if key not in cache:
            cache[key] = getattr(self, name).map(count, "serial")
        return cache[key]

    _keep: np.ndarray


def identify(robot: Robot, data: Measurements, *, max_iter: int = 50,
             fix_radius: bool = False, per_wheel: bool = True, fix_body: bool = False) -> Fit:
    """Fit the parameters of ``robot`` (its values are the starting point) to ``data``.

    ``per_wheel``: a torque constant and a friction per wheel (motors and gearboxes differ
    from one another: a common value absorbs their spread into the inertia and the radii,
    up to 3.4 % and 1.5 % measured), else one for all wheels. ``fix_radius``: keep every
    wheel's radius (velocities that are odometry computed from the wheel speeds carry no
    information on it). ``fix_body``: keep the platform's mass and inertia (a robot that was
    weighed) and anchor the fit's one free scale there instead of at the wheels' mean torque
    constant. Raises IdentificationError naming what the data cannot determine."""
    n = robot.n_wheels
    t, X, W, I = _checked(robot, data, fix_radius)
    H = np.diff(t)
    keep = H <= _gap(t)
    layout = _layout(n, per_wheel)
    names = parameter_names(n, per_wheel)
    free = np.ones(len(names), bool)
    notes = []
    if fix_radius:
        free[layout["radius_scale"]] = False
        notes.append("radii fixed at the robot file's (fix_radius)")
    if fix_body:
        free[layout["body_mass"]] = free[layout["body_inertia"]] = False
        notes.append("the platform's mass and inertia fixed at the robot file's (fix_body)")
    res = _Residuals(robot, layout)
    res._keep = keep
    Hk = H[keep]
    scales = _vector(robot, layout, typical=True)  # the solver works on theta / scales
    theta = scales.copy()  # from the robot file's values (typical ones where it has 0)
    anchor = None if fix_body else (layout["torque_constant"], float(np.mean(
        theta[layout["torque_constant"]])), ANCHOR_WEIGHT)

    weights = np.ones(2)
    iterations = 0
    for stage in range(2):  # a fit, then the fit weighted by the first one's residual RMS
        theta, it = _levenberg_marquardt(res, theta, (X, W, I, Hk), free, scales, weights,
                                         max_iter, anchor)
        iterations += it
        r_k, _, r_d, _, _, _ = res.evaluate(theta, (X, W, I, Hk))
        rms = np.array([np.sqrt(np.mean(r_k**2)), np.sqrt(np.mean(r_d**2))])
        weights = 1.0 / np.maximum(rms, 1e-12)

    r_k, J_k, r_d, J_d, psi, end = res.evaluate(theta, (X, W, I, Hk))
    std = _standard_deviations(theta, scales, free, names, weights, (r_k, J_k, r_d, J_d),
                               anchor)
    ci = np.zeros(len(names))
    ci[free] = 1.96 * std
    nominal = _vector(robot, layout)
    unit_of = {name: _UNITS[group] for group, sl in layout.items()
               for name in np.array(names)[sl]}
    estimates = {name: Estimate(name, float(theta[k]), float(nominal[k]), float(ci[k]),
                                unit_of[name])
                 for k, name in enumerate(names)}
    fitted = fitted_robot(robot, {group: theta[sl] for group, sl in layout.items()})
    return Fit(estimates, fitted,
               {"kinematic": np.sqrt(np.mean(r_k**2, axis=0)),
                "dynamic": np.sqrt(np.mean(r_d**2, axis=0))},
               int(t.size), float(t[-1] - t[0]), iterations, notes,
               t=t, measured_velocity=X,
               predicted_velocity=_simulated(res, theta, t, X, I, SIMULATION_WINDOW),
               measured_wheel_speed=W, predicted_wheel_speed=psi)


#: s: the fit's model is run free from the measured velocity over windows this long (plots)
SIMULATION_WINDOW = 0.5


def _checked(robot: Robot, data: Measurements, fix_radius: bool):
    """The measurements as arrays (t, velocity, wheel speeds, currents), or an
    IdentificationError naming what they lack."""
    n = robot.n_wheels
    t = np.asarray(data.t, float)
    X = np.asarray(data.velocity, float)
    W = np.asarray(data.wheel_speed, float)
    I = np.asarray(data.wheel_current, float)
    if not (X.ndim == 2 and X.shape == (t.size, 3) and W.shape == (t.size, n)
            and I.shape == (t.size, n)):
        raise IdentificationError(f"measurements of {t.size} samples must have velocity "
                                  f"(k, 3), wheel_speed and wheel_current (k, {n})")
    if t.size < 2 or t[-1] - t[0] < MIN_DURATION:
        raise IdentificationError(
            f"the recording is too short: {max(0.0, t[-1] - t[0]) if t.size else 0:.1f} s of "
            f"states, at least {MIN_DURATION:g} s needed (record an excitation run: "
            "omniwheel identify excite)")
    if not np.all(np.isfinite(I)):
        raise IdentificationError("the recording has no motor currents (NaN in "
                                  "State.wheel_current): the torques, and so every inertia "
                                  "and friction, cannot be told from the accelerations")
    if not (np.all(np.isfinite(X)) and np.all(np.isfinite(W)) and np.all(np.diff(t) > 0)):
        raise IdentificationError("the samples must be finite and in increasing time")
    for name, values in (("velocity", X), ("wheel_speed", W), ("wheel_current", I)):
        worst = np.unravel_index(np.argmax(np.abs(values)), values.shape)
        if abs(values[worst]) > PLAUSIBLE[name]:
            raise IdentificationError(
                f"state {worst[0]} (t = {t[worst[0]]:.3f} s) has {name} {values[worst]:.3g}: "
                f"not a measurement of a robot (above {PLAUSIBLE[name]:g} in magnitude)")
    if np.sqrt(np.mean(X**2)) < MIN_MOTION:
        raise IdentificationError("the recording does not excite any parameter: the robot "
                                  "did not move (record an excitation run: omniwheel "
                                  "identify excite)")
    usable = np.diff(t) <= _gap(t)
    if usable.sum() < MIN_INTERVALS or np.diff(t)[usable].sum() < MIN_DURATION:
        raise IdentificationError(
            f"only {int(usable.sum())} intervals ({np.diff(t)[usable].sum():.1f} s) between "
            f"consecutive states without a lost state between them; at least "
            f"{MIN_INTERVALS} and {MIN_DURATION:g} s needed (states were lost: record again "
            "on a less busy machine)")
    if not fix_radius:
        # velocities computed from the wheel speeds with the file's radii (odometry) say
        # nothing of the radii: the fit would return the file's, looking determined
        K = Model(robot).kinematic_matrix
        odometry = np.linalg.lstsq(K, W.T, rcond=None)[0].T
        if np.sqrt(np.mean((X - odometry) ** 2)) < ODOMETRY_MATCH:
            raise IdentificationError(
                "the recorded velocities are odometry (eq. 3 of the measured wheel speeds "
                "with the robot file's radii): they carry nothing on the wheel radii. Fit "
                "with the radii fixed (fix_radius), or record with an external pose "
                "source (a motion-capture pose, docs/serial.md)")
    return t, X, W, I


def _standard_deviations(theta, scales, free, names, weights, residuals,
                         anchor=None) -> np.ndarray:
    """Each free parameter's standard deviation from the weighted fit's Jacobian, or an
    IdentificationError naming the parameters the recording does not determine."""
    r_k, J_k, r_d, J_d = residuals
    J = np.vstack([weights[0] * J_k, weights[1] * J_d])[:, free] * scales[free]
    r = np.r_[weights[0] * r_k.ravel(), weights[1] * r_d.ravel()]
    r, J = _anchored(r, J, theta, free, scales, anchor)
    dof = max(1, r.size - int(free.sum()))
    s2 = float(r @ r) / dof
    u, sv, vt = np.linalg.svd(J, full_matrices=False)
    if not sv[0] > 0:
        raise IdentificationError("the recording does not excite any parameter (the robot "
                                  "did not move): record an excitation run (omniwheel "
                                  "identify excite)")
    if sv[-1] < 1e-10 * sv[0]:
        worst = np.argsort(-np.abs(vt[-1]))[:2]
        raise IdentificationError(
            "the recording does not excite " + " and ".join(
                np.array(names)[free][worst]) + " independently (the fit's Jacobian is "
            f"rank-deficient: condition {sv[0] / max(sv[-1], 1e-300):.1e}); record an "
            "excitation run (omniwheel identify excite)")
    cov = s2 * (vt.T / sv**2) @ vt
    std = np.sqrt(np.diag(cov)) * scales[free]
    relative = std / np.abs(theta[free])
    bad = [name for name, rel in zip(np.array(names)[free], relative) if rel > MAX_RELATIVE_STD]
    if bad:
        raise IdentificationError(
            "the recording does not determine " + ", ".join(bad) + " (standard deviation "
            f"over {MAX_RELATIVE_STD:.0%} of the value): it does not excite them; record an "
            "excitation run (omniwheel identify excite)")
    return std

def _simulated(res, theta, t, X, I, window):
    """The fitted model run free over consecutive windows of ``window`` s, each from the
    measured velocity at its start, driven by the measured mean currents: what the model
    predicts, not one interval ahead but half a second (NaN across gaps in the samples)."""
    out = np.full_like(X, np.nan)
    step = res.dynamic
    gap = _gap(t)
    start = t[0]
    xi = X[0]
    out[0] = xi
    for k in range(1, t.size):
        h = t[k] - t[k - 1]
        if h > gap or t[k] - start >= window:
            start, xi = t[k], X[k]  # a new window from the measurement
            out[k] = xi
            continue
        xi = np.array(step(theta, xi, X[k], I[k], h)[2]).ravel()
        out[k] = xi
    return out


def _anchored(r, J, theta, free, scales, anchor):
    """The residuals and Jacobian with the anchor's row: ``anchor`` = (slice of the torque
    constants, the file's mean, weight), or None."""
    if anchor is None:
        return r, J
    rows, mean, weight = anchor
    row = np.zeros(theta.size)
    row[rows] = weight / (mean * (rows.stop - rows.start))
    return (np.r_[r, weight * (np.mean(theta[rows]) / mean - 1.0)],
            np.vstack([J, (row * scales)[free]]))


def _levenberg_marquardt(res, theta, data, free, scales, weights, max_iter, anchor=None):
    """Minimise the weighted squared residuals over the free parameters (scaled)."""
    theta = theta.copy()
    damping = 1e-3

    def cost_and_jac(th):
        r_k, J_k, r_d, J_d, _, _ = res.evaluate(th, data)
        r = np.r_[weights[0] * r_k.ravel(), weights[1] * r_d.ravel()]
        J = np.vstack([weights[0] * J_k, weights[1] * J_d])[:, free] * scales[free]
        return _anchored(r, J, th, free, scales, anchor)

    r, J = cost_and_jac(theta)
    cost = float(r @ r)
    it = 0
    for it in range(1, max_iter + 1):
        g = J.T @ r
        A = J.T @ J
        improved = False
        while damping < 1e10:
            step = np.linalg.solve(A + damping * np.diag(np.diag(A) + 1e-12), -g)
            trial = theta.copy()
            trial[free] += step * scales[free]
            trial = np.maximum(trial, 0.0)  # inertia, constants, friction, scales: >= 0
            r_t, J_t = cost_and_jac(trial)
            cost_t = float(r_t @ r_t)
            if cost_t < cost:
                theta, r, J = trial, r_t, J_t
                improved = cost - cost_t > 1e-10 * cost
                cost = cost_t
                damping = max(damping / 3, 1e-9)
                break
            damping *= 4
        if not improved:
            break
    return theta, it


def fitted_robot(robot: Robot, groups: dict[str, np.ndarray]) -> Robot:
    """``robot`` with fitted values (group name -> one value or one per wheel): rotor
    inertia, torque constant (the back-EMF constant with it: each wheel keeps its C_e / C_m,
    C_e = C_m in SI), friction, wheel radii. The shared ``[motor]`` and ``[realism]`` take
    each group's mean over the wheels; a group fitted per wheel goes into each wheel's
    ``drive`` as well, so the robot file carries every wheel's own values. The rotor inertia
    is fitted as one for every wheel: a wheel's own is dropped."""
    n = robot.n_wheels
    values = {k: np.broadcast_to(np.asarray(v, float).reshape(-1), (n,))
              if np.size(v) in (1, n) else np.asarray(v, float) for k, v in groups.items()}
    mean = {k: float(np.mean(v)) for k, v in values.items()}
    per_wheel = {k for k, v in groups.items() if np.size(v) == n and k != "radius_scale"}
    motor = robot.motor
    shared_ratio = motor.back_emf_constant / motor.torque_constant
    own = robot.motor_parameters
    ratio = own.back_emf_constant / own.torque_constant  # each wheel's C_e / C_m
    wheels = []
    for k, w in enumerate(robot.wheels):
        drive = dataclasses.replace(w.drive, rotor_inertia=None)
        if "torque_constant" in per_wheel:
            c_m = float(values["torque_constant"][k])
            keep_ratio = abs(ratio[k] - shared_ratio) <= 1e-12 * shared_ratio
            drive = dataclasses.replace(drive, torque_constant=c_m, back_emf_constant=None
                                        if keep_ratio else float(ratio[k] * c_m))
        else:
            drive = dataclasses.replace(drive, torque_constant=None, back_emf_constant=None)
        friction = {g: float(values[g][k]) if g in per_wheel else None
                    for g in ("friction_coulomb", "friction_viscous")}
        wheels.append(dataclasses.replace(
            w, radius=float(w.radius * values["radius_scale"][k]),
            drive=dataclasses.replace(drive, **friction)))
    return dataclasses.replace(
        robot,
        name=f"{robot.name}-fitted",
        body=dataclasses.replace(robot.body, mass=mean.get("body_mass", robot.body.mass),
                                 inertia=mean.get("body_inertia", robot.body.inertia)),
        motor=dataclasses.replace(motor, rotor_inertia=mean["rotor_inertia"],
                                  torque_constant=mean["torque_constant"],
                                  back_emf_constant=shared_ratio * mean["torque_constant"]),
        realism=dataclasses.replace(robot.realism, friction_coulomb=mean["friction_coulomb"],
                                    friction_viscous=mean["friction_viscous"]),
        wheels=tuple(wheels))
