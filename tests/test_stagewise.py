"""The stage-wise planner path (Fatrop) against the general one (IPOPT).

Every multiple-shooting task goes through planner/stagewise.py by default; its answers must
be the IPOPT optimum on the same grid (duration within 1e-4), pass the checker, and fall
back to IPOPT when Fatrop fails.
"""

from __future__ import annotations

import logging

import numpy as np
import pytest
from omniwheel.planner import (
    PlanError,
    Planner,
    PlannerOptions,
    check_trajectory,
    parse_request,
)
from omniwheel.planner.stagewise import StageProblem, fatrop_options

OBSTACLES = [{"type": "circle", "center": [1.0, 0.2], "radius": 0.25},
             {"type": "circle", "center": [1.6, 0.9], "radius": 0.2}]
CASES = {
    "pose_obstacles": {"task": {"type": "pose", "goal": [2.0, 0.5, 1.0]},
                       "obstacles": OBSTACLES},
    "waypoints": {"task": {"type": "waypoints",
                           "points": [[0.6, 0.5], [1.2, 0.0, 0.5], [1.8, 0.4]]},
                  "obstacles": [{"type": "circle", "center": [0.9, 0.3], "radius": 0.1}]},
    "energy": {"task": {"type": "pose", "goal": [1.0, 0.5, 0.5], "duration": 2.5},
               "objective": "energy"},
    "line_time": {"task": {"type": "line", "heading_deg": 210, "speed": 0.5, "duration": 2.0},
                  "objective": "time"},
    "line_track": {"task": {"type": "line", "heading_deg": 30, "speed": 0.5, "duration": 2.0}},
    "circle_time": {"task": {"type": "circle", "radius": 0.65, "speed": 1.0, "rotate": False},
                    "objective": "time"},
    "circle_track": {"task": {"type": "circle", "radius": 0.65, "speed": 1.0, "rotate": True}},
}


@pytest.fixture(scope="module")
def fatrop_planner(robot):
    """Fatrop on every shape it can take, those ``auto`` gives IPOPT included."""
    return Planner(robot, PlannerOptions(solver="fatrop"))


@pytest.mark.parametrize("case", CASES)
def test_fatrop_finds_the_ipopt_optimum(fatrop_planner, ipopt_planner, plan_limits, case):
    req = parse_request(CASES[case])
    fast = fatrop_planner.plan(req)
    reference = ipopt_planner.plan(req)
    assert fast.solver.name == "fatrop" and reference.solver.name == "ipopt"
    assert fast.duration == pytest.approx(reference.duration, rel=1e-4)
    assert not check_trajectory(fatrop_planner.robot, fast, req, limits=plan_limits(req))
    # the same motion, not only the same duration: positions within a few millimetres
    t = np.linspace(0, min(fast.duration, reference.duration), 50)
    gap = np.max(np.abs(fast.sample(t)["pose"][:, :2] - reference.sample(t)["pose"][:, :2]))
    assert gap < 5e-3


def test_fatrop_holds_the_heading_on_a_path_to_its_end(fatrop_planner):
    """The last node of a path has no heading bound of its own (stagewise.py): the rows
    before it and the rest at the end must still leave the heading where the path wants."""
    for case in ("line_time", "circle_time"):
        traj = fatrop_planner.plan(CASES[case])
        assert traj.solver.name == "fatrop"
        assert abs(traj.pose[-1, 2] - traj.pose[0, 2]) < 1e-6
        assert np.max(np.abs(traj.pose[:, 2] - traj.pose[0, 2])) < 1e-6


def _starved(tol, max_iter, shape):
    """Fatrop's options with 2 iterations: every Fatrop solve fails."""
    options = fatrop_options(tol, max_iter, shape)
    for variant in options.values():
        variant["fatrop"]["max_iter"] = 2
    return options


