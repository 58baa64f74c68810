"""Manoeuvres nobody tuned for: the default planner (Fatrop where it takes the shape) against
IPOPT alone on random requests, in one run.

24 requests from a fixed seed, five kinds in turn: pose, pose past an obstacle on the way,
three waypoints, a line (time, track, energy), a circle (track, time; with and without
rotation), random goals, headings, speeds and sizes. Each is planned twice by each planner
(the second, with the structure cached, is timed): duration, solver, iterations, solve time,
and the relative difference of the durations.

    .venv/bin/python benchmarks/bench_sweep.py [--count 24] [--seed 11]
"""

from __future__ import annotations

import argparse

import numpy as np

from _stats import write
from omniwheel import PlanError, Planner, PlannerOptions, load_robot


def requests(count: int, seed: int) -> list[dict]:
    rng = np.random.default_rng(seed)
    out = []
    for k in range(count):
        kind = ["pose", "pose_obstacle", "waypoints", "line", "circle"][k % 5]
        if kind.startswith("pose"):
            goal = [float(rng.uniform(0.5, 2.5)), float(rng.uniform(-1, 1)),
                    float(rng.uniform(-3, 3))]
            req = {"task": {"type": "pose", "goal": goal}}
            if kind == "pose_obstacle":
                middle = [goal[0] * 0.5 + float(rng.normal(0, 0.05)),
                          goal[1] * 0.5 + float(rng.normal(0, 0.05))]
                req["obstacles"] = [{"type": "circle", "center": middle, "radius": 0.15}]
        elif kind == "waypoints":
            req = {"task": {"type": "waypoints", "points": [
                [float(rng.uniform(0.3, 1.0) * (i + 1)), float(rng.uniform(-0.6, 0.6))]
                for i in range(3)]}}
        elif kind == "line":
            req = {"task": {"type": "line", "heading_deg": float(rng.uniform(0, 360)),
                            "speed": float(rng.uniform(0.2, 0.8)),
                            "duration": float(rng.uniform(1, 3))},
                   "objective": ["time", "track", "energy"][k % 3]}
        else:
            req = {"task": {"type": "circle", "radius": float(rng.uniform(0.4, 1.0)),
                            "speed": float(rng.uniform(0.3, 1.0)), "rotate": bool(k % 2)},
                   "objective": ["track", "time"][k % 2]}
        out.append({"kind": kind, "request": req})
    return out


def solve(planner, request) -> dict:
    try:
        planner.plan(request)
        t = planner.plan(request)
    except PlanError as err:
        return {"error": err.code}
    return {"T": t.duration, "solver": t.solver.name, "iterations": t.solver.iterations,
            "solve_s": t.solver.solve_time}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--count", type=int, default=24)
    ap.add_argument("--seed", type=int, default=11)
    args = ap.parse_args()
    robot = load_robot()
    auto, ipopt = Planner(robot), Planner(robot, PlannerOptions(solver="ipopt"))
    rows = []
    for k, item in enumerate(requests(args.count, args.seed)):
        a, b = solve(auto, item["request"]), solve(ipopt, item["request"])
        rel = abs(a["T"] - b["T"]) / b["T"] if "T" in a and "T" in b else None
        rows.append({**item, "default": a, "ipopt": b, "T_relative_difference": rel})
        print(f"{k:2d} {item['kind']:13s} {item['request'].get('objective', 'time'):6s} "
              f"default {a.get('solver', a.get('error'))} {a.get('iterations', 0):3d} it "
              f"{1e3 * a.get('solve_s', 0):6.1f} ms | ipopt {b.get('iterations', 0):3d} it "
              f"{1e3 * b.get('solve_s', 0):6.1f} ms | dT {rel if rel is None else f'{rel:.1e}'}",
              flush=True)
    ok = [r for r in rows if r["T_relative_difference"] is not None]
    faster = sum(r["default"]["solve_s"] < r["ipopt"]["solve_s"] for r in ok)
    agree = sum(r["T_relative_difference"] <= 1e-4 for r in ok)
    ratio = np.median([r["ipopt"]["solve_s"] / r["default"]["solve_s"] for r in ok])
    print(f"{len(ok)} of {len(rows)} solved by both; durations within 1e-4: {agree}; default "
          f"faster: {faster}; median IPOPT / default solve time: {ratio:.2f}")
    print(write("sweep", {"rows": rows, "agree_1e-4": agree, "default_faster": faster,
                          "median_ipopt_over_default": float(ratio)}))


if __name__ == "__main__":
    main()
