"""One solve of a cached problem: bounds and parameters filled from the setup and limits,
the initial guess (cold from the setup, warm from the previous solution of the shape), IPOPT,
and the solution sampled into a trajectory at the request's dt."""

from __future__ import annotations

import math
import time

import numpy as np
from omniwheel.planner.fatrop_process import IsolatedFatrop
from omniwheel.planner.limits import EffectiveLimits
from omniwheel.planner.problem import Problem
from omniwheel.planner.propagate import Propagator
from omniwheel.planner.request import PlanError
from omniwheel.planner.stagewise import StageProblem
from omniwheel.planner.stages import (
    BODY_SPEED,
    OBSTACLE,
    WHEEL_SPEED,
    WHEEL_TORQUE,
    Shape,
    backed_off,
    constraint_bounds,
    parameter_values,
    state_bounds,
)
from omniwheel.planner.tasks import Setup
from omniwheel.planner.trajectory import Control, SolverStats, Trajectory
from omniwheel.plant.model import Model
from omniwheel.plant.robot import Robot

__all__ = ["TIGHTENINGS", "Solver", "ipopt_options", "shifted"]

_SUCCESS = {"Solve_Succeeded", "Solved_To_Acceptable_Level"}
_INFEASIBLE = {"Infeasible_Problem_Detected"}
#: how many times a plan whose check finds a limit violated is solved again, warm, with that
#: limit's back-off tightened (``planner.stages.tighten``)
TIGHTENINGS = 3


def ipopt_options(tol: float, max_iter: int, shape: Shape,
                  max_wall_time: float | None = None) -> dict:
    """IPOPT settings, measured on the benchmark problems (BENCHMARKS.md): the monotone
    barrier update takes a third fewer iterations than the adaptive default, from mu = 1e-2
    for minimum-time and energy problems and from 1e-4 for tracking (45 -> 23 iterations on
    the paper's circle); primal feasibility is held to 1e-9 so that limits hold to 1e-6
    relative. The ``rescue`` variant answers a cold request Fatrop failed on (``auto``):
    there the monotone barrier, down at its floor after some 20 iterations, crawls (517 to
    698 iterations, 2.4 to 5 s, on three of 50 random poses), where IPOPT's adaptive one
    takes 36 to 127; over 396 random requests, p99 96 iterations against 449 (BENCHMARKS.md,
    "The fallback's barrier")."""
    base = {"print_time": False, "ipopt.print_level": 0, "ipopt.sb": "yes",
            "ipopt.tol": tol, "ipopt.max_iter": max_iter,
            "ipopt.acceptable_tol": 1e-5, "ipopt.acceptable_iter": 5,
            "ipopt.constr_viol_tol": 1e-9, "ipopt.acceptable_constr_viol_tol": 1e-9,
            "ipopt.mu_strategy": "monotone",
            "ipopt.mu_init": 1e-4 if shape.objective == "track" else 1e-2,
            "ipopt.linear_solver": "mumps"}
    if max_wall_time is not None:  # the plan's budget (PlannerOptions.budget)
        base["ipopt.max_wall_time"] = float(max_wall_time)
    warm = dict(base)
    warm.update({"ipopt.warm_start_init_point": "yes", "ipopt.mu_init": 1e-5,
                 "ipopt.warm_start_bound_push": 1e-7, "ipopt.warm_start_mult_bound_push": 1e-7,
                 "ipopt.warm_start_slack_bound_push": 1e-7})
    return {"cold": base, "warm": warm, "rescue": {**base, "ipopt.mu_strategy": "adaptive"}}


