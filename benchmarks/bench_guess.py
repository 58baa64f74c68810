"""Python outside the solver (issue 12, first part): the polyline guess and the guess torques,
vectorised, against the loops they replaced (kept in tests/legacy_guess.py and inline here),
and the share of a plan spent outside IPOPT, at 2 and 16 obstacles, in one run.

    .venv/bin/python benchmarks/bench_guess.py
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from _stats import machine, repeat, summary, write  # noqa: E402

import legacy_guess  # noqa: E402
from omniwheel import Planner, load_robot, parse_request  # noqa: E402
from omniwheel.planner.guess import polyline  # noqa: E402


def obstacles(count: int) -> list[dict]:
    if count == 2:
        return [{"center": [1.0, 0.2], "radius": 0.25}, {"center": [1.8, -0.3], "radius": 0.2}]
    return [{"center": [0.4 + 0.5 * (k % 4), -0.6 + 0.4 * (k // 4)], "radius": 0.1}
            for k in range(count)]


def loop_torques(planner, setup, problem):
    """The guess torques as computed before: one dynamics call per interval."""
    X = setup.guess_X
    h = np.diff(problem.knot_times(setup.durations_guess))
    xi = X[3:6]
    xi_dot = np.diff(xi, axis=1) / h
    M, K = planner.model.mass_matrix, planner.model.kinematic_matrix
    pinv = np.linalg.pinv(K.T)
    U = np.zeros((problem.n, problem.shape.total_intervals))
    for k in range(U.shape[1]):
        free = np.array(planner.model.dynamics_fn(xi[:, k], np.zeros(problem.n))).ravel()
        U[:, k] = pinv @ (M @ (xi_dot[:, k] - free))
    return U


def main() -> None:
    robot = load_robot()
    planner = Planner(robot)
    reach = robot.body.footprint_radius
    out = {"machine": machine()}
    for count in (2, 16):
        request = parse_request({"task": {"type": "pose", "goal": [2.4, 0.05, 0.0]},
                                 "obstacles": obstacles(count)})
        limits = planner.limits(request)
        setup = planner.tasks.setup(request, limits)
        problem, _ = planner._problem("fatrop", setup.shape)
        centers = np.array([o.center for o in request.obstacles])
        radii = np.array([o.radius + reach + request.margin for o in request.obstacles])
        start, goal = np.zeros(2), np.array([2.4, 0.05])
        rows = {
            "polyline, loop (before)": repeat(
                lambda: legacy_guess.polyline(start, goal, centers, radii), 15),
            "polyline, vectorised": repeat(lambda: polyline(start, goal, centers, radii), 15),
            "guess torques, loop (before)": repeat(
                lambda: loop_torques(planner, setup, problem), 15),
            "guess torques, one mapped call": repeat(
                lambda: planner.solver._guess_torques(setup, problem), 15),
        }
        planner.plan(request)  # the problem built and compiled
        plans = [planner.plan(request) for _ in range(7)]
        outside = [(p.solver.wall_time - p.solver.solve_time) / p.solver.wall_time for p in plans]
        out[f"{count}_obstacles"] = {
            **{k: summary(v) for k, v in rows.items()},
            "plan_wall_s": summary([p.solver.wall_time for p in plans]),
            "outside_solver_share": summary(outside),
            "iterations": plans[0].solver.iterations}
        print(f"{count} obstacles ({plans[0].solver.iterations} {plans[0].solver.name} iterations):")
        for k, v in rows.items():
            s = summary(v)
            print(f"| {k} | {1e3 * s['median']:.3f} ms | {1e3 * s['min']:.3f} to "
                  f"{1e3 * s['max']:.3f} ms |")
        s = summary(outside)
        w = summary([p.solver.wall_time for p in plans])
        print(f"| cached plan, wall | {1e3 * w['median']:.1f} ms | outside the solver "
              f"{100 * s['median']:.1f} % ({100 * s['min']:.1f} to {100 * s['max']:.1f}) |")
    write("guess", out)


if __name__ == "__main__":
    main()
