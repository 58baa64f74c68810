"""The plans held fixed across refactors of the problem (issue 21): requests that between them
reach every constraint, cost and transcription, each solved by every solver that takes it.

``python tests/plan_cases.py`` writes ``tests/data/plans.json`` from the code as it is;
``tests/test_transcriptions.py`` holds later code to it (durations within 1e-6 relative,
iteration counts equal)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
RECORD = HERE / "data" / "plans.json"

OBSTACLES = [{"type": "circle", "center": [1.0, 0.2], "radius": 0.25},
             {"type": "circle", "center": [1.6, 0.9], "radius": 0.2}]
CASES = {
    "pose_time": {"task": {"type": "pose", "goal": [1.5, 0.5, 1.0]}, "intervals": 40},
    "pose_obstacles": {"task": {"type": "pose", "goal": [2.0, 0.5, 1.0]},
                       "obstacles": OBSTACLES, "intervals": 50},
    "pose_energy": {"task": {"type": "pose", "goal": [1.0, 0.3, 0.5], "duration": 3.0},
                    "objective": "energy", "intervals": 40},
    "pose_body_limits": {"task": {"type": "pose", "goal": [1.5, -0.4, 0.0]}, "intervals": 40,
                         "limits": {"body_speed": 0.8, "body_acceleration": 1.5}},
    "pose_collocation": {"task": {"type": "pose", "goal": [1.6, -0.3, 0.6]}, "intervals": 30,
                         "transcription": "collocation", "obstacles": OBSTACLES[:1]},
    "waypoints": {"task": {"type": "waypoints",
                           "points": [[0.8, 0.5], [1.6, 0.0, 0.5], [2.2, 0.6, 0.0]]},
                  "intervals": 60, "obstacles": [{"center": [1.2, 0.5], "radius": 0.1}]},
    "line_track": {"task": {"type": "line", "heading_deg": 30.0, "speed": 0.4, "duration": 2.5},
                   "intervals": 50},
    "line_time": {"task": {"type": "line", "heading_deg": -60.0, "speed": 0.4, "duration": 2.5},
                  "objective": "time", "intervals": 40},
    "circle_track_rotate": {"task": {"type": "circle", "radius": 0.65, "speed": 0.5,
                                     "rotate": True}, "intervals": 60},
    "circle_time": {"task": {"type": "circle", "radius": 0.5, "speed": 0.5, "rotate": False,
                             "clockwise": True}, "objective": "time", "intervals": 60},
}
SOLVERS = ("ipopt", "fatrop")


def solve_all() -> dict:
    """Every case with every solver that takes it: duration, iterations, final pose."""
    from omniwheel.planner import Planner, PlannerOptions
    from omniwheel.planner.request import PlanError
    from omniwheel.plant.robot import load_robot

    robot = load_robot()
    planners = {name: Planner(robot, PlannerOptions(solver=name)) for name in SOLVERS}
    out: dict = {}
    for case, request in CASES.items():
        for name, planner in planners.items():
            try:
                traj = planner.plan(request)
            except PlanError as exc:
                out[f"{case}/{name}"] = {"error": exc.code}
                continue
            out[f"{case}/{name}"] = {
                "duration": traj.duration, "iterations": traj.solver.iterations,
                "solver": traj.solver.name, "final_pose": traj.pose[-1].tolist()}
            print(case, name, out[f"{case}/{name}"], file=sys.stderr)
    return out


if __name__ == "__main__":
    RECORD.parent.mkdir(exist_ok=True)
    RECORD.write_text(json.dumps(solve_all(), indent=1) + "\n")
