"""How much tracking reserve the planner must leave: accuracy against plan duration.

In-process closed loop (planner, MPC and the realistic plant, no transport) on the two
time-optimal tasks of the closed-loop goals, three plant seeds each, for a sweep of the
planner's supply fraction (the share of the supply voltage a plan may use; the rest is the
reserve in torque), the speed fraction held at its default. The first row is the planner as
it was before the envelope counted the friction (robot friction zero for the planner only),
at its old supply fraction 0.9: the baseline, measured in the same run.

    python benchmarks/bench_reserve.py

Results: benchmarks/results/reserve.json; the table in BENCHMARKS.md.
"""

from __future__ import annotations

import dataclasses
import json
import math

from _stats import summary, write

from omniwheel.mpc.controller import Mpc
from omniwheel.mpc.scenario import run_closed_loop
from omniwheel.plant.robot import load_robot
from omniwheel.planner import PlanError, Planner, PlannerOptions
from bench_closed_loop import POSE, WAYPOINTS

CASES = {"pose": POSE, "waypoints": WAYPOINTS}
SEEDS = (0, 1, 2)
SWEEP = [("no friction in the envelope (before)", 0.9, False),
         ("f = 1.00", 1.0, True), ("f = 0.95", 0.95, True), ("f = 0.90", 0.9, True),
         ("f = 0.85", 0.85, True)]


def main() -> int:
    robot = load_robot()
    frictionless = dataclasses.replace(robot, realism=dataclasses.replace(
        robot.realism, friction_coulomb=0.0, friction_viscous=0.0))
    mpc = Mpc(robot)
    rows = []
    for label, fraction, friction in SWEEP:
        planner = Planner(robot if friction else frictionless,
                          PlannerOptions(supply_fraction=fraction))
        for case, request in CASES.items():
            try:
                traj = planner.plan(request)
            except PlanError as err:  # a result too: this reserve gives no plan
                rows.append({"reserve": label, "supply_fraction": fraction, "case": case,
                             "friction": friction, "plan_error": str(err),
                             "meets_goals": False, "duration_s": math.nan})
                print(f"{label:38s} {case:9s} no plan: {err}", flush=True)
                continue
            rms, head = [], []
            for seed in SEEDS:
                run = run_closed_loop(robot, request, seed=seed, mpc=mpc, trajectory=traj)
                m = run.metrics()
                rms.append(1e3 * m["rms_position_error_m"])
                head.append(m["max_heading_error_deg"])
            row = {"reserve": label, "supply_fraction": fraction, "friction": friction,
                   "case": case, "duration_s": traj.duration, "rms_mm": summary(rms),
                   "max_heading_deg": summary(head),
                   "meets_goals": max(rms) <= 10.0 and max(head) <= 0.5}
            rows.append(row)
            print(f"{label:38s} {case:9s} T {traj.duration:.3f} s  RMS {max(rms):6.2f} mm "
                  f"(worst of {len(SEEDS)})  heading {max(head):.3f} deg  "
                  f"{'meets' if row['meets_goals'] else 'misses'} the goals", flush=True)
    base = {r["case"]: r["duration_s"] for r in rows if r["reserve"] == "f = 0.95"}
    for r in rows:
        r["duration_cost"] = r["duration_s"] / base[r["case"]] - 1.0  # against the default
    print(json.dumps([{k: r[k] for k in ("reserve", "case", "duration_cost")} for r in rows]))
    print(f"wrote {write('reserve', {'seeds': list(SEEDS), 'rows': rows})}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
