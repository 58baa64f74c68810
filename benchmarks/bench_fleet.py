"""Many robots in one plant process (issue 12): the fleet's mapped tick against stepping the
same plants one by one, in one run. Real-time factor: simulated seconds of the whole fleet per
wall second (each robot at the paper's 200 Hz PID, 5 RK4 substeps, realistic preset).

    .venv/bin/python benchmarks/bench_fleet.py [ROBOTS]
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _stats import machine, summary, write  # noqa: E402

from omniwheel import Plant, load_robot  # noqa: E402
from omniwheel.plant.fleet import Fleet  # noqa: E402


def main(count: int = 100) -> None:
    robot = load_robot()
    seeds = list(range(count))
    t0 = time.perf_counter()
    fleet = Fleet(robot, "realistic", seeds)
    build_fleet = time.perf_counter() - t0
    plants = [Plant(robot, "realistic", seed=s) for s in seeds]
    sp = np.tile(robot.kinematic_matrix @ [0.3, 0.1, 0.5], (count, 1))
    rates = {"one by one": [], "fleet (one mapped call per tick)": []}
    for _ in range(5):
        states = [p.initial_state() for p in plants]
        t0 = time.perf_counter()
        for _ in range(50):  # 1 s of simulated time in 20 ms steps
            states = [p.step(s, sp[i], 0.02) for i, (p, s) in enumerate(zip(plants, states))]
        rates["one by one"].append(1.0 / (time.perf_counter() - t0))
        fs = fleet.initial_states()
        t0 = time.perf_counter()
        for _ in range(50):
            fs = fleet.step(fs, sp, 0.02)
        rates["fleet (one mapped call per tick)"].append(1.0 / (time.perf_counter() - t0))
    same = all(a == b for a, b in zip(fs, states))
    out = {"machine": machine(), "robots": count, "fleet_build_s": build_fleet,
           "bit_identical": same, **{k: summary(v) for k, v in rates.items()}}
    write("fleet", out)
    base = summary(rates["one by one"])["median"]
    print(f"{count} robots, realistic, 200 Hz PID; bit-identical: {same}; fleet built in "
          f"{build_fleet:.2f} s")
    for k, v in rates.items():
        s = summary(v)
        print(f"| {k} | real-time factor {s['median']:.1f}x ({s['min']:.1f} to {s['max']:.1f}) "
              f"| {s['median'] / base:.2f}x one by one |")


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 100)