def test_a_fatrop_failure_falls_back_to_ipopt(robot, monkeypatch, tmp_path):
    """... at once: on CasADi's VM when the fallback's library is not compiled yet (no
    compile of up to 20 s while a client waits)."""
    monkeypatch.setattr("omniwheel.planner.planner.fatrop_options", _starved)
    monkeypatch.setenv("OMNIWHEEL_CACHE", str(tmp_path))  # an empty compile cache
    auto = Planner(robot)
    traj = auto.plan(CASES["pose_obstacles"])
    assert traj.solver.name == "ipopt"
    assert len(list(tmp_path.glob("nlp-*.so"))) == 1  # Fatrop's; IPOPT ran on the VM
    only = Planner(robot, PlannerOptions(solver="fatrop"))
    with pytest.raises(PlanError) as err:
        only.plan(CASES["pose_obstacles"])
    assert err.value.code == "solver_failed" and "Fatrop" in err.value.message


def test_the_fallback_does_not_crawl_where_the_monotone_barrier_does(robot, monkeypatch,
                                                                      plan_limits):
    """A pose behind the robot with half a turn: IPOPT's monotone barrier, at its floor
    after some 20 iterations, crawls (642 iterations, seconds); the fallback after a Fatrop
    failure takes IPOPT's adaptive barrier (``ipopt_options``' ``rescue``: 60) and the plan
    holds every limit."""
    monkeypatch.setattr("omniwheel.planner.planner.fatrop_options", _starved)
    req = parse_request({"task": {"type": "pose", "goal": [-1.3, 1.0, -2.6]}})
    traj = Planner(robot).plan(req)
    assert traj.solver.name == "ipopt" and not traj.solver.warm_start
    assert traj.solver.iterations < 150
    assert not check_trajectory(robot, traj, req, limits=plan_limits(req))


def test_fatrop_answers_poses_anywhere_around_the_robot(planner, plan_limits):
    """Fifty random poses in a 3 m square around the start, headings to +-3 rad (the
    service's concurrency test asks these): Fatrop answers all but at most one, and every
    plan holds its limits. With the interval length in units of 50 ms, Fatrop failed on 12
    of 300 such poses (on 1 of 300 in seconds): BENCHMARKS.md, "The interval length,
    undone"."""
    rng = np.random.default_rng(0)
    goals = rng.uniform([-1.5, -1.5, -3], [1.5, 1.5, 3], (50, 3))
    solvers = []
    for goal in goals:
        req = parse_request({"task": {"type": "pose", "goal": [float(g) for g in goal]}})
        traj = planner.plan(req)
        assert not check_trajectory(planner.robot, traj, req, limits=plan_limits(req)), goal
        solvers.append(traj.solver.name)
    assert solvers.count("ipopt") <= 1, solvers


def test_body_limits_go_to_ipopt_and_fatrop_still_solves_them(planner, robot):
    """Fatrop is slow on the body limits (stagewise.takes): the default planner gives such
    a task to IPOPT, and Fatrop asked for it explicitly still finds the same optimum."""
    request = {"task": {"type": "pose", "goal": [1.0, -0.4, 0.0]},
               "limits": {"body_speed": 0.8}}
    auto = planner.plan(request)
    assert auto.solver.name == "ipopt"
    only = Planner(robot, PlannerOptions(solver="fatrop")).plan(request)
    assert only.solver.name == "fatrop"
    assert only.duration == pytest.approx(auto.duration, rel=1e-4)


def test_auto_gives_a_line_at_minimum_time_to_ipopt_and_the_rest_of_the_line_to_fatrop(
        planner):
    """``auto`` goes by what was measured (stagewise.takes): IPOPT for a line at minimum
    time, Fatrop for the same line tracked and for a circle at minimum time."""
    line = CASES["line_time"]
    assert planner.plan(line).solver.name == "ipopt"
    assert planner.plan({**line, "objective": "track"}).solver.name == "fatrop"
    assert planner.plan(CASES["circle_time"]).solver.name == "fatrop"


def test_solver_choice_is_checked(robot):
    with pytest.raises(ValueError, match="solver"):
        PlannerOptions(solver="snopt")  # type: ignore[arg-type]
    only = Planner(robot, PlannerOptions(solver="fatrop"))
    with pytest.raises(PlanError) as err:
        only.plan({**CASES["pose_obstacles"], "transcription": "collocation"})
    assert err.value.code == "invalid_request" and err.value.field == "transcription"


