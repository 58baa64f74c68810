"""mpc: the OSQP MPC that tracks planned trajectories with wheel-speed setpoints.

    from omniwheel.mpc import Mpc, MpcSettings, run_closed_loop, run_open_loop
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

_EXPORTS = {
    "Mpc": "omniwheel.mpc.controller",
    "MpcSettings": "omniwheel.mpc.controller",
    "MpcTick": "omniwheel.mpc.controller",
    "WheelResponse": "omniwheel.mpc.identify",
    "identify": "omniwheel.mpc.identify",
    "Fault": "omniwheel.mpc.scenario",
    "RunResult": "omniwheel.mpc.scenario",
    "run_closed_loop": "omniwheel.mpc.scenario",
    "run_open_loop": "omniwheel.mpc.scenario",
}

__all__ = [
    "Fault",
    "Mpc",
    "MpcSettings",
    "MpcTick",
    "RunResult",
    "WheelResponse",
    "identify",
    "run_closed_loop",
    "run_open_loop",
]

if TYPE_CHECKING:
    from omniwheel.mpc.controller import Mpc, MpcSettings, MpcTick
    from omniwheel.mpc.identify import WheelResponse, identify
    from omniwheel.mpc.scenario import Fault, RunResult, run_closed_loop, run_open_loop


def __getattr__(name: str) -> Any:
    """The names above load on first use: importing one module of the package (the client's
    message models, say) does not import the solvers."""
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value
