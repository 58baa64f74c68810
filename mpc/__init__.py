"""mpc: the OSQP MPC that tracks planned trajectories with wheel-speed setpoints.

    from mpc import Mpc, MpcSettings, run_closed_loop, run_open_loop
"""

from mpc.controller import Mpc, MpcSettings, MpcTick
from mpc.identify import WheelResponse, identify
from mpc.scenario import Fault, RunResult, run_closed_loop, run_open_loop

__all__ = ["Fault", "Mpc", "MpcSettings", "MpcTick", "RunResult", "WheelResponse", "identify",
           "run_closed_loop", "run_open_loop"]
