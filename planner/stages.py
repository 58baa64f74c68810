"""The optimal control problem on eq. 5, each piece defined once.

States ``x = (x, y, phi, v1, v2, omega)`` (pose and body velocities), controls the wheel axle
torques ``u`` (n). Torques, not voltages: the torque is what eq. 5 takes and what the
motor's envelope bounds, the constraints stay linear in it, and the armature lag (3.4 ms) is
far below the planning resolution (tens of ms). The dynamics are ``plant.model.Model``'s
expressions, never retyped.

A :class:`Shape` fixes the structure (task family, objective, transcription, intervals per
phase, obstacle slots, which optional constraints exist); everything else (start, goal,
obstacles, limits, path geometry, durations) enters as bounds and parameters.

This module holds what both transcriptions share (:mod:`omniwheel.planner.problem`, the
general form for IPOPT, and :mod:`omniwheel.planner.stagewise`, the stage-wise form for
Fatrop), which only lay it out:

* :class:`StageFunctions`: the dynamics step, every path constraint on one node or one
  interval, and the costs, as CasADi functions of one stage;
* the constraint names (one name per constraint, used by the NLP's row groups, the
  back-off, the checker's ``Violation.kind`` and the notes);
* :func:`constraint_bounds`, :func:`parameter_values` and :func:`state_bounds`: every bound
  and parameter of one solve, from the setup, the limits and the back-off.

Constraints, per interval ``k`` with its torque ``u_k`` held over ``[t_k, t_k+1]``:

* dynamics: multiple shooting (RK4, ``SHOOTING_SUBSTEPS`` steps per interval) or Radau IIA
  collocation of degree 3;
* torque box ``|u| <= tau_max`` (variable bounds);
* torque-speed envelope ``|u_k + k_e psi_dot| <= f M_stall`` at both ends of the interval
  (``psi_dot = K xi``; linear in both, so it holds inside wherever the wheel speed is
  monotone over the interval);
* wheel speeds ``|K xi| <= w_max`` at every node;
* optional ``|v| <= v_max`` and ``|a| <= a_max`` (body acceleration) at both ends;
* circular obstacles: ``|p - c|^2 >= r^2`` at every node (and collocation point), with
  ``r`` = obstacle radius + footprint radius + margin;
* on a line or circle with a time or energy objective, on the path; on a circle, progress
  (each interval turns forward, the turns add up to the laps);
* start and end conditions as bounds on the first and last nodes.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import casadi as ca
import numpy as np
from omniwheel.plant.model import Model, rk4, to_world
from omniwheel.plant.motor import MotorParameters, torque_per_amp

__all__ = [
    "BACKED_OFF", "BODY_ACCELERATION", "BODY_SPEED", "COLLOCATION_DEGREE", "DYNAMICS",
    "CircleGeometry", "LineGeometry",
    "INITIAL_BACKOFF", "OBSTACLE", "ON_PATH", "REGULARISATION", "SHOOTING_SUBSTEPS",
    "TORQUE_ENVELOPE", "TRACK_WEIGHTS", "TURN", "WHEEL_SPEED", "WHEEL_TORQUE", "WINDING",
    "Shape", "StageFunctions", "constraint_bounds", "copper_loss_per_torque2",
    "envelope_torques", "knot_times", "wheel_speeds",
    "parameter_sizes", "parameter_values", "path_error_function", "state_bounds",
    "tighten", "turn_about",
]

SHOOTING_SUBSTEPS = 1
COLLOCATION_DEGREE = 3
REGULARISATION = 1e-5  # weight of sum h |u / tau_max|^2 in time objectives
# Tracking weights (docs/planner.md): cross-track [1/m^2], heading [1/rad^2], speed [s^2/m^2]
TRACK_WEIGHTS = {"cross": 1e4, "heading": 1e3, "speed": 10.0, "torque": 1e-2}

# ---------------------------------------------------------------- constraint names
DYNAMICS = "dynamics"
WHEEL_TORQUE = "wheel_torque"  # the torque box, a bound on the control variables
WHEEL_SPEED = "wheel_speed"
TORQUE_ENVELOPE = "torque_envelope"
BODY_SPEED = "body_speed"
BODY_ACCELERATION = "body_acceleration"
OBSTACLE = "obstacle"
ON_PATH = "on_path"
TURN = "turn"
WINDING = "winding"

#: the limits the NLP keeps inside the true ones by a relative back-off, by constraint name:
#: the attribute of :class:`omniwheel.planner.limits.EffectiveLimits` and whether the
#: constraint is on the limited quantity's square (its norm would not be smooth at zero)
BACKED_OFF = {WHEEL_TORQUE: ("wheel_torque", False), WHEEL_SPEED: ("wheel_speed", False),
              TORQUE_ENVELOPE: ("envelope_reference", False), BODY_SPEED: ("body_speed", True),
              BODY_ACCELERATION: ("body_acceleration", True)}
# The NLP enforces its limits at the nodes; between nodes a wheel speed held at its limit can
# bulge over it by O(h^2). The NLP therefore keeps each limit this much (relative) inside the
# true one (the obstacle's: metres added to the clearance), and tightens further,
# warm-started, if the check of the result still finds a violation.
INITIAL_BACKOFF = {WHEEL_SPEED: 5e-4, TORQUE_ENVELOPE: 5e-4, BODY_SPEED: 5e-4,
                   BODY_ACCELERATION: 5e-4, WHEEL_TORQUE: 1e-6, OBSTACLE: 0.0}

Kind = Literal["pose", "waypoints", "line", "circle"]


@dataclass(frozen=True)
class Shape:
    """The structure of a problem: one built NLP per shape, reused for every request."""

    kind: Kind
    objective: str  # time | energy | track
    transcription: str  # multiple_shooting | collocation
    intervals: tuple[int, ...]  # per phase
    obstacle_slots: int = 0
    body_speed: bool = False
    body_acceleration: bool = False
    rotate: bool = False  # circle
    path_constrained: bool = False  # line/circle with time or energy: stay on the path

    @property
    def free_time(self) -> bool:
        """Minimum time; and a line or circle followed (``track``), whose duration is what it
        takes to cover the whole length from rest at the nominal speed."""
        return self.objective == "time" or (self.objective == "track"
                                             and self.kind in ("line", "circle"))

    @property
    def phases(self) -> int:
        """Phases (one per waypoint; one otherwise)."""
        return len(self.intervals)

    @property
    def total_intervals(self) -> int:
        """Intervals over all phases (N: the nodes are N + 1)."""
        return sum(self.intervals)

    @property
    def on_a_path(self) -> bool:
        """A line or a circle: the problem has path geometry."""
        return self.kind in ("line", "circle")


def knot_times(shape: Shape, durations) -> np.ndarray:
    """Times of the N+1 nodes of ``shape`` for phase durations ``durations`` [s]."""
    steps = np.concatenate([[0.0]] + [np.full(n, d / n) for n, d in
                                      zip(shape.intervals, durations)])
    return np.cumsum(steps)


class _Geometry:
    """Path geometry: named fields, laid out as one NLP parameter vector in ``LAYOUT``'s
    order (the only place that order is written)."""

    LAYOUT: tuple[tuple[str, int], ...] = ()

    @classmethod
    def size(cls) -> int:
        """Entries of the parameter vector."""
        return sum(k for _, k in cls.LAYOUT)

    @classmethod
    def fields_of(cls, g) -> dict:
        """The named fields of a parameter vector ``g`` (NumPy or CasADi): vectors as
        slices, scalars as entries."""
        out, at = {}, 0
        for name, k in cls.LAYOUT:
            out[name] = g[at:at + k] if k > 1 else g[at]
            at += k
        return out

    def vector(self) -> np.ndarray:
        """The parameter vector of this geometry."""
        return np.concatenate([np.ravel(np.asarray(getattr(self, name), float))
                               for name, _ in self.LAYOUT])


@dataclass(frozen=True)
class LineGeometry(_Geometry):
    """A line: its origin [m] and unit direction (world), the heading held [rad], the speed
    along it [m/s]."""

    origin: tuple[float, float]
    direction: tuple[float, float]
    heading: float
    speed: float

    LAYOUT = (("origin", 2), ("direction", 2), ("heading", 1), ("speed", 1))


@dataclass(frozen=True)
class CircleGeometry(_Geometry):
    """A circle: its centre [m], radius [m], speed [m/s], sense (+1 counter-clockwise), the
    initial heading [rad], and the initial angle of the body to the radius [rad] (held when
    the body rotates)."""

    centre: tuple[float, float]
    radius: float
    speed: float
    sense: float
    heading: float
    body_angle: float

    LAYOUT = (("centre", 2), ("radius", 1), ("speed", 1), ("sense", 1), ("heading", 1),
              ("body_angle", 1))


def path_error_function(shape: Shape) -> ca.Function:
    """``path_errors(x, g)``: the cross-track, heading and speed errors (3,) of state ``x``
    on a line or circle of geometry ``g``.

    ``g``: the vector of a :class:`LineGeometry` or :class:`CircleGeometry`."""
    x = ca.SX.sym("x", 6)
    px, heading = x[0:2], x[2]
    vel_world = to_world(heading, x[3:5])
    if shape.kind == "line":
        g = ca.SX.sym("g", LineGeometry.size())
        f = LineGeometry.fields_of(g)
        origin, direction, phi0, speed = f["origin"], f["direction"], f["heading"], f["speed"]
        normal = ca.vertcat(-direction[1], direction[0])
        cross = ca.dot(px - origin, normal)
        heading_err = heading - phi0
        along = ca.dot(vel_world, direction)
    else:
        g = ca.SX.sym("g", CircleGeometry.size())
        f = CircleGeometry.fields_of(g)
        centre, radius, speed, sense = f["centre"], f["radius"], f["speed"], f["sense"]
        phi0, delta0 = f["heading"], f["body_angle"]
        rel = px - centre
        dist = ca.sqrt(ca.sumsqr(rel) + 1e-12)
        radial = rel / dist
        tangent = sense * ca.vertcat(-radial[1], radial[0])
        cross = dist - radius
        along = ca.dot(vel_world, tangent)
        if shape.rotate:
            # the body keeps its angle to the radius: sin(phi - theta - delta0) = 0
            want = to_world(delta0, radial)  # the radius turned by delta0
            heading_err = want[0] * ca.sin(heading) - want[1] * ca.cos(heading)
        else:
            heading_err = heading - phi0
    return ca.Function("path_errors", [x, g], [ca.vertcat(cross, heading_err, along - speed)])


def turn_about(a, b, sense):
    """The angle [rad] from ``a`` to ``b`` (2 x m, positions relative to a centre) about the
    centre, positive in the circle's sense (``sense`` +1 counter-clockwise): one interval's
    progress around a circle."""
    return sense * ca.atan2(a[0, :] * b[1, :] - a[1, :] * b[0, :], ca.sum1(a * b))


def wheel_speeds(K, x):
    """The wheel speeds ``K xi`` (n x m) at states ``x`` (6 x m), SX or MX: the general form
    takes them on all nodes at once (a matrix product, whose Jacobian CasADi forms at once;
    mapped as a function it took twice as long, BENCHMARKS.md), the stage-wise form on one."""
    return K @ x[3:6, :]


def envelope_torques(u, ke, scale, K, x0, x1):
    """``scale (u + ke psi_dot)`` at both ends of intervals (2n x m): torques ``u`` (n x m)
    held from states ``x0`` to ``x1`` (6 x m), each wheel's envelope slope ``ke`` and scale
    (n x 1: its bound is the rows' bound over its scale, so that every row keeps one bound
    and a wheel with a weaker drive keeps its own)."""
    m = u.shape[1]
    ke, scale = ca.repmat(ke, 1, m), ca.repmat(scale, 1, m)
    return ca.vertcat(scale * (u + ke * wheel_speeds(K, x0)),
                      scale * (u + ke * wheel_speeds(K, x1)))


def copper_loss_per_torque2(robot) -> np.ndarray:
    """``R / k^2`` [W / (N m)^2], shape (n,): each wheel's copper loss per squared wheel
    torque (the wheel torque is ``k`` times the armature current): the energy objective's
    weights."""
    m = robot.motor_parameters
    return np.asarray(m.resistance / torque_per_amp(m) ** 2, float)


class StageFunctions:
    """The problem's functions of one node or one interval, for one shape and model.

    Each transcription maps them over its nodes and intervals (the general form) or calls
    them once per stage (the stage-wise form). Arguments: ``x`` a state (6), ``u`` the
    interval's torques (n), ``h`` its length [s], ``ke`` the envelope's slope, ``tau`` the
    torque scale (the torque box's limit), ``g`` the path geometry."""

    def __init__(self, shape: Shape, model: Model):
        n = model.n
        x, x1, u, h = ca.SX.sym("x", 6), ca.SX.sym("x1", 6), ca.SX.sym("u", n), ca.SX.sym("h")
        ke, scale, tau = ca.SX.sym("ke", n), ca.SX.sym("scale", n), ca.SX.sym("tau")
        K = ca.DM(model.kinematic_matrix)
        f = model.ode_fn(x, u)
        #: ``ode(x, u)``: eq. 5, the state's derivative
        self.ode = ca.Function("ode", [x, u], [f])
        #: ``step(x, u, h)``: the state after one interval (RK4)
        self.step = ca.Function("rk4", [x, u, h], [rk4(self.ode, x, h, u,
                                                       steps=SHOOTING_SUBSTEPS)])
        #: ``wheel_speed(x)``: the wheel speeds ``K xi`` (n) at a node
        self.wheel_speed = ca.Function(WHEEL_SPEED, [x], [wheel_speeds(K, x)])
        #: ``torque_envelope(x, u, x1, ke, scale)``: ``scale (u + ke psi_dot)`` at both
        #: ends (2n)
        self.torque_envelope = ca.Function(TORQUE_ENVELOPE, [x, u, x1, ke, scale],
                                           [envelope_torques(u, ke, scale, K, x, x1)])
        self.K = K
        #: ``body_speed(x)``: ``|v|^2`` at a node
        self.body_speed = ca.Function(BODY_SPEED, [x], [x[3] ** 2 + x[4] ** 2])
        acc = ca.sumsqr(model.body_acceleration(x[3:6], f[3:6]))  # body frame; |a| frame-free
        self._acceleration = ca.Function("acceleration", [x, u], [acc])
        #: ``body_acceleration(x, u, x1)``: ``|a|^2`` at both ends of an interval (2)
        self.body_acceleration = ca.Function(BODY_ACCELERATION, [x, u, x1], [ca.vertcat(
            self._acceleration(x, u), self._acceleration(x1, u))])
        S = shape.obstacle_slots
        point, centres, clearance = ca.SX.sym("pt", 2), ca.SX.sym("c", 2, S), ca.SX.sym("r", S)
        #: ``obstacle(point, centres, clearances)``: ``|p - c_j|^2 - r_j^2`` (S)
        self.obstacle = ca.Function(OBSTACLE, [point, centres, clearance], [ca.vertcat(*[
            ca.sumsqr(point - centres[:, j]) - clearance[j] ** 2 for j in range(S)])])
        #: ``path_errors(x, g)`` (lines and circles): cross-track, heading and speed errors
        self.path_errors = path_error_function(shape) if shape.on_a_path else None
        effort = h * ca.sumsqr(u)
        if shape.objective == "time":
            running = REGULARISATION * (effort / tau**2)
        elif shape.objective == "energy":
            loss = ca.DM(copper_loss_per_torque2(model.robot))
            running = h * ca.dot(loss, u**2) + REGULARISATION * (effort / tau**2)
        else:
            running = TRACK_WEIGHTS["torque"] * (effort / tau**2)
        #: ``running_cost(u, h, tau)``: one interval's cost besides its duration and the
        #: tracking errors: the copper loss [J] (energy) and the torque regularisation
        self.running_cost = ca.Function("running_cost", [u, h, tau], [running])
        self.tracking_cost = None
        if shape.objective == "track":
            assert self.path_errors is not None
            g = ca.SX.sym("g", self.path_errors.size1_in(1))
            weights = ca.DM([TRACK_WEIGHTS["cross"], TRACK_WEIGHTS["heading"],
                             TRACK_WEIGHTS["speed"]])
            #: ``tracking_cost(x, g)``: the weighted squared path errors at a node, the
            #: integrand of the tracking objective (integrated by the trapezoid rule)
            self.tracking_cost = ca.Function("tracking_cost", [x, g], [
                ca.dot(weights, self.path_errors(x, g) ** 2)])

    def turn(self, a, b, geometry):
        """The turn about the circle's centre from position ``a`` to ``b`` (2 x m)."""
        f = CircleGeometry.fields_of(geometry)
        c0, sense = f["centre"], f["sense"]
        m = a.shape[1]
        return turn_about(a - ca.repmat(c0, 1, m), b - ca.repmat(c0, 1, m), sense)


# ---------------------------------------------------------------- bounds and parameters

def backed_off(limits, backoff: dict, name: str) -> float:
    """The bound the NLP holds for limit ``name`` (a key of :data:`BACKED_OFF`)."""
    attribute, squared = BACKED_OFF[name]
    value = getattr(limits, attribute) * (1 - backoff[name])
    return value**2 if squared else value


def constraint_bounds(shape: Shape, limits, backoff: dict, winding: float | None
                      ) -> dict[str, tuple[float, float]]:
    """``(lower, upper)`` of every constraint group of ``shape``, by name: the same in both
    transcriptions (``winding`` [rad]: the laps' angle, circles only)."""
    w = backed_off(limits, backoff, WHEEL_SPEED)
    e = backed_off(limits, backoff, TORQUE_ENVELOPE)
    out = {DYNAMICS: (0.0, 0.0), WHEEL_SPEED: (-w, w), TORQUE_ENVELOPE: (-e, e)}
    if shape.body_speed:
        out[BODY_SPEED] = (-np.inf, backed_off(limits, backoff, BODY_SPEED))
    if shape.body_acceleration:
        out[BODY_ACCELERATION] = (-np.inf, backed_off(limits, backoff, BODY_ACCELERATION))
    if shape.obstacle_slots:
        out[OBSTACLE] = (0.0, np.inf)
    if shape.path_constrained:
        out[ON_PATH] = (0.0, 0.0)
    if shape.kind == "circle":
        assert winding is not None
        out[TURN] = (0.0, np.inf)
        out[WINDING] = (winding, winding)
    return out


def parameter_sizes(shape: Shape, n: int) -> dict[str, tuple[int, int]]:
    """The parameters of ``shape``'s NLP for ``n`` wheels by name, with their shapes, in
    order."""
    sizes = {"envelope_slope": (n, 1), "envelope_scale": (n, 1), "torque_scale": (1, 1),
             "obstacle_center": (2, shape.obstacle_slots),
             "obstacle_clearance": (shape.obstacle_slots, 1)}
    if shape.on_a_path:
        sizes[shape.kind] = ((LineGeometry if shape.kind == "line" else CircleGeometry).size(), 1)
    return sizes


def parameter_values(shape: Shape, setup, limits, backoff: dict) -> dict[str, np.ndarray]:
    """The value of every parameter of :func:`parameter_sizes` for one solve."""
    values = {"envelope_slope": np.asarray(limits.envelope_slope),
              "envelope_scale": limits.envelope_scale,
              "torque_scale": np.array(limits.wheel_torque)}
    if shape.obstacle_slots:
        values["obstacle_center"] = np.column_stack([c for c, r in setup.obstacles])
        values["obstacle_clearance"] = np.array(
            [r + backoff[OBSTACLE] if r > 0 else 0.0 for c, r in setup.obstacles])
    if shape.on_a_path:
        values[shape.kind] = setup.path.vector()
    return values


def state_bounds(setup, node_of_phase_end) -> tuple[np.ndarray, np.ndarray]:
    """Bounds on the node states (6, N+1): the start fixed, each phase's end bounded, the
    rest free."""
    N = setup.shape.total_intervals
    lb, ub = np.full((6, N + 1), -np.inf), np.full((6, N + 1), np.inf)
    lb[:, 0] = ub[:, 0] = setup.start
    for (lo, hi), node in zip(setup.bounds_end, node_of_phase_end):
        lb[:, node] = np.maximum(lb[:, node], lo)
        ub[:, node] = np.minimum(ub[:, node], hi)
    return lb, ub


def tighten(backoff: dict, violations) -> bool:
    """Tighten the back-off of every violated limit (each violation's ``kind`` is the
    constraint's name); False if a violation is not of a backed-off limit."""
    for v in violations:
        if v.kind == OBSTACLE:
            backoff[OBSTACLE] += 2 * v.size + 1e-6
        elif v.kind in BACKED_OFF:
            backoff[v.kind] = min(0.05, backoff[v.kind] + 2 * v.relative)
        else:
            return False
    return True