def test_warm_replan_on_fatrop_starts_from_the_last_solution(planner):
    request = CASES["pose_obstacles"]
    planner.plan(request)
    moved = {**request, "start": {"pose": [0.05, 0.0, 0.0]}}
    warm = planner.plan(moved, warm=True)
    cold = planner.plan(moved)
    assert warm.solver.name == cold.solver.name == "fatrop"
    assert warm.solver.warm_start and not cold.solver.warm_start
    assert warm.duration == pytest.approx(cold.duration, rel=1e-6)


def test_stage_layout_round_trips(planner):
    """The interleaved variable vector (z_0, v_0, ..., z_N) packs and unpacks exactly, and
    the gap rows are the first of every stage (what Fatrop's structure detection needs)."""
    req = parse_request(CASES["waypoints"])
    shape = planner.tasks.setup(req, planner.limits(req)).shape
    problem = StageProblem(shape, planner.model, fatrop_options(1e-6, 100, shape))
    rng = np.random.default_rng(0)
    Z, V = rng.normal(size=(problem.nz, problem.N + 1)), rng.normal(size=(problem.nv, problem.N))
    w = problem.pack(Z, V)
    assert w.size == problem.nw
    Z2, V2 = problem.unpack(w)
    np.testing.assert_array_equal(Z2, Z)
    np.testing.assert_array_equal(V2, V)
    equality = np.array(problem.nlp.options["cold"]["equality"])
    stage = equality[:problem.N * problem.stage_rows].reshape(problem.N, problem.stage_rows)
    assert stage[:, :problem.nz].all()
    assert problem.multiphase and problem.nv == problem.n + 1


@pytest.mark.parametrize("case", ["pose_obstacles", "waypoints", "circle_track", "line_time"])
def test_stage_derivatives_equal_casadis(planner, case):
    """The Hessian and Jacobian assembled stage by stage (what the compiled NLP uses) have
    CasADi's sparsity and values, at points and multipliers the solver never saw."""
    import casadi as ca

    req = parse_request(CASES[case])
    shape = planner.tasks.setup(req, planner.limits(req)).shape
    problem = StageProblem(shape, planner.model, fatrop_options(1e-6, 100, shape))
    nlp = problem.nlp
    reference = ca.nlpsol("reference", "fatrop", nlp.nlp, nlp.options["cold"])
    own = nlp._derivatives(reference)
    assert set(own) == {"nlp_hess_l", "nlp_jac_g"}
    rng = np.random.default_rng(3)
    for _ in range(3):
        w = rng.normal(size=problem.nw) * 0.3
        Z, V = problem.unpack(w)
        Z[6] = 0.02 + 0.01 * rng.random(problem.N + 1)  # interval lengths are positive
        w = problem.pack(Z, V)
        p = rng.normal(size=problem.np)
        lam = rng.normal(size=problem.ng)
        for name, args in (("nlp_hess_l", (w, p, 0.7, lam)), ("nlp_jac_g", (w, p))):
            mine, theirs = own[name](*args), reference.get_function(name)(*args)
            for a, b in zip(mine, theirs):
                assert a.sparsity() == b.sparsity()
                scale = max(1.0, float(ca.norm_inf(b)))
                assert float(ca.norm_inf(a - b)) <= 1e-10 * scale, name


def test_a_replan_from_the_middle_of_a_plan(planner, ipopt_planner, plan_limits):
    """From where the robot got to (a state of the plan, moving, a wheel at its speed limit):
    the warm replan keeps the rest of the previous plan (``solve.shifted``) and finds the
    cold replan's optimum; the start's own limits do not make it infeasible."""
    request = CASES["pose_obstacles"]
    traj = planner.plan(request)
    limit = plan_limits(parse_request(request)).wheel_speed
    speed = np.max(np.abs(traj.wheel_speed), axis=1)
    at = int(np.argmax(speed > 0.999 * limit))  # the first sample on the limit
    assert speed[at] > 0.999 * limit and 0 < at < len(traj.t) - 10
    moved = {**request, "start": {"pose": traj.pose[at].tolist(),
                                  "velocity": traj.velocity[at].tolist()}}
    warm = planner.plan(moved, warm=True)
    cold = planner.plan(moved)
    general = ipopt_planner.plan(moved)
    assert warm.solver.warm_start and warm.solver.name == "fatrop"
    assert warm.duration == pytest.approx(cold.duration, rel=1e-6)
    assert cold.duration == pytest.approx(general.duration, rel=1e-4)
    # the rest of an optimal plan is (to the grid's accuracy) the optimal plan from there
    assert cold.duration == pytest.approx(traj.duration - traj.t[at], rel=2e-3)
    assert warm.solver.iterations < cold.solver.iterations


