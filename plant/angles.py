"""Angles: the one wrapping helper every layer uses (headings, heading errors)."""

from __future__ import annotations

import math

import numpy as np

__all__ = ["wrap_angle"]

_TURN = 2.0 * math.pi


def wrap_angle(angle):
    """``angle`` [rad] wrapped into [-pi, pi]: the shortest signed turn. A number gives a
    float (``math.remainder``: no array overhead on a control loop's hot path), an array an
    array of its shape, in [-pi, pi)."""
    if np.ndim(angle) == 0:
        return math.remainder(float(angle), _TURN)
    return np.remainder(np.asarray(angle, float) + math.pi, _TURN) - math.pi
