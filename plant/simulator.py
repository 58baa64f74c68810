"""The plant: eq. 5 rigid body, four DC motors through their gears, a PID per wheel at 200 Hz.

Functional core and clock, after Drake's System / Context split::

    plant = Plant(robot, preset="realistic", seed=1)
    state = plant.initial_state()
    state = plant.step(state, wheel_setpoints, dt=0.01)   # pure: same inputs, same output
    sim = Simulator(plant)                                # owns a state and a clock
    sim.advance(wheel_setpoints, 0.5)

One PID tick (every ``1 / pid.rate`` s), in the order the firmware runs it:

1. read the encoders (quantised in the realistic preset); the measured speed is the reading's
   change over the last tick plus measurement noise;
2. run the PID (:func:`plant.pid.pid_update`) on setpoint and measurement in r/min;
3. the duty computed on the previous tick takes effect (``pid.delay_ticks = 1``);
4. integrate the coupled system over the tick with that duty held: pose kinematics, eq. 5
   (:class:`plant.model.Model`), armature currents (:mod:`plant.motor`), gearbox friction, by
   ``substeps`` RK4 steps (5 by default: 1 ms against the 3.4 ms armature time constant).

The whole tick is one CasADi function built from the model's expressions, compiled to native
code where a C compiler exists (:mod:`plant.compiled`) and called through CasADi's buffer
interface, with no conversion per call. Randomness (measurement noise) is a function of
``(seed, tick)`` only, so ``step`` is deterministic and free of hidden state.
"""

from __future__ import annotations

import dataclasses
import math
import threading
from dataclasses import dataclass

import casadi as ca
import numpy as np
from omniwheel.plant.compiled import SYMBOLIC_LOCK, bind_buffers, compile_function
from omniwheel.plant.model import Model, model_for, rk4, to_world
from omniwheel.plant.motor import (
    MotorParameters,
    current_rate,
    friction_torque,
    motor_torque,
)
from omniwheel.plant.array_ops import CASADI
from omniwheel.plant.pid import RPM_PER_RAD_S, pid_update
from omniwheel.plant.robot import PAPER_TOLERANCES, Preset, Robot

__all__ = ["Plant", "PlantState", "Preset", "Simulator", "SpeedNoise", "built_robot",
           "draw_parameters", "file_parameters", "wheel_rate"]

_NOISE_BLOCK = 1024  # ticks of noise drawn together (a function of seed and block index)
_TICKS: dict = {}  # (robot, built robot, realistic, substeps) -> (tick, compiled tick)
_TICKS_KEPT = 64


# Layout of the flat state vector: name -> size (n: number of wheels).
_FIELDS = (
    ("pose", 3),  # x [m], y [m], phi [rad]
    ("velocity", 3),  # v1 [m/s], v2 [m/s], omega [rad/s]
    ("current", None),  # armature currents [A]
    ("wheel_angle", None),  # psi [rad]
    ("charge", None),  # integral of the armature current [A s]: mean currents over a period
    ("reading", None),  # encoder reading at the last tick [rad]
    ("integral", None),  # PID error sum [r/min sample]
    ("prev_error", None),  # PID e_{k-1} [r/min]
    ("pending_duty", None),  # duty computed on the last tick, applied on the next [-]
    ("duty", None),  # duty in effect during the last tick [-]
    ("measured_speed", None),  # speed the PID measured on the last tick [rad/s]
    ("saturated", None),  # 1.0 where the PID output was at its PWM limit
)


def _layout(n: int) -> dict[str, slice]:
    out, i = {}, 0
    for name, size in _FIELDS:
        size = n if size is None else size
        out[name] = slice(i, i + size)
        i += size
    return out


