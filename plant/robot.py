"""Robot description: geometry, masses, motor, PID and limits of an omniwheel robot.

A robot is a frozen tree of dataclasses loaded from one TOML file. Every field carries its
unit in its docstring comment; loading checks every field and names the offending one
(``wheels[2].radius: must be positive, got -0.1``).

The model is the general one of Kilin et al. (2017), eq. 3 and 5: any number of wheels, each
with its position ``r_i``, axle direction ``n_i``, roller-axis direction ``alpha_i`` and radius
``h_i``, all in the body frame ``O e1 e2``. See ``docs/robot-file.md`` for the file format and
the convention that makes the default robot reproduce the paper's eq. 6.
"""

from __future__ import annotations

import dataclasses
import enum
import math
import sys
import types
import typing
from dataclasses import dataclass, field
from functools import cached_property
from importlib import resources
from pathlib import Path

import numpy as np
from omniwheel.plant.array_ops import read_only
from omniwheel.plant.errors import OmniwheelError

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - exercised on Python 3.10 only
    import tomli as tomllib

__all__ = [
    "Body",
    "Drive",
    "Encoder",
    "Limits",
    "Motor",
    "Pid",
    "Realism",
    "Robot",
    "RobotFileError",
    "Wheel",
    "DEFAULT_ROBOT",
    "PAPER_TOLERANCES",
    "Preset",
    "load_robot",
    "robot_from_dict",
    "robot_to_toml",
]

#: Name of the robot file shipped with the package: the prototype of the paper.
DEFAULT_ROBOT = "kilin2017"

_PARALLEL_TOL = 1e-9
_RANK_TOL = 1e-9


class Preset(str, enum.Enum):
    """How real a simulated robot is. ``ideal``: the paper's model as written.
    ``realistic``: plus gearbox friction, a per-wheel spread of motor parameters, encoder
    quantisation and speed noise, and the manufacturing tolerances the robot file gives
    (its ``realism`` table). ``paper``: realistic with the tolerances of
    :data:`PAPER_TOLERANCES` in place of the file's geometric ones (a robot built like the
    paper's: its open-loop drift has the paper's magnitude, docs/plant.md)."""

    IDEAL = "ideal"
    REALISTIC = "realistic"
    PAPER = "paper"

    def __str__(self) -> str:
        return self.value

    @property
    def realistic(self) -> bool:
        """Imperfections on (friction, spreads, quantisation, noise)."""
        return self is not Preset.IDEAL


#: The ``paper`` preset's manufacturing tolerances (1 sigma, clipped at 3 sigma, drawn per
#: wheel and seed). Chosen, not measured: plausible for cast Mecanum wheels on a hand-built
#: frame (docs/plant.md says where each comes from), and together they give the 13 open-loop
#: lines of the paper a worst heading drift of the paper's magnitude (8 degrees).
PAPER_TOLERANCES = {
    "spread_wheel_radius": 0.01,  # relative: 0.5 mm on 47.5 mm, roller wear and load
    "spread_wheel_position": 0.001,  # m, each coordinate: drilled mounting holes
    "spread_roller_angle": math.radians(1.0),  # rad: the rollers' axes in a cast hub
    "spread_axle_angle": math.radians(0.5),  # rad: a motor bracket's toe
}


class RobotFileError(OmniwheelError, ValueError):
    """A robot description is invalid. ``field`` names the offending entry (dotted path)."""

    def __init__(self, field: str, message: str):
        self.field = field
        self.reason = message
        super().__init__(f"{field}: {message}" if field else message)


# ----------------------------------------------------------------------------- checks


def _positive(value: float) -> str | None:
    return None if value > 0 else f"must be positive, got {value!r}"


def _non_negative(value: float) -> str | None:
    return None if value >= 0 else f"must be non-negative, got {value!r}"


def _fraction(value: float) -> str | None:
    return None if 0 < value <= 1 else f"must be in (0, 1], got {value!r}"


