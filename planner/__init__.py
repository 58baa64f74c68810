"""planner: optimal control on the eq. 5 dynamics with wheel torque and speed limits.

    from omniwheel.planner import Planner, parse_request, check_trajectory
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from omniwheel._lazy import lazy_exports

_EXPORTS = {
    "Violation": "omniwheel.planner.checker",
    "check_trajectory": "omniwheel.planner.checker",
    "Planner": "omniwheel.planner.planner",
    "PlannerOptions": "omniwheel.planner.options",
    "EffectiveLimits": "omniwheel.planner.limits",
    "limits_for": "omniwheel.planner.limits",
    "PlanError": "omniwheel.planner.request",
    "PlanRequest": "omniwheel.planner.request",
    "parse_request": "omniwheel.planner.request",
    "Control": "omniwheel.planner.trajectory",
    "SolverStats": "omniwheel.planner.trajectory",
    "Trajectory": "omniwheel.planner.trajectory",
}

__all__ = [
    "Control",
    "EffectiveLimits",
    "PlanError",
    "PlanRequest",
    "Planner",
    "PlannerOptions",
    "SolverStats",
    "Trajectory",
    "Violation",
    "check_trajectory",
    "limits_for",
    "parse_request",
]

if TYPE_CHECKING:
    from omniwheel.planner.checker import Violation, check_trajectory
    from omniwheel.planner.planner import Planner
    from omniwheel.planner.options import PlannerOptions
    from omniwheel.planner.limits import EffectiveLimits, limits_for
    from omniwheel.planner.request import PlanError, PlanRequest, parse_request
    from omniwheel.planner.trajectory import Control, SolverStats, Trajectory


__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
