"""Plant real-time factor: simulated seconds per wall second, realistic preset.

Runs the simulator as the plant process does (one ``step`` per 10 ms state sample, 2 PID
ticks each) for one robot and for ten robots stepped in turn, and, in the same run, the
baseline a hand-written script would use: the same CasADi tick function evaluated by CasADi's
virtual machine, called with NumPy arrays once per tick.

    python benchmarks/bench_plant.py [--seconds 10] [--repeats 5]
"""

from __future__ import annotations

import argparse

import numpy as np

from _stats import repeat, summary, write
from omniwheel.plant.robot import load_robot
from omniwheel.plant.simulator import Plant


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=10.0, help="simulated seconds per repeat")
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    robot = load_robot()
    sp = robot.kinematic_matrix @ [0.5 * np.cos(np.radians(210)), 0.5 * np.sin(np.radians(210)),
                                   0.3]
    steps = int(round(args.seconds / 0.01))

    one = Plant(robot, "realistic", seed=0)

    def run_one():
        s = one.initial_state()
        for _ in range(steps):
            s = one.step(s, sp, 0.01)

    fleet = [Plant(robot, "realistic", seed=k) for k in range(10)]

    def run_ten():
        states = [p.initial_state() for p in fleet]
        for _ in range(steps):
            states = [p.step(s, sp, 0.01) for p, s in zip(fleet, states)]

    tick = one.tick_function  # the uncompiled CasADi function
    params = one.params
    zero = np.zeros(one.n)
    base_steps = max(1, steps // 10)

    def run_baseline():
        z = one.initial_state().x
        for _ in range(2 * base_steps):
            z = np.asarray(tick(z, sp, zero, params)).ravel()

    t_one = repeat(run_one, args.repeats)
    t_ten = repeat(run_ten, args.repeats)
    t_base = repeat(run_baseline, args.repeats)
    rtf_one = [args.seconds / t for t in t_one]
    rtf_ten = [args.seconds / t for t in t_ten]  # all ten robots advanced by `seconds`
    rtf_base = [base_steps * 0.01 / t for t in t_base]
    result = {
        "simulated_s": args.seconds,
        "rtf_one_robot": summary(rtf_one),
        "rtf_ten_robots": summary(rtf_ten),
        "rtf_baseline_casadi_vm_per_tick": summary(rtf_base),
        "ratio_one_vs_baseline": summary(rtf_one)["median"] / summary(rtf_base)["median"],
    }
    path = write("plant_rtf", result)
    for key in ("rtf_one_robot", "rtf_ten_robots", "rtf_baseline_casadi_vm_per_tick"):
        s = result[key]
        print(f"{key:34s} median {s['median']:8.1f}x  IQR {s['q1']:.1f}..{s['q3']:.1f}  "
              f"range {s['min']:.1f}..{s['max']:.1f}")
    print(f"ratio one robot / baseline: {result['ratio_one_vs_baseline']:.1f}x   ({path})")


if __name__ == "__main__":
    main()