def _nonzero_vector(value: tuple[float, ...]) -> str | None:
    return None if math.hypot(*value) > 0 else "must be a non-zero vector"


def _spec(check=None, unit: str = "") -> dict:
    return {"check": check, "unit": unit}


# ----------------------------------------------------------------------------- dataclasses


@dataclass(frozen=True)
class Drive:
    """One wheel's own motor and gearbox values where they differ from the shared ``[motor]``
    and ``[realism]`` tables (motors and gearboxes differ from one another; ``omniwheel
    identify --out`` writes what it fits per wheel here). A field left out is the shared one;
    ``back_emf_constant`` left out keeps the shared ``C_e / C_m`` ratio to this wheel's
    torque constant (C_e = C_m in SI)."""

    resistance: float | None = field(default=None, metadata=_spec(_positive, "Ohm"))
    torque_constant: float | None = field(default=None, metadata=_spec(_positive, "N m/A"))
    back_emf_constant: float | None = field(default=None, metadata=_spec(_positive, "V s/rad"))
    rotor_inertia: float | None = field(default=None, metadata=_spec(_non_negative, "kg m^2"))
    friction_coulomb: float | None = field(default=None, metadata=_spec(_non_negative, "N m"))
    friction_viscous: float | None = field(default=None,
                                           metadata=_spec(_non_negative, "N m s/rad"))

    def own(self, name: str, shared: float) -> float:
        """This wheel's ``name`` where it sets it, else ``shared``."""
        value = getattr(self, name)
        return shared if value is None else value

    def given(self) -> dict[str, float]:
        """The fields this wheel sets, by name."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)
                if getattr(self, f.name) is not None}


@dataclass(frozen=True)
class Wheel:
    """One omniwheel, all vectors in the body frame.

    ``axis`` and ``roller`` are directions: they are normalised on construction, and the sign
    of ``roller`` is chosen so that ``s = (alpha, tau) > 0`` as the paper assumes.
    """

    name: str
    position: tuple[float, float] = field(metadata=_spec(unit="m"))  # r_i
    axis: tuple[float, float] = field(metadata=_spec(_nonzero_vector))  # n_i
    roller: tuple[float, float] = field(metadata=_spec(_nonzero_vector))  # alpha_i
    radius: float = field(metadata=_spec(_positive, "m"))  # h_i
    mass: float = field(metadata=_spec(_positive, "kg"))  # m_i
    axial_inertia: float = field(metadata=_spec(_positive, "kg m^2"))  # I_i, wheel alone
    diametral_inertia: float = field(metadata=_spec(_non_negative, "kg m^2"))  # I~_i
    drive: Drive = field(default_factory=Drive)  # this wheel's own motor and friction values

    def __post_init__(self):
        n = np.asarray(self.axis, dtype=float)
        n = n / np.linalg.norm(n)
        a = np.asarray(self.roller, dtype=float)
        a = a / np.linalg.norm(a)
        tau = np.array([n[1], -n[0]])  # tau = -J n, so that tau x n points up (paper, fig. 1)
        s = float(a @ tau)
        if abs(s) < _PARALLEL_TOL:
            raise RobotFileError(
                "roller",
                "roller axis is along the wheel axle (s = sin(delta) = 0): the wheel cannot drive",
            )
        if s < 0:
            a = -a
        object.__setattr__(self, "axis", (float(n[0]), float(n[1])))
        object.__setattr__(self, "roller", (float(a[0]), float(a[1])))

    @property
    def tangent(self) -> np.ndarray:
        """tau_i, shape (2,): unit tangent of the wheel plane, tau x n pointing up."""
        return np.array([self.axis[1], -self.axis[0]])

    @property
    def s(self) -> float:
        """s_i = (alpha_i, tau_i) = sin(delta_i) > 0, dimensionless."""
        return float(np.dot(self.roller, self.tangent))


@dataclass(frozen=True)
class Body:
    """The platform without its wheels (paper: the framework)."""

    mass: float = field(metadata=_spec(_positive, "kg"))  # m_0
    inertia: float = field(metadata=_spec(_positive, "kg m^2"))  # I_0 about O
    footprint_radius: float = field(metadata=_spec(_positive, "m"))  # for obstacle clearance
    com: tuple[float, float] = field(default=(0.0, 0.0), metadata=_spec(unit="m"))  # R_oc


@dataclass(frozen=True)
class Motor:
    """DC motor with gearbox (paper, Table 1). Shared by every wheel, but for what a wheel's
    own :class:`Drive` sets."""

    supply_voltage: float = field(metadata=_spec(_positive, "V"))
    resistance: float = field(metadata=_spec(_positive, "Ohm"))
    inductance: float = field(metadata=_spec(_positive, "H"))
    torque_constant: float = field(metadata=_spec(_positive, "N m/A"))  # C_m
    back_emf_constant: float = field(metadata=_spec(_positive, "V s/rad"))  # C_e
    rotor_inertia: float = field(metadata=_spec(_non_negative, "kg m^2"))  # at the motor shaft
    gear_ratio: float = field(metadata=_spec(_positive))  # motor turns per wheel turn
    gear_efficiency: float = field(metadata=_spec(_fraction))

    def reflected_rotor_inertia(self, rotor_inertia=None):
        """Rotor inertia seen at the wheel axle, J i^2 [kg m^2]; of ``rotor_inertia`` (a
        number or a symbol: identification) in place of this motor's where given."""
        rotor = self.rotor_inertia if rotor_inertia is None else rotor_inertia
        return rotor * self.gear_ratio**2


