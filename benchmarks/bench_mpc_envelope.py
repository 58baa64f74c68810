"""Variants of the MPC (issue 24 part 2) on the same plans and plant seeds: the wheel-loop
model (the default), the response model (``model=response``), its soft torque-speed
envelope (``model=response,envelope_weight=1000,envelope_supply=1.1``).

In-process (realistic plant): the goal matrix's four manoeuvres (time-optimal pose past two
obstacles, time-optimal waypoints, the paper's circle with rotation, the slalom), each plan
tracked on every seed by each variant of ``MpcSettings`` given. Reported per variant and
manoeuvre: runs outside 1 cm RMS or 0.5 deg, the worst RMS and heading error, ticks without
an accepted solution, OSQP iterations and the tick's wall time (median, p99; in-process,
one core: a comparison between variants, not the service's figure).

    python benchmarks/bench_mpc_envelope.py [--seeds 12] \\
        [--variants "" "model=response" "model=response,envelope_weight=1000"]
"""

from __future__ import annotations

import argparse

import numpy as np

from _stats import machine, summary, write
from bench_closed_loop import CASES
from omniwheel.mpc.controller import Mpc, MpcSettings
from omniwheel.mpc.scenario import run_closed_loop
from omniwheel.mpc.wheel_response import identify_wheel_response
from omniwheel.planner import Planner
from omniwheel.plant.robot import load_robot

REST = {"task": {"type": "pose", "goal": [0.0, 0.0, 0.0]}}  # a start; the plan is given
VARIANTS = ["", "model=response"]


def settings_of(spec: str) -> MpcSettings:
    """``name=value,...`` of MpcSettings' fields ("": the defaults)."""
    kw: dict = {}
    for part in filter(None, spec.split(",")):
        name, _, value = part.partition("=")
        kind = type(getattr(MpcSettings(), name.strip()))
        kw[name.strip()] = value.strip() if kind is str else kind(float(value))
    return MpcSettings(**kw)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=12)
    ap.add_argument("--variants", nargs="+", default=VARIANTS)
    args = ap.parse_args()
    robot = load_robot()
    planner = Planner(robot)
    response = identify_wheel_response(robot)
    plans = {name: planner.plan(request) for name, request in CASES}
    out = {"machine": machine(), "seeds": args.seeds, "variants": {}}
    for spec in args.variants:
        mpc = Mpc(robot, settings_of(spec), response=response)
        rows = {}
        for name, traj in plans.items():
            runs, iterations, walls = [], [], []
            for seed in range(args.seeds):
                run = run_closed_loop(robot, REST, trajectory=traj, mpc=mpc, seed=seed)
                m = run.metrics()
                runs.append({"seed": seed, "rms_mm": 1e3 * m["rms_position_error_m"],
                             "heading_deg": m["max_heading_error_deg"],
                             "failures": run.mpc_stats()["failures"]})
                iterations += [tk.iterations for tk in run.ticks if tk.mode.value == "mpc"]
                walls += [tk.timings["total"] for tk in run.ticks if "total" in tk.timings]
            misses = [r for r in runs if r["rms_mm"] > 10 or r["heading_deg"] > 0.5]
            rows[name] = {"misses": len(misses), "runs": runs,
                          "worst_rms_mm": max(r["rms_mm"] for r in runs),
                          "worst_heading_deg": max(r["heading_deg"] for r in runs),
                          "failures": sum(r["failures"] for r in runs),
                          "iterations": summary(iterations),
                          "iterations_p99": float(np.percentile(iterations, 99)),
                          "tick_ms": summary([1e3 * w for w in walls]),
                          "tick_p99_ms": 1e3 * float(np.percentile(walls, 99))}
            r = rows[name]
            print(f"{spec or 'default':42s} {name:9s} {r['misses']}/{args.seeds} outside, worst "
                  f"{r['worst_rms_mm']:.2f} mm {r['worst_heading_deg']:.3f} deg, "
                  f"{r['failures']} ticks without a solution, iterations "
                  f"{r['iterations']['median']:.0f} (p99 {r['iterations_p99']:.0f}), tick "
                  f"{r['tick_ms']['median']:.2f} ms (p99 {r['tick_p99_ms']:.2f})", flush=True)
        out["variants"][spec or "default"] = rows
        print(f"{spec or 'default'}: {sum(r['misses'] for r in rows.values())} of "
              f"{args.seeds * len(rows)} runs outside", flush=True)
    print(f"wrote {write('mpc_envelope', out)}")


if __name__ == "__main__":
    main()
