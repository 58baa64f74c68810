"""The end of a plan that ends moving (issue 24, part 3): the paper's circle of the ``track``
objective ends at 1 m/s. Before, the run ended there and the MPC service's stop braked the
robot to rest untracked; now the run goes on over a tail to rest (``Mpc.rest_tail``).

In-process (realistic plant, seeds 1-3), each way, the service's behaviour at the run's end
reproduced: the MPC is told to stop when its run is complete, and the plant runs on 1.5 s.
Reported per seed: the run's RMS position and max heading error (the run: the plan, and the
tail where there is one), the robot's largest distance from the circle after the plan's
end, and how far it travels from the plan's end.

    python benchmarks/bench_plan_end.py [--seeds 1 2 3] [--fractions 0.5 0.35 0.25]
"""

from __future__ import annotations

import argparse
import math

import numpy as np

from _stats import summary, write
from omniwheel.mpc import controller
from omniwheel.mpc.controller import Mpc
from omniwheel.mpc.scenario import run_closed_loop
from omniwheel.planner import Planner, parse_request
from omniwheel.plant.robot import load_robot

CIRCLE = {"task": {"type": "circle", "radius": 0.65, "speed": 1.0, "rotate": True}}


class ServiceMpc(Mpc):
    """An MPC that stops when its run is complete, as the MPC service does."""

    no_tail = False

    def rest_tail(self, trajectory):
        return 0.0 if self.no_tail else super().rest_tail(trajectory)

    def tick(self, t, pose, velocity):
        ref = self.reference
        if ref is not None and t - ref.t0 >= ref.end - 1e-9:
            self.stop()
        return super().tick(t, pose, velocity)


def circle_of(traj) -> tuple[float, float, float]:
    """Centre and radius of the circle through the plan's positions (least squares)."""
    P = traj.pose[:, :2]
    cx, cy, c = np.linalg.lstsq(np.c_[2 * P, np.ones(len(P))], (P**2).sum(1), rcond=None)[0]
    return cx, cy, math.sqrt(c + cx**2 + cy**2)


def one(robot, planner, traj, seed: int, fraction: float | None) -> dict:
    mpc = ServiceMpc(robot)
    mpc.no_tail = fraction is None
    if fraction is not None:
        controller.TAIL_DECELERATION = fraction
    tail = mpc.rest_tail(traj)
    run = run_closed_loop(robot, parse_request(CIRCLE), trajectory=traj, planner=planner,
                          seed=seed, mpc=mpc, extra_time=1.5)
    cx, cy, radius = circle_of(traj)
    inside = run.t <= traj.duration + tail + 1e-9
    after = run.t > traj.duration
    off = np.abs(np.hypot(run.pose[:, 0] - cx, run.pose[:, 1] - cy) - radius)
    heading = np.degrees(np.abs(run.heading_error))
    return {"seed": seed, "tail_s": tail,
            "rms_mm": 1e3 * float(np.sqrt(np.mean(run.position_error[inside] ** 2))),
            "heading_deg": float(heading[inside].max()),
            "heading_plan_deg": float(heading[run.t <= traj.duration].max()),
            "off_circle_mm": 1e3 * float(off[after].max()),
            "travel_m": float(np.sum(np.hypot(*np.diff(run.pose[after, :2], axis=0).T)))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    ap.add_argument("--fractions", type=float, nargs="+", default=[0.5, 0.35, 0.25])
    args = ap.parse_args()
    robot = load_robot()
    planner = Planner(robot)
    traj = planner.plan(CIRCLE)
    default = controller.TAIL_DECELERATION
    out = {}
    for fraction in [None, *args.fractions]:
        label = "hard stop" if fraction is None else f"tail at {fraction:g}"
        rows = [one(robot, planner, traj, seed, fraction) for seed in args.seeds]
        out[label] = {"runs": rows, **{k: summary([r[k] for r in rows]) for k in
                                       ("rms_mm", "heading_deg", "off_circle_mm",
                                        "travel_m")}}
        for r in rows:
            print(f"{label:12s} seed {r['seed']}: tail {r['tail_s']:.2f} s, RMS "
                  f"{r['rms_mm']:.2f} mm, max heading {r['heading_deg']:.3f} deg (plan "
                  f"{r['heading_plan_deg']:.3f}), off the circle after the plan's end "
                  f"{r['off_circle_mm']:.1f} mm, travelled {r['travel_m']:.2f} m", flush=True)
    controller.TAIL_DECELERATION = default
    print(f"wrote {write('plan_end', {'plan_duration_s': traj.duration, **out})}")


if __name__ == "__main__":
    main()