@dataclass(frozen=True)
class Pid:
    """Per-wheel speed PID of the paper: setpoint and measurement in r/min, output PWM counts.

    Discrete position form with gains per sample, run every ``1 / rate`` seconds::

        e_k = r_k - y_k                                [r/min]
        u_k = kp e_k + ki S_k + kd (e_k - e_{k-1})     [PWM counts], S_k = sum of e_j
        duty = clip(u_k, -pwm_max, pwm_max) / pwm_max  (applied ``delay_ticks`` later)

    with clamping anti-windup: S is not advanced while the output is saturated and the error
    drives it further into saturation.
    """

    kp: float = field(metadata=_spec(_non_negative, "counts per r/min"))
    ki: float = field(metadata=_spec(_non_negative, "counts per r/min per sample"))
    kd: float = field(metadata=_spec(_non_negative, "counts per r/min change per sample"))
    rate: float = field(default=200.0, metadata=_spec(_positive, "Hz"))
    pwm_max: int = field(default=255, metadata=_spec(_positive, "counts"))
    delay_ticks: int = field(default=1, metadata=_spec(_non_negative, "ticks"))

    def __post_init__(self):
        if self.delay_ticks > 1:
            raise RobotFileError("delay_ticks", f"must be 0 or 1, got {self.delay_ticks}")

    @property
    def period(self) -> float:
        """Control period [s]."""
        return 1.0 / self.rate


@dataclass(frozen=True)
class Encoder:
    """Wheel encoder. Quantisation applies in the realistic preset only."""

    counts_per_rev: int = field(metadata=_spec(_positive, "counts per wheel revolution"))


@dataclass(frozen=True)
class Limits:
    """Operating limits. ``wheel_torque`` defaults to the motor's stall torque at the wheel."""

    wheel_speed: float = field(metadata=_spec(_positive, "rad/s"))
    wheel_torque: float | None = field(default=None, metadata=_spec(_positive, "N m"))
    body_speed: float | None = field(default=None, metadata=_spec(_positive, "m/s"))
    body_acceleration: float | None = field(default=None, metadata=_spec(_positive, "m/s^2"))
    setpoint_ttl: float = field(default=0.5, metadata=_spec(_positive, "s: longest hold of one "
                                                                         "setpoint (ttl clamp)"))
    clock_skew: float = field(default=0.25, metadata=_spec(_positive, "s: largest accepted "
                                                                        "setpoint stamp skew"))