@dataclass(frozen=True, eq=False)
class PlantState:
    """Full plant state at time ``t``. ``x`` is the flat vector; fields are views of it.

    t : s, simulation time; tick : PID ticks done since t = 0.
    """

    t: float
    tick: int
    x: np.ndarray

    def _get(self, name):
        return self.x[_layout(self._n)[name]]

    @property
    def _n(self) -> int:
        return (self.x.size - 6) // 10

    pose = property(lambda self: self._get("pose"))  # (3,) x [m], y [m], phi [rad]
    velocity = property(lambda self: self._get("velocity"))  # (3,) v1, v2 [m/s], omega [rad/s]
    current = property(lambda self: self._get("current"))  # (n,) [A]
    wheel_angle = property(lambda self: self._get("wheel_angle"))  # (n,) [rad]
    charge = property(lambda self: self._get("charge"))  # (n,) [A s] since t = 0
    integral = property(lambda self: self._get("integral"))
    duty = property(lambda self: self._get("duty"))  # (n,) duty in effect [-1, 1]
    measured_speed = property(lambda self: self._get("measured_speed"))  # (n,) [rad/s]
    saturated = property(lambda self: self._get("saturated") > 0.5)  # (n,) bool

    def __eq__(self, other):
        return (
            isinstance(other, PlantState)
            and self.tick == other.tick
            and self.t == other.t
            and np.array_equal(self.x, other.x)
        )


def draw_parameters(robot: Robot, preset: Preset | str, seed: int) -> np.ndarray:
    """Per-wheel (R, C_m = C_e, Coulomb, viscous, torque scale) of the plant of ``seed``,
    shape (5, n): each wheel's robot-file values (the shared ``[motor]`` and ``[realism]``
    with what its ``drive`` sets; no friction: ``ideal``), or those spread per wheel by the
    robot file's ``realism`` tolerances, clipped at 3 sigma (``realistic``). The torque scale
    starts at 1 (fault injection changes it)."""
    m, rz, n = robot.motor_parameters, robot.realism, robot.n_wheels
    coulomb, viscous = robot.wheel_friction
    if not Preset(preset).realistic:
        return np.array([m.resistance, m.torque_constant, np.zeros(n), np.zeros(n),
                         np.ones(n)])
    rng = np.random.default_rng([int(seed), 0x5EED])

    def spread(sigma):  # multiplicative, clipped at 3 sigma
        return 1.0 + sigma * np.clip(rng.standard_normal(n), -3.0, 3.0)

    return np.array([
        m.resistance * spread(rz.spread_resistance),
        m.torque_constant * spread(rz.spread_torque_constant),
        coulomb * spread(rz.spread_friction),
        viscous * spread(rz.spread_friction),
        np.ones(n),
    ])


def built_robot(robot: Robot, preset: Preset | str, seed: int) -> Robot:
    """The robot the plant of ``seed`` is: the file's, with each wheel's radius, position,
    roller and axle directions drawn within the manufacturing tolerances (the file's
    ``realism`` table; the ``paper`` preset's :data:`PAPER_TOLERANCES`; none for ``ideal``),
    1 sigma, clipped at 3 sigma. The planner and the controller keep the file's robot: the
    difference is what a robot off the shelf is to its drawing."""
    preset = Preset(preset)
    if not preset.realistic:
        return robot
    rz = robot.realism
    tol = {k: getattr(rz, k) for k in PAPER_TOLERANCES}
    if preset is Preset.PAPER:
        tol = dict(PAPER_TOLERANCES)
    if not any(tol.values()):
        return robot
    rng = np.random.default_rng([int(seed), 0x6E0])  # its own stream: motor draws unchanged
    wheels = []
    for w in robot.wheels:
        z = np.clip(rng.standard_normal(5), -3.0, 3.0)
        toe = tol["spread_axle_angle"] * z[3]
        roller = toe + tol["spread_roller_angle"] * z[4]
        wheels.append(dataclasses.replace(
            w, radius=w.radius * (1.0 + tol["spread_wheel_radius"] * z[0]),
            position=(w.position[0] + tol["spread_wheel_position"] * z[1],
                      w.position[1] + tol["spread_wheel_position"] * z[2]),
            axis=tuple(to_world(toe, np.asarray(w.axis))),
            roller=tuple(to_world(roller, np.asarray(w.roller)))))
    return dataclasses.replace(robot, wheels=tuple(wheels))


