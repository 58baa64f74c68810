"""The plant simulator: the paper's lines open loop, determinism, the functional core."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest
from omniwheel.plant.simulator import Plant, PlantState, Simulator

V, DURATION = 0.5, 2.0
HEADINGS = [n * 30 for n in range(13)]


def line_setpoints(robot, heading_deg, speed=V):
    th = np.radians(heading_deg)
    return robot.kinematic_matrix @ [speed * np.cos(th), speed * np.sin(th), 0.0]


@pytest.mark.parametrize("heading", HEADINGS)
def test_ideal_plant_follows_each_paper_line_open_loop(robot, ideal_plant, heading):
    """Constant eq. 6 setpoints for 2 s from rest: the robot moves along the line."""
    state, rows = ideal_plant.trajectory(ideal_plant.initial_state(),
                                         line_setpoints(robot, heading), DURATION)
    pose = rows[:, ideal_plant.layout["pose"]]
    th = np.radians(heading)
    along = pose[:, 0] * np.cos(th) + pose[:, 1] * np.sin(th)
    across = -pose[:, 0] * np.sin(th) + pose[:, 1] * np.cos(th)
    assert np.max(np.abs(np.degrees(pose[:, 2]))) < 0.1  # heading drift (measured: 0)
    # the start-up lag costs a few centimetres of the nominal 1 m (measured 0.944..0.955 m)
    assert 0.93 < along[-1] < V * DURATION
    # while the PWM saturates the robot starts off the line's direction (measured 8.8 mm)
    assert np.max(np.abs(across)) < 0.012
    np.testing.assert_allclose(state.velocity, [V * np.cos(th), V * np.sin(th), 0], atol=2e-3)


def test_realistic_open_loop_heading_drift_at_210_degrees(robot, record_property, capsys):
    """Report the open-loop drift the paper measured at 8 degrees on the real robot. The
    realistic preset's imperfections break the symmetry that keeps the ideal plant straight."""
    drifts = []
    for seed in (0, 1, 2):
        plant = Plant(robot, "realistic", seed=seed)
        _, rows = plant.trajectory(plant.initial_state(), line_setpoints(robot, 210), DURATION)
        drifts.append(np.degrees(np.max(np.abs(rows[:, 2]))))
    record_property("heading_drift_210_deg", [float(d) for d in drifts])
    with capsys.disabled():
        print(f"\nrealistic open-loop heading drift at 210 deg, seeds 0-2: "
              f"{', '.join(f'{d:.3f}' for d in drifts)} deg (real robot: 8 deg)", end="")
    assert all(d > 0.01 for d in drifts)  # the asymmetry is there
    assert len(set(np.round(drifts, 9))) == 3  # each seed is a different robot


def test_same_seed_same_run_different_seed_different_run(robot, realistic_plant):
    sp = line_setpoints(robot, 60)
    a = realistic_plant.step(realistic_plant.initial_state(), sp, 0.5)
    b = Plant(robot, "realistic", seed=0).step(Plant(robot, "realistic", seed=0)
                                                .initial_state(), sp, 0.5)
    c = Plant(robot, "realistic", seed=1)
    c = c.step(c.initial_state(), sp, 0.5)
    assert a == b
    assert not np.allclose(a.x, c.x)


def test_step_composes(robot, realistic_plant):
    """step is a pure function of (state, setpoints, dt): two 10 ms steps are one 20 ms step."""
    p = realistic_plant
    sp = line_setpoints(robot, 120)
    s0 = p.step(p.initial_state(), sp, 0.3)
    once = p.step(s0, sp, 0.02)
    twice = p.step(p.step(s0, sp, 0.01), sp, 0.01)
    assert once == twice
    assert once.t == pytest.approx(0.32) and once.tick == 64
    assert p.step(s0, sp, 0.02) == once  # and repeatable