@dataclass(frozen=True)
class Realism:
    """Imperfections switched on by the simulator's ``realistic`` preset (defaults documented
    in docs/plant.md). Friction acts in each gearbox, on the wheel axle."""

    friction_coulomb: float = field(default=0.045, metadata=_spec(_non_negative, "N m"))
    friction_viscous: float = field(default=0.00125, metadata=_spec(_non_negative, "N m s/rad"))
    friction_smoothing: float = field(default=0.1, metadata=_spec(_positive, "rad/s"))
    spread_resistance: float = field(default=0.05, metadata=_spec(_non_negative, "relative"))
    spread_torque_constant: float = field(default=0.03, metadata=_spec(_non_negative, "relative"))
    spread_friction: float = field(default=0.2, metadata=_spec(_non_negative, "relative"))
    # manufacturing tolerances of the geometry, 1 sigma per wheel (0: exact, the default)
    spread_wheel_radius: float = field(default=0.0, metadata=_spec(_non_negative, "relative"))
    spread_wheel_position: float = field(default=0.0, metadata=_spec(_non_negative, "m"))
    spread_roller_angle: float = field(default=0.0, metadata=_spec(_non_negative, "rad"))
    spread_axle_angle: float = field(default=0.0, metadata=_spec(_non_negative, "rad"))
    speed_noise: float = field(default=0.05, metadata=_spec(_non_negative, "rad/s"))


