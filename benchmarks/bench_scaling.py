"""How the planner's cost grows: with the horizon N and with the number of obstacles, for
the stage-wise path (Fatrop, the default) and the general one (IPOPT), in one run.

The pose task past two obstacles at N = 50, 100, 200, 400, planned round by round (per-iteration
time = the solve's time over its iterations, median of the repeats; the ratio N = 400 over
N = 100 also round by round); and the pose task to (2.4, 0.05, 0) past 2
obstacles and past a 4 x 4 lattice of 16 (N = 100): iterations and the share of the plan
spent outside the solver.

    .venv/bin/python benchmarks/bench_scaling.py [--repeats 7]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _stats import summary, write  # noqa: E402
from bench_guess import obstacles  # noqa: E402
from bench_peers import POSE  # noqa: E402

from omniwheel import Planner, PlannerOptions, load_robot, parse_request  # noqa: E402


def measure(planner, request, repeats, plans=None):
    """One request's figures over ``repeats`` plans (or over the ``plans`` given)."""
    if plans is None:
        planner.plan(request)
        plans = [planner.plan(request) for _ in range(repeats)]
    per_it = [p.solver.solve_time / max(1, p.solver.iterations) for p in plans]
    outside = [(p.solver.wall_time - p.solver.solve_time) / p.solver.wall_time for p in plans]
    return {"iterations": int(np.median([p.solver.iterations for p in plans])),
            "solve_s": summary([p.solver.solve_time for p in plans]),
            "per_iteration_s": summary(per_it), "outside_share": summary(outside),
            "T": plans[-1].duration, "solver": plans[-1].solver.name}


def interleaved(planner, horizons, repeats: int) -> dict:
    """The pose task at each horizon, planned round by round (one plan of each horizon a
    round, the order rotated), so that the host's drift falls on every horizon alike."""
    requests = {N: parse_request({**POSE, "intervals": N}) for N in horizons}
    for request in requests.values():
        planner.plan(request)
    plans: dict = {N: [] for N in horizons}
    order = list(horizons)
    for r in range(repeats):
        for N in order[r % len(order):] + order[:r % len(order)]:
            plans[N].append(planner.plan(requests[N]))
    return plans


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=7)
    args = ap.parse_args()
    robot = load_robot()
    planners = {"fatrop": Planner(robot), "ipopt": Planner(robot, PlannerOptions(solver="ipopt"))}
    out: dict = {"horizon": {}, "obstacles": {}}
    for name, planner in planners.items():
        rows, plans = {}, interleaved(planner, (50, 100, 200, 400), args.repeats)
        for N in (50, 100, 200, 400):
            rows[N] = measure(planner, None, args.repeats, plans[N])
            r = rows[N]
            print(f"{name} N={N}: {r['iterations']} it, "
                  f"{r['per_iteration_s']['median'] * 1e3:.2f} ms/it, "
                  f"solve {r['solve_s']['median'] * 1e3:.1f} ms, T = {r['T']:.5f}", flush=True)
        ratio = rows[400]["per_iteration_s"]["median"] / rows[100]["per_iteration_s"]["median"]
        by_round = summary([(a.solver.solve_time / a.solver.iterations)
                            / (b.solver.solve_time / b.solver.iterations)
                            for a, b in zip(plans[400], plans[100])])
        print(f"{name}: per iteration N=400 / N=100 = {ratio:.2f} (round by round: median "
              f"{by_round['median']:.2f}, {by_round['min']:.2f}..{by_round['max']:.2f})",
              flush=True)
        out["horizon"][name] = {"rows": {str(k): v for k, v in rows.items()},
                                "per_iteration_400_over_100": ratio,
                                "per_iteration_400_over_100_by_round": by_round}
        counts = {}
        for count in (2, 16):
            request = parse_request({"task": {"type": "pose", "goal": [2.4, 0.05, 0.0]},
                                     "obstacles": obstacles(count)})
            counts[count] = measure(planner, request, args.repeats)
            r = counts[count]
            print(f"{name} {count} obstacles: {r['iterations']} it, solve "
                  f"{r['solve_s']['median'] * 1e3:.1f} ms, outside the solver "
                  f"{100 * r['outside_share']['median']:.1f} %, T = {r['T']:.5f}", flush=True)
        out["obstacles"][name] = {str(k): v for k, v in counts.items()}
        out["obstacles"][name]["iterations_16_over_2"] = (
            counts[16]["iterations"] / counts[2]["iterations"])
    print(write("scaling", out))


if __name__ == "__main__":
    main()
