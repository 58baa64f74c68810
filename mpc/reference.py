"""Reference states along a planned trajectory, extended past its end by its final twist."""

from __future__ import annotations

import numpy as np

from omniwheel.plant.model import to_world
from omniwheel.planner.trajectory import Trajectory

__all__ = ["Reference"]


class Reference:
    """Pose (heading unwrapped) and body velocity of ``trajectory`` at any time.

    Before the start it holds the first sample; after the end it continues with the final
    body velocity held (a straight line, or an arc when omega != 0), so that a horizon that
    runs past the end still has a physically consistent reference.
    """

    def __init__(self, trajectory: Trajectory, t0: float = 0.0):
        self.traj = trajectory
        self.t0 = float(t0)
        self.t = trajectory.t - trajectory.t[0]
        self.pose = trajectory.pose.copy()
        self.pose[:, 2] = np.unwrap(self.pose[:, 2])
        self.velocity = trajectory.velocity
        self.duration = float(self.t[-1])
        self._data = np.hstack([self.pose, self.velocity])
        # samples dt apart (the last may be closer): the interval of a time is one division
        steps = np.diff(self.t[:-1])
        self._step = float(self.t[1]) if len(self.t) > 2 and np.allclose(
            steps, self.t[1], rtol=1e-9, atol=1e-12) else None

    def grid(self, start: float, step: float, count: int) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`states` at ``start + k step``, ``k < count``: the MPC's horizon. Where
        ``step`` is a whole number of sample intervals, the points inside the trajectory's
        evenly spaced samples all have the same interpolation weight and are two strided
        slices (no search, no gather); the rest (before the start, in the last interval,
        past the end) go through :meth:`states`."""
        tau = start - self.t0
        if self._step is None or tau < 0.0:
            return self.states(start + step * np.arange(count))
        stride = step / self._step
        k = int(round(stride))
        if k < 1 or abs(stride - k) > 1e-9:
            return self.states(start + step * np.arange(count))
        lo = int(tau / self._step)
        w = tau / self._step - lo
        if not 0.0 <= w < 1.0:
            return self.states(start + step * np.arange(count))
        # points k_i = lo + k i whose interval [k_i, k_i + 1] lies in the even part
        inside = min(count, max(0, (len(self.t) - 3 - lo) // k + 1))
        stop = lo + k * (inside - 1) + 1
        a, b = self._data[lo:stop:k], self._data[lo + 1:stop + 1:k]
        out = np.empty((count, 6))
        np.multiply(b - a, w, out=out[:inside])
        out[:inside] += a
        if inside < count:
            rest = tau + step * np.arange(inside, count)
            late = int(np.searchsorted(rest, self.duration, side="right"))
            if late > 0:  # in the last interval
                pose, vel = self.states(self.t0 + rest[:late])
                out[inside:inside + late, :3], out[inside:inside + late, 3:] = pose, vel
            if late < len(rest):  # past the end: the final twist held
                self._past_end(rest[late:], out[inside + late:])
        return out[:, :3], out[:, 3:]

    def _past_end(self, tau: np.ndarray, out: np.ndarray) -> None:
        """Pose and velocity (into ``out`` (m, 6)) at trajectory times past the end."""
        p_end, xi = self.pose[-1], self.velocity[-1]
        out[:, :3] = p_end + _twist_displacement(p_end[2], xi, tau - self.duration)
        out[:, 3:] = xi

    def states(self, times) -> tuple[np.ndarray, np.ndarray]:
        """(pose (m, 3), velocity (m, 3)) at absolute ``times`` (m,)."""
        tau = np.asarray(times, float) - self.t0
        inside = np.clip(tau, 0.0, self.duration)
        last = len(self.t) - 2
        if self._step is not None:
            lo = np.minimum((inside / self._step).astype(np.intp), last)
            lo -= inside < self.t[lo]  # a rounding below a sample time
            hi = lo + 1
        else:
            hi = np.clip(np.searchsorted(self.t, inside, side="right"), 1, last + 1)
            lo = hi - 1
        w = ((inside - self.t[lo]) / (self.t[hi] - self.t[lo]))[:, None]
        both = self._data[lo] * (1.0 - w) + self._data[hi] * w
        pose, vel = both[:, :3], both[:, 3:]
        late = tau > self.duration
        if np.any(late):
            rows = np.empty((int(late.sum()), 6))
            self._past_end(tau[late], rows)
            pose[late], vel[late] = rows[:, :3], rows[:, 3:]
        return pose, vel


def _twist_displacement(phi0: float, xi: np.ndarray, tau: np.ndarray) -> np.ndarray:
    """World displacement (dx, dy, dphi) after ``tau`` of constant body velocity ``xi``."""
    w = xi[2]
    wt = w * tau
    if abs(w) < 1e-9:
        s, c1 = tau, 0.5 * w * tau**2  # int_0^tau sin(w s) ds ~ w tau^2 / 2
    else:
        s, c1 = np.sin(wt) / w, (1 - np.cos(wt)) / w
    # int_0^tau R(w s) ds @ v = [[s, -c1], [c1, s]] @ v, then rotate by phi0
    bx = s * xi[0] - c1 * xi[1]
    by = c1 * xi[0] + s * xi[1]
    return np.column_stack([*to_world(phi0, np.stack([bx, by])), wt])
