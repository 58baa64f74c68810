"""The nominal motion of the paper's tasks: what the paper fed eq. 6, written once.

A line at constant speed with the orientation held; a circle at constant speed through the
start, tangent to the start heading, with the platform turning once per lap (``rotate``) or
its orientation held. The planner sizes its envelope from it, the open-loop runs send its
wheel speeds, the paper's experiments draw its path.
"""

from __future__ import annotations

import math

import numpy as np
from omniwheel.planner.request import CircleTask, LineTask
from omniwheel.plant.model import to_body, to_world

__all__ = ["nominal_path", "nominal_twist"]


def _sense(task: CircleTask) -> float:
    return -1.0 if task.clockwise else 1.0


def nominal_twist(task: LineTask | CircleTask, start_heading: float, t: float,
                  speed: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Body velocity ``xi`` (3,) and its rate ``xi_dot`` (3,) at ``t`` [s] of the nominal
    motion (instant start), at the task's speed or ``speed`` [m/s]."""
    v = task.speed if speed is None else speed
    if isinstance(task, LineTask):
        th = math.radians(task.heading_deg) - start_heading
        return np.array([v * math.cos(th), v * math.sin(th), 0.0]), np.zeros(3)
    if isinstance(task, CircleTask):
        sense = _sense(task)
        if task.rotate:  # velocity fixed in the body, the body turns with the tangent
            return np.array([v, 0.0, sense * v / task.radius]), np.zeros(3)
        a = sense * v * t / task.radius  # the tangent has turned by a; the body has not
        tangent = np.array([math.cos(a), math.sin(a)])
        normal = sense * (v**2 / task.radius) * np.array([-tangent[1], tangent[0]])
        return np.r_[v * tangent, 0.0], np.r_[normal, 0.0]
    raise ValueError("the nominal motion is defined for the paper's line and circle tasks")


def nominal_path(task: LineTask | CircleTask, start, t) -> np.ndarray:
    """World positions (len(t), 2) of the nominal motion from ``start`` (x, y, phi)."""
    t = np.atleast_1d(np.asarray(t, float))
    p0, phi0 = np.asarray(start[:2], float), float(start[2])
    if isinstance(task, LineTask):
        th = math.radians(task.heading_deg)
        return p0 + task.speed * t[:, None] * np.array([math.cos(th), math.sin(th)])
    if isinstance(task, CircleTask):
        sense = _sense(task)
        centre = p0 + sense * task.radius * to_world(phi0, np.array([0.0, 1.0]))
        a = sense * task.speed * t / task.radius
        rel = to_body(phi0, p0 - centre)  # in the start frame, then turned by a
        return centre + to_world(phi0 + a, np.broadcast_to(rel[:, None], (2, t.size))).T
    raise ValueError("the nominal motion is defined for the paper's line and circle tasks")
