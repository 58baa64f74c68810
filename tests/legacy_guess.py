"""The polyline guess before it was vectorised (planner/guess.py of issue 11), kept as the
oracle of tests/test_guess.py."""
# ruff: noqa
# mypy: ignore-errors

import math

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

from omniwheel.planner.guess import _INFLATE, _SIDES, NoPath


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


