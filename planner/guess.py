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

__all__ = ["polyline", "trapezoid", "NoPath"]

_SIDES = 12
_INFLATE = 1.08


class NoPath(Exception):
    """No collision-free polyline exists (the goal is walled in)."""


def _segment_clear(a, b, centers, radii) -> bool:
    d = b - a
    L2 = float(d @ d)
    for c, r in zip(centers, radii):
        if L2 == 0.0:
            s = 0.0
        else:
            s = min(1.0, max(0.0, float((c - a) @ d) / L2))
        if np.linalg.norm(a + s * d - c) < r * (1 - 1e-9):
            return False
    return True


def polyline(start, goal, centers, radii) -> np.ndarray:
    """Shortest collision-free polyline from ``start`` to ``goal`` (shape (k, 2)) avoiding the
    discs ``(centers[j], radii[j])``. Raises :class:`NoPath` if there is none."""
    start, goal = np.asarray(start, float), np.asarray(goal, float)
    centers = np.asarray(centers, float).reshape(-1, 2)
    radii = np.asarray(radii, float).reshape(-1)
    if _segment_clear(start, goal, centers, radii):
        return np.array([start, goal])
    found = [start, goal]
    ring = _INFLATE / math.cos(math.pi / _SIDES)  # polygon edges stay outside the circle
    for c, r in zip(centers, radii):
        for k in range(_SIDES):
            a = 2 * math.pi * k / _SIDES
            q = c + r * ring * np.array([math.cos(a), math.sin(a)])
            if all(np.linalg.norm(q - c2) >= r2 for c2, r2 in zip(centers, radii)):
                found.append(q)
    nodes = np.array(found)
    m = len(nodes)
    rows, cols, vals = [], [], []
    for i in range(m):
        for j in range(i + 1, m):
            if _segment_clear(nodes[i], nodes[j], centers, radii):
                d = float(np.linalg.norm(nodes[i] - nodes[j]))
                rows += [i, j]
                cols += [j, i]
                vals += [d, d]
    graph = csr_matrix((vals, (rows, cols)), shape=(m, m))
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
    return float(np.sum(np.linalg.norm(np.diff(points, axis=0), axis=1)))