class SpeedNoise:
    """The speed-measurement noise of the plant of ``seed`` [rad/s]: a function of the seed and
    the tick alone (drawn in blocks of ticks), so any stretch of ticks is reproducible."""

    def __init__(self, robot: Robot, preset: Preset | str, seed: int):
        self.n = robot.n_wheels
        self.seed = int(seed)
        self.sigma = robot.realism.speed_noise if Preset(preset).realistic else 0.0
        self._cache: dict[int, np.ndarray] = {}

    def __call__(self, tick: int, count: int) -> np.ndarray:
        """Noise for ticks ``tick .. tick+count-1``, shape (n, count)."""
        if self.sigma == 0.0:
            return np.zeros((self.n, count))
        cols = []
        k = tick
        while k < tick + count:
            block, offset = divmod(k, _NOISE_BLOCK)
            data = self._cache.get(block)
            if data is None:
                rng = np.random.default_rng([self.seed, 0xD1CE, block])
                data = self.sigma * rng.standard_normal((self.n, _NOISE_BLOCK))
                if len(self._cache) > 4:
                    self._cache.clear()
                self._cache[block] = data
            take = min(_NOISE_BLOCK - offset, tick + count - k)
            cols.append(data[:, offset:offset + take])
            k += take
        return cols[0] if len(cols) == 1 else np.hstack(cols)


def file_parameters(robot: Robot) -> np.ndarray:
    """Each wheel's (R, C_m, Coulomb, viscous, torque scale) as the robot file gives them,
    friction included, shape (5, n): the centre of the realistic preset's spread, and the
    MPC's model of the wheels (``mpc.wheel_loop``)."""
    m = robot.motor_parameters
    coulomb, viscous = robot.wheel_friction
    return np.array([m.resistance, m.torque_constant, coulomb, viscous,
                     np.ones(robot.n_wheels)])


def motor_parameters_of(robot: Robot, p) -> MotorParameters:
    """The motor parameters for parameter rows ``p`` (5, n; CasADi), per wheel: the back-EMF
    constant keeps the file's ratio to the torque constant when both spread."""
    m = robot.motor_parameters
    ratio = ca.DM(m.back_emf_constant / m.torque_constant)
    return MotorParameters(
        resistance=p[0, :].T, inductance=ca.DM(m.inductance), torque_constant=p[1, :].T,
        back_emf_constant=ratio * p[1, :].T, gear_ratio=m.gear_ratio,
        gear_efficiency=m.gear_efficiency, supply_voltage=m.supply_voltage,
    )


def wheel_rate(model: Model, robot: Robot, y, duty, p):
    """Continuous dynamics of ``y = (pose, xi, current, wheel_angle, charge)`` under each
    motor's ``duty`` held, for parameter rows ``p`` (CasADi): eq. 5 (``model``, the robot as
    built) driven by each wheel's motor torque less its gearbox friction. The plant's
    physics, and the MPC's model of the wheels (``mpc.wheel_loop``)."""
    n = robot.n_wheels
    pose, xi, current = y[0:3], y[3:6], y[6:6 + n]
    mp = motor_parameters_of(robot, p)
    psi_dot = model.wheel_speeds(xi)
    friction = friction_torque(psi_dot, p[2, :].T, p[3, :].T, robot.realism.friction_smoothing,
                               CASADI)
    tau = p[4, :].T * motor_torque(mp, current) - friction
    return ca.vertcat(
        model.pose_rate(pose, xi),
        model.dynamics(xi, tau),
        current_rate(mp, duty, current, psi_dot),
        psi_dot,
        current,
    )


