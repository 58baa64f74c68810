"""Forward integration of eq. 5 under piecewise-constant wheel torques.

Used to sample a plan at the request's ``dt`` (so that the samples obey the model exactly)
and by the trajectory checker (with finer steps). One RK4 step function of
``plant.model.Model``'s ODE, mapped over chunks of segments: one CasADi call per chunk.
"""

from __future__ import annotations

import threading

import casadi as ca
import numpy as np
from omniwheel.plant.compiled import bind_buffers, compile_function
from omniwheel.plant.model import Model, rk4

__all__ = ["Propagator"]

_CHUNK = 128


class Propagator:
    """Integrates ``x_dot = f(x, tau)`` over segments with the torque held on each.

    Parameters
    ----------
    model : the robot model
    max_step : s, longest RK4 step; each segment is split into ceil(h / max_step) steps
    """

    def __init__(self, model: Model, max_step: float = 2.5e-3, substeps: int = 4):
        self.model = model
        self.max_step = max_step
        x = ca.SX.sym("x", 6)
        u = ca.SX.sym("u", model.n)
        h = ca.SX.sym("h")
        y = rk4(model.ode_fn, x, h, u, steps=substeps)
        self._steps_per_call = substeps
        # native code (cached on disk): the checker and the sampling integrate every plan
        self._chunk = compile_function(
            ca.Function("segment", [x, u, h], [y]).mapaccum("segments", _CHUNK))
        # evaluated in place through CasADi's buffer interface: no conversions per chunk
        self._x = np.zeros(6)
        self._u = np.zeros((_CHUNK, model.n))  # row k is segment k's torque (column-major)
        self._h = np.zeros(_CHUNK)
        self._out = np.zeros((_CHUNK, 6))
        self._buffer, self._evaluate = bind_buffers(self._chunk, (self._x, self._u, self._h),
                                                    (self._out,))
        self._lock = threading.Lock()  # the buffers are shared: one integration at a time

    def segments(self, x0, torques: np.ndarray, durations: np.ndarray) -> np.ndarray:
        """States after each segment, shape (S + 1, 6) including ``x0``.

        torques : (S, n) [N m]; durations : (S,) [s], each >= 0
        """
        torques = np.asarray(torques, float)
        durations = np.asarray(durations, float)
        # split long segments so that no RK4 step exceeds max_step
        splits = np.maximum(1, np.ceil(durations / (self.max_step * self._steps_per_call)))
        splits = splits.astype(int)
        seg_u = np.repeat(torques, splits, axis=0)
        seg_h = np.repeat(durations / splits, splits)
        ends = np.cumsum(splits) - 1
        out = np.empty((seg_h.size, 6))
        with self._lock:
            self._integrate(np.asarray(x0, float).reshape(6), seg_u, seg_h, out)
        return np.vstack([np.asarray(x0, float).reshape(1, 6), out[ends]])

    def _integrate(self, x0, seg_u, seg_h, out) -> None:
        self._x[:] = x0
        for s in range(0, seg_h.size, _CHUNK):
            count = min(_CHUNK, seg_h.size - s)
            self._u[:count] = seg_u[s:s + count]
            self._h[:count] = seg_h[s:s + count]
            self._u[count:] = 0.0
            self._h[count:] = 0.0
            self._evaluate()
            out[s:s + count] = self._out[:count]
            self._x[:] = self._out[count - 1]

    def sample(self, x0, knots: np.ndarray, torques: np.ndarray, times: np.ndarray) -> np.ndarray:
        """States at ``times`` (within [knots[0], knots[-1]]) under the control
        ``torques[k]`` on ``[knots[k], knots[k+1])``, shape (len(times), 6)."""
        grid = np.union1d(knots, times)
        k = np.clip(np.searchsorted(knots, grid[:-1], side="right") - 1, 0, len(torques) - 1)
        states = self.segments(x0, torques[k], np.diff(grid))
        idx = np.searchsorted(grid, times)
        return states[idx]
