"""omniwheel: optimal trajectories and MPC for omniwheel mobile robots (Kilin et al. 2017, eq. 5).

    import omniwheel

    robot = omniwheel.load_robot()                  # the paper's four-Mecanum prototype
    request = omniwheel.parse_request({"task": {"type": "pose", "goal": [1.0, 0.5, 0.3]}})
    plan = omniwheel.Planner(robot).plan(request)   # a typed Trajectory
    assert not omniwheel.check_trajectory(robot, plan, request)
    run = omniwheel.run_closed_loop(robot, request, trajectory=plan)  # MPC on the simulated wheels

The packages below keep one job each and depend in one direction
(``plant`` <- ``planner`` <- ``mpc`` <- ``bridge``); only ``bridge`` knows Zenoh.

- ``omniwheel.plant``: the robot file, the eq. 5 model, motors, PID and the simulator.
- ``omniwheel.planner``: optimal control on the eq. 5 dynamics, requests and their checker.
- ``omniwheel.mpc``: the OSQP MPC that tracks a plan with wheel-speed setpoints.
- ``omniwheel.bridge``: the Zenoh services, the serial bridge and the ``omniwheel`` command.

The names below load on first use, so ``import omniwheel`` (and ``omniwheel --version``) stays
cheap; each one is documented where it is defined.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from omniwheel._lazy import lazy_exports

__version__ = "0.2.0"

# public name -> the module that defines it
_EXPORTS = {
    "Robot": "omniwheel.plant.robot",
    "RobotFileError": "omniwheel.plant.robot",
    "OmniwheelError": "omniwheel.plant.errors",
    "load_robot": "omniwheel.plant.robot",
    "robot_from_dict": "omniwheel.plant.robot",
    "Model": "omniwheel.plant.model",
    "model_for": "omniwheel.plant.model",
    "Plant": "omniwheel.plant.simulator",
    "Preset": "omniwheel.plant.simulator",
    "Planner": "omniwheel.planner.planner",
    "PlannerOptions": "omniwheel.planner.options",
    "PlanError": "omniwheel.planner.request",
    "PlanRequest": "omniwheel.planner.request",
    "parse_request": "omniwheel.planner.request",
    "Trajectory": "omniwheel.planner.trajectory",
    "check_trajectory": "omniwheel.planner.checker",
    "Mpc": "omniwheel.mpc.controller",
    "MpcSettings": "omniwheel.mpc.controller",
    "RunResult": "omniwheel.mpc.scenario",
    "run_closed_loop": "omniwheel.mpc.scenario",
    "run_open_loop": "omniwheel.mpc.scenario",
}

__all__ = [
    "__version__",
    "Model", "Mpc", "MpcSettings", "OmniwheelError", "PlanError", "PlanRequest", "Planner", "PlannerOptions",
    "Plant", "Preset", "Robot", "RobotFileError", "RunResult", "Trajectory", "check_trajectory",
    "load_robot", "model_for", "parse_request", "robot_from_dict", "run_closed_loop",
    "run_open_loop",
]

if TYPE_CHECKING:
    from omniwheel.mpc.controller import Mpc, MpcSettings
    from omniwheel.mpc.scenario import RunResult, run_closed_loop, run_open_loop
    from omniwheel.planner.checker import check_trajectory
    from omniwheel.planner.planner import Planner
    from omniwheel.planner.options import PlannerOptions
    from omniwheel.planner.request import PlanError, PlanRequest, parse_request
    from omniwheel.planner.trajectory import Trajectory
    from omniwheel.plant.model import Model, model_for
    from omniwheel.plant.errors import OmniwheelError
    from omniwheel.plant.robot import Robot, RobotFileError, load_robot, robot_from_dict
    from omniwheel.plant.simulator import Plant, Preset


__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