@dataclass(frozen=True)
class Robot:
    """A whole omniwheel robot."""

    name: str
    body: Body
    wheels: tuple[Wheel, ...]
    motor: Motor
    pid: Pid
    encoder: Encoder
    limits: Limits
    realism: Realism = field(default_factory=Realism)

    def __post_init__(self):
        if len(self.wheels) == 0:
            raise RobotFileError("wheels", "at least one wheel is required")
        rollers = np.array([w.roller for w in self.wheels])
        if np.linalg.matrix_rank(rollers, tol=_PARALLEL_TOL) < 2:
            raise RobotFileError(
                "wheels[*].roller",
                "all roller axes alpha_i are parallel: Gamma is degenerate and the robot cannot "
                "move in every direction",
            )
        sv = np.linalg.svd(self.kinematic_matrix, compute_uv=False)
        if sv.size < 3 or sv[-1] < _RANK_TOL * sv[0]:
            raise RobotFileError(
                "wheels",
                "no yaw authority: the wheel speeds cannot set omega independently of v "
                "(the kinematic matrix has rank < 3)",
            )
        coulomb, _ = self.wheel_friction
        for k, w in enumerate(self.wheels):
            if coulomb[k] >= self.stall_wheel_torques[k]:
                where = (f"wheels[{k}].drive.friction_coulomb"
                         if w.drive.friction_coulomb is not None else "realism.friction_coulomb")
                raise RobotFileError(where, f"{coulomb[k]:g} N m is not below wheel {w.name!r}'s "
                                            f"stall torque ({self.stall_wheel_torques[k]:.4g} "
                                            "N m): the wheel could not turn")
        stall = self.stall_wheel_torque
        if self.limits.wheel_torque is not None and self.limits.wheel_torque > stall:
            weakest = self.wheels[int(np.argmin(self.stall_wheel_torques))].name
            which = "the motor's" if self.uniform_drives else f"wheel {weakest!r}'s"
            raise RobotFileError(
                "limits.wheel_torque",
                f"{self.limits.wheel_torque} N m exceeds {which} stall torque at the wheel "
                f"({stall:.4g} N m)",
            )

    @property
    def n_wheels(self) -> int:
        """The number of wheels."""
        return len(self.wheels)

    @cached_property
    def kinematic_matrix(self) -> np.ndarray:
        """K, shape (n, 3): wheel speeds [rad/s] = K @ (v1 [m/s], v2 [m/s], omega [rad/s])."""
        from omniwheel.plant.model import (
            kinematic_matrix,  # model depends on this module, not vice versa
        )

        return kinematic_matrix(self)

    @property
    def uniform_drives(self) -> bool:
        """Whether every wheel has the shared motor and friction (no wheel's ``drive`` sets
        anything)."""
        return not any(w.drive.given() for w in self.wheels)

    @cached_property
    def motor_parameters(self):
        """Each wheel's motor (:class:`plant.motor.MotorParameters`, arrays of shape (n,)):
        the shared ``[motor]`` with what each wheel's ``drive`` sets."""
        from omniwheel.plant.motor import MotorParameters

        return MotorParameters.of_robot(self)

    @cached_property
    def wheel_friction(self) -> tuple[np.ndarray, np.ndarray]:
        """Each wheel's gearbox friction at the axle: Coulomb [N m] and viscous [N m s/rad],
        shape (n,) each: the ``[realism]`` values with what each wheel's ``drive`` sets."""
        rz = self.realism

        def per_wheel(name: str) -> np.ndarray:
            return read_only(np.array([w.drive.own(name, getattr(rz, name))
                                       for w in self.wheels]))

        return per_wheel("friction_coulomb"), per_wheel("friction_viscous")

    @cached_property
    def rotor_inertias(self) -> np.ndarray:
        """Each wheel's rotor inertia at its motor shaft [kg m^2], shape (n,)."""
        return read_only(np.array([w.drive.own("rotor_inertia", self.motor.rotor_inertia)
                                   for w in self.wheels]))

    @cached_property
    def stall_wheel_torques(self) -> np.ndarray:
        """Each wheel's torque at the supply voltage and zero speed [N m], shape (n,)."""
        from omniwheel.plant.motor import stall_wheel_torque

        return read_only(np.asarray(stall_wheel_torque(self.motor_parameters), float))

    @property
    def stall_wheel_torque(self) -> float:
        """The weakest wheel's stall torque [N m] (every wheel's, for one shared motor)."""
        return float(np.min(self.stall_wheel_torques))

    @cached_property
    def no_load_wheel_speed(self) -> float:
        """The slowest wheel's speed at the supply voltage with no load and no friction
        [rad/s]."""
        from omniwheel.plant.motor import no_load_wheel_speed

        return float(np.min(no_load_wheel_speed(self.motor_parameters)))

    @property
    def wheel_torque_limit(self) -> float:
        """Largest wheel torque magnitude allowed [N m]: limits.wheel_torque or the weakest
        wheel's stall torque."""
        if self.limits.wheel_torque is not None:
            return self.limits.wheel_torque
        return self.stall_wheel_torque

    @property
    def wheel_inertias(self) -> np.ndarray:
        """I_i of eq. 5, shape (n,): wheel plus reflected rotor, about the axle [kg m^2]."""
        return np.array([w.axial_inertia + self.motor.reflected_rotor_inertia(rotor)
                         for w, rotor in zip(self.wheels, self.rotor_inertias)])

    @property
    def total_mass(self) -> float:
        """m = m_0 + sum m_i [kg]."""
        return self.body.mass + sum(w.mass for w in self.wheels)


# ----------------------------------------------------------------------------- loading


def load_robot(path: str | Path | None = None) -> Robot:
    """Load and validate a robot description file.

    Parameters
    ----------
    path : str or Path, optional
        TOML file. ``None`` loads the package's default robot (the paper's prototype).

    Raises
    ------
    RobotFileError
        With ``field`` naming the offending entry.
    """
    if path is None:
        text = resources.files("omniwheel.plant.robots").joinpath(f"{DEFAULT_ROBOT}.toml").read_text()
        source = f"<default robot {DEFAULT_ROBOT}>"
    else:
        p = Path(path)
        try:
            text = p.read_text()
        except FileNotFoundError:
            raise RobotFileError("", f"robot file not found: {p}") from None
        except (OSError, UnicodeDecodeError) as exc:
            raise RobotFileError("", f"cannot read robot file {p}: {exc}") from None
        source = str(p)
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise RobotFileError("", f"{source}: not valid TOML: {exc}") from None
    return robot_from_dict(data)


