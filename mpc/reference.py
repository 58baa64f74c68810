"""Reference states along a planned trajectory, extended past its end by its final twist,
ramped down to rest over the plan's tail."""

from __future__ import annotations

import math

import numpy as np

from omniwheel.plant.model import to_world
from omniwheel.planner.trajectory import Trajectory

__all__ = ["FIT_WINDOW", "Reference"]

#: s of a plan's end its tail's direction and curvature are fitted over
FIT_WINDOW = 0.5


class Reference:
    """Pose (heading unwrapped) and body velocity of ``trajectory`` at any time.

    Before the start it holds the first sample; after the end it continues with the final
    body velocity, so that a horizon that runs past the end still has a physically consistent
    reference. With a ``tail`` [s] (a plan that ends moving: the ``track`` objective's
    circle), the plan's last motion goes on with its speed brought to zero over the tail
    along a smoothstep, ``g = 1 - 3 x^2 + 2 x^3`` of ``x = u / tail`` (no jump in the
    acceleration where it starts or ends: a linear ramp's end left the robot turning at
    0.13 rad/s when its reference stopped, measured): the path keeps the plan's final curvature (its world velocity turning at the same
    rate per metre) and the heading the same turn per metre, so a circle's reference stays
    on the circle, with or without rotation, and comes to rest at :attr:`end`. Without one
    the final body velocity is held (a straight line, or an arc when omega != 0).
    """

    def __init__(self, trajectory: Trajectory, t0: float = 0.0, tail: float = 0.0):
        self.traj = trajectory
        self.t0 = float(t0)
        self.t = trajectory.t - trajectory.t[0]
        self.pose = trajectory.pose.copy()
        self.pose[:, 2] = np.unwrap(self.pose[:, 2])
        self.velocity = trajectory.velocity
        self.duration = float(self.t[-1])
        if not (np.isfinite(tail) and tail >= 0):
            raise ValueError(f"tail must be a non-negative number of seconds, got {tail!r}")
        self.tail = float(tail)
        #: s after the start where the reference is at rest for good (its tail's end)
        self.end = self.duration + self.tail
        self._data = np.hstack([self.pose, self.velocity])
        self._end_velocity: np.ndarray = np.zeros(2)
        self._end_turn = 0.0
        if self.tail > 0:
            self._end_velocity, self._end_turn = self._final_motion()
        # samples dt apart (the last may be closer): the interval of a time is one division
        steps = np.diff(self.t[:-1])
        self._step = float(self.t[1]) if len(self.t) > 2 and np.allclose(
            steps, self.t[1], rtol=1e-9, atol=1e-12) else None

    def _final_motion(self) -> tuple[np.ndarray, float]:
        """The plan's last motion, for its tail: the world velocity at the end (2,) and the
        rate [rad/s] it turns at there. The curvature is the median of the velocity
        direction's turn per metre over the last :data:`FIT_WINDOW` s, the direction at the
        end the median of each sample's carried on at it, the speed the last sample's: a
        plan's last interval bends a little off its path (the circle's last 10 ms turn at
        0.87 of its curvature; taken as they are, the tail went 13.6 mm off the circle, and
        fitted by least squares 1.7 mm, measured)."""
        world = to_world(self.pose[:, 2], self.velocity[:, :2].T).T
        speed = np.hypot(world[:, 0], world[:, 1])
        keep = (self.t >= self.duration - FIT_WINDOW) & (speed > 1e-6)
        if keep.sum() < 3:
            return world[-1].copy(), 0.0
        angle = np.unwrap(np.arctan2(world[keep, 1], world[keep, 0]))
        t, v = self.t[keep], speed[keep]
        arc = np.r_[0.0, np.cumsum(0.5 * (v[1:] + v[:-1]) * np.diff(t))]
        steps = np.diff(arc)
        curvature = float(np.median(np.diff(angle)[steps > 0] / steps[steps > 0]))
        at_end = float(np.median(angle + curvature * (arc[-1] - arc)))
        return speed[-1] * np.array([np.cos(at_end), np.sin(at_end)]), float(curvature
                                                                              * speed[-1])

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
        """Pose and velocity (into ``out`` (m, 6)) at trajectory times past the end.

        In the tail, at ``u = x tail`` past the end, the final motion runs at ``g(x)`` of its
        speed: its world velocity turning at the final rate and its heading turning at the
        final omega, both per unit of ``s = int g = tail (x - x^3 + x^4 / 2)``, so the pose
        is the final motion's after ``s`` of time (a slower run of the same curve)."""
        p_end, xi = self.pose[-1], self.velocity[-1]
        late = tau - self.duration
        if self.tail <= 0.0:
            out[:, :3] = p_end + _twist_displacement(p_end[2], xi, late)
            out[:, 3:] = xi
            return
        x = np.minimum(late / self.tail, 1.0)
        s = self.tail * (x - x**3 + 0.5 * x**4)
        scale = 1.0 - 3.0 * x**2 + 2.0 * x**3
        turn = self._end_turn
        moved = _twist_displacement(0.0, np.r_[self._end_velocity, turn], s)
        heading = p_end[2] + xi[2] * s
        out[:, 0:2] = p_end[:2] + moved[:, :2]
        out[:, 2] = heading
        direction = turn * s - heading  # the world velocity's turn, seen in the body frame
        c, d = np.cos(direction), np.sin(direction)
        vx, vy = self._end_velocity
        out[:, 3] = scale * (c * vx - d * vy)
        out[:, 4] = scale * (d * vx + c * vy)
        out[:, 5] = scale * xi[2]

    def path(self) -> tuple[np.ndarray, np.ndarray]:
        """The poses a run follows (heading unwrapped): the plan's samples, then its tail
        at the plan's sample interval to :attr:`end`; (times from the start (m,), poses
        (m, 3))."""
        if self.tail <= 0.0:
            return self.t, self.pose
        step = float(np.median(np.diff(self.t))) if len(self.t) > 1 else self.tail
        count = max(1, int(math.ceil(self.tail / step - 1e-9)))
        late = self.duration + np.minimum(np.arange(1, count + 1) * step, self.tail)
        rows = np.empty((count, 6))
        self._past_end(late, rows)
        return np.r_[self.t, late], np.vstack([self.pose, rows[:, :3]])

    def torques(self, times) -> np.ndarray:
        """The plan's wheel torques (m, n) [N m] at absolute ``times``: its piecewise-constant
        controls where it has them, else its samples interpolated; zero before its start and
        past its end (the tail to rest is the feedback's)."""
        tau = np.asarray(times, float) - self.t0
        traj = self.traj
        if traj.control is not None:
            out = traj.control.at(tau + traj.t[0])
        else:
            torque = traj.wheel_torque
            out = np.column_stack([np.interp(tau, self.t, torque[:, i])
                                   for i in range(torque.shape[1])])
        return np.where(((tau >= 0.0) & (tau <= self.duration))[:, None], out, 0.0)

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
