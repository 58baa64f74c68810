"""The MPC's tick against the floor: the same QPs solved by bare OSQP, in one run.

For horizons 10, 25, 50 and 100 at 50 Hz: the paper's circle with rotation is tracked once
in closed loop on the realistic plant (seed 0), the measured states of every tick recorded;
then the ticks are replayed from a reset MPC (deterministic: the same QPs again), and each
tick's QP (its P, q, A, l, u and the warm start the MPC gave OSQP) is handed to a second,
bare OSQP object set up with the same settings: update, warm start, solve, nothing else.
The ratio is the median tick (everything: reference, linearisation, assembly, observer,
OSQP, gating) over the median bare update-and-solve.

    .venv/bin/python benchmarks/bench_mpc_floor.py [--horizons 10 25 50 100]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from _stats import summary, write

CIRCLE = {"task": {"type": "circle", "radius": 0.65, "speed": 1.0, "rotate": True}}


def floor_run(robot, response, traj, horizon: int) -> dict:
    from omniwheel.mpc.controller import Mpc, MpcSettings
    from omniwheel.mpc.scenario import run_closed_loop

    settings = MpcSettings(horizon=horizon)
    mpc = Mpc(robot, settings, response)
    inputs = []
    tick = mpc.tick

    def recording(t, pose, velocity):
        inputs.append((t, np.array(pose, float), np.array(velocity, float)))
        return tick(t, pose, velocity)
    mpc.tick = recording  # type: ignore[method-assign]
    run = run_closed_loop(robot, CIRCLE, mpc=mpc, trajectory=traj)
    summary_run = run.metrics()
    mpc.tick = tick  # type: ignore[method-assign]

    warm: list = []
    warm_start = mpc.solver.warm_start

    def capture(**kwargs):
        warm.append(kwargs)
        return warm_start(**kwargs)
    mpc.solver.warm_start = capture  # type: ignore[method-assign]
    bare = mpc.qp.osqp(settings)
    mpc.reset()
    mpc.set_trajectory(traj, 0.0)
    ticks, floors, modes, tick_solve, bare_solve = [], [], [], [], []
    for t, pose, velocity in inputs:
        warm.clear()
        out = mpc.tick(t, pose, velocity)
        ticks.append(out.timings["total"])
        modes.append(str(out.mode))
        qp = mpc.last_qp
        if qp is None or out.mode != "mpc":
            continue
        start = warm[-1] if warm else None
        t0 = time.perf_counter()
        bare.update(q=qp["q"], l=qp["l"], u=qp["u"], Px=qp["P"], Ax=qp["A"])
        if start is not None:
            bare.warm_start(**start)
        t1 = time.perf_counter()
        bare.solve(raise_error=False)
        floors.append(time.perf_counter() - t0)
        bare_solve.append(time.perf_counter() - t1)
        tick_solve.append(out.timings["solve"])
    tick_s, floor_s = summary(ticks), summary(floors)
    return {"horizon": horizon, "ticks": len(ticks), "tick_s": tick_s, "floor_s": floor_s,
            "tick_p99_s": float(np.percentile(ticks, 99)),
            "ratio": tick_s["median"] / floor_s["median"],
            "tick_osqp_solve_s": summary(tick_solve), "bare_osqp_solve_s": summary(bare_solve),
            "mpc_ticks": modes.count("mpc"),
            "rms_position_error_m": summary_run["rms_position_error_m"],
            "max_heading_error_deg": summary_run["max_heading_error_deg"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--horizons", type=int, nargs="*", default=[10, 25, 50, 100])
    args = ap.parse_args()
    from omniwheel.mpc.wheel_response import identify_wheel_response
    from omniwheel.planner import Planner
    from omniwheel.plant.robot import load_robot

    robot = load_robot()
    response = identify_wheel_response(robot, dt=0.02)
    traj = Planner(robot).plan(CIRCLE)
    out = {}
    for horizon in args.horizons:
        r = floor_run(robot, response, traj, horizon)
        out[str(horizon)] = r
        print(f"horizon {horizon}: tick {r['tick_s']['median'] * 1e3:.3f} ms (IQR "
              f"{r['tick_s']['q1'] * 1e3:.3f}..{r['tick_s']['q3'] * 1e3:.3f}), bare OSQP "
              f"{r['floor_s']['median'] * 1e3:.3f} ms: {r['ratio']:.2f}x (OSQP solve alone: "
              f"{r['tick_osqp_solve_s']['median'] * 1e3:.3f} in the tick, "
              f"{r['bare_osqp_solve_s']['median'] * 1e3:.3f} bare); "
              f"RMS {r['rms_position_error_m'] * 1e3:.2f} mm, "
              f"max heading {r['max_heading_error_deg']:.3f} deg", flush=True)
    print(write("mpc_floor", out))


if __name__ == "__main__":
    main()
