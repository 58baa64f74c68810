"""The benchmark's referee (benchmarks/peers/check.py): it judges every entrant's answer, the
planner's among them, from the exported problem alone. It must pass a true solution and
catch each way an answer can be wrong."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
sys.path.insert(0, str(ROOT / "benchmarks" / "peers"))

from bench_peers import CASES, export_spec  # noqa: E402
from check import check, rk4  # noqa: E402

POSE = {"task": {"type": "pose", "goal": [1.0, 0.3, 0.5]}, "intervals": 40,
        "obstacles": [{"type": "circle", "center": [0.5, 0.05], "radius": 0.1}]}


@pytest.fixture(scope="module")
def solved():
    """A pose past an obstacle, planned, with the NLP's own nodes (as benchmarks/peers/ours.py
    hands them to the checker)."""
    from omniwheel.planner import Planner
    from omniwheel.plant.robot import load_robot

    planner = Planner(load_robot())
    last = {}
    sample = planner.solver.sample

    def keep(problem, setup, solution, dt):
        last["solution"] = solution
        return sample(problem, setup, solution, dt)
    planner.solver.sample = keep
    traj = planner.plan(POSE)
    s = last["solution"]
    answer = {"X": np.asarray(s["X"]), "U": np.asarray(s["U"]), "T": np.atleast_1d(s["T"])}
    return export_spec(planner, POSE, "pose"), answer, traj


def test_a_true_solution_passes_with_its_duration_and_objective(solved):
    spec, answer, traj = solved
    out = check(spec, answer, spec["start"])
    assert out["ok"], out
    assert out["gap"] < 1e-8 and out["end_error"] < 1e-8
    assert out["T"] == pytest.approx(traj.duration, rel=1e-12)
    # minimum time: T plus the small torque regularisation
    assert traj.duration < out["objective"] < traj.duration * (1 + 1e-3)
    assert out["clearance"] > -1e-9


def test_the_checkers_step_is_the_planners(solved):
    """One RK4 step of eq. 5 from the exported numbers equals the planner's own step."""
    from omniwheel.planner.stages import StageFunctions
    from omniwheel.planner.stages import Shape
    from omniwheel.plant.model import model_for
    from omniwheel.plant.robot import load_robot

    spec, answer, _ = solved
    model = model_for(load_robot())
    step = StageFunctions(Shape("pose", "time", "multiple_shooting", (1,)), model).step
    rng = np.random.default_rng(3)
    for _ in range(5):
        x = rng.normal(size=6) * [1, 1, 1, 0.5, 0.5, 2]
        u = rng.normal(size=4) * 0.3
        want = np.array(step(x, u, 0.05)).ravel()
        assert np.allclose(rk4(spec, x, u, 0.05), want, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("damage, caught", [
    ("node", "gap"), ("torque", "torque"), ("speed", "gap"), ("start", "start_error"),
    ("end", "end_error"), ("obstacle", "clearance"),
])
def test_each_kind_of_wrong_answer_is_caught(solved, damage, caught):
    spec, answer, _ = solved
    X, U, T = answer["X"].copy(), answer["U"].copy(), answer["T"].copy()
    k = X.shape[1] // 2
    if damage == "node":
        X[0, k] += 1e-4
    elif damage == "torque":
        U[0, k] = 1.01 * spec["limits"]["torque"]
    elif damage == "speed":
        X[3, k] += 0.5
    elif damage == "start":
        X[:, 0] += 1e-3
    elif damage == "end":
        X[0, -1] += 1e-3
    else:  # every node at the obstacle's centre: the gap is caught too, clearance as well
        cx, cy, _ = spec["obstacles"][0]
        X[0, k], X[1, k] = cx, cy
    out = check(spec, {"X": X, "U": U, "T": T}, spec["start"])
    assert not out["ok"]
    bad = {"gap": out["gap"] > 1e-6, "torque": out["torque"] > 1e-6,
           "start_error": out["start_error"] > 1e-6, "end_error": out["end_error"] > 1e-6,
           "clearance": out.get("clearance", 0) < -1e-6}
    assert bad[caught], out


def test_an_answer_of_the_wrong_shape_is_refused(solved):
    spec, answer, _ = solved
    out = check(spec, {"X": answer["X"][:, :-1], "U": answer["U"], "T": answer["T"]},
                spec["start"])
    assert out == {"ok": False, "error": out["error"]} and "shapes" in out["error"]


def test_the_three_benchmark_problems_export():
    """Every case exports with what a peer needs: its phases, limits, guess, and (circle) the
    geometry and the moved centre of the warm replan."""
    from omniwheel.planner import Planner
    from omniwheel.plant.robot import load_robot

    planner = Planner(load_robot())
    for name, request in CASES.items():
        spec = export_spec(planner, request, name)
        N = sum(spec["intervals"])
        assert np.shape(spec["guess"]["X"]) == (6, N + 1)
        assert np.shape(spec["guess"]["U"]) == (4, N)
        assert len(spec["phase_ends"]) == len(spec["intervals"]) == len(
            spec["guess"]["durations"])
        assert spec["moved_start"][0] == pytest.approx(spec["start"][0] + 0.05)
        if name == "circle":
            moved = np.subtract(spec["moved_centre"], spec["circle"]["centre"])
            assert moved == pytest.approx([0.05, 0.0])
