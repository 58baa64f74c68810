"""The baseline: a straightforward CasADi Opti formulation, rebuilt for every request.

Written the way CasADi's own examples (``race_car.py``, ``direct_multiple_shooting.py``)
write an optimal control problem: one ``Opti`` stack per request, the dynamics typed in a
Python loop of RK4 steps, ``opti.bounded`` constraints, IPOPT with its default options. It
uses the same eq. 5 model function, the same limits and the same grid, so the optimum is the
same problem's; only the engineering differs. Kept out of the package on purpose.
"""

from __future__ import annotations

import math

import casadi as ca
import numpy as np

from omniwheel.plant.model import Model
from omniwheel.plant.robot import Robot
from omniwheel.planner.request import CircleTask, PlanRequest, PoseTask


def solve(robot: Robot, request: PlanRequest, supply_fraction: float = 0.9,
          initial=None) -> dict:
    """Build and solve ``request`` (pose or circle tasks). ``initial``: optional dict with
    ``X`` (6, N+1) and ``T`` to start from. Returns T, X, U, iterations, status."""
    model = Model(robot)
    N = request.intervals
    n = model.n
    K = model.kinematic_matrix
    stall = robot.stall_wheel_torque
    ke = stall / robot.no_load_wheel_speed
    E = supply_fraction * stall
    wmax = min(robot.limits.wheel_speed, request.limits.wheel_speed or math.inf)
    tmax = min(robot.wheel_torque_limit, request.limits.wheel_torque or math.inf)
    x0 = np.r_[request.start_pose, request.start_velocity]

    opti = ca.Opti()
    X = opti.variable(6, N + 1)
    U = opti.variable(n, N)
    task = request.task
    if isinstance(task, PoseTask):
        T = opti.variable()
        opti.minimize(T)
        opti.subject_to(T >= 0.05)
    else:
        T = 2 * math.pi * task.radius * task.laps / task.speed
    dt = T / N
    f = model.ode_fn
    for k in range(N):
        k1 = f(X[:, k], U[:, k])
        k2 = f(X[:, k] + dt / 2 * k1, U[:, k])
        k3 = f(X[:, k] + dt / 2 * k2, U[:, k])
        k4 = f(X[:, k] + dt * k3, U[:, k])
        opti.subject_to(X[:, k + 1] == X[:, k] + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4))
    for k in range(N + 1):
        opti.subject_to(opti.bounded(-wmax, K @ X[3:6, k], wmax))
    for k in range(N):
        opti.subject_to(opti.bounded(-E, U[:, k] + ke * (K @ X[3:6, k]), E))
        opti.subject_to(opti.bounded(-E, U[:, k] + ke * (K @ X[3:6, k + 1]), E))
    opti.subject_to(opti.bounded(-tmax, U, tmax))
    reach = robot.body.footprint_radius
    for o in request.obstacles:
        clearance = o.radius + reach + request.margin
        for k in range(N + 1):
            opti.subject_to(ca.sumsqr(X[0:2, k] - ca.DM(o.center)) >= clearance**2)
    opti.subject_to(X[:, 0] == x0)
    if isinstance(task, PoseTask):
        opti.subject_to(X[:, N] == ca.DM([*task.goal, 0, 0, 0]))
    else:
        opti.minimize(_tracking_cost(X, U, dt, N, task, x0, tmax))
    if initial is not None:
        opti.set_initial(X, initial["X"])
        if isinstance(task, PoseTask):
            opti.set_initial(T, initial["T"])
    elif isinstance(task, PoseTask):  # the examples' guess: a straight line, T = 1
        opti.set_initial(T, 1.0)
        opti.set_initial(X[0:3, :], np.linspace(x0[:3], task.goal, N + 1).T)
    opti.solver("ipopt", {"print_time": False}, {"print_level": 0, "sb": "yes"})
    sol = opti.solve()
    stats = opti.stats()
    return {"T": float(sol.value(T)) if not isinstance(T, float) else T,
            "X": sol.value(X), "U": sol.value(U), "iterations": stats["iter_count"],
            "status": stats["return_status"]}


def _tracking_cost(X, U, dt, N, task: CircleTask, x0, tmax):
    """The same tracking objective as planner.problem (cross-track, heading, speed)."""
    sense = -1.0 if task.clockwise else 1.0
    phi0 = x0[2]
    t0 = np.array([math.cos(phi0), math.sin(phi0)])
    centre = x0[:2] + sense * task.radius * np.array([-t0[1], t0[0]])
    rel0 = x0[:2] - centre
    delta0 = phi0 - math.atan2(rel0[1], rel0[0])
    cost = 0
    stage = []
    for k in range(N + 1):
        x = X[:, k]
        c, s = ca.cos(x[2]), ca.sin(x[2])
        vw = ca.vertcat(c * x[3] - s * x[4], s * x[3] + c * x[4])
        rel = x[0:2] - centre
        dist = ca.sqrt(ca.sumsqr(rel) + 1e-12)
        radial = rel / dist
        tangent = sense * ca.vertcat(-radial[1], radial[0])
        want = ca.vertcat(math.cos(delta0) * radial[0] - math.sin(delta0) * radial[1],
                          math.sin(delta0) * radial[0] + math.cos(delta0) * radial[1])
        e_h = want[0] * s - want[1] * c if task.rotate else x[2] - phi0
        stage.append(1e4 * (dist - task.radius) ** 2 + 1e3 * e_h**2
                     + 10.0 * (ca.dot(vw, tangent) - task.speed) ** 2)
    for k in range(N):
        cost += 0.5 * dt * (stage[k] + stage[k + 1])
        cost += 1e-2 * dt * ca.sumsqr(U[:, k]) / tmax**2
    return cost