class Plant:
    """The simulated robot: model, motors, PIDs, for one robot and preset.

    Parameters
    ----------
    robot : the robot description
    preset : ``"ideal"`` or ``"realistic"``
    seed : draws the per-wheel parameter spread and the measurement noise
    substeps : RK4 steps per PID tick
    """

    def __init__(self, robot: Robot, preset: Preset | str = Preset.REALISTIC, seed: int = 0,
                 substeps: int = 5):
        try:
            self.preset = Preset(preset)
        except ValueError:
            raise ValueError(f"preset must be 'ideal', 'realistic' or 'paper', got {preset!r}") \
                from None
        if not (isinstance(substeps, int) and substeps >= 1):
            raise ValueError(f"substeps must be a positive integer, got {substeps!r}")
        self.robot = robot
        self.seed = int(seed)
        self.substeps = substeps
        self.n = robot.n_wheels
        #: the robot as built (its geometry within the tolerances): what the physics uses
        self.built = built_robot(robot, self.preset, self.seed)
        self.model = model_for(self.built)
        self.period = robot.pid.period
        self.layout = _layout(self.n)
        self.size = 6 + 10 * self.n
        self.params = draw_parameters(robot, self.preset, self.seed)
        self.tick_function, compiled = self._tick()
        self._speed_noise = SpeedNoise(robot, self.preset, self.seed)
        self._bind(compiled)

    # ------------------------------------------------------------------ construction

    @property
    def realistic(self) -> bool:
        """Whether the preset has the real robot's imperfections (friction, noise, encoder,
        spread)."""
        return self.preset.realistic

    def set_torque_scale(self, scale) -> None:
        """Fault injection: scale each motor's torque (1 = healthy, 0.8 = a 20 % loss). Takes
        effect on the next step; the back-EMF is unchanged (a weakened gearbox, not motor)."""
        scale = np.asarray(scale, dtype=float).reshape(-1)
        if scale.shape != (self.n,) or not np.all(np.isfinite(scale)) or np.any(scale < 0):
            raise ValueError(f"torque scale must be {self.n} non-negative numbers")
        with self._lock:
            self.params[4] = scale
            self._p[:] = np.asfortranarray(self.params).ravel(order="F")

    def motor_parameters(self, p) -> MotorParameters:
        """The motor parameters for parameter rows ``p`` (CasADi), per wheel."""
        return motor_parameters_of(self.robot, p)

    def rate(self, y, duty, p):
        """Continuous dynamics of (pose, xi, current, wheel_angle, charge) with duty held
        (CasADi)."""
        return wheel_rate(self.model, self.robot, y, duty, p)

    def _tick(self) -> tuple[ca.Function, ca.Function]:
        """The PID tick (symbolic, and compiled), built once per robot as built, preset kind
        and substeps in this process: the seed enters only as parameters and noise, so the
        plants of one robot share it (a sweep over seeds builds it once)."""
        key = (self.robot, self.built, self.realistic, self.substeps)
        with SYMBOLIC_LOCK:
            cached = _TICKS.get(key)
            if cached is None:
                tick = self._build_tick()
                cached = _TICKS[key] = (tick, compile_function(tick))
                while len(_TICKS) > _TICKS_KEPT:
                    del _TICKS[next(iter(_TICKS))]
        return cached

    def _build_tick(self) -> ca.Function:
        n, L = self.n, self.layout
        z = ca.SX.sym("z", self.size)
        setpoint = ca.SX.sym("setpoint", n)  # rad/s
        noise = ca.SX.sym("noise", n)  # rad/s
        p = ca.SX.sym("p", 5, n)
        pid = self.robot.pid
        angle = z[L["wheel_angle"]]
        if self.realistic:
            step = 2.0 * math.pi / self.robot.encoder.counts_per_rev
            reading = ca.floor(angle / step) * step
        else:
            reading = angle
        measured = (reading - z[L["reading"]]) / self.period + noise
        out = pid_update(pid.kp, pid.ki, pid.kd, float(pid.pwm_max), z[L["integral"]],
                         z[L["prev_error"]], setpoint * RPM_PER_RAD_S,
                         measured * RPM_PER_RAD_S, CASADI)
        applied = z[L["pending_duty"]] if pid.delay_ticks else out.duty
        y = z[0:6 + 3 * n]
        y = rk4(self.rate, y, self.period, applied, p, steps=self.substeps)
        z_next = ca.vertcat(y, reading, out.integral, out.error, out.duty, applied, measured,
                            out.saturated)
        return ca.Function("tick", [z, setpoint, noise, p], [z_next],
                           ["z", "setpoint", "noise", "p"], ["z_next"])

    def _bind(self, f: ca.Function) -> None:
        """Fixed argument and result arrays bound to ``f``'s buffer: a tick is one native call."""
        self._z = np.zeros(self.size)
        self._setpoint = np.zeros(self.n)
        self._noise = np.zeros(self.n)
        self._p = np.asfortranarray(self.params).ravel(order="F").copy()
        self._z_next = np.zeros(self.size)
        self._buffer, self._evaluate = bind_buffers(
            f, (self._z, self._setpoint, self._noise, self._p), (self._z_next,))
        self._lock = threading.Lock()

    def _run(self, state: PlantState, setpoints, count: int, record: bool):
        sp = np.asarray(setpoints, dtype=float).reshape(-1)
        if sp.shape != (self.n,):
            raise ValueError(f"setpoints must have {self.n} entries, got {sp.size}")
        if not np.all(np.isfinite(sp)):
            raise ValueError("setpoints must be finite")
        if state.x.shape != (self.size,):
            raise ValueError(f"state does not belong to this plant ({state.x.size} != {self.size})")
        noise = self.noise(state.tick, count)
        rows = np.empty((count, self.size)) if record else None
        with self._lock:
            self._z[:] = state.x
            self._setpoint[:] = sp
            for k in range(count):
                self._noise[:] = noise[:, k]
                self._evaluate()
                self._z[:] = self._z_next
                if rows is not None:
                    rows[k] = self._z_next
            x = self._z_next.copy()
        return PlantState(state.t + count * self.period, state.tick + count, x), rows

    # ------------------------------------------------------------------ stepping

    def initial_state(self, pose=(0.0, 0.0, 0.0), velocity=(0.0, 0.0, 0.0)) -> PlantState:
        """At rest (or moving with ``velocity``, wheels rolling accordingly), PIDs reset."""
        x = np.zeros(self.size)
        x[self.layout["pose"]] = _finite_vector(pose, 3, "pose")
        xi = _finite_vector(velocity, 3, "velocity")
        x[self.layout["velocity"]] = xi
        return PlantState(0.0, 0, x)

    def noise(self, tick: int, count: int) -> np.ndarray:
        """Speed-measurement noise for ticks ``tick .. tick+count-1``, shape (n, count) [rad/s]."""
        return self._speed_noise(tick, count)

    def ticks_for(self, dt: float) -> int:
        """Number of PID ticks in ``dt`` seconds; ``dt`` must be a positive multiple of the
        PID period."""
        if not (isinstance(dt, (int, float)) and math.isfinite(dt) and dt > 0):
            raise ValueError(f"dt must be a positive finite number of seconds, got {dt!r}")
        count = round(dt / self.period)
        if count < 1 or abs(count * self.period - dt) > 1e-9 * max(1.0, dt):
            raise ValueError(
                f"dt = {dt} s is not a multiple of the PID period {self.period} s"
            )
        return count

    def step(self, state: PlantState, setpoints, dt: float) -> PlantState:
        """Advance ``dt`` seconds with the wheel-speed setpoints held.

        Parameters
        ----------
        state : the state at ``state.t``
        setpoints : array_like, shape (n,): wheel speeds [rad/s]
        dt : s, a positive multiple of the PID period (5 ms for the paper's robot)
        """
        return self._run(state, setpoints, self.ticks_for(dt), record=False)[0]

    def trajectory(self, state: PlantState, setpoints, dt: float):
        """Like :meth:`step`, also returning the state vector after every tick.

        Returns
        -------
        state : PlantState at ``state.t + dt``
        rows : ndarray, shape (ticks, size); slice columns with :attr:`layout`
        """
        return self._run(state, setpoints, self.ticks_for(dt), record=True)

    @staticmethod
    def mean_current(before: PlantState, after: PlantState) -> np.ndarray:
        """Each wheel's mean armature current [A] from ``before`` to ``after`` (what a
        firmware averaging its current readings over a State period reports); the current
        at ``after`` when no time passed."""
        span = after.t - before.t
        if span <= 0:
            return after.current.copy()
        return (after.charge - before.charge) / span

    def kinetic_energy(self, state: PlantState) -> float:
        """Kinetic energy of the robot (body, wheels, rotors) [J]."""
        return float(self.model.kinetic_energy_fn(state.velocity))


class Simulator:
    """A plant with its state and a clock: the simulated robot as a process would run it."""

    def __init__(self, plant: Plant, state: PlantState | None = None):
        self.plant = plant
        self.state = state if state is not None else plant.initial_state()

    @property
    def t(self) -> float:
        """s, the simulated clock."""
        return self.state.t

    def advance(self, setpoints, dt: float) -> PlantState:
        """Hold ``setpoints`` (rad/s, shape (n,)) for ``dt`` seconds."""
        self.state = self.plant.step(self.state, setpoints, dt)
        return self.state

    def reset(self, pose=(0.0, 0.0, 0.0)) -> PlantState:
        """Back to rest at ``pose``, PIDs reset, the clock at 0."""
        self.state = self.plant.initial_state(pose)
        return self.state


def _finite_vector(value, size: int, name: str) -> np.ndarray:
    a = np.asarray(value, dtype=float).reshape(-1)
    if a.shape != (size,) or not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be {size} finite numbers, got {value!r}")
    return a
