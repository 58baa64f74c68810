"""The planner: requests in, trajectories out, problem structures cached and warm-started.

    planner = Planner(robot)
    traj = planner.plan(request)                 # PlanRequest, dict or JSON text
    traj = planner.plan(moved_request, warm=True)  # replan from the previous solution

Errors are :class:`omniwheel.planner.request.PlanError` (``invalid_request``, ``infeasible``,
``solver_failed``), never a trajectory that breaks a limit: every result is checked by
:func:`omniwheel.planner.checker.check_trajectory` before it is returned. The work is split:
``limits`` (what a plan keeps), ``setup`` (a request's shape, bounds and guess), ``problem``
(the NLP of a shape, built once), ``solve`` (one solve and its sampling).
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Callable

import numpy as np
from omniwheel.planner.checker import check_trajectory
from omniwheel.planner.limits import EffectiveLimits, limits_for
from omniwheel.planner.problem import Problem
from omniwheel.planner.propagate import Propagator
from omniwheel.planner.request import (
    CircleTask,
    LineTask,
    PlanError,
    PlanRequest,
    parse_request,
    validate_against_robot,
)
from omniwheel.planner.tasks import TaskSetup, path_timing
from omniwheel.planner.solve import TIGHTENINGS, Solver, ipopt_options
from omniwheel.planner.stages import INITIAL_BACKOFF, Shape, tighten
from omniwheel.planner.stagewise import (
    AUTO_MAX_ITER,
    StageProblem,
    fatrop_options,
    takes,
)
from omniwheel.planner.options import PlannerOptions
from omniwheel.planner.trajectory import SolverStats, Trajectory
from omniwheel.plant.compiled import SYMBOLIC_LOCK
from omniwheel.plant.model import model_for
from omniwheel.plant.robot import Robot

__all__ = ["EffectiveLimits", "Planner", "PlannerOptions", "limits_for"]

log = logging.getLogger(__name__)


class Planner:
    """Plans for one robot. Thread-safe; one solve at a time per problem shape."""

    def __init__(self, robot: Robot, options: PlannerOptions | None = None):
        self.robot = robot
        self.options = options or PlannerOptions()
        self.model = model_for(robot)
        with SYMBOLIC_LOCK:  # planners in threads of one process (the planner service)
            self.propagator = Propagator(self.model)
        self.tasks = TaskSetup(robot, self.model, lambda request: self.plan(request).duration)
        self.solver = Solver(robot, self.model, self.propagator)
        if self.options.fatrop_deadline is not None:
            from omniwheel.planner.fatrop_process import IsolatedFatrop

            self.solver.isolated = IsolatedFatrop(self.options.fatrop_deadline)
        self._problems: dict[tuple[str, Shape], Problem | StageProblem] = {}
        self._lock = threading.Lock()
        self._shape_locks: dict[Shape, threading.Lock] = {}

    # ------------------------------------------------------------------ public

    def limits(self, request: PlanRequest | None = None) -> EffectiveLimits:
        """The limits this planner's plans keep: the physical ones less the tracking reserve."""
        return limits_for(self.robot, request, self.options.supply_fraction,
                          self.options.speed_fraction)

    def plan(self, request, warm: bool = False, budget: float | None = None,
             progress: Callable[[str], None] | None = None) -> Trajectory:
        """Plan ``request`` (PlanRequest, dict or JSON). ``warm``: start from the previous
        solution of the same problem shape (replanning). ``budget``: this plan's wall time
        [s] in place of ``PlannerOptions.budget`` (the request's own ``budget`` may lower
        it). ``progress``: told each phase the plan
        enters, in words ("solving with ipopt, attempt 1")."""
        t_wall = time.perf_counter()
        say = progress or (lambda phase: None)
        say("reading the request")
        if not isinstance(request, PlanRequest):
            request = parse_request(request)
        validate_against_robot(request, self.robot)
        limits = self.limits(request)
        say("setting the problem up")
        setup = self.tasks.setup(request, limits)
        backoff = dict(INITIAL_BACKOFF)
        iterations, solve_time, build_time = 0, 0.0, 0.0
        budget = min((b for b in (self.options.budget if budget is None else budget,
                                  request.budget) if b is not None), default=None)
        fatrop = True  # once IPOPT answered, the tightenings stay with it
        with self._shape_lock(setup.shape):
            for attempt in range(TIGHTENINGS + 1):
                self._within_budget(t_wall, budget, attempt, iterations)
                problem, solution, stats, built = self._solve(setup, limits,
                                                              warm or attempt > 0, backoff,
                                                              say, attempt + 1, fatrop)
                fatrop = isinstance(problem, StageProblem)
                build_time += built
                iterations += stats.iterations
                solve_time += stats.solve_time
                traj = self.solver.sample(problem, setup, solution, request.dt)
                violations = check_trajectory(self.robot, traj, request, limits=limits,
                                              limit_tolerance=1e-6)
                if not violations or not tighten(backoff, violations):
                    break
        if violations:
            worst = max(violations, key=lambda v: v.relative)
            raise PlanError("solver_failed", f"the solution fails its own check: {worst}")
        stats = SolverStats(**{**stats.__dict__, "build_time": build_time,
                               "iterations": iterations, "solve_time": solve_time,
                               "wall_time": time.perf_counter() - t_wall})
        extra = {}
        if isinstance(request.task, (LineTask, CircleTask)):
            extra["timing"] = path_timing(request, traj, setup)
        return Trajectory(traj.t, traj.pose, traj.velocity, traj.wheel_speed, traj.wheel_torque,
                          setup.status, tuple(setup.notes), stats, traj.control, extra)

    @staticmethod
    def _within_budget(t_wall: float, budget: float | None, attempt: int,
                       iterations: int) -> None:
        """Raise ``timeout`` when the plan's ``budget`` [s] is spent."""
        spent = time.perf_counter() - t_wall
        if budget is not None and spent > budget:
            raise PlanError("timeout", f"the plan ran out of its budget of {budget:.3g} s "
                                       f"({spent:.1f} s: {attempt} solves, {iterations} "
                                       "iterations, its limits still violated)" if attempt
                            else f"the plan ran out of its budget of {budget:.3g} s before "
                                 f"its first solve ({spent:.1f} s setting it up)")

    def initial_guess(self, request) -> tuple[np.ndarray, np.ndarray]:
        """The guess a cold solve of ``request`` starts from: node states (6, N+1) and phase
        durations [s]."""
        if not isinstance(request, PlanRequest):
            request = parse_request(request)
        setup = self.tasks.setup(request, self.limits(request))
        return setup.guess_X, setup.durations_guess

    # ------------------------------------------------------------------ structure

    def _shape_lock(self, shape: Shape) -> threading.Lock:
        with self._lock:
            return self._shape_locks.setdefault(shape, threading.Lock())

    def _solve(self, setup, limits, warm: bool, backoff: dict, say, attempt: int,
               fatrop: bool = True):
        """One solve: Fatrop on the stage-wise form where the options and the shape allow
        it (and ``fatrop``: false once IPOPT answered an earlier attempt of the plan, which
        its tightening then warm-starts, where Fatrop would fail or hang again), IPOPT on the
        general form otherwise and when Fatrop fails. Returns the problem solved, the
        solution, its stats and the time spent building structures. ``say``: told each
        phase (``plan``'s ``progress``)."""
        shape = setup.shape
        choice = self.options.solver
        if choice == "fatrop" and shape.transcription != "multiple_shooting":
            raise PlanError("invalid_request", f"Fatrop takes no {shape.transcription} "
                                               "problem (use the IPOPT planner)",
                            "transcription")
        built, rescue = 0.0, False
        if choice == "fatrop" or (choice == "auto" and fatrop and takes(shape)):
            stage, t = self._problem("fatrop", shape, say)
            built += t
            assert isinstance(stage, StageProblem)
            say(f"solving with fatrop, attempt {attempt}")
            try:
                solution, stats = self.solver.solve_stagewise(stage, setup, limits, backoff,
                                                              warm)
                return stage, solution, stats, built
            except PlanError as exc:
                if choice == "fatrop":
                    raise
                log.info("Fatrop failed (%s); solving with IPOPT", exc.message)
                rescue = True
        general, t = self._problem("ipopt", shape, say)
        built += t
        assert isinstance(general, Problem)
        say(f"solving with ipopt, attempt {attempt}")
        solution, stats = self.solver.solve(general, setup, limits, warm, backoff, rescue)
        return general, solution, stats, built

    def _problem(self, solver: str, shape: Shape,
                 say=lambda phase: None) -> tuple[Problem | StageProblem, float]:
        key = (solver, shape)
        with self._lock:
            problem = self._problems.get(key)
        if problem is not None:
            return problem, 0.0
        say(f"building the {solver} problem ({shape.transcription}, "
            f"{shape.total_intervals} intervals, {shape.obstacle_slots} obstacle slots)")
        t0 = time.perf_counter()
        with SYMBOLIC_LOCK:  # another planner's thread may be building too
            if solver == "fatrop":
                iterations = self.options.max_iter if self.options.solver == "fatrop" else \
                    min(self.options.max_iter, AUTO_MAX_ITER)
                problem = StageProblem(shape, self.model,
                                       fatrop_options(self.options.tol, iterations, shape))
            else:
                # IPOPT as Fatrop's fallback answers now: on the VM unless its library is
                # cached (a compile of up to 20 s would outlast a client's patience)
                fallback = self.options.solver == "auto" and takes(shape)
                problem = Problem(shape, self.model, "ipopt",
                                  ipopt_options(self.options.tol, self.options.max_iter, shape,
                                                self.options.budget),
                                  compile_missing=not fallback)
            problem.nlp.solver("cold")
        with self._lock:
            self._problems[key] = problem
        return problem, time.perf_counter() - t0