class Solver:
    """Solves the problems of one robot and keeps each shape's last solution (warm starts)."""

    def __init__(self, robot: Robot, model: Model, propagator: Propagator):
        self.robot = robot
        self.model = model
        self.propagator = propagator
        self._last: dict[Shape, dict] = {}
        self._last_stagewise: dict[Shape, np.ndarray] = {}
        #: an :class:`omniwheel.planner.fatrop_process.IsolatedFatrop`, or None: Fatrop in-process
        self.isolated: IsolatedFatrop | None = None

    def solve(self, problem: Problem, setup: Setup, limits: EffectiveLimits, warm: bool,
              backoff: dict, rescue: bool = False):
        """One IPOPT solve of the general form: cold from the setup's guess, or warm from the
        previous solution of the shape (primal and dual, its start blended to the new one).
        ``rescue``: a cold solve takes the ``rescue`` options (:func:`ipopt_options`): the
        request is one Fatrop failed on. Raises PlanError (``infeasible``,
        ``solver_failed``)."""
        nlp = problem.nlp
        a = self._general_arrays(problem, setup, limits, backoff)
        previous = self._last.get(setup.shape) if warm else None
        if previous is not None:
            a["x0"] = previous["x"].copy()
            # the start moved: blend the displacement into the guess, fading to zero at the
            # end, so that the warm point is nearly feasible again
            X = nlp.get(a["x0"], "X").copy()
            X += np.outer(setup.start - X[:, 0], np.linspace(1.0, 0.0, X.shape[1]))
            nlp.set_w(a, "x0", "X", X)
            a.update(lam_x0=previous["lam_x"], lam_g0=previous["lam_g"])
            variant = "warm"
        else:
            nlp.set_w(a, "x0", "U", self._guess_torques(setup, problem))
            if setup.shape.transcription == "collocation":
                nlp.set_w(a, "x0", "Xc", self._collocation_guess(setup, problem))
            variant = "rescue" if rescue else "cold"
        return self._run_ipopt(problem, setup, variant, a)

    def _general_arrays(self, problem: Problem, setup: Setup, limits: EffectiveLimits,
                        backoff: dict) -> dict:
        """x0 (the setup's guess of states and durations), bounds and parameters of one
        solve of the general form."""
        nlp, shape = problem.nlp, setup.shape
        a = nlp.new_arrays()
        lbX, ubX = state_bounds(setup, problem.node_of_phase_end)
        nlp.set_w(a, "lbx", "X", lbX)
        nlp.set_w(a, "ubx", "X", ubX)
        nlp.set_w(a, "x0", "X", setup.guess_X)
        tau = backed_off(limits, backoff, WHEEL_TORQUE)
        nlp.set_w(a, "lbx", "U", -tau)
        nlp.set_w(a, "ubx", "U", tau)
        if shape.free_time:
            nlp.set_w(a, "lbx", "T", setup.duration_bounds[0])
            nlp.set_w(a, "ubx", "T", setup.duration_bounds[1])
            nlp.set_w(a, "x0", "T", setup.durations_guess)
        else:
            nlp.set_p(a, "T", setup.fixed_durations)
        for name, value in parameter_values(shape, setup, limits, backoff).items():
            nlp.set_p(a, name, value)
        for name, (lo, hi) in constraint_bounds(shape, limits, backoff,
                                                setup.winding).items():
            nlp.set_g(a, name, lo, hi)
        # the start is fixed: its own rows constrain nothing the solver chooses, and a start
        # on a limit (a replan from the middle of a plan) would be infeasible against the
        # back-off. Node 0 is the first entry of each node-wise group (and the first of
        # each obstacle's row in the obstacle group, stored column-major)
        first = {WHEEL_SPEED: self.model.n, BODY_SPEED: 1 if shape.body_speed else 0,
                 OBSTACLE: shape.obstacle_slots}
        for name, count in first.items():
            if count:
                rows = nlp.g_slice(name)
                a["lbg"][rows.start:rows.start + count] = -np.inf
                a["ubg"][rows.start:rows.start + count] = np.inf
        return a

    def _run_ipopt(self, problem: Problem, setup: Setup, variant: str, a: dict):
        """IPOPT from the arrays ``a``; its solution kept for the next warm start."""
        nlp, shape = problem.nlp, setup.shape
        solver = nlp.solver(variant)
        t0 = time.perf_counter()
        res = solver(**a)
        elapsed = time.perf_counter() - t0
        st = solver.stats()
        status = st.get("return_status", "")
        if status in _INFEASIBLE:
            raise PlanError("infeasible", "no trajectory keeps every limit and constraint "
                                          f"(IPOPT: {status})")
        if status == "Maximum_WallTime_Exceeded":
            raise PlanError("timeout", f"IPOPT ran out of the plan's budget after "
                                       f"{st.get('iter_count', 0)} iterations")
        if status not in _SUCCESS:
            raise PlanError("solver_failed", f"the solver stopped with {status} after "
                                             f"{st.get('iter_count', 0)} iterations")
        x = np.array(res["x"]).ravel()
        self._last[shape] = {"x": x, "lam_x": np.array(res["lam_x"]).ravel(),
                             "lam_g": np.array(res["lam_g"]).ravel()}
        stats = SolverStats(name="ipopt", iterations=int(st.get("iter_count", 0)),
                            solve_time=elapsed, transcription=shape.transcription,
                            intervals=shape.total_intervals, warm_start=variant == "warm", return_status=status)
        solution = {"X": nlp.get(x, "X"), "U": nlp.get(x, "U"),
                    "T": nlp.get(x, "T").ravel() if shape.free_time else setup.fixed_durations}
        return solution, stats

    def solve_stagewise(self, problem: StageProblem, setup: Setup, limits: EffectiveLimits,
                        backoff: dict, warm: bool):
        """One Fatrop solve of the stage-wise form: cold from the setup's guess, or warm from
        the previous solution of the shape (its start blended to the new one). Raises
        PlanError as :meth:`solve` does; the planner falls back to IPOPT on
        ``solver_failed``."""
        previous = self._last_stagewise.get(setup.shape) if warm else None
        guess_U = self._guess_torques(setup, problem) if previous is None else None
        a = problem.arrays(setup, limits, backoff, guess_U)
        variant = "cold"
        if previous is not None:
            Z, V = shifted(problem, *problem.unpack(previous), setup.start)
            Z[:6] += np.outer(setup.start - Z[:6, 0], np.linspace(1.0, 0.0, Z.shape[1]))
            a["x0"] = problem.pack(Z, V)
            variant = "warm"
        if self.isolated is not None:  # in a child process, within a deadline
            x, st = self.isolated.solve(problem, variant, a)
            elapsed = st["solve_time"]
        else:
            solver = problem.nlp.solver(variant)
            t0 = time.perf_counter()
            try:
                res = solver(**a)
            except RuntimeError as exc:  # Fatrop asserts on what it cannot factorise
                raise PlanError("solver_failed",
                                f"Fatrop stopped: {str(exc).splitlines()[-1]}") from exc
            elapsed = time.perf_counter() - t0
            st = solver.stats()
            x = np.array(res["x"]).ravel()
        iterations = int(st.get("iter_count", 0))
        if not st.get("success", False):
            raise PlanError("solver_failed", f"Fatrop stopped ({st.get('return_status')}, "
                                             f"{st.get('unified_return_status')}) after "
                                             f"{iterations} iterations")
        self._last_stagewise[setup.shape] = x
        stats = SolverStats(name="fatrop", iterations=iterations, solve_time=elapsed,
                            transcription=setup.shape.transcription,
                            intervals=setup.shape.total_intervals,
                            warm_start=variant == "warm",
                            return_status=str(st.get("unified_return_status", "")))
        return problem.solution(x), stats

    def _guess_torques(self, setup: Setup, problem: Problem | StageProblem) -> np.ndarray:
        """Inverse dynamics of the guess, least norm: tau = K^+T M (xi_dot - xi_dot_free)."""
        X = setup.guess_X
        knots = problem.knot_times(setup.durations_guess)
        h = np.diff(knots)
        xi = X[3:6]
        xi_dot = np.diff(xi, axis=1) / h
        M, K = self.model.mass_matrix, self.model.kinematic_matrix
        pinv = np.linalg.pinv(K.T)
        N = problem.shape.total_intervals
        # every interval at once: a CasADi function called on N columns evaluates each
        free = np.array(self.model.dynamics_fn(xi[:, :N], np.zeros((problem.n, N))))
        U = pinv @ (M @ (xi_dot[:, :N] - free))
        return np.clip(U, -0.9 * self.robot.wheel_torque_limit, 0.9 * self.robot.wheel_torque_limit)

    def _collocation_guess(self, setup: Setup, problem: Problem) -> np.ndarray:
        X = setup.guess_X
        tau = problem.collocation_tau[1:]
        cols = []
        for k in range(X.shape[1] - 1):
            for tj in tau:
                cols.append((1 - tj) * X[:, k] + tj * X[:, k + 1])
        return np.column_stack(cols)

    def sample(self, problem: Problem, setup: Setup, solution: dict, dt: float) -> Trajectory:
        """The solution re-integrated (eq. 5, its torques) and sampled every ``dt`` s into a
        Trajectory."""
        knots = problem.knot_times(solution["T"])
        U = solution["U"].T  # (N, n)
        T = knots[-1]
        count = int(math.floor(T / dt + 1e-9))
        times = np.arange(count + 1) * dt
        if T - times[-1] > 1e-9 * max(1.0, T):
            times = np.append(times, T)
        else:
            times[-1] = T
        states = self.propagator.sample(setup.start, knots, U, times)
        states[:, 2] = np.unwrap(states[:, 2])
        control = Control(knots, U)
        torque = control.at(times)
        wheel = states[:, 3:6] @ self.model.kinematic_matrix.T
        return Trajectory(times, states[:, 0:3], states[:, 3:6], wheel, torque,
                          control=control)


