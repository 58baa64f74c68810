"""The vectorised polyline guess finds the same paths as the loop it replaced."""

from __future__ import annotations

import numpy as np
import pytest

import legacy_guess
from omniwheel.planner.guess import NoPath, polyline


def _field(seed: int, count: int):
    rng = np.random.default_rng(seed)
    centers = rng.uniform([0.2, -1.0], [2.8, 1.0], (count, 2))
    radii = rng.uniform(0.05, 0.35, count)
    return centers, radii


def _path(fn, *args):
    try:
        return fn(*args)
    except NoPath:
        return None


@pytest.mark.parametrize("seed", range(40))
def test_the_same_paths_as_the_loop(seed):
    count = [0, 1, 2, 4, 8, 16][seed % 6]
    centers, radii = _field(seed, count)
    start, goal = np.array([0.0, 0.0]), np.array([3.0, 0.2 * (seed % 5) - 0.4])
    inside = [np.linalg.norm(p - c) < r for p in (start, goal) for c, r in zip(centers, radii)]
    if any(inside):
        pytest.skip("an endpoint inside a disc: the planner refuses those before the guess")
    new = _path(polyline, start, goal, centers, radii)
    old = _path(legacy_guess.polyline, start, goal, centers, radii)
    if old is None:
        assert new is None
        return
    assert new is not None and new.shape == old.shape
    np.testing.assert_allclose(new, old, rtol=0, atol=1e-12)


def test_a_walled_in_goal_has_no_path():
    ring = np.array([[np.cos(a), np.sin(a)] for a in np.linspace(0, 2 * np.pi, 12,
                                                                    endpoint=False)])
    with pytest.raises(NoPath):
        polyline([0.0, 0.0], [3.0, 0.0], np.array([3.0, 0.0]) + 0.5 * ring, np.full(12, 0.2))
