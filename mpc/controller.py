"""A linear time-varying MPC on OSQP that sends wheel-speed setpoints to the wheel PIDs.

Each tick (50 Hz by default), from the measured pose and body velocity:

1. **linearise**: the prediction model (``mpc.prediction``) and its Jacobians along the
   reference over the horizon, one call of a compiled, mapped CasADi function;
2. **update**: the QP's vectors and the changed matrix values (the dynamics blocks and the
   terminal cost), in the fixed sparsity pattern built once at construction;
3. **solve**: OSQP, warm-started from the previous solution shifted by one period;
4. **gate**: a setpoint goes out only from a solved (or "solved inaccurate") solution whose
   values are finite and inside the limits. Otherwise the shifted previous solution is
   followed for at most ``fallback_s`` (0.25 s), then the plan's own feedforward for at most
   ``feedforward_s`` (0.5 s), then the wheels are brought to rest at the torque-limited rate;
   the tick says why. A failure before the run's first solution brings them to rest at once.

Decision variables: the deviations of the states ``dx_1..dx_N`` and of the setpoints
``dr_0..dr_N-1`` from the reference and its feedforward. The setpoint feedforward is the
model inverse of the reference (``WheelResponse.feedforward``), so the PID lag is compensated
before feedback sees an error.

Cost: ``sum dx' Q dx + dr' R dr + w |N r|^2`` with ``N`` the projection onto setpoints that no
body motion explains (the wheels would only fight), and the terminal cost from the discrete
Riccati equation of the linearisation at the horizon's end. Constraints: the setpoints inside
the wheel speed limit and their change per period inside the rate limit (from the torque
envelope). Both act on the decision variables only, and the rate constraint starts from the
last sent setpoint clamped into the limits, so the QP is always feasible: no state
constraints, no softening needed.
"""

from __future__ import annotations

import contextlib
import enum
import math
import time
from dataclasses import dataclass, field

import numpy as np
import osqp
import scipy.linalg
import scipy.sparse as sp

from omniwheel.plant.compiled import bind_buffers
from omniwheel.plant.model import model_for
from omniwheel.plant.robot import Robot
from omniwheel.plant.watchdog import Setpoint
from omniwheel.mpc.loop_tick import LoopTick
from omniwheel.mpc.tick_function import TickAssembly
from omniwheel.mpc.wheel_response import WheelResponse, identify_wheel_response
from omniwheel.mpc.prediction import NX, PredictionModel
from omniwheel.mpc.qp import EnvelopeRows, QpLayout
from omniwheel.mpc.reference import Reference
from omniwheel.planner.trajectory import Trajectory
from omniwheel.plant.angles import wrap_angle

__all__ = ["SEQUENCE_ROWS", "SINGLE_TTL", "START_PREVIEW", "TAIL_DECELERATION", "Mpc",
           "MpcSettings", "MpcTick",
           "TickMode"]

SINGLE_TTL = 0.1  # s, of a setpoint without a sequence (fallback modes, rest)
SEQUENCE_ROWS = 14  # future rows per setpoint: 0.3 s at the MPC's period
TERMINAL_EVERY = 5  # periods between the precomputed terminal costs (0.1 s at 50 Hz)
#: a plan that ends moving is tracked on to rest: its speed comes down so that the fastest
#: wheel slows, at the steepest, at this share of the stop deceleration (:meth:`Mpc.rest_tail`)
TAIL_DECELERATION = 0.5
REST_SPEED = 1e-3  # rad/s: a plan whose wheels end slower than this ends at rest
#: periods a run's MPC ticks before its plan starts: a setpoint reaches the wheels some ms
#: after the state it answers, and a time-optimal plan accelerates at its first instant, so
#: the first setpoints go out before it (measured in-process, the time-optimal pose on seeds
#: 0-2 with a 10 ms delay: max heading 0.34-0.53 deg, all in the first 0.1 s, without;
#: 0.17-0.27 deg with one period)
START_PREVIEW = 1
_ACCEPTED = {osqp.SolverStatus.OSQP_SOLVED, osqp.SolverStatus.OSQP_SOLVED_INACCURATE}
#: what the MPC predicts with (``MpcSettings.model``)
MODELS = ("wheel_loop", "response")


