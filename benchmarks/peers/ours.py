"""The planner as one entrant among the peers, in a process of its own like them.

    python ours.py SPEC.json [auto|ipopt|fatrop]

Plans the spec's ``request`` (cold: ``plan(request)``, from the planner's guess) and, warm,
its ``moved_request`` (``plan(moved, warm=True)``, from the previous solution), with the
planner's default options or the solver named. ``solve_s`` is the planner's
``solve_time``: every solve of the plan (a plan whose check finds a limit crossed between
nodes is solved again, warm, with that limit tightened), inside the solver. The solution the
checker gets is the last solve's nodes, as the NLP has them.
"""

from __future__ import annotations

import json
import os
import sys

sys.path.insert(0, os.path.dirname(__file__))

import numpy as np  # noqa: E402
from serve import serve  # noqa: E402


def build(spec_path: str, variant: str):
    from omniwheel.planner import Planner, PlannerOptions
    from omniwheel.plant.robot import load_robot

    with open(spec_path) as f:
        spec = json.load(f)
    planner = Planner(load_robot(), PlannerOptions(solver=variant or "auto"))
    last: dict = {}
    sample = planner.solver.sample

    def keep(problem, setup, solution, dt):  # the NLP's own nodes, for the checker
        last["solution"] = solution
        return sample(problem, setup, solution, dt)
    planner.solver.sample = keep
    planner.plan(spec["request"])  # builds (and compiles) the shape's problem

    def solve(warm: bool, start, centre):
        traj = planner.plan(spec["moved_request"], warm=True) if warm else \
            planner.plan(spec["request"])
        s, stats = last["solution"], traj.solver
        return {"solve_s": stats.solve_time, "iterations": stats.iterations,
                "status": f"{stats.name}: {stats.return_status}", "success": True,
                "X": np.asarray(s["X"]).tolist(), "U": np.asarray(s["U"]).tolist(),
                "T": np.atleast_1d(s["T"]).tolist()}
    return solve


if __name__ == "__main__":
    serve(build)
