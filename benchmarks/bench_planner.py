"""Planner speed: first build, cached solve, warm replan, against a rebuilt Opti baseline.

Two problems at 100 intervals: a ``pose`` task past two obstacles (minimum time) and the
paper's circle with rotation (V = 1 m/s, R = 0.65 m, tracking). For each: the time of the
first-ever build (empty compile cache, in a fresh process), the solve time with the structure
cached, the warm replan after the start moved 5 cm, IPOPT iterations; and in the same run the
baseline (benchmarks/baseline_opti.py), rebuilt per request as CasADi's examples do, started
from the naive guess of those examples and from this planner's guess.

    python benchmarks/bench_planner.py [--repeats 10]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

import numpy as np

from _stats import summary, write

POSE = {"task": {"type": "pose", "goal": [2.0, 0.5, 1.0]},
        "obstacles": [{"type": "circle", "center": [1.0, 0.2], "radius": 0.25},
                      {"type": "circle", "center": [1.6, 0.9], "radius": 0.2}]}
CIRCLE = {"task": {"type": "circle", "radius": 0.65, "speed": 1.0, "rotate": True}}
CASES = {"pose_two_obstacles": POSE, "circle_with_rotation": CIRCLE}

_FIRST_BUILD = """
import json, sys, time
t0 = time.perf_counter()
from omniwheel.plant.robot import load_robot
from omniwheel.planner import Planner
planner = Planner(load_robot())
traj = planner.plan(json.loads(sys.argv[1]))
print(json.dumps({"build_s": traj.solver.build_time, "first_plan_s": time.perf_counter() - t0}))
"""


def first_build(request: dict, cache: str) -> dict:
    env = dict(os.environ, OMNIWHEEL_CACHE=cache)
    out = subprocess.run([sys.executable, "-c", _FIRST_BUILD, json.dumps(request)], env=env,
                         check=True, capture_output=True, text=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--baseline-repeats", type=int, default=3)
    args = ap.parse_args()
    sys.path.insert(0, os.path.dirname(__file__))
    import baseline_opti
    from omniwheel.plant.robot import load_robot
    from omniwheel.planner import Planner, parse_request

    robot = load_robot()
    results = {}
    for name, request in CASES.items():
        with tempfile.TemporaryDirectory() as cache:
            cold_cache = first_build(request, cache)  # compiles into the empty cache
            warm_cache = first_build(request, cache)  # a new process, the library on disk
        planner = Planner(robot)
        req = parse_request(request)
        planner.plan(req)  # structure built
        solve, wall, iters = [], [], []
        for _ in range(args.repeats):
            t = planner.plan(req)
            solve.append(t.solver.solve_time)
            wall.append(t.solver.wall_time)
            iters.append(t.solver.iterations)
        reference = planner.plan(req)
        moved = parse_request({**request, "start": {"pose": [0.05, 0.0, 0.0]}})
        warm_solve, warm_wall, warm_iters = [], [], []
        interleaved = []
        for _ in range(args.repeats):
            # the previous solution the replan starts from, timed too: the cold solve
            # interleaved with the replans is the ratio's baseline (the host's speed drifts)
            interleaved.append(planner.plan(req).solver.solve_time)
            t = planner.plan(moved, warm=True)
            warm_solve.append(t.solver.solve_time)
            warm_wall.append(t.solver.wall_time)
            warm_iters.append(t.solver.iterations)
        warm_T = t.duration
        cold_moved = planner.plan(moved)
        # a replan from where the robot got to, 0.6 s into the plan (moving): the warm start
        # keeps the rest of the previous plan
        mid = None
        if name == "pose_two_obstacles":
            s = reference.sample(np.array([0.6]))
            along = parse_request({**request, "start": {
                "pose": s["pose"][0].tolist(), "velocity": s["velocity"][0].tolist()}})
            mid_warm, mid_cold = [], []
            for _ in range(args.repeats):
                planner.plan(req)
                mid_warm.append(planner.plan(along, warm=True).solver)
                mid_cold.append(planner.plan(along).solver)
            mid = {"warm_solve_s": summary([m.solve_time for m in mid_warm]),
                   "cold_solve_s": summary([m.solve_time for m in mid_cold]),
                   "warm_iterations": mid_warm[-1].iterations,
                   "cold_iterations": mid_cold[-1].iterations}
        # baseline, rebuilt per request
        base = {}
        X_guess, T_guess = planner.initial_guess(req)
        for variant in ("examples_guess", "planner_guess"):
            initial = {"X": X_guess, "T": float(T_guess[0])}
            if variant == "examples_guess" and name == "pose_two_obstacles":
                initial = None  # a straight line and T = 1, as in the examples
            # (for the circle the examples have no guess of their own: both use the nominal)
            times, out = [], None
            for _ in range(args.baseline_repeats):
                t0 = time.perf_counter()
                try:
                    out = baseline_opti.solve(robot, req, initial=initial)
                except RuntimeError as exc:  # did not converge
                    out = {"T": float("nan"), "iterations": -1, "status": str(exc)[-60:]}
                times.append(time.perf_counter() - t0)
            base[variant] = {"wall_s": summary(times), "T": out["T"],
                             "iterations": out["iterations"], "status": out["status"]}
        T = reference.duration
        results[name] = {
            "T": T,
            "first_build_cold_cache_s": cold_cache["build_s"],
            "first_plan_cold_cache_s": cold_cache["first_plan_s"],
            "first_build_warm_cache_s": warm_cache["build_s"],
            "cached_solve_s": summary(solve), "cached_plan_wall_s": summary(wall),
            "iterations": int(np.median(iters)),
            "warm_replan_solve_s": summary(warm_solve), "warm_replan_wall_s": summary(warm_wall),
            "cold_interleaved_solve_s": summary(interleaved),
            "warm_over_cold": summary(warm_solve)["median"] / summary(interleaved)["median"],
            "warm_iterations": int(np.median(warm_iters)),
            "warm_T": warm_T, "cold_T_after_move": cold_moved.duration,
            "cold_iterations_after_move": cold_moved.solver.iterations,
            "baseline": base, "replan_mid_plan": mid,
        }
        b = base["planner_guess"]
        results[name]["speedup_vs_baseline_planner_guess"] = (
            b["wall_s"]["median"] / summary(wall)["median"])
        results[name]["T_relative_difference_vs_baseline"] = abs(b["T"] - T) / T
        eg = base["examples_guess"]
        results[name]["speedup_vs_baseline_examples_guess"] = (
            eg["wall_s"]["median"] / summary(wall)["median"])
    path = write("planner", results)
    for name, r in results.items():
        print(f"== {name}: T = {r['T']:.5f} s")
        print(f"  first build (cold cache) {r['first_build_cold_cache_s']:.2f} s, "
              f"(warm cache) {r['first_build_warm_cache_s']:.3f} s")
        s, w = r["cached_solve_s"], r["cached_plan_wall_s"]
        print(f"  cached: solve median {s['median'] * 1e3:.1f} ms (IQR {s['q1'] * 1e3:.1f}.."
              f"{s['q3'] * 1e3:.1f}), plan wall {w['median'] * 1e3:.1f} ms, {r['iterations']} it")
        s, w = r["warm_replan_solve_s"], r["warm_replan_wall_s"]
        print(f"  warm replan: solve median {s['median'] * 1e3:.1f} ms (IQR {s['q1'] * 1e3:.1f}.."
              f"{s['q3'] * 1e3:.1f}), wall {w['median'] * 1e3:.1f} ms, {r['warm_iterations']} it"
              f" (cold after move: {r['cold_iterations_after_move']} it); cold interleaved "
              f"{r['cold_interleaved_solve_s']['median'] * 1e3:.1f} ms: ratio "
              f"{r['warm_over_cold']:.2f}")
        if r["replan_mid_plan"]:
            m = r["replan_mid_plan"]
            print(f"  replan 0.6 s into the plan: warm {m['warm_solve_s']['median'] * 1e3:.1f} ms"
                  f" ({m['warm_iterations']} it), cold {m['cold_solve_s']['median'] * 1e3:.1f} ms"
                  f" ({m['cold_iterations']} it)")
        for v, b in r["baseline"].items():
            print(f"  baseline ({v}): {b['wall_s']['median']:.3f} s, T = {b['T']:.5f}, "
                  f"{b['iterations']} it, {b['status']}")
        print(f"  speedup vs baseline (same guess) {r['speedup_vs_baseline_planner_guess']:.1f}x,"
              f" vs examples' guess {r['speedup_vs_baseline_examples_guess']:.1f}x; "
              f"T differs by {r['T_relative_difference_vs_baseline']:.2e}")
    print(path)


if __name__ == "__main__":
    main()