@dataclass(frozen=True)
class MpcSettings:
    """Tuning. Weights are per unit squared of the deviation from the reference.

    horizon : periods; dt : s (a multiple of the PID period)
    position_weight [1/m^2], heading_weight [1/rad^2], velocity_weight [1/(m/s)^2]
    setpoint_weight [1/(rad/s)^2] on the deviation from the feedforward
    consistency_weight [1/(rad/s)^2] on setpoints no body motion explains
    rate_limit : rad/s per period on the setpoints in the QP; None: none (the PIDs and
        motors limit the wheels' acceleration themselves; measured: a rate constraint from the
        torque envelope cost time-optimal plans 3x their RMS error, docs/mpc.md)
    speed_fraction : share of the robot's wheel speed limit the setpoints may use: strictly
        inside the plant's clamp (1) and strictly outside the planner's share
    fallback_s : how long the shifted previous solution may be followed
    feedforward_s : how long after that the plan's feedforward alone may be followed (only
        in a run that has had a solution: a failure on the first tick brings the wheels to
        rest)
    observer_gain : share of each one-period velocity prediction error added to the
        disturbance estimate (0: no offset-free action)
    max_disturbance : bound on the estimate [m/s, m/s, rad/s]
    model : what the MPC predicts with. ``"wheel_loop"`` (default): it plans each motor's
        duty on eq. 5 with the motors, inside ``duty_limit``, and sends the setpoints that
        make each wheel's PID give it (``mpc.wheel_loop``, ``mpc.loop_tick``).
        ``"response"``: the linear model of the PID-controlled wheels identified from the
        plant (``mpc.wheel_response``), the QP in the setpoints (issue 4's design)
    duty_limit : the share of full duty the wheel-loop model plans up to
    duty_weight : its cost per unit duty squared off the plan's own duties (the plan's
        internal torques, which the tracking cost does not see); duty_rate_weight : per
        unit squared of a duty's change per period
    envelope_weight : the soft torque-speed envelope (issue 24 part 2, docs/mpc.md): the
        linear cost per N m of a stage's slack beyond each wheel's envelope (0: no envelope
        rows, the QP as before); envelope_quadratic its quadratic cost per (N m)^2;
        envelope_supply the share of the supply voltage the envelope allows (the response
        model's only)

    eps_abs, eps_rel, max_iter, time_limit : OSQP (time_limit in s; 0: none)
    """

    horizon: int = 25
    dt: float = 0.02
    position_weight: float = 4e4
    heading_weight: float = 1e5
    velocity_weight: float = 40.0
    setpoint_weight: float = 0.3
    consistency_weight: float = 1.0
    rate_limit: float | None = None
    speed_fraction: float = 0.97
    fallback_s: float = 0.25
    feedforward_s: float = 0.5
    eps_abs: float = 5e-4
    eps_rel: float = 5e-4
    max_iter: int = 400
    time_limit: float = 0.0
    rho: float = 1.0
    observer_gain: float = 0.2
    max_disturbance: tuple = (0.3, 0.3, 1.5)
    envelope_weight: float = 0.0
    envelope_quadratic: float = 1e3
    envelope_supply: float = 1.0
    model: str = "wheel_loop"
    duty_limit: float = 0.98
    duty_weight: float = 1.0
    duty_rate_weight: float = 1.0

    def __post_init__(self):
        if not (isinstance(self.horizon, int) and self.horizon >= 2):
            raise ValueError(f"horizon must be an integer >= 2, got {self.horizon!r}")
        if not 0 < self.speed_fraction <= 1:
            raise ValueError(f"speed_fraction must be in (0, 1], got {self.speed_fraction!r}")
        for name in ("dt", "position_weight", "heading_weight", "fallback_s", "envelope_supply"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be positive and finite, got {value!r}")
        for name in ("envelope_weight", "envelope_quadratic", "duty_weight", "duty_rate_weight"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be non-negative and finite, got {value!r}")
        if self.model not in MODELS:
            raise ValueError(f"model must be one of {', '.join(map(repr, MODELS))}, got "
                             f"{self.model!r}")
        if not 0 < self.duty_limit <= 1:
            raise ValueError(f"duty_limit must be in (0, 1], got {self.duty_limit!r}")
        if self.model == "wheel_loop" and self.envelope_weight > 0:
            raise ValueError("envelope_weight belongs to the response model (model="
                             "'response'): the wheel-loop model bounds the duties themselves")


class TickMode(str, enum.Enum):
    """Where a tick's setpoints came from."""

    MPC = "mpc"  # this tick's accepted QP solution
    FALLBACK = "fallback"  # the previous solution, shifted (at most ``fallback_s``)
    FEEDFORWARD = "feedforward"  # the plan's own feedforward (at most ``feedforward_s``)
    REST = "rest"  # ramping the wheels to rest
    IDLE = "idle"  # no trajectory

    def __str__(self) -> str:
        return self.value


@dataclass
class MpcTick:
    """What one tick decided. ``setpoints`` is what goes out (rad/s, shape (n,))."""

    t: float
    setpoints: np.ndarray
    mode: TickMode
    status: str  # OSQP status text
    reason: str = ""
    iterations: int = 0
    timings: dict = field(default_factory=dict)  # s: linearise, update, solve, total


class Mpc:
    """The setpoint-level MPC for one robot.

    Parameters
    ----------
    robot : the robot description
    settings : :class:`MpcSettings`
    response : the identified wheel response; identified from the plant when None
    """

    def __init__(self, robot: Robot, settings: MpcSettings | None = None,
                 response: WheelResponse | None = None):
        self.robot = robot
        self.settings = s = settings or MpcSettings()
        self.n = robot.n_wheels
        self.N = s.horizon
        K = robot.kinematic_matrix
        self.K = K
        self.null = np.eye(self.n) - K @ np.linalg.pinv(K)  # setpoints no motion explains
        self.wheel_limit = s.speed_fraction * robot.limits.wheel_speed
        self.stop_rate = self._envelope_rate()  # ramps to rest and out of a fallback
        self.rate_limit = s.rate_limit if s.rate_limit is not None else math.inf
        self.Q = np.diag([s.position_weight, s.position_weight, s.heading_weight,
                          s.velocity_weight, s.velocity_weight, s.velocity_weight, 0, 0, 0])
        self.R = s.setpoint_weight * np.eye(self.n) + s.consistency_weight * self.null
        #: the wheel-loop model's tick (``model="wheel_loop"``), else None
        self._loop: LoopTick | None = None
        self.response = response
        if s.model == "wheel_loop":
            self._loop = LoopTick(robot, s, K)
            self.solver = self._loop.solver
        else:
            self._build_response_qp(response)
        self.reference: Reference | None = None
        self._terminal: list[np.ndarray] = []
        self._P_cache: dict[int, np.ndarray] = {}
        self._disturbance_bound = np.asarray(s.max_disturbance, float)
        self._last_sent = np.zeros(self.n)
        self.disturbance = np.zeros(3)
        self._predicted: np.ndarray | None = None  # this tick's model prediction of the next xi
        self._xi_prev: np.ndarray | None = None
        self._phi_prev: float | None = None
        self._accepted: dict | None = None  # last accepted absolute plan
        self._sequence: dict | None = None  # the last tick's, if it went out as a sequence
        self._solved = False  # a solution since the trajectory was set
        self.last_qp: dict | None = None

    def _build_response_qp(self, response: WheelResponse | None) -> None:
        """The response model's prediction, QP layout, OSQP and compiled tick
        (``model="response"``)."""
        s = self.settings
        self.response = response or identify_wheel_response(self.robot, dt=s.dt)
        if abs(self.response.dt - s.dt) > 1e-12:
            raise ValueError("the wheel response was identified at a different period")
        self.model = PredictionModel(self.robot, self.response, s.horizon)
        self.qp = QpLayout(self.N, self.n, self.Q, self.R, self._envelope_rows())
        self.nz, self.m = self.qp.nz, self.qp.m
        self.solver = self.qp.osqp(s)
        self._bind_linearise()
        self._assembly = TickAssembly(self.model, self.response, self.qp, self.K,
                                      self._null_q_of(s))

    @property
    def _identified(self) -> WheelResponse:
        """The identified wheel response: the response model's (``model="response"``)."""
        if self.response is None:
            raise RuntimeError("the wheel-loop model has no identified wheel response")
        return self.response

    @property
    def planned_setpoints(self) -> np.ndarray | None:
        """The setpoints (N, n) [rad/s] of the last accepted solution over the horizon, or
        None before the run's first."""
        return None if self._accepted is None else self._accepted["r"]

    def setpoint(self, tick: MpcTick, stamp: float, seq: int = 0) -> Setpoint:
        """What goes to the robot after ``tick``, solved from the state at ``stamp`` (robot
        clock): with an accepted solution, its first ``SEQUENCE_ROWS + 1`` setpoints as a
        sequence stamped with that state's stamp (the robot plays row j from stamp + j dt by
        its own clock, so a setpoint that arrives late starts at the row due then, and a
        late next one finds the wheels still following the plan); otherwise (fallback
        modes, rest) the tick's setpoints alone, held ``SINGLE_TTL``. The same setpoint
        whether it goes over Zenoh (``bridge.services.mpc_node``) or in-process (``mpc.scenario``)."""
        plan = self.planned_setpoints if tick.mode is TickMode.MPC else None
        if plan is None:
            return Setpoint(np.asarray(tick.setpoints, float), stamp, SINGLE_TTL, seq)
        dt = self.settings.dt
        rows = np.clip(plan[:SEQUENCE_ROWS + 1], -self.wheel_limit, self.wheel_limit)
        return Setpoint(rows[0], stamp, (SEQUENCE_ROWS + 1) * dt, seq, 0, rows[1:], dt)

    def qp_matrices(self) -> tuple[sp.csc_matrix, sp.csc_matrix]:
        """P (upper triangle) and A of the last tick's QP, in the fixed pattern (copies;
        ``last_qp`` itself holds the tick's buffers, valid until the next tick)."""
        if self._loop is not None:
            raise RuntimeError("qp_matrices is the response model's; the wheel-loop model's "
                               "QP is last_qp (its condensed H and g)")
        if self.last_qp is None:
            raise RuntimeError("no tick yet")
        return self.qp.matrices(self.last_qp["P"].copy(), self.last_qp["A"].copy())

    # ------------------------------------------------------------------ limits

    def _envelope_rate(self) -> float:
        """Largest setpoint change per period the motors can follow: the wheel acceleration
        of the stop policy (:attr:`Model.stop_deceleration`)."""
        return model_for(self.robot).stop_deceleration * self.settings.dt

    def _envelope_rows(self) -> EnvelopeRows | None:
        """The QP's soft envelope (``qp.EnvelopeRows``) of each wheel's own limits, or None
        when ``envelope_weight`` is 0: the torque of a stage's body acceleration and its
        wheels' back-EMF share at the stage's mean speed, ``|tau + k psi| <= E``."""
        s = self.settings
        if s.envelope_weight <= 0:
            return None
        from omniwheel.planner.limits import limits_for

        model = model_for(self.robot)
        K, M = self.K, model.mass_matrix
        torque = K @ np.linalg.inv(K.T @ K)  # least-norm wheel torques of K' tau = M xi_dot
        lim = limits_for(self.robot, None, s.envelope_supply)
        slope = np.diag(lim.envelope_slope) @ K
        accel = torque @ M / s.dt
        null = np.linalg.svd(K.T)[2][3:].T  # (n, n - 3): K' null = 0
        return EnvelopeRows(accel + 0.5 * slope, -accel + 0.5 * slope, torque,
                            lim.torque_envelope, null, s.envelope_weight, s.envelope_quadratic)

    def rest_tail(self, trajectory: Trajectory) -> float:
        """s the run of ``trajectory`` goes on past its end to come to rest, tracked: 0 for a
        plan that ends at rest; for one that ends moving, its speed comes down along the
        reference's smoothstep, whose steepest slope (1.5 / tail) slows the fastest wheel at
        :data:`TAIL_DECELERATION` of the stop deceleration (so no wheel is braked at its
        limit, and the reference stays on the plan's last line or arc)."""
        speed = float(np.max(np.abs(self.K @ np.asarray(trajectory.velocity[-1], float))))
        if speed < REST_SPEED:
            return 0.0
        return 1.5 * speed / (TAIL_DECELERATION * model_for(self.robot).stop_deceleration)

    def update_solver_settings(self, **kwargs) -> None:
        """Change OSQP settings at run time (max_iter, time_limit, eps_abs, ...)."""
        self.solver.update_settings(**kwargs)

    # ------------------------------------------------------------------ trajectory

    def set_trajectory(self, trajectory: Trajectory, t0: float = 0.0) -> None:
        """Track ``trajectory`` starting at absolute time ``t0``. Precomputes the terminal
        costs (Riccati) along it."""
        self.install(self.prepare(trajectory), t0)

    def prepare(self, trajectory: Trajectory, lock=None, deadline: float | None = None):
        """The heavy part of :meth:`set_trajectory`, without touching the running trajectory:
        the reference and the terminal costs (one discrete Riccati equation every
        ``TERMINAL_EVERY`` periods, linear in the duration). ``lock`` (a context manager) is
        held only around each use of the shared linearisation buffers, so that a running
        control loop ticks in between; past ``deadline`` (``time.monotonic()``) it raises
        TimeoutError."""
        reference = Reference(trajectory, 0.0, self.rest_tail(trajectory))
        if self._loop is not None:  # its terminal cost is a stage's, scaled
            return reference, []
        dt, N = self.settings.dt, self.N
        count = int(math.ceil(reference.end / dt)) + 2
        knots = np.arange(0, count, TERMINAL_EVERY)
        times = (knots[:, None] + N - 1 + np.array([0, 1])) * dt  # each knot's last stage
        terminal: list[np.ndarray] = []
        for s in range(0, len(knots), N):  # a chunk of knots per buffer use
            rows = slice(s, min(s + N, len(knots)))
            x_ref, r_ref = self._knot_inputs(reference, times[rows])
            with (lock if lock is not None else contextlib.nullcontext()):
                _, A, B = self._linearise(x_ref, r_ref)
            for k in range(len(A)):
                if deadline is not None and time.monotonic() > deadline:
                    raise TimeoutError(f"preparing the trajectory took longer than allowed "
                                       f"({len(terminal)} of {len(knots)} terminal costs)")
                terminal.append(self._riccati(A[k], B[k]))
        return reference, terminal

    def _knot_inputs(self, reference: Reference, times: np.ndarray):
        """Reference state and feedforward at each row's first time, the row being (t, t +
        dt): the inputs of the linearisation at the knots (disturbance-free)."""
        dt = self.settings.dt
        t = times[:, 0]
        pose, xi = reference.states(np.r_[t - dt, t, t + dt])
        m = len(t)
        xi_prev, xi_now, xi_next = xi[:m], xi[m:2 * m], xi[2 * m:]
        x_ref = np.hstack([pose[m:2 * m], xi_now, xi_prev])
        u = self._identified.feedforward(xi_next, xi_now, xi_prev)
        return x_ref, u @ self.K.T

    def install(self, prepared, t0: float) -> None:
        """Make a :meth:`prepare`d trajectory the one tracked, starting at time ``t0``."""
        reference, terminal = prepared
        reference.t0 = float(t0)
        self.reference = reference
        self._terminal = terminal
        self._P_cache = {}
        self._accepted = None
        self._sequence = None
        self._solved = False
        if self._loop is not None:
            self._loop.restart()

    def retime(self, t0: float) -> None:
        """Move the trajectory's start to absolute time ``t0`` (cheap: the precomputed terminal
        costs depend on the time since the start only). Lets a service prepare a trajectory
        first and start it at the next state sample."""
        if self.reference is None:
            raise RuntimeError("no trajectory set")
        self.reference.t0 = float(t0)
        self._accepted = None
        self._sequence = None
        self._solved = False
        if self._loop is not None:
            self._loop.restart()

    def _null_q_of(self, s: MpcSettings) -> np.ndarray:
        """The linear cost of the setpoints per reference setpoint: ``q_r = null_q^T r``
        (the consistency term's cross product with the feedforward)."""
        return 2 * s.consistency_weight * self.null.T

    def _P_of(self, index: int) -> np.ndarray:
        """OSQP's P data with terminal cost ``index``: the terminal changes every
        ``TERMINAL_EVERY`` periods, so each is filled in once per trajectory."""
        Px = self._P_cache.get(index)
        if Px is None:
            Px = self._P_cache[index] = self.qp.P_data(self._terminal[index])
        return Px

    def _riccati(self, A, B) -> np.ndarray:
        try:
            P = scipy.linalg.solve_discrete_are(A, B, self.Q, self.R)
        except (np.linalg.LinAlgError, ValueError):
            P = self.Q.copy() * 10.0
        return 0.5 * (P + P.T)

    def _reference_inputs(self, times: np.ndarray):
        """Reference states at ``times`` (m,) and the feedforward setpoints (m-1, n) that
        take the model from each to the next."""
        dt = self.settings.dt
        assert self.reference is not None  # only while a trajectory is tracked
        if len(times) > 1 and abs(times[1] - times[0] - dt) < 1e-12:  # the horizon's grid
            pose, xi = self.reference.grid(times[0] - dt, dt, len(times) + 1)
        else:
            pose, xi = self.reference.states(np.r_[times[0] - dt, times])
        pose, xi_prev, xi = pose[1:], xi[:-1], xi[1:]
        x_ref = np.hstack([pose, xi, xi_prev])
        u = self._identified.feedforward(xi[1:], xi[:-1], xi_prev[:-1]) - self.disturbance
        return x_ref, u @ self.K.T

    def _linearise(self, x_ref: np.ndarray, r_ref: np.ndarray):
        """F (m, 9), A (m, 9, 9), B (m, 9, n) along m reference points: one native call per
        horizon-sized chunk, through fixed buffers (no conversions)."""
        m, N = len(x_ref), self.N
        outF, outA, outB = [], [], []
        for s in range(0, m, N):
            xs, rs = x_ref[s:s + N], r_ref[s:s + N]
            keep = len(xs)
            self._lin_x[:, :keep] = xs.T
            self._lin_x[:, keep:] = xs[-1:].T
            self._lin_r[:, :keep] = rs.T
            self._lin_r[:, keep:] = rs[-1:].T
            self._lin_d[:] = self.disturbance[:, None]
            self._lin_eval()
            # a mapped matrix output is [M_0, M_1, ...] side by side
            outF.append(self._lin_F.T[:keep])
            outA.append(self._lin_A.reshape(NX, N, NX).transpose(1, 0, 2)[:keep])
            outB.append(self._lin_B.reshape(NX, N, self.n).transpose(1, 0, 2)[:keep])
        if len(outF) == 1:
            return outF[0].copy(), outA[0].copy(), outB[0].copy()
        return np.concatenate(outF), np.concatenate(outA), np.concatenate(outB)

    def _bind_linearise(self) -> None:
        N, n = self.N, self.n
        flat = [np.zeros(NX * N), np.zeros(n * N), np.zeros(NX * N), np.zeros(NX * NX * N),
                np.zeros(NX * n * N), np.zeros(3 * N)]
        buf, self._lin_eval = bind_buffers(self.model.linearise, (flat[0], flat[1], flat[5]),
                                           flat[2:5])
        self._lin_buffer, self._lin_flat = buf, flat  # keep the memory alive
        self._lin_x = flat[0].reshape((NX, N), order="F")
        self._lin_r = flat[1].reshape((n, N), order="F")
        self._lin_F = flat[2].reshape((NX, N), order="F")
        self._lin_A = flat[3].reshape((NX, NX * N), order="F")
        self._lin_B = flat[4].reshape((NX, n * N), order="F")
        self._lin_d = flat[5].reshape((3, N), order="F")

    # ------------------------------------------------------------------ tick

    def tick(self, t: float, pose, velocity, delay: float = 0.0) -> MpcTick:
        """One control period at time ``t`` from the measured pose (world) and body velocity.

        Parameters
        ----------
        t : s, the same clock as ``set_trajectory``'s ``t0``
        pose : (3,) x [m], y [m], phi [rad]; velocity : (3,) v1, v2 [m/s], omega [rad/s]
        delay : s from ``t`` until this tick's setpoint reaches the robot, as the caller
            measures it (the wheel-loop model plays the previous sequence until then; the
            response model does not use it)
        """
        t_start = time.perf_counter()
        pose = np.asarray(pose, float).reshape(3)
        velocity = np.asarray(velocity, float).reshape(3)
        if self.reference is None:
            return self._rest(t, "no trajectory", t_start)
        if not math.isfinite(pose.sum() + velocity.sum()):  # NaN or inf anywhere
            return self._failure(t, "measured state is not finite", "invalid_input", t_start, 0)
        if self._loop is not None:
            return self._loop_tick(t, pose, velocity, t_start, delay)
        N, n, dt = self.N, self.n, self.settings.dt
        self._observe(velocity)
        t_lin = time.perf_counter()
        asm, last = self._assemble(t, pose, velocity)
        t_upd = time.perf_counter()
        x_ref, r_ref = asm.x_ref, asm.r_ref
        k = int(round((t - self.reference.t0) / dt))
        terminal_index = min(max(k, 0) // TERMINAL_EVERY, len(self._terminal) - 1)
        q, lower, upper, Px, Ax = asm.q, asm.lower, asm.upper, self._P_of(terminal_index), asm.Ax
        # the assembly's buffers: the data of the latest tick, overwritten by the next one
        self.last_qp = {"P": Px, "q": q, "A": Ax, "l": lower, "u": upper}
        bad = ~(lower <= upper)  # also catches NaN
        if np.any(bad) or not np.isfinite(Ax.sum()):  # Px: finite when cached
            row = int(np.argmax(bad)) if np.any(bad) else -1
            return self._failure(t, f"infeasible QP data (row {row}: lower bound above upper, "
                                    "or non-finite values); OSQP not called", "invalid_data",
                                 t_start, 0)
        try:
            self.solver.update(q=q, l=lower, u=upper, Px=Px, Ax=Ax)
        except (ValueError, osqp.OSQPException) as exc:  # e.g. inconsistent bounds
            return self._failure(t, f"OSQP rejected the update ({exc})", "update_rejected",
                                 t_start, 0)
        self._warm(x_ref, r_ref)
        t_solve = time.perf_counter()
        result = self.solver.solve(raise_error=False)
        t_done = time.perf_counter()
        timings = {"linearise": t_upd - t_lin, "update": t_solve - t_upd,
                   "solve": t_done - t_solve, "osqp_solve": result.info.solve_time}
        status = result.info.status
        z = result.x
        ok = bool(result.info.status_val in _ACCEPTED and z is not None
                  and np.all(np.isfinite(z)))
        if ok:
            r_abs = r_ref + z[6 * N:6 * N + n * N].reshape(N, n)
            ok = self._inside_limits(r_abs, last)
            if not ok:
                status = f"{status} (outside the limits)"
        if not ok:
            return self._failure(t, f"OSQP: {status}", status, t_start,
                                 result.info.iter, timings)
        dxs = z[:6 * N].reshape(N, 6)
        self._solved = True
        self._accepted = {"t": t, "r": r_abs, "x": x_ref[1:, :6] + dxs, "z": z, "y": result.y}
        self._last_sent = r_abs[0].copy()
        # the velocity rows of the model are linear: its prediction from the measured state
        # is the linearisation's, exactly (A0, B0 are the transposed Jacobians, see assembly)
        dx0 = asm.x0 - x_ref[0]
        self._predicted = (asm.F0 + dx0 @ asm.A0 + (self._last_sent - r_ref[0]) @ asm.B0)[3:6]
        timings["total"] = time.perf_counter() - t_start
        return MpcTick(t, r_abs[0].copy(), TickMode.MPC, status, "", result.info.iter, timings)

    def _loop_tick(self, t: float, pose: np.ndarray, velocity: np.ndarray,
                   t_start: float, delay: float) -> MpcTick:
        """The wheel-loop model's tick (``mpc.loop_tick``), gated like the response model's:
        its setpoints inside the speed limit, the first inside the rate limit of the last."""
        assert self._loop is not None and self.reference is not None
        solution = self._loop.solve(t, pose, velocity, self.reference, self._last_sent,
                                    self._playing(t), delay)
        self.last_qp = self._loop.last_qp
        timings = solution.timings
        if solution.setpoints is None:
            return self._failure(t, solution.reason, solution.status, t_start,
                                 solution.iterations, timings)
        lim, rate = self.wheel_limit, self.rate_limit
        rows = np.clip(solution.setpoints, -lim, lim)
        rows[0] = np.clip(rows[0], self._last_sent - rate, self._last_sent + rate)
        self._solved = True
        self._accepted = {"t": t, "r": rows}
        self._sequence = self._accepted  # goes out as a sequence (Mpc.setpoint)
        self._last_sent = rows[0].copy()
        timings["total"] = time.perf_counter() - t_start
        return MpcTick(t, rows[0].copy(), TickMode.MPC, solution.status, "",
                       solution.iterations, timings)

    def _playing(self, t: float) -> np.ndarray:
        """What the robot plays at ``t`` until this tick's setpoint arrives: the row due of
        the last sequence sent, or the last setpoint sent alone (fallback modes, rest)."""
        sent = self._sequence
        if sent is None:
            return self._last_sent
        j = int(round((t - sent["t"]) / self.settings.dt))
        return sent["r"][min(max(j, 0), min(SEQUENCE_ROWS, len(sent["r"]) - 1))]

    def _assemble(self, t: float, pose: np.ndarray, velocity: np.ndarray):
        """The tick's QP data in the assembly's buffers (mpc.tick_function: reference,
        linearisation, bounds, cost, matrix values) from the measured state; returns the
        assembly and the last setpoint sent, clamped inside the limits (the rate
        constraint's start)."""
        asm = self._assembly
        assert self.reference is not None
        dt = self.settings.dt
        pose_ref, xi_ref = self.reference.grid(t - dt, dt, self.N + 2)
        asm.pose[:], asm.xi[:] = pose_ref, xi_ref
        # measured state in the reference's heading branch
        phi_ref = pose_ref[1, 2]
        x0 = asm.x0
        x0[0:2], x0[2] = pose[:2], phi_ref + wrap_angle(pose[2] - phi_ref)
        x0[3:6] = velocity
        x0[6:9] = self._xi_prev if self._xi_prev is not None else velocity
        self._xi_prev = velocity
        lim, rate = self.wheel_limit, self.rate_limit
        last = np.minimum(np.maximum(self._last_sent, -lim), lim)  # the start is inside
        asm.disturbance[:], asm.last[:] = self.disturbance, last
        asm.limits[0], asm.limits[1] = lim, rate
        asm.evaluate()
        return asm, last

    def _inside_limits(self, r_abs: np.ndarray, last: np.ndarray) -> bool:
        """Whether OSQP's setpoints (N, n) keep the speed and rate limits to a few times its
        tolerance (it meets constraints only to that); if so, the first row is clamped
        inside them exactly: what goes out is."""
        s, lim, rate = self.settings, self.wheel_limit, self.rate_limit
        slack = 10 * (s.eps_abs + s.eps_rel * lim)
        if not (np.abs(r_abs).max() <= lim + slack and (math.isinf(rate) or np.abs(np.diff(
                np.vstack([last, r_abs]), axis=0)).max() <= rate + slack)):
            return False
        r_abs[0] = np.minimum(np.maximum(np.minimum(np.maximum(
            r_abs[0], last - rate), last + rate), -lim), lim)
        return True

    def _observe(self, velocity: np.ndarray) -> None:
        """Offset-free action: integrate the one-period prediction error of the body velocity
        into a velocity deficit of the wheels (the model's unit-gain input disturbance)."""
        if self._predicted is not None and self.settings.observer_gain > 0:
            error = self._identified.B_inv @ (velocity - self._predicted)
            bound = self._disturbance_bound
            self.disturbance = np.minimum(np.maximum(
                self.disturbance + self.settings.observer_gain * error, -bound), bound)
        self._predicted = None

    def _warm(self, x_ref, r_ref) -> None:
        prev = self._accepted
        if prev is None:
            return
        N = self.N
        n = self.n
        # shifted by one period, the last stage held
        z = np.empty(self.nz)
        dx = z[:6 * N].reshape(N, 6)
        np.subtract(prev["x"][1:], x_ref[1:N, :6], out=dx[:N - 1])
        np.subtract(prev["x"][-1], x_ref[N, :6], out=dx[N - 1])
        dr = z[6 * N:6 * N + n * N].reshape(N, n)
        np.subtract(prev["r"][1:], r_ref[:N - 1], out=dr[:N - 1])
        np.subtract(prev["r"][-1], r_ref[N - 1], out=dr[N - 1])
        qp = self.qp
        if qp.ns:  # the envelope's slacks and internal torques, shifted likewise
            start = 6 * N + n * N
            for size, width in ((qp.ns, 1), (qp.nl, qp.nl // N)):
                was = prev["z"][start:start + size].reshape(N, width)
                now = z[start:start + size].reshape(N, width)
                now[:-1], now[-1] = was[1:], was[-1]
                start += size
        self.solver.warm_start(x=z, y=prev["y"])

    def _failure(self, t, reason, status, t_start, iterations, timings=None) -> MpcTick:
        timings = dict(timings or {})
        self._sequence = None  # what goes out now is one setpoint
        prev = self._accepted
        age = math.inf if prev is None else t - prev["t"]
        if prev is not None and age <= self.settings.fallback_s + 1e-9:
            j = min(int(round(age / self.settings.dt)), self.N - 1)
            r = np.clip(prev["r"][j], self._last_sent - self.rate_limit,
                        self._last_sent + self.rate_limit)
            self._last_sent = r.copy()
            timings["total"] = time.perf_counter() - t_start
            return MpcTick(t, r, TickMode.FALLBACK, status,
                           f"{reason}; following the previous solution ({age:.3f} s old)",
                           iterations, timings)
        if self._solved and self.reference is not None \
                and age <= self.settings.fallback_s + self.settings.feedforward_s + 1e-9:
            if self._loop is not None:
                r_ff = self._loop.feedforward_setpoints(t, self.reference)
            else:
                r_ff = self._reference_inputs(np.array([t, t + self.settings.dt]))[1][0]
            r = np.clip(r_ff, -self.wheel_limit, self.wheel_limit)
            self._last_sent = r.copy()
            timings["total"] = time.perf_counter() - t_start
            return MpcTick(t, r, TickMode.FEEDFORWARD, status,
                           f"{reason}; following the plan's feedforward ({age:.3f} s since "
                           "the last solution)", iterations, timings)
        tick = self._rest(t, f"{reason}; no valid solution for {age:.3f} s: bringing the "
                             "wheels to rest", t_start)
        tick.status, tick.iterations = status, iterations
        return tick

    def _rest(self, t, reason, t_start) -> MpcTick:
        self._sequence = None
        step = np.clip(-self._last_sent, -self.stop_rate, self.stop_rate)
        self._last_sent = self._last_sent + step
        return MpcTick(t, self._last_sent.copy(), TickMode.REST if self.reference is not None
                       else TickMode.IDLE, "", reason,
                       timings={"total": time.perf_counter() - t_start})

    def stop(self) -> None:
        """Forget the trajectory: following ticks bring the wheels to rest."""
        self.reference = None
        self._accepted = None
        self._sequence = None

    def reset(self, last_sent=None) -> None:
        """Start afresh (for example after the robot was moved by hand): a run after a reset
        does not depend on what ran before it."""
        self._last_sent = np.zeros(self.n) if last_sent is None else np.asarray(last_sent, float)
        self._xi_prev = None
        self._accepted = None
        self._sequence = None
        self.disturbance = np.zeros(3)
        self._predicted = None
        if self._loop is not None:
            self._loop.reset()
        else:
            self.solver.warm_start(x=np.zeros(self.nz), y=np.zeros(self.m))
        self.solver.update_settings(rho=self.settings.rho)  # undo the adaptation