def test_substeps_converge(robot, monkeypatch):
    sp = line_setpoints(robot, 30) + 2.0  # add some rotation
    with monkeypatch.context() as m:  # CasADi's VM: compiling 40 substeps costs 10 s, once
        m.setenv("OMNIWHEEL_JIT", "0")
        fine = Plant(robot, "ideal", substeps=40)
    coarse = Plant(robot, "ideal", substeps=5)
    a = fine.step(fine.initial_state(), sp, 1.0)
    b = coarse.step(coarse.initial_state(), sp, 1.0)
    np.testing.assert_allclose(a.pose, b.pose, atol=1e-7)
    np.testing.assert_allclose(a.current, b.current, atol=1e-5)


def test_duty_stays_in_range_and_saturation_is_flagged(robot, realistic_plant):
    p = realistic_plant
    rng = np.random.default_rng(2)
    state = p.initial_state()
    saw_saturation = False
    for _ in range(20):
        state, rows = p.trajectory(state, rng.uniform(-30, 30, 4), 0.05)
        duty = rows[:, p.layout["duty"]]
        sat = rows[:, p.layout["saturated"]]
        assert np.all(np.abs(duty) <= 1.0)
        assert set(np.unique(sat)) <= {0.0, 1.0}
        saw_saturation |= bool(sat.any())
    assert saw_saturation


def test_bad_inputs_are_rejected_with_clear_errors(ideal_plant):
    s = ideal_plant.initial_state()
    with pytest.raises(ValueError, match="not a multiple of the PID period"):
        ideal_plant.step(s, np.zeros(4), 0.0123)
    with pytest.raises(ValueError, match="positive finite"):
        ideal_plant.step(s, np.zeros(4), -0.01)
    with pytest.raises(ValueError, match="4 entries"):
        ideal_plant.step(s, np.zeros(3), 0.01)
    with pytest.raises(ValueError, match="finite"):
        ideal_plant.step(s, [0, np.nan, 0, 0], 0.01)
    with pytest.raises(ValueError, match="preset"):
        Plant(ideal_plant.robot, "noisy")


def test_simulator_clock(robot, ideal_plant):
    sim = Simulator(ideal_plant)
    for _ in range(10):
        sim.advance(line_setpoints(robot, 0), 0.01)
    assert sim.t == pytest.approx(0.1)
    assert sim.state.tick == 20
    assert sim.reset().t == 0.0


def test_native_code_and_casadi_vm_agree(robot, tmp_path):
    """The compiled tick (plant.compiled) gives the same numbers as CasADi's VM."""
    code = (
        "import numpy as np\n"
        "from omniwheel.plant.robot import load_robot\n"
        "from omniwheel.plant.simulator import Plant\n"
        "r = load_robot(); p = Plant(r, 'realistic', seed=3)\n"
        "s = p.step(p.initial_state(), r.kinematic_matrix @ [0.3, -0.2, 0.5], 0.5)\n"
        "np.save(%r, s.x)\n"
    )
    outs = []
    for jit in ("0", "1"):
        path = str(tmp_path / f"x{jit}.npy")
        env = dict(os.environ, OMNIWHEEL_JIT=jit, OMNIWHEEL_CACHE=str(tmp_path / "cache"))
        subprocess.run([sys.executable, "-c", code % path], env=env, check=True)
        outs.append(np.load(path))
    np.testing.assert_allclose(outs[0], outs[1], rtol=1e-12, atol=1e-12)