def shifted(problem: StageProblem, Z: np.ndarray, V: np.ndarray, start: np.ndarray):
    """The previous solution ``(Z, V)`` moved to begin where ``start`` lies along it.

    A replan from where the robot got to (a state the previous plan passed through) keeps
    the rest of the previous plan: its remaining duration spread over the same number of
    intervals, the states interpolated onto the new knots, each new interval's torque the one
    in effect at its start. Only for single-phase, free-time shapes without a winding state
    (pose tasks); elsewhere, and when ``start`` is nearest the first node, the previous
    solution as it is (copies either way)."""
    shape = problem.shape
    if problem.multiphase or problem.circle or not shape.free_time or shape.kind != "pose":
        return Z.copy(), V.copy()
    scale = np.r_[1.0, 1.0, 0.5, 0.5, 0.5, 0.5]  # m, m, rad, m/s, m/s, rad/s to one scale
    nearest = int(np.argmin(np.linalg.norm((Z[:6, :-1] - start[:, None]) / scale[:, None],
                                           axis=0)))
    if nearest == 0:
        return Z.copy(), V.copy()
    knots = np.r_[0.0, np.cumsum(Z[6, :-1])]
    times = np.linspace(knots[nearest], knots[-1], problem.N + 1)
    Z_new = np.empty_like(Z)
    for row in range(6):
        Z_new[row] = np.interp(times, knots, Z[row])
    Z_new[6] = (knots[-1] - knots[nearest]) / problem.N
    interval = np.clip(np.searchsorted(knots, times[:-1], side="right") - 1, 0, problem.N - 1)
    return Z_new, V[:, interval].copy()