def robot_from_dict(data: dict) -> Robot:
    """Build a :class:`Robot` from the parsed TOML tables, validating every field."""
    return _build(Robot, data, "")


def robot_to_toml(robot: Robot, comment: str = "") -> str:
    """The robot as a robot file (TOML) that :func:`load_robot` reads back to an equal
    robot; ``comment`` lines go on top. Units are those of docs/robot-file.md."""

    def value(v) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
        if isinstance(v, (tuple, list)):
            return "[" + ", ".join(value(x) for x in v) + "]"
        if isinstance(v, float):
            return repr(v)
        return str(v)

    def table(obj) -> list[str]:
        lines = []
        for f in dataclasses.fields(obj):
            v = getattr(obj, f.name)
            if v is not None and not dataclasses.is_dataclass(v):  # sub-tables: their own
                unit = f.metadata.get("unit")
                lines.append(f"{f.name} = {value(v)}" + (f"  # [{unit}]" if unit else ""))
        return lines

    out = [f"# {line}" if line else "#" for line in comment.splitlines()]
    out += [f"name = {value(robot.name)}", ""]
    for section in ("body",):
        out += [f"[{section}]", *table(getattr(robot, section)), ""]
    for wheel in robot.wheels:
        out += ["[[wheels]]", *table(wheel), ""]
        if wheel.drive.given():
            out += ["[wheels.drive]", *table(wheel.drive), ""]
    for section in ("motor", "pid", "encoder", "limits", "realism"):
        out += [f"[{section}]", *table(getattr(robot, section)), ""]
    return "\n".join(out)


def _join(path: str, name: str) -> str:
    return f"{path}.{name}" if path else name


def _build(cls, table, path: str):
    if not isinstance(table, dict):
        raise RobotFileError(path, f"must be a table, got {type(table).__name__}")
    hints = typing.get_type_hints(cls)
    known = {f.name: f for f in dataclasses.fields(cls)}
    for key in table:
        if key not in known:
            raise RobotFileError(
                _join(path, key), f"unknown field (expected one of: {', '.join(known)})"
            )
    kwargs = {}
    for name, f in known.items():
        where = _join(path, name)
        if name not in table:
            if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                raise RobotFileError(where, "missing required field")
            continue
        value = _convert(hints[name], table[name], where)
        check = f.metadata.get("check")
        if check is not None and value is not None:
            problem = check(value)
            if problem:
                raise RobotFileError(where, problem)
        kwargs[name] = value
    try:
        return cls(**kwargs)
    except RobotFileError as exc:  # raised by __post_init__, relative to this table
        raise RobotFileError(_join(path, exc.field), exc.reason) from None


def _convert(hint, value, where: str):
    origin = typing.get_origin(hint)
    args = typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        inner = [a for a in args if a is not type(None)]
        return _convert(inner[0], value, where)
    if dataclasses.is_dataclass(hint):
        return _build(hint, value, where)
    if origin is tuple:
        if not isinstance(value, list):
            raise RobotFileError(where, f"must be an array, got {type(value).__name__}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(args[0], v, f"{where}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise RobotFileError(where, f"must have {len(args)} entries, got {len(value)}")
        return tuple(_convert(a, v, f"{where}[{i}]") for i, (a, v) in enumerate(zip(args, value)))
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise RobotFileError(where, f"must be a number, got {type(value).__name__}")
        if not math.isfinite(value):
            raise RobotFileError(where, f"must be finite, got {value}")
        return float(value)
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise RobotFileError(where, f"must be an integer, got {type(value).__name__}")
        return value
    if hint is str:
        if not isinstance(value, str):
            raise RobotFileError(where, f"must be a string, got {type(value).__name__}")
        return value
    raise TypeError(f"unsupported field type {hint!r} at {where}")  # programming error
