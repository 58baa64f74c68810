"""mpc: the OSQP MPC that tracks planned trajectories with wheel-speed setpoints.

    from omniwheel.mpc import Mpc, MpcSettings, run_closed_loop, run_open_loop
"""

from omniwheel.mpc.controller import Mpc, MpcSettings, MpcTick
from omniwheel.mpc.identify import WheelResponse, identify
from omniwheel.mpc.scenario import Fault, RunResult, run_closed_loop, run_open_loop

__all__ = ["Fault", "Mpc", "MpcSettings", "MpcTick", "RunResult", "WheelResponse", "identify",
           "run_closed_loop", "run_open_loop"]