def test_processes_that_start_together_compile_a_function_once(tmp_path):
    """Three processes ask for the same function on an empty cache at once (a deployment's
    services, test workers): the compiler runs once, each loads the same library, and it
    evaluates. The compiler is a wrapper that counts its runs and takes a second, so that
    the three overlap."""
    real = next(p for p in ("cc", "gcc", "clang") if __import__("shutil").which(p))
    wrapper = tmp_path / "cc"
    wrapper.write_text(f"#!/bin/sh\necho run >> {tmp_path / 'runs'}\nsleep 1\nexec {real} \"$@\"\n")
    wrapper.chmod(0o755)
    code = ("import casadi as ca, sys\n"
            "from omniwheel.plant.compiled import compile_function\n"
            "x = ca.SX.sym('x')\n"
            "f = compile_function(ca.Function('twice', [x], [2 * x]))\n"
            "print(float(f(21)), type(f).__name__, flush=True)\n")
    env = dict(os.environ, CC=str(wrapper), OMNIWHEEL_CACHE=str(tmp_path / "cache"),
               OMNIWHEEL_JIT="1")
    procs = [subprocess.Popen([sys.executable, "-c", code], env=env, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for _ in range(3)]
    outs = [p.communicate(timeout=300) for p in procs]
    assert all(p.returncode == 0 for p in procs), outs
    assert all(out.split()[0] == "42.0" for out, _ in outs), outs
    assert (tmp_path / "runs").read_text().split() == ["run"]
    assert len(list((tmp_path / "cache").glob("twice-*.so"))) == 1


def test_initial_state_at_a_pose(ideal_plant):
    s = ideal_plant.initial_state(pose=(1.0, -2.0, 0.5))
    assert isinstance(s, PlantState)
    np.testing.assert_array_equal(s.pose, [1.0, -2.0, 0.5])
    with pytest.raises(ValueError, match="pose"):
        ideal_plant.initial_state(pose=(1.0, np.inf, 0.0))


# ----------------------------------------------------------------------------- tolerances


def test_tolerances_draw_a_different_robot_per_seed_and_none_without_them(robot, table):
    from omniwheel.plant.robot import robot_from_dict
    from omniwheel.plant.simulator import built_robot

    assert built_robot(robot, "realistic", 0) is robot  # the shipped file has none
    assert built_robot(robot, "ideal", 0) is robot
    table["realism"].update(spread_wheel_radius=0.01, spread_roller_angle=0.02)
    spread = robot_from_dict(table)
    a, b = built_robot(spread, "realistic", 0), built_robot(spread, "realistic", 1)
    assert built_robot(spread, "realistic", 0) == a  # the seed is the robot
    radii = [np.array([w.radius for w in x.wheels]) for x in (a, b)]
    assert not np.allclose(radii[0], radii[1])
    assert np.all(np.abs(radii[0] / 0.0475 - 1) <= 0.03 + 1e-12)  # clipped at 3 sigma
    # the positions were not given a tolerance: unchanged; the rollers turned, unit length
    assert all(w.position == v.position for w, v in zip(a.wheels, spread.wheels))
    assert all(abs(np.hypot(*w.roller) - 1) < 1e-12 for w in a.wheels)
    assert any(abs(np.dot(w.roller, v.roller)) < 1 - 1e-6 for w, v in zip(a.wheels, spread.wheels))
    # the plant moves as the robot it was built as; the motor draws are those of the seed
    from omniwheel.plant.simulator import draw_parameters

    np.testing.assert_array_equal(draw_parameters(spread, "realistic", 3),
                                  draw_parameters(robot, "realistic", 3))
    assert Plant(spread, "realistic", seed=1).model.kinematic_matrix.tolist() != \
        Plant(spread, "realistic", seed=2).model.kinematic_matrix.tolist()


def test_a_fleet_refuses_robots_of_different_geometry(robot):
    from omniwheel.plant.fleet import Fleet

    with pytest.raises(ValueError, match="one geometry"):
        Fleet(robot, "paper", seeds=[0, 1])


@pytest.mark.slow
def test_the_paper_preset_drifts_like_the_paper_open_loop_and_not_closed_loop(robot,
                                                                             capsys):
    """The issue's goal: open loop on the ``paper`` preset the 13 lines' worst heading drift
    is within a factor of 2 of the paper's 8 degrees; closed loop, on the same seeds, every
    scenario stays within the tracking goals (1 cm RMS, 0.5 deg)."""
    from omniwheel.mpc.experiments import run_paper_experiments

    results = run_paper_experiments(robot, seeds=(0, 1, 2), preset="paper")
    lines = [r.summary() for r in results if r.name.startswith("line")]
    worst = max(s["open_loop"]["max_heading_error_deg"] for s in lines)
    with capsys.disabled():
        print(f"\npaper preset: worst open-loop line heading drift {worst:.2f} deg "
              "(the paper: 8 deg)", end="")
    assert 4.0 <= worst <= 16.0
    for r in results:
        closed = r.summary()["closed_loop"]
        assert closed["rms_position_error_m"] <= 0.01, r.name
        assert closed["max_heading_error_deg"] <= 0.5, r.name
