"""Robots unlike their file, identified, then planned and tracked with the fitted file at
minimum time (issue 24, goal 3).

Three true robots, each unlike the robot file in its own way, with no per-seed spread (the
robot is the one described here; seeds change the measurement noise only):

- ``heavier``: 50 % more platform mass and yaw inertia, and every gearbox 30 % stiffer
  (Coulomb friction);
- ``lighter``: 30 % less platform mass and yaw inertia, 30 % less viscous friction;
- ``worn wheel``: wheel 3's motor weaker (C_m -12 %, R +9 %), its gearbox stiffer (Coulomb
  +60 %, viscous +30 %) and its wheel 1.5 % smaller.

Each runs the excitation manoeuvre (in-process, States at 100 Hz) and is identified per
wheel (``omniwheel identify``'s fit); then ten minimum-time poses are planned with the
fitted file and tracked on the true robot, and, in the same run, planned and tracked with
the unfitted file. A run is ``done`` within 1 cm RMS and 0.5 deg.

    python benchmarks/bench_identified_robots.py [--runs 10] [--robots heavier lighter worn]
"""

from __future__ import annotations

import argparse
import dataclasses
import math

import numpy as np
from _stats import machine, summary, write

from omniwheel.mpc.scenario import run_closed_loop
from omniwheel.planner import Planner
from omniwheel.planner.excitation import excitation
from omniwheel.plant.identification import Measurements, identify
from omniwheel.plant.robot import Drive, load_robot

REST = {"task": {"type": "pose", "goal": [0.0, 0.0, 0.0]}}
GOAL_RMS, GOAL_HEADING_DEG = 0.01, 0.5


def unlike(robot, kind: str):
    """The true robot ``kind``: the file's, changed as the module says, without spread."""
    rz = dataclasses.replace(robot.realism, spread_resistance=0.0, spread_torque_constant=0.0,
                             spread_friction=0.0)
    body, wheels, m = robot.body, list(robot.wheels), robot.motor
    if kind == "heavier":
        body = dataclasses.replace(body, mass=1.5 * body.mass, inertia=1.5 * body.inertia)
        rz = dataclasses.replace(rz, friction_coulomb=1.3 * rz.friction_coulomb)
    elif kind == "lighter":
        body = dataclasses.replace(body, mass=0.7 * body.mass, inertia=0.7 * body.inertia)
        rz = dataclasses.replace(rz, friction_viscous=0.7 * rz.friction_viscous)
    elif kind == "worn":
        w = wheels[2]
        wheels[2] = dataclasses.replace(w, radius=0.985 * w.radius, drive=Drive(
            torque_constant=0.88 * m.torque_constant, resistance=1.09 * m.resistance,
            friction_coulomb=1.6 * rz.friction_coulomb,
            friction_viscous=1.3 * rz.friction_viscous))
    else:
        raise SystemExit(f"unknown robot {kind!r}: heavier, lighter or worn")
    return dataclasses.replace(robot, name=f"{robot.name}-{kind}", body=body,
                               wheels=tuple(wheels), realism=rz)


def goals(count: int) -> list[dict]:
    """``count`` minimum-time poses from the origin, reproducible."""
    rng = np.random.default_rng(24)
    out = []
    for _ in range(count):
        r, a = rng.uniform(0.6, 1.6), rng.uniform(-math.pi, math.pi)
        out.append({"task": {"type": "pose", "goal": [r * math.cos(a), r * math.sin(a),
                                                      float(rng.uniform(-2.5, 2.5))]}})
    return out


def tracked(file_robot, planner, true, task, seed) -> dict:
    run = run_closed_loop(file_robot, task, plant_robot=true, seed=seed, planner=planner)
    m = run.metrics()
    done = (m["rms_position_error_m"] <= GOAL_RMS
            and m["max_heading_error_deg"] <= GOAL_HEADING_DEG)
    return {"rms_mm": 1e3 * m["rms_position_error_m"], "heading_deg": m["max_heading_error_deg"],
            "duration_s": run.trajectory.duration, "done": bool(done)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=10)
    ap.add_argument("--robots", nargs="+", default=["heavier", "lighter", "worn"])
    ap.add_argument("--seed", type=int, default=1, help="the excitation run's noise seed")
    args = ap.parse_args()
    robot = load_robot()
    planner = Planner(robot)
    manoeuvre = excitation(planner)
    tasks = goals(args.runs)
    out = {"machine": machine(), "runs": args.runs, "robots": {}}
    for kind in args.robots:
        true = unlike(robot, kind)
        run = run_closed_loop(robot, REST, trajectory=manoeuvre, plant_robot=true,
                              sample_period=0.01, seed=args.seed)
        fit = identify(robot, Measurements.from_states(run.samples))
        fitted = fit.robot
        fitted_planner = Planner(fitted)
        rows = {"fitted": [], "file": []}
        for k, task in enumerate(tasks):
            seed = 100 + k
            rows["fitted"].append(tracked(fitted, fitted_planner, true, task, seed))
            rows["file"].append(tracked(robot, planner, true, task, seed))
            f, n = rows["fitted"][-1], rows["file"][-1]
            print(f"{kind:8s} pose {k + 1:2d}: fitted {'done' if f['done'] else 'MISS'} "
                  f"{f['rms_mm']:5.2f} mm {f['heading_deg']:.3f} deg ({f['duration_s']:.2f} s)"
                  f" | file {'done' if n['done'] else 'MISS'} {n['rms_mm']:5.2f} mm "
                  f"{n['heading_deg']:.3f} deg ({n['duration_s']:.2f} s)", flush=True)
        stall = {"true": true.stall_wheel_torques.tolist(),
                 "fitted": fitted.stall_wheel_torques.tolist(),
                 "file": robot.stall_wheel_torques.tolist()}
        out["robots"][kind] = {
            "estimates": fit.table(), "stall_torques": stall,
            **{name: {"done": sum(r["done"] for r in rs), "rms_mm": summary([r["rms_mm"]
                                                                          for r in rs]),
                      "heading_deg": summary([r["heading_deg"] for r in rs]), "runs": rs}
               for name, rs in rows.items()}}
        res = out["robots"][kind]
        print(f"{kind}: fitted file {res['fitted']['done']}/{args.runs} done (worst "
              f"{res['fitted']['rms_mm']['max']:.2f} mm, {res['fitted']['heading_deg']['max']:.3f}"
              f" deg); robot file {res['file']['done']}/{args.runs} (worst "
              f"{res['file']['rms_mm']['max']:.2f} mm, {res['file']['heading_deg']['max']:.3f} "
              "deg)", flush=True)
    print(f"wrote {write('identified_robots', out)}")


if __name__ == "__main__":
    main()
