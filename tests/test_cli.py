"""The command line: JSON keys, human output, one-line errors with distinct exit statuses."""

from __future__ import annotations

import json
import math
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest

from omniwheel.bridge.cli import main

EQ6 = [[21.053, 21.053, 4.764], [-21.053, 21.053, 4.764],
       [-21.053, -21.053, 4.764], [21.053, -21.053, 4.764]]


def _exe():
    path = shutil.which("omniwheel")
    return [path] if path else [sys.executable, "-m", "omniwheel"]


def run(*args, input=None):
    return subprocess.run([*_exe(), *args], capture_output=True, text=True, input=input,
                          timeout=120)


def test_robot_show_json_keys(capsys):
    assert main(["robot", "show", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["wheels"] == 4
    np.testing.assert_array_equal(np.round(doc["kinematic_matrix"], 3), EQ6)
    assert doc["wheel_speed_limit"] == 32.0
    assert doc["wheel_torque_limit"] == pytest.approx(0.7853, abs=5e-5)
    assert doc["no_load_wheel_speed"] == pytest.approx(35.874, abs=5e-4)


def test_robot_show_text(capsys):
    assert main(["robot", "show"]) == 0
    out = capsys.readouterr().out
    assert "+21.053" in out and "+4.764" in out and "front-right" in out


def test_tune_pid_json_keys(capsys, tmp_path):
    plot = tmp_path / "fig7.png"
    assert main(["tune", "pid", "--json", "--no-progress", "--plot", str(plot)]) == 0
    doc = json.loads(capsys.readouterr().out)
    zn = doc["ziegler_nichols"]
    for key in ("ultimate_gain", "period_s"):
        assert zn[key] > 0
    for form in ("paper", "classic"):
        assert set(zn[form]) == {"kp", "ki", "kd"}
    grid = doc["grid"]
    assert grid["runs"] == 52111
    keys = {"kp", "ki", "kd", "t_set_s", "sigma_rpm"}
    assert set(grid["best"]) == keys and set(grid["paper_choice"]) == keys
    assert grid["paper_choice"]["kp"] == 17.1 and grid["paper_choice"]["kd"] == 19.3
    assert grid["elapsed_s"] > 0
    assert len(grid["figure_7"]) == 3
    assert plot.stat().st_size > 10_000


def _one_line_error(proc, *words, status=2):
    assert proc.returncode == status, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert "Traceback" not in proc.stderr
    for w in words:
        assert w in lines[0]


def test_bad_robot_file_is_one_line_naming_the_field(tmp_path):
    from importlib import resources

    text = resources.files("omniwheel.plant.robots").joinpath("kilin2017.toml").read_text()
    bad = tmp_path / "bad.toml"
    bad.write_text(text.replace("radius = 0.0475\nmass = 0.3", "radius = -0.0475\nmass = 0.3", 1))
    _one_line_error(run("robot", "show", "--robot", str(bad)), "wheels[0].radius", "positive")
    _one_line_error(run("tune", "pid", "--robot", str(bad)), "wheels[0].radius")
    _one_line_error(run("robot", "show", "--robot", str(tmp_path / "none.toml")), "not found")


def test_bad_arguments_are_one_line(tmp_path):
    _one_line_error(run("tune", "pid", "--seed", "-3"), "--seed", "non-negative")
    _one_line_error(run("tune", "pid", "--preset", "perfect"), "--preset")
    _one_line_error(run("robot", "display"), "robot")
    _one_line_error(run(), "required")


PLAN = '{"task": {"type": "line", "heading_deg": 90, "speed": 0.5, "duration": 1.0}}'


def test_plan_inline_json(capsys):
    assert main(["plan", PLAN, "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["status"] == "optimal" and doc["timing"]["nominal_duration"] == 1.0
    # the whole 0.5 m, plus the time the start from rest costs
    assert 1.0 < doc["duration"] < 1.3 and doc["pose"][-1][:2] == pytest.approx([0, 0.5], abs=1e-6)
    assert len(doc["t"]) == math.ceil(doc["duration"] / 0.01 - 1e-9) + 1  # dt, then the end
    assert len(doc["wheel_speed"][0]) == 4


def test_plan_solver_choice(capsys):
    """--solver picks the NLP solver; both answer the same plan, and the reply says which."""
    durations = {}
    for solver in ("fatrop", "ipopt"):
        assert main(["plan", PLAN, "--json", "--solver", solver]) == 0
        doc = json.loads(capsys.readouterr().out)
        assert doc["solver"]["name"] == solver
        durations[solver] = doc["duration"]
    assert durations["fatrop"] == pytest.approx(durations["ipopt"], rel=1e-4)
    _one_line_error(run("plan", PLAN, "--solver", "snopt"), "--solver")


def test_plan_from_file_and_stdin_with_plot(tmp_path):
    path = tmp_path / "req.json"
    path.write_text(PLAN)
    plot = tmp_path / "plan.png"
    proc = run("plan", str(path), "--plot", str(plot))
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.startswith("optimal: line task, duration 1.07")  # 0.5 m, from rest
    assert "end pose (0.0000 m, 0.5000 m" in proc.stdout and "nominal duration 1.000 s" in proc.stdout
    assert plot.stat().st_size > 10_000
    proc = run("plan", "-", "--json", input=PLAN)
    assert proc.returncode == 0 and json.loads(proc.stdout)["status"] == "optimal"


def test_plan_errors_print_the_error_object():
    proc = run("plan", '{"task": {"type": "circle", "radius": -1, "speed": 1, "rotate": true}}',
               "--json")
    assert proc.returncode == 2
    assert json.loads(proc.stdout) == {"error": {"code": "invalid_request",
                                                 "message": "must be positive, got -1.0",
                                                 "field": "task.radius"}}
    proc = run("plan", '{"task": {"type": "pose", "goal": [1, 0, 0]}, "obstacles": '
                       '[{"type": "circle", "center": [1, 0], "radius": 0.3}]}')
    # without --json the error is a sentence naming the field and the kind, not JSON
    _one_line_error(proc, "error: task.goal: the goal puts the robot's footprint inside "
                          "obstacle 0", "(infeasible)", status=3)
    assert "{" not in proc.stderr
    _one_line_error(run("plan", "no-such-file.json"), "cannot read request file")
    _one_line_error(run("plan", "{not json"), "invalid_request")


@pytest.mark.parametrize("args, words, status", [
    (["plant", "--rate-factor", "-1"], ["--rate-factor", "positive"], 2),
    (["mpc", "--id", "a/b"], ["--id"], 2),
    (["planner", "--connect", "nonsense"], ["not a zenoh endpoint"], 2),
    (["router", "--listen", "tcp/127.0.0.1:99999"], ["port must be 0..65535", "99999"], 2),
    (["plant", "--zenoh-config", "/nonexistent.json5"], ["zenoh config file not found"], 2),
    (["robot-bridge", "serial", "--port", "/dev/omniwheel-none"], ["cannot open serial port"], 4),
    (["plant", "--serial", "/dev/omniwheel-none"], ["cannot open serial port"], 4),
    (["plant", "--serial", "/dev/x", "--baud", "fast"], ["--baud", "baud rate"], 2),
    (["up", "--robot", "/nonexistent.toml"], ["not found"], 2),
    (["up", "--log-dir", "/nonexistent-dir"], ["--log-dir", "no such directory"], 2),
    (["track", "{", "--connect", "tcp/127.0.0.1:1"], ["invalid_request"], 2),
    (["plan", "{}", "--plot", "/nonexistent-dir/p.png"], ["--plot", "no such directory"], 2),
    (["plan", "{}", "--plot", "plan.xyz"], ["--plot", "unknown image type .xyz"], 2),
    (["demo", "--out", "demo"], ["--out", "unknown image type (no extension)"], 2),
    (["robot", "shwo"], ["invalid choice: 'shwo'"], 2),
    (["plant", "--id", "r1", "--fleet", "r1"], ["--fleet r1", "own --id"], 2),
    (["plant", "--serial", "/dev/x", "--fleet", "r2"], ["--fleet and --serial"], 2),
    (["up", "--fleet", "--secure", "/nonexistent-dir"], ["--fleet and --secure"], 2),
    (["frobnicate"], ["invalid choice: 'frobnicate'"], 2),
])
def test_commands_refuse_bad_arguments_in_one_line(args, words, status):
    _one_line_error(run(*args), *words, status=status)


def test_track_without_a_router_says_so_in_one_line():
    from omniwheel.bridge.demo import free_endpoint

    endpoint = free_endpoint()  # nothing listens there
    proc = run("track", '{"task": {"type": "pose", "goal": [1, 0, 0]}}', "--connect", endpoint,
               "--wait", "0")
    _one_line_error(proc, "no zenoh router", endpoint, status=4)
    # with --json the error is the protocol's error object, on stdout, and stderr is quiet
    proc = run("track", '{"task": {"type": "pose", "goal": [1, 0, 0]}}', "--connect", endpoint,
               "--json", "--wait", "0")
    assert proc.returncode == 4 and proc.stderr == ""
    err = json.loads(proc.stdout)["error"]
    assert err["code"] == "unavailable" and endpoint in err["message"]


def test_a_busy_router_port_is_one_line_exit_4():
    import socket

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        proc = run("router", "--listen", f"tcp/127.0.0.1:{port}")
    _one_line_error(proc, "port in use", f"127.0.0.1:{port}", f"pid {os.getpid()}",
                    status=4)


def test_version_and_verbosity():
    from omniwheel import __version__

    proc = run("--version")
    assert proc.returncode == 0 and proc.stdout.strip() == f"omniwheel {__version__}"
    assert __version__.count(".") == 2
    import logging

    assert main(["-vv", "robot", "show", "--json"]) == 0
    assert logging.getLogger().getEffectiveLevel() == logging.DEBUG
    assert main(["-q", "robot", "show", "--json"]) == 0
    assert logging.getLogger().getEffectiveLevel() == logging.ERROR


def test_a_closed_pipe_is_quiet_exit_141():
    # the reader takes 10 bytes of a long plan and leaves: no traceback, status 141
    proc = subprocess.run(
        f"{' '.join(_exe())} plan '{PLAN_LONG}' --json | "
        f"{sys.executable} -c 'import sys; sys.stdin.buffer.read(10)'; "
        "echo status=${PIPESTATUS[0]}", shell=True, executable="/bin/bash",
        capture_output=True, text=True, timeout=120)
    assert "status=141" in proc.stdout, proc.stdout + proc.stderr
    assert "Traceback" not in proc.stderr and "Error" not in proc.stderr, proc.stderr


PLAN_LONG = '{"task": {"type": "pose", "goal": [3, 0.5, 0]}, "dt": 0.001}'


def _all_parsers(parser):
    import argparse

    yield parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in action.choices.values():
                yield from _all_parsers(sub)


def test_every_option_has_help_and_the_top_level_help_reads_plainly():
    import argparse

    from omniwheel.bridge.cli import build_parser

    parser = build_parser()
    missing = [f"{p.prog} {a.option_strings or a.dest}" for p in _all_parsers(parser)
               for a in p._actions
               if not isinstance(a, argparse._SubParsersAction) and not a.help]
    assert not missing, missing
    text = parser.format_help()
    assert "``" not in text and ":func:" not in text  # no reStructuredText
    assert "exit status" in text and "141" in text


def test_in_process_commands_never_load_zenoh():
    code = ("import sys, io, contextlib\n"
            "from omniwheel.bridge.cli import main\n"
            "with contextlib.redirect_stdout(io.StringIO()):\n"
            "    assert main(['robot', 'show']) == 0\n"
            f"    assert main(['plan', {PLAN!r}, '--json']) == 0\n"
            "print(sorted(m for m in ('zenoh', 'serial', 'cryptography') if m in sys.modules))\n")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "[]"
