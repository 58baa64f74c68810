"""Requests nobody tuned for, and what the planner does when Fatrop fails on one.

Part 1, the default planner (``auto``) on random poses anywhere around the robot: goals in a
3 m square centred on the start, headings to +-3 rad, 50 per seed (the generator of the
service's concurrency test, ``tests/test_services.py``, is seed 0). How many Fatrop answered
and how many fell back to IPOPT, the iterations, the wall time of each plan.

Part 2, IPOPT alone with its two barriers on the same poses and on ``bench_sweep.py``'s
random requests (seeds 11 to 14): the monotone barrier (the planner's ``cold`` options) and
the adaptive one (``rescue``, what a fallback runs), each request planned by both in turn.
Iterations, wall time, and how far apart the two optima are.

    .venv/bin/python benchmarks/bench_fallback.py [--seeds 0 1 2 3 4 5] [--skip-ipopt]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from _stats import summary, write
from bench_sweep import requests as sweep_requests
from omniwheel import PlanError, Planner, PlannerOptions, load_robot


def poses(seed: int, count: int = 50) -> list[dict]:
    rng = np.random.default_rng(seed)
    goals = rng.uniform([-1.5, -1.5, -3], [1.5, 1.5, 3], (count, 3))
    return [{"task": {"type": "pose", "goal": [float(g) for g in goal]}} for goal in goals]


def plan(planner, request) -> dict:
    t0 = time.perf_counter()
    try:
        traj = planner.plan(request)
    except PlanError as err:
        return {"error": err.code, "wall_s": time.perf_counter() - t0}
    return {"solver": traj.solver.name, "iterations": traj.solver.iterations,
            "T": traj.duration, "wall_s": time.perf_counter() - t0}


def percentiles(values) -> dict:
    p = np.percentile(values, [50, 90, 99, 100])
    return {"p50": float(p[0]), "p90": float(p[1]), "p99": float(p[2]), "max": float(p[3]),
            "sum": float(np.sum(values))}


def part_auto(robot, seeds) -> dict:
    auto = Planner(robot)
    auto.plan(poses(99, 1)[0])  # the structure built and compiled, outside the figures
    rows = []
    for seed in seeds:
        for k, request in enumerate(poses(seed)):
            row = {"seed": seed, "index": k, **plan(auto, request)}
            rows.append(row)
        mine = [r for r in rows if r["seed"] == seed]
        fell = [r["index"] for r in mine if r.get("solver") != "fatrop"]
        print(f"seed {seed}: Fatrop answered {50 - len(fell)} of 50, fell back on {fell}; "
              f"{sum(r['wall_s'] for r in mine):.1f} s in all", flush=True)
    fatrop = [r["iterations"] for r in rows if r.get("solver") == "fatrop"]
    fallbacks = [r for r in rows if r.get("solver") != "fatrop"]
    out = {"requests": len(rows), "fallbacks": len(fallbacks),
           "fallback_requests": [(r["seed"], r["index"]) for r in fallbacks],
           "fatrop_iterations": percentiles(fatrop),
           "wall_s": summary([r["wall_s"] for r in rows]),
           "fallback_wall_s": summary([r["wall_s"] for r in fallbacks]) if fallbacks else None,
           "rows": rows}
    print(f"auto: {len(rows) - len(fallbacks)} of {len(rows)} by Fatrop; Fatrop iterations "
          f"{out['fatrop_iterations']}; wall per plan median {out['wall_s']['median']:.3f} s "
          f"(max {out['wall_s']['max']:.2f} s)", flush=True)
    return out


def part_barriers(robot, seeds) -> dict:
    monotone = Planner(robot, PlannerOptions(solver="ipopt"))
    adaptive = Planner(robot, PlannerOptions(solver="ipopt"))
    items = [("pose anywhere", r) for seed in seeds for r in poses(seed)]
    items += [(item["kind"], item["request"]) for seed in (11, 12, 13, 14)
              for item in sweep_requests(24, seed)]
    rows = []
    for k, (kind, request) in enumerate(items):
        pair = {}
        for name in (("monotone", "adaptive") if k % 2 == 0 else ("adaptive", "monotone")):
            if name == "adaptive":
                pair[name] = _rescued(adaptive, request)
            else:
                pair[name] = plan(monotone, request)
        rows.append({"kind": kind, "request": request, **pair})
        if k % 50 == 49:
            print(f"  {k + 1} of {len(items)} requests", flush=True)
    out = {"requests": len(rows)}
    for name in ("monotone", "adaptive"):
        solved = [r[name] for r in rows if "T" in r[name]]
        out[name] = {"solved": len(solved),
                     "iterations": percentiles([s["iterations"] for s in solved]),
                     "wall_s": summary([s["wall_s"] for s in solved])}
    both = [r for r in rows if "T" in r["monotone"] and "T" in r["adaptive"]]
    rel = np.array([(r["adaptive"]["T"] - r["monotone"]["T"]) / r["monotone"]["T"]
                    for r in both])
    out["T_adaptive_over_monotone"] = {
        "shorter_by_1e-4": int((rel < -1e-4).sum()), "longer_by_1e-4": int((rel > 1e-4).sum()),
        "median": float(np.median(rel)), "min": float(rel.min()), "max": float(rel.max())}
    out["rows"] = rows
    for name in ("monotone", "adaptive"):
        print(f"IPOPT {name}: solved {out[name]['solved']} of {len(rows)}; iterations "
              f"{out[name]['iterations']}; wall median {out[name]['wall_s']['median']:.3f} s",
              flush=True)
    print(f"adaptive's T against monotone's: {out['T_adaptive_over_monotone']}")
    return out


def _rescued(planner: Planner, request) -> dict:
    """A plan on the options a fallback runs: the ``rescue`` variant for the cold solve."""
    shape_solver = planner.solver
    original = shape_solver.solve

    def solve(problem, setup, limits, warm, backoff, rescue=False):
        return original(problem, setup, limits, warm, backoff, True)
    shape_solver.solve = solve
    try:
        return plan(planner, request)
    finally:
        shape_solver.solve = original


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4, 5])
    ap.add_argument("--skip-ipopt", action="store_true", help="part 1 only")
    args = ap.parse_args()
    robot = load_robot()
    result = {"seeds": args.seeds, "auto": part_auto(robot, args.seeds)}
    if not args.skip_ipopt:
        result["barriers"] = part_barriers(robot, args.seeds)
    print(write("fallback", result))


if __name__ == "__main__":
    main()
