"""planner: optimal control on the eq. 5 dynamics with wheel torque and speed limits.

    from omniwheel.planner import Planner, parse_request, check_trajectory
"""

from omniwheel.planner.checker import Violation, check_trajectory
from omniwheel.planner.core import Planner, PlannerOptions
from omniwheel.planner.limits import EffectiveLimits, limits_for
from omniwheel.planner.request import PlanError, PlanRequest, parse_request
from omniwheel.planner.trajectory import Control, SolverStats, Trajectory

__all__ = [
    "Control", "EffectiveLimits", "PlanError", "PlanRequest", "Planner", "PlannerOptions",
    "SolverStats", "Trajectory", "Violation", "check_trajectory", "limits_for", "parse_request",
]
