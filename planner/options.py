"""How the planner solves (not what: that is the request): :class:`PlannerOptions`, apart from
the planner itself so that reading its defaults (``omniwheel robot show``) costs no solver."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

__all__ = ["PlannerOptions"]


@dataclass(frozen=True)
class PlannerOptions:
    """How the planner solves (not what: that is the request).

    supply_fraction : share of the supply voltage a plan may use for its torque-speed
        envelope (friction included); the rest is the tracking reserve in torque, headroom
        for the wheel PIDs and the MPC (default 0.95, chosen by measurement: docs/planner.md)
    speed_fraction : share of the robot's wheel speed limit a plan may use; the rest is the
        tracking reserve in speed. It must stay below the MPC's share
        (``mpc.controller.MpcSettings.speed_fraction``), which stays below the plant's 1
    tol : the NLP solver's convergence tolerance
    max_iter : the NLP solver's iteration limit
    solver : ``"auto"`` (default): Fatrop on the stage-wise form for the shapes it is faster
        on (multiple shooting without body limits, not a line at minimum time:
        ``planner.stagewise.takes``), IPOPT on
        the general form otherwise and whenever Fatrop fails (after at most
        ``AUTO_MAX_ITER`` iterations); ``"ipopt"``: IPOPT only; ``"fatrop"``: Fatrop on every
        multiple-shooting shape (an error for collocation)
    """

    supply_fraction: float = 0.95
    speed_fraction: float = 0.9
    tol: float = 1e-6
    max_iter: int = 1000
    solver: Literal["auto", "ipopt", "fatrop"] = "auto"
    #: s: run each Fatrop solve in a child process and stop it after this long (then IPOPT
    #: answers, in ``auto``): Fatrop can loop forever (``planner.fatrop_process``). None (the
    #: default): in this process, no deadline. The planner service sets it.
    fatrop_deadline: float | None = None
    #: s: the wall time one plan may take, every solve and tightening together; a plan that
    #: runs out is refused ``timeout``, saying what was tried. None (the default): no
    #: budget. The planner service sets one (docs/protocol.md).
    budget: float | None = None

    def __post_init__(self):
        if not 0 < self.supply_fraction <= 1:
            raise ValueError(f"supply_fraction must be in (0, 1], got {self.supply_fraction}")
        if not 0 < self.speed_fraction <= 1:
            raise ValueError(f"speed_fraction must be in (0, 1], got {self.speed_fraction}")
        if self.solver not in ("auto", "ipopt", "fatrop"):
            raise ValueError(f"solver must be 'auto', 'ipopt' or 'fatrop', got {self.solver!r}")
        if self.budget is not None and not self.budget > 0:
            raise ValueError(f"budget must be positive seconds or None, got {self.budget!r}")
        if self.fatrop_deadline is not None and not self.fatrop_deadline > 0:
            raise ValueError(f"fatrop_deadline must be positive seconds or None, got "
                             f"{self.fatrop_deadline!r}")
