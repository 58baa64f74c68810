"""Initial guesses: a collision-free polyline around circular obstacles, then a time law.

The polyline is the shortest path in a visibility graph whose nodes are the start, the goal
and points on a slightly enlarged circumscribed polygon around each obstacle (SciPy's
Dijkstra). It tells the solver on which side of each obstacle to pass, which is most of what
a local NLP solver needs. The time law is a trapezoid at a cautious speed and acceleration.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra
from omniwheel.plant.errors import OmniwheelError

__all__ = ["polyline", "trapezoid", "NoPath"]

_SIDES = 12
_INFLATE = 1.08


class NoPath(OmniwheelError):
    """No collision-free polyline exists (the goal is walled in)."""


def _clear(a: np.ndarray, b: np.ndarray, centers: np.ndarray, radii: np.ndarray) -> np.ndarray:
    """Whether each segment ``a[..] -> b[..]`` (arrays (..., 2), broadcast together) keeps
    out of every disc: the nearest point of the segment to each centre is at least its radius
    away (to 1e-9 relative). One vectorised pass over segments and discs."""
    d = b - a  # (..., 2)
    L2 = np.sum(d * d, axis=-1)[..., None]  # (..., 1)
    rel = centers - a[..., None, :]  # (..., k, 2)
    along = np.sum(rel * d[..., None, :], axis=-1)  # (..., k)
    s = np.clip(np.divide(along, L2, out=np.zeros_like(along), where=L2 > 0), 0.0, 1.0)
    gap = a[..., None, :] + s[..., None] * d[..., None, :] - centers
    return np.all(np.sqrt(np.sum(gap * gap, axis=-1)) >= radii * (1 - 1e-9), axis=-1)


def polyline(start, goal, centers, radii) -> np.ndarray:
    """Shortest collision-free polyline from ``start`` to ``goal`` (shape (k, 2)) avoiding the
    discs ``(centers[j], radii[j])``. Raises :class:`NoPath` if there is none."""
    start, goal = np.asarray(start, float), np.asarray(goal, float)
    centers = np.asarray(centers, float).reshape(-1, 2)
    radii = np.asarray(radii, float).reshape(-1)
    if _clear(start, goal, centers, radii):
        return np.array([start, goal])
    ring = _INFLATE / math.cos(math.pi / _SIDES)  # polygon edges stay outside the circle
    angles = 2 * math.pi * np.arange(_SIDES) / _SIDES
    unit = np.column_stack([np.cos(angles), np.sin(angles)])
    corners = (centers[:, None, :] + (radii * ring)[:, None, None] * unit).reshape(-1, 2)
    outside = np.all(np.linalg.norm(corners[:, None, :] - centers, axis=-1) >= radii, axis=1)
    nodes = np.vstack([start, goal, corners[outside]])
    m = len(nodes)
    i, j = np.triu_indices(m, 1)
    keep = _clear(nodes[i], nodes[j], centers, radii)
    i, j = i[keep], j[keep]
    d = np.linalg.norm(nodes[i] - nodes[j], axis=1)
    graph = csr_matrix((np.r_[d, d], (np.r_[i, j], np.r_[j, i])), shape=(m, m))
    dist, pred = dijkstra(graph, indices=0, return_predecessors=True)
    if not np.isfinite(dist[1]):
        raise NoPath()
    path = [1]
    while path[-1] != 0:
        path.append(pred[path[-1]])
    return nodes[path[::-1]]


def trapezoid(length: float, speed: float, accel: float, times: np.ndarray) -> np.ndarray:
    """Arc length at ``times`` of a rest-to-rest trapezoidal profile (duration from
    :func:`trapezoid_duration`)."""
    t_acc = speed / accel
    if length < speed * t_acc:  # triangular
        t_acc = math.sqrt(length / accel)
        speed = accel * t_acc
    total = 2 * t_acc + (length - speed * t_acc) / speed
    t = np.clip(times, 0.0, total)
    s = np.where(t < t_acc, 0.5 * accel * t**2,
                 np.where(t < total - t_acc, 0.5 * accel * t_acc**2 + speed * (t - t_acc),
                          length - 0.5 * accel * (total - t) ** 2))
    return s


def trapezoid_duration(length: float, speed: float, accel: float) -> float:
    """s, the time to cover ``length`` from rest to rest with a trapezoidal speed profile
    (top ``speed``, ``accel``)."""
    t_acc = speed / accel
    if length < speed * t_acc:
        return 2 * math.sqrt(length / accel)
    return 2 * t_acc + (length - speed * t_acc) / speed


def along(points: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Positions at arc lengths ``s`` along the polyline ``points``, shape (len(s), 2)."""
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    x = np.interp(s, cum, points[:, 0])
    y = np.interp(s, cum, points[:, 1])
    return np.column_stack([x, y])


def length(points: np.ndarray) -> float:
    """m, the length of the polyline ``points`` (k, 2)."""
    return float(np.sum(np.linalg.norm(np.diff(points, axis=0), axis=1)))
