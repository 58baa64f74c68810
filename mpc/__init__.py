"""mpc: the OSQP MPC that tracks planned trajectories with wheel-speed setpoints.

    from omniwheel.mpc import Mpc, MpcSettings, run_closed_loop, run_open_loop
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from omniwheel._lazy import lazy_exports

_EXPORTS = {
    "Mpc": "omniwheel.mpc.controller",
    "MpcSettings": "omniwheel.mpc.controller",
    "MpcTick": "omniwheel.mpc.controller",
    "WheelResponse": "omniwheel.mpc.wheel_response",
    "identify_wheel_response": "omniwheel.mpc.wheel_response",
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
    "identify_wheel_response",
    "run_closed_loop",
    "run_open_loop",
]

if TYPE_CHECKING:
    from omniwheel.mpc.controller import Mpc, MpcSettings, MpcTick
    from omniwheel.mpc.wheel_response import WheelResponse, identify_wheel_response
    from omniwheel.mpc.scenario import Fault, RunResult, run_closed_loop, run_open_loop


__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
