"""The paper's 52,111-run PID grid: vectorised wall time against a per-run Python loop.

The baseline, measured in the same run, simulates a random sample of the same grid one run at
a time (the same step-response code called per gain set); its per-run time times 52,111 is the
loop's projected wall time.

    python benchmarks/bench_pid_grid.py [--repeats 5] [--sample 200]
"""

from __future__ import annotations

import argparse

import numpy as np

from _stats import repeat, summary, write
from omniwheel.plant.robot import load_robot
from omniwheel.plant.tuning import grid_search, paper_grid
from omniwheel.plant.wheel_air import WheelRig, settling, step_response


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--sample", type=int, default=200, help="runs in the per-run loop sample")
    args = ap.parse_args()
    rig = WheelRig.from_robot(load_robot(), "realistic")
    kp, ki, kd = paper_grid()
    t_grid = repeat(lambda: grid_search(rig), args.repeats)
    pick = np.random.default_rng(0).choice(kp.size, args.sample, replace=False)

    def loop():
        for i in pick:
            log = step_response(rig, kp[i], ki[i], kd[i])
            settling(log.t, log.speed_rpm, 170.0)

    t_loop = repeat(loop, max(1, args.repeats // 2))
    per_run = [t / args.sample for t in t_loop]
    projected = [p * kp.size for p in per_run]
    g, p = summary(t_grid), summary(projected)
    result = {"runs": int(kp.size), "grid_wall_s": g, "loop_per_run_s": summary(per_run),
              "loop_projected_wall_s": p, "sample": args.sample,
              "speedup": p["median"] / g["median"]}
    path = write("pid_grid", result)
    print(f"grid of {kp.size} runs: median {g['median']:.3f} s  IQR {g['q1']:.3f}..{g['q3']:.3f}"
          f"  range {g['min']:.3f}..{g['max']:.3f}")
    print(f"per-run loop ({args.sample} runs sampled): {summary(per_run)['median'] * 1e3:.2f} ms "
          f"per run, projected {p['median']:.1f} s for the grid")
    print(f"speedup: {result['speedup']:.0f}x   ({path})")


if __name__ == "__main__":
    main()