@pytest.mark.slow
def test_a_request_fatrop_never_returns_from_is_answered(robot, caplog):
    """Fatrop 1.1.8 loops forever on this request (a slalom from where the demo's circle left
    the robot, with an obstacle 1e6 m away: its row's slack cannot meet the tolerance; its
    restoration phase). With a deadline, as the planner service runs it, the solve is
    stopped and IPOPT answers, the plan's tightenings too; the next hang, on a fresh Fatrop
    process that builds the shape again, is stopped as soon (the deadline counts from the
    solver built)."""
    import json
    from pathlib import Path

    from omniwheel.planner import (
        Planner,
        PlannerOptions,
        check_trajectory,
        parse_request,
    )

    request = json.loads((Path(__file__).parent / "fatrop_hang_request.json").read_text())
    moved = {**request, "start": {"pose": [0.0, 0.0, 0.0]}}
    planner = Planner(robot, PlannerOptions(fatrop_deadline=2.0))
    try:
        assert planner.plan(moved).solver.name == "fatrop"
        with caplog.at_level(logging.INFO, logger="omniwheel.planner.planner"):
            traj = planner.plan(request)  # without the deadline, this never returns
            assert traj.solver.name == "ipopt" and planner.solver.isolated.kills == 1
            assert not check_trajectory(robot, traj, parse_request(request))
            # a fresh child builds the shape again, then has the deadline alone
            assert planner.plan(request).solver.name == "ipopt"
            assert planner.solver.isolated.kills == 2
        failed = [r.getMessage() for r in caplog.records if "Fatrop failed" in r.getMessage()]
        assert failed == ["Fatrop failed (Fatrop did not finish in 2 s (stopped)); solving "
                          "with IPOPT"] * 2, failed
        again = planner.plan(moved)
        assert again.solver.name == "fatrop" and planner.solver.isolated.kills == 2
    finally:
        planner.solver.isolated.close()


@pytest.mark.slow
def test_unused_obstacle_slots_do_not_hang_fatrop(robot):
    """Three obstacles take four slots; the fourth, unused, was a zero disc 1e6 m away whose
    row (2e12) Fatrop could never meet to 1e-9: these slaloms, from where the demo's circle
    left the robot, hung it (6 of 30 such starts). Padded within reach, Fatrop answers each,
    and the padding's rows stay small beside the task's."""
    import json
    from pathlib import Path

    from omniwheel.planner import Planner, PlannerOptions, parse_request

    request = json.loads((Path(__file__).parent / "fatrop_hang_request.json").read_text())
    request["obstacles"] = request["obstacles"][:3]  # without the far one the file adds
    starts = [[0.17191603097596653, 0.030495997188253736, 6.730860963524399],
              [0.17923314387327574, 0.03449579881547067, 6.719069908220436],
              [0.1718588203620857, 0.025201948954744466, 6.7847739346269105]]
    planner = Planner(robot, PlannerOptions(fatrop_deadline=5.0))
    try:
        setup = planner.tasks.setup(parse_request(request), planner.limits())
        assert len(setup.obstacles) == 4 and setup.obstacles[3][1] == 0.0
        far = np.linalg.norm(setup.guess_X[:2].T - setup.obstacles[3][0], axis=1)
        assert far.min() > 10.0 and far.max() ** 2 < 1e3
        for pose in starts:
            traj = planner.plan({**request, "start": {"pose": pose}})
            assert traj.solver.name == "fatrop", (pose, traj.solver)
        assert planner.solver.isolated.kills == 0
    finally:
        planner.solver.isolated.close()
