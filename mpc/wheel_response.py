"""The closed-loop response of the PID-controlled wheels, identified from the plant.

The MPC sends wheel-speed setpoints; what it needs to predict is how the body velocity
answers them through four PIDs, four motors and eq. 5. That response is identified from the
plant itself (``plant.simulator.Plant``, the one source of the physics) as a second-order
ARX model in body-velocity space at the MPC's period::

    xi[k+1] = A1 xi[k] + A2 xi[k-1] + B u[k],     u = K^+ r  (setpoints r, eq. 3 inverse)

with unit steady-state gain imposed (``B = I - A1 - A2``: the PIDs' integrators remove any
steady error), fitted by least squares to a random-step excitation of the plant (a
realistic one by default: its friction shapes the response the MPC must predict).

Why this model (measured, docs/mpc.md): over a 25-step (0.5 s) horizon it predicts the body
velocities of the *realistic* plant within 0.032 m/s and 0.11 rad/s RMS under aggressive
random steps; a first-order model does 15 % worse, a third order 3 % better. The plant's
tick function linearised about rest (42 states) predicts 3x worse (0.094 m/s: the PIDs
saturate, it does not know), needs the PID integrators and armature currents, which a real
robot's State message does not carry, and would make the QP five times larger.
"""

from __future__ import annotations

import threading

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from omniwheel.plant.robot import Robot
from omniwheel.plant.simulator import Plant

__all__ = ["WheelResponse", "identify"]


@dataclass(frozen=True, eq=False)
class WheelResponse:
    """``xi[k+1] = A1 xi[k] + A2 xi[k-1] + B u[k]`` at period ``dt``.

    dt : s; A1, A2, B : (3, 3); fit_rms : (3,) one-step RMS residual on the training data
    [m/s, m/s, rad/s]; horizon_rms : (3,) RMS error of 25-step predictions on held-out data
    of the realistic plant.
    """

    dt: float
    A1: np.ndarray
    A2: np.ndarray
    B: np.ndarray
    fit_rms: np.ndarray
    horizon_rms: np.ndarray

    @cached_property
    def B_inv(self) -> np.ndarray:
        """``B^-1`` (3, 3): the feedforward and the observer apply it every tick."""
        return np.linalg.inv(self.B)

    def step(self, xi, xi_prev, u):
        """The next body velocity from the last two and the setpoints ``u``."""
        return self.A1 @ xi + self.A2 @ xi_prev + self.B @ u

    def predict(self, xi, xi_prev, inputs) -> np.ndarray:
        """Velocities after each input of ``inputs`` (H, 3), shape (H, 3)."""
        out = []
        for u in inputs:
            xi, xi_prev = self.step(xi, xi_prev, u), xi
            out.append(xi)
        return np.array(out)

    def feedforward(self, xi_next, xi, xi_prev) -> np.ndarray:
        """The body-velocity command that takes the model from (xi, xi_prev) to xi_next;
        works row-wise on (m, 3) arrays."""
        rhs = np.atleast_2d(xi_next) - np.atleast_2d(xi) @ self.A1.T - \
            np.atleast_2d(xi_prev) @ self.A2.T
        return rhs @ self.B_inv.T


def _excite(robot: Robot, preset: str, seed: int, steps: int, dt: float, hold: int,
            amplitude) -> tuple[np.ndarray, np.ndarray]:
    plant = Plant(robot, preset, seed=seed)
    K = robot.kinematic_matrix
    Kp = np.linalg.pinv(K)
    rng = np.random.default_rng([seed, 0xA2])
    state = plant.initial_state()
    U, Y = np.zeros((steps, 3)), np.zeros((steps, 3))
    u = np.zeros(3)
    for k in range(steps):
        if k % hold == 0:
            u = rng.uniform(-1.0, 1.0, 3) * amplitude
        setpoints = K @ u
        state = plant.step(state, setpoints, dt)
        U[k] = Kp @ setpoints
        Y[k] = state.velocity
    return U, Y


def _fit(U, Y):
    """Least squares with unit DC gain: (xi+ - u) = A1 (xi - u) + A2 (xi- - u)."""
    rows = np.hstack([Y[1:-1] - U[2:], Y[:-2] - U[2:]])
    target = Y[2:] - U[2:]
    theta, *_ = np.linalg.lstsq(rows, target, rcond=None)
    A1, A2 = theta[:3].T, theta[3:].T
    B = np.eye(3) - A1 - A2
    residual = target - rows @ theta
    return A1, A2, B, np.sqrt(np.mean(residual**2, axis=0))


def _horizon_rms(A1, A2, B, U, Y, horizon: int) -> np.ndarray:
    errors = []
    for k0 in range(2, len(Y) - horizon, 5):
        xi, xi_prev = Y[k0 - 1], Y[k0 - 2]
        for h in range(horizon):
            xi, xi_prev = A1 @ xi + A2 @ xi_prev + B @ U[k0 + h], xi
            errors.append(xi - Y[k0 + h])
    return np.sqrt(np.mean(np.square(errors), axis=0))


def identify_wheel_response(robot: Robot, dt: float = 0.02, seconds: float = 30.0, seed: int = 100,
             amplitude=None, horizon: int = 25, preset: str = "realistic") -> WheelResponse:
    """Identify the wheels' closed-loop response of ``robot`` at period ``dt``.

    Parameters
    ----------
    dt : s, the MPC period (a multiple of the PID period)
    seconds : simulated excitation time; 10 s more of another realistic plant validate it
    seed, preset : the plant identified. The default is a realistic plant of seed 100: a
        robot of the same build as, but other than, the seeds 0-2 the experiments run on,
        as a lab would identify one robot and run the fleet on it. On hardware: the robot.
    amplitude : (3,) body-velocity step amplitudes [m/s, m/s, rad/s]; default a quarter of
        the top speed along the worst direction and an eighth of the top rotation rate
        (0.27 m/s and 0.81 rad/s for the paper's robot)
    """
    if amplitude is None:  # the MPC's own identification: once per robot and settings
        key = (robot, float(dt), float(seconds), int(seed), int(horizon), str(preset))
        with _LOCK:
            cached = _IDENTIFIED.get(key)
        if cached is None:
            cached = _identify(robot, dt, seconds, seed, None, horizon, preset)
            with _LOCK:
                _IDENTIFIED[key] = cached
        return cached
    return _identify(robot, dt, seconds, seed, amplitude, horizon, preset)


_IDENTIFIED: dict = {}  # (robot, dt, seconds, seed, horizon, preset) -> WheelResponse
_LOCK = threading.Lock()


def _identify(robot: Robot, dt: float, seconds: float, seed: int, amplitude, horizon: int,
              preset: str) -> WheelResponse:
    if amplitude is None:
        K = robot.kinematic_matrix
        v = robot.limits.wheel_speed / np.max(np.linalg.norm(K[:, :2], axis=1))
        w = robot.limits.wheel_speed / np.max(np.abs(K[:, 2]))
        amplitude = np.array([0.25 * v, 0.25 * v, 0.12 * w])
    steps = int(round(seconds / dt))
    hold = max(1, int(round(0.1 / dt)))
    U, Y = _excite(robot, preset, seed, steps, dt, hold, amplitude)
    A1, A2, B, rms = _fit(U, Y)
    Uv, Yv = _excite(robot, "realistic", seed + 1, int(round(10.0 / dt)), dt, hold, amplitude)
    return WheelResponse(dt, A1, A2, B, rms, _horizon_rms(A1, A2, B, Uv, Yv, horizon))
