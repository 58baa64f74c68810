"""The operator's first hour, as the command line gives it: `omniwheel up` running, `track`
interrupted, killed and detached, errors that name the real cause, the one table of exit
statuses (docs/cli.md).

What is asserted holds whatever the load on the machine: the run ends honestly (named), the
wheels are at rest after a cancel, nothing is left running. Times (how fast the wheels
rest after Ctrl-C, how fast `up` stops) are measured in benchmarks/bench_operator.py.
"""

from __future__ import annotations

import json
import math
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from omniwheel.bridge.cli.common import ExitCode

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[1]
LAPS = '{"task": {"type": "circle", "radius": 0.65, "speed": 1.0, "rotate": true, "laps": 2}}'
LINE = '{"task": {"type": "line", "heading_deg": 120, "speed": 0.5, "duration": 1.0}}'


def omniwheel(*args):
    return [sys.executable, "-m", "omniwheel", *args]


def run(*args, timeout=120, **kw):
    return subprocess.run(omniwheel(*args), capture_output=True, text=True, timeout=timeout,
                          **kw)


@pytest.fixture(scope="module")
def up(tmp_path_factory):
    """`omniwheel up --json` on a free port: (endpoint, its ready document, a client
    session to it)."""
    import zenoh

    from omniwheel.bridge.demo import free_endpoint
    from omniwheel.bridge.transport.net import zenoh_config

    logs = tmp_path_factory.mktemp("up")
    endpoint = free_endpoint()
    err = open(logs / "up.err", "w")
    proc = subprocess.Popen(omniwheel("up", "--listen", endpoint, "--log-dir", str(logs),
                                      "--json"), stdout=subprocess.PIPE, stderr=err, text=True)
    try:
        ready = json.loads(proc.stdout.readline())
        session = zenoh.open(zenoh_config([endpoint], mode="client"))
        yield endpoint, ready, session
        session.close()
    finally:
        proc.send_signal(signal.SIGINT)
        code = proc.wait(timeout=30)
        err.close()
    assert code == ExitCode.INTERRUPTED, (logs / "up.err").read_text()
    assert not _children_of(proc.pid)


def _children_of(pid: int) -> list[str]:
    """Processes still running whose command line names this deployment's parent pid's
    children (by `ps`: none may outlive `up`)."""
    out = subprocess.run(["ps", "-eo", "ppid=,args="], capture_output=True, text=True).stdout
    return [line for line in out.splitlines() if line.split(maxsplit=1)[0] == str(pid)]


class Statuses:
    """Every TrackStatus of robot r1, for waiting on a run's start and end."""

    def __init__(self, session):
        from omniwheel.bridge.wire.keys import Keys

        self.docs: list[dict] = []
        self.cond = threading.Condition()
        self.sub = session.declare_subscriber(Keys("r1").status, self._on)

    def _on(self, sample):
        doc = json.loads(sample.payload.to_bytes())
        with self.cond:
            self.docs.append(doc)
            self.cond.notify_all()

    def wait(self, predicate, timeout=60.0):
        deadline = time.monotonic() + timeout
        with self.cond:
            while True:
                hit = next((d for d in self.docs if predicate(d)), None)
                if hit is not None or time.monotonic() > deadline:
                    return hit
                self.cond.wait(0.2)

    def close(self):
        self.sub.undeclare()


def _at_rest_now(session, wheels=4):
    from omniwheel.bridge.client import latest_state
    from omniwheel.bridge.wire.keys import Keys

    return latest_state(session, Keys("r1"), wheels, timeout=5.0, at_rest=True)


def _env(endpoint):
    return dict(os.environ, OMNIWHEEL_ENDPOINT=endpoint)


def test_up_says_ready_once_with_every_service(up):
    endpoint, ready, _ = up
    assert ready["ready"] is True and ready["endpoint"] == endpoint
    names = {s["name"]: s["key"] for s in ready["services"]}
    assert names == {"router": endpoint, "planner": "omniwheel/*/plan",
                     "plant r1": "omniwheel/r1/state", "mpc r1": "omniwheel/r1/track"}


def test_ctrl_c_cancels_the_run_and_the_robot_rests_and_the_next_track_runs(up):
    endpoint, _, session = up
    statuses = Statuses(session)
    try:
        proc = subprocess.Popen(omniwheel("track", LAPS, "--json"), env=_env(endpoint),
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        started = statuses.wait(lambda d: d["state"] == "tracking" and d.get("t", 0) > 0.5)
        assert started is not None, proc.communicate(timeout=5)
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=60)
    finally:
        statuses.close()
    assert proc.returncode == ExitCode.INTERRUPTED, err
    final = json.loads(out)  # the final TrackStatus, as the MPC sent it
    assert final["run"] == started["run"] and final["state"] == "aborted"
    assert final["reason"] == "cancelled"  # not run to its end: it was not done
    assert "Traceback" not in err
    _at_rest_now(session)  # the client returned once the robot was at rest: still at rest
    proc = run("track", LINE, "--no-progress", env=_env(endpoint))
    assert proc.returncode in (ExitCode.OK, ExitCode.RUN_FAILED), proc.stderr
    assert re.match(r"run \w+: (done|degraded \()", proc.stdout), proc.stdout


def test_sigterm_cancels_too(up):
    endpoint, _, session = up
    statuses = Statuses(session)
    try:
        proc = subprocess.Popen(omniwheel("track", LAPS, "--no-progress"), env=_env(endpoint),
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        assert statuses.wait(lambda d: d["state"] == "tracking") is not None
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=60)
    finally:
        statuses.close()
    assert proc.returncode == ExitCode.INTERRUPTED, err
    assert ": cancelled," in out and "the robot is at rest" in out, out


def test_a_killed_client_loses_its_run(up):
    endpoint, _, session = up
    statuses = Statuses(session)
    try:
        proc = subprocess.Popen(omniwheel("track", LAPS, "--no-progress"), env=_env(endpoint),
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        started = statuses.wait(lambda d: d["state"] == "tracking")
        assert started is not None
        proc.kill()
        proc.wait()
        final = statuses.wait(lambda d: d["run"] == started["run"] and d["state"] != "tracking")
    finally:
        statuses.close()
    assert final is not None and final["state"] == "aborted"
    assert final["reason"].startswith("client gone"), final
    _at_rest_now(session)


def test_a_detached_run_outlives_its_client_and_cancel_stops_it(up):
    endpoint, _, session = up
    statuses = Statuses(session)
    try:
        proc = run("track", LAPS, "--detach", "--json", env=_env(endpoint))
        assert proc.returncode == 0, proc.stderr
        doc = json.loads(proc.stdout)
        assert doc["detached"] is True and doc["state"] == "tracking"
        # the client has gone; the run goes on
        assert statuses.wait(lambda d: d["run"] == doc["run"] and d.get("t", 0) > 1.0)
        cancel = run("cancel", "--run", doc["run"], "--json", env=_env(endpoint))
        assert cancel.returncode == 0, cancel.stderr
        assert json.loads(cancel.stdout)["run"] == doc["run"]
        final = statuses.wait(lambda d: d["run"] == doc["run"] and d["state"] != "tracking")
    finally:
        statuses.close()
    assert final["state"] == "aborted" and final["reason"] == "cancelled"
    # a cancel of a run that is over cancels nothing, and says so
    again = run("cancel", "--run", doc["run"], env=_env(endpoint))
    assert again.returncode == 0 and "is not the active one" in again.stdout


def test_verbose_logs_each_step_and_no_progress_bar_in_a_log(up):
    endpoint, _, _ = up
    proc = run("-v", "track", LINE, env=_env(endpoint))  # stderr is a pipe, not a terminal
    assert proc.returncode in (0, 1), proc.stderr
    for step in ("connected to", "plan received: optimal", r"run \w+ started",
                 r"run \w+: (done|degraded)"):
        assert re.search(step, proc.stderr), (step, proc.stderr)
    assert "\r" not in proc.stderr and "it/s" not in proc.stderr


def test_a_robot_file_of_another_robot_is_named(up, tmp_path):
    from test_robot_file import three_wheel_table  # the kiwi drive of the model tests

    from omniwheel.plant.robot import robot_from_dict, robot_to_toml

    kiwi = tmp_path / "kiwi.toml"
    kiwi.write_text(robot_to_toml(robot_from_dict(three_wheel_table()), "a kiwi drive"))
    endpoint, _, _ = up
    proc = run("track", LINE, "--robot", str(kiwi), env=_env(endpoint))
    assert proc.returncode == ExitCode.USAGE, proc.stderr
    assert "has 4 wheels; the robot file has 3" in proc.stderr, proc.stderr


def test_a_second_up_on_the_same_port_says_port_in_use(up):
    endpoint, _, _ = up
    proc = run("up", "--listen", endpoint)
    assert proc.returncode == ExitCode.UNAVAILABLE
    assert f"port in use: {endpoint} is held by pid" in proc.stderr, proc.stderr
    assert proc.stderr.count("\n") == 1 and proc.stdout == ""


def test_ctrl_c_during_up_start_up_stops_everything(tmp_path):
    from omniwheel.bridge.demo import free_endpoint

    proc = subprocess.Popen(omniwheel("up", "--listen", free_endpoint()),
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    time.sleep(1.0)  # the children are starting
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=30)
    assert proc.returncode == ExitCode.INTERRUPTED, err
    assert "Traceback" not in err and not _children_of(proc.pid)


_INTERRUPT_IN_A_STRING = """
import builtins, sys
_exec = builtins.exec
_done = []


def _interrupting_exec(source, *args, **kwargs):
    # the first string exec'd while the command line imports (a dataclass's methods): a
    # Ctrl-C arriving inside it, as one did on a fresh clone
    if isinstance(source, str) and "omniwheel.bridge.cli" in sys.modules and not _done:
        _done.append(1)
        return _exec("raise KeyboardInterrupt", *args, **kwargs)
    return _exec(source, *args, **kwargs)


builtins.exec = _interrupting_exec
"""


def test_ctrl_c_inside_generated_code_still_ends_with_status_130(tmp_path):
    """CPython remembers an interrupt that escaped code exec'd from a string and, under
    ``python -m``, ended the process by SIGINT (-2) although the command caught it and said
    so in one line (CI, a fresh clone: a Ctrl-C 1 s into ``up``). The interrupt is injected
    into the first such exec of the command's imports."""
    (tmp_path / "sitecustomize.py").write_text(_INTERRUPT_IN_A_STRING)
    env = dict(os.environ, PYTHONPATH=str(tmp_path))
    proc = subprocess.run(omniwheel("robot", "show"), capture_output=True, text=True,
                          timeout=120, env=env)
    assert proc.returncode == ExitCode.INTERRUPTED, (proc.returncode, proc.stderr)
    assert proc.stderr == "omniwheel: interrupted\n" and proc.stdout == ""


def test_what_answers_at_an_endpoint_is_named(up):
    """Only a router that refused the session is called secured: an HTTP server, a silent
    port and a port nobody listens on are named for what they are; an unsecured router
    answers the handshake."""
    import http.server
    import socket

    from omniwheel.bridge.demo import free_endpoint
    from omniwheel.bridge.transport.net import explain_endpoint, probe_endpoint

    class Quiet(http.server.BaseHTTPRequestHandler):
        def log_message(self, *args):
            pass

    web = http.server.HTTPServer(("127.0.0.1", 0), Quiet)
    threading.Thread(target=web.serve_forever, daemon=True).start()
    silent = socket.socket()
    silent.bind(("127.0.0.1", 0))
    silent.listen()
    http_endpoint = f"tcp/127.0.0.1:{web.server_address[1]}"
    try:
        assert probe_endpoint(up[0]).kind == "zenoh"
        assert probe_endpoint(http_endpoint).kind == "other"
        quiet = f"tcp/127.0.0.1:{silent.getsockname()[1]}"
        assert probe_endpoint(quiet).kind == "silent"
        assert "does not answer the zenoh handshake" in explain_endpoint(quiet)
        # and as the user reads it (Zenoh itself waits 10 s on a silent port: not that one)
        for endpoint, words in [(http_endpoint, "is not a zenoh router"),
                                (free_endpoint(), "Connection refused")]:
            proc = run("track", LINE, "--connect", endpoint, "--wait", "0")
            assert proc.returncode == ExitCode.UNAVAILABLE, proc.stderr
            assert words in proc.stderr and "secured" not in proc.stderr, proc.stderr
    finally:
        web.shutdown()
        silent.close()


def test_a_bad_request_is_named_before_anything_connects():
    proc = run("track", '{"task": {"type": "circle", "radius": 0.65, "speed": 1}}',
               "--connect", "tcp/127.0.0.1:1", "--wait", "0")
    assert proc.returncode == ExitCode.USAGE
    assert proc.stderr == ("omniwheel: error: task.rotate: missing required field "
                           "(invalid_request)\n")


def _documented_exit_codes() -> dict[int, str]:
    text = (ROOT / "docs" / "cli.md").read_text()
    table = text.split("The exit status", 1)[1].split("\n\n", 2)[1]
    rows = [line for line in table.splitlines() if re.match(r"^\| \d+ \|", line)]
    return {int(r.split("|")[1]): r.split("|")[2].strip() for r in rows}


def test_every_exit_status_is_the_documented_one(up, tmp_path):
    """docs/cli.md's table is the code's: every ExitCode is in it and only those, the help's
    epilog lists the same, and each status comes out of the path the table gives it."""
    from omniwheel.bridge.cli import EPILOG
    from omniwheel.bridge.demo import free_endpoint

    documented = _documented_exit_codes()
    assert set(documented) == {int(c) for c in ExitCode}
    assert {int(m) for m in re.findall(r"^  (\d+) ", EPILOG, re.M)} == set(documented)
    endpoint, _, session = up
    env = _env(endpoint)
    infeasible = ('{"task": {"type": "pose", "goal": [1, 0, 0]}, "obstacles": [{"type": '
                  '"circle", "center": [1, 0], "radius": 0.3}]}')
    scenarios = {
        ExitCode.OK: lambda: run("robot", "show"),
        ExitCode.RUN_FAILED: lambda: run("track", LINE, "--rms-tolerance", "1e-9", env=env),
        ExitCode.USAGE: lambda: run("track", "{not json", env=env),
        ExitCode.INFEASIBLE: lambda: run("plan", infeasible),
        ExitCode.UNAVAILABLE: lambda: run("track", LINE, "--connect", free_endpoint(),
                                          "--wait", "0"),
        ExitCode.INTERRUPTED: lambda: _interrupted_track(env, session),
        ExitCode.BROKEN_PIPE: _closed_pipe,
    }
    assert set(scenarios) == set(ExitCode)
    for code, scenario in scenarios.items():
        proc = scenario()
        assert proc.returncode == code, (code, documented[code], proc.stdout, proc.stderr)
        assert "Traceback" not in proc.stderr


def _interrupted_track(env, session):
    statuses = Statuses(session)
    try:
        proc = subprocess.Popen(omniwheel("track", LAPS, "--no-progress"), env=env,
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        statuses.wait(lambda d: d["state"] == "tracking")
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=60)
    finally:
        statuses.close()
    return subprocess.CompletedProcess(proc.args, proc.returncode, out, err)


def _closed_pipe():
    long_plan = '{"task": {"type": "pose", "goal": [3, 0.5, 0]}, "dt": 0.001}'
    cmd = (f"{sys.executable} -m omniwheel plan '{long_plan}' --json | "
           f"{sys.executable} -c 'import sys; sys.stdin.buffer.read(10)'; "
           "exit ${PIPESTATUS[0]}")
    return subprocess.run(cmd, shell=True, executable="/bin/bash", capture_output=True,
                          text=True, timeout=120)


def test_the_run_line_reads_in_millimetres_and_degrees():
    """The human line of a run: errors in mm and deg, not the wire's m and rad."""
    from omniwheel.bridge.cli.client import run_line
    from omniwheel.bridge.client import RunReport

    class Plan:
        duration = 2.0

    report = RunReport("abc", Plan(), {"state": "done", "rms_position_error": 0.002,
                                       "max_heading_error": math.radians(0.3)})
    assert run_line(report) == ("run abc: done, 2.00 s planned, RMS position error 2.00 mm, "
                                "max heading error 0.300 deg")


def test_sigterm_stops_a_service_whose_main_thread_holds_the_events_lock():
    """SIGTERM while the main thread holds the shutdown event's own lock (``Event.wait``
    takes it back when its timeout ends): the handler must not wait for it. The handler
    that set the event itself deadlocked there (a plant killed at teardown under load, its
    stacks in its log); the signal is delivered with the lock held, deterministically."""
    code = ("import signal\n"
            "from omniwheel.bridge.transport.net import install_shutdown\n"
            "stop = install_shutdown()\n"
            "with stop._cond:  # CPython's Event: the lock Event.wait re-takes\n"
            "    signal.raise_signal(signal.SIGTERM)  # its handler runs here, now\n"
            "print(stop.wait(10), stop.exit_code, flush=True)\n")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=60)
    assert done.returncode == 0, done.stderr
    assert done.stdout.split() == ["True", "0"]


def test_a_service_that_does_not_stop_is_killed_with_its_stacks_in_its_log(tmp_path, capfd):
    """Supervisor.stop: a child that ignores SIGTERM is killed after the timeout (status -9),
    and its log holds every thread's Python stack (SIGUSR1 via install_shutdown), so that
    whoever reads the log sees where it hung; the router is stopped after the others."""
    from omniwheel.bridge.services.processes import Supervisor

    hung = ("import signal, sys, time\n"
            "from omniwheel.bridge.transport.net import install_shutdown\n"
            "install_shutdown()\n"
            "signal.signal(signal.SIGTERM, signal.SIG_IGN)\n"
            "def stuck_in_close():\n"
            "    print('up', flush=True)\n"
            "    time.sleep(60)\n"
            "stuck_in_close()\n")
    polite = ("import signal, sys, time\n"
              "signal.signal(signal.SIGTERM, lambda *a: (print('term', time.time_ns(), "
              "flush=True), sys.exit(0)))\n"
              "print('up', flush=True)\n"
              "time.sleep(60)\n")
    sup = Supervisor("tcp/127.0.0.1:1", log_dir=str(tmp_path))
    for name, code in (("plant-r1", hung), ("router", polite)):
        with open(tmp_path / f"{name}.log", "w") as log:
            sup.children[name] = subprocess.Popen([sys.executable, "-c", code], stdout=log,
                                                  stderr=subprocess.STDOUT)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and not all(
            (tmp_path / f"{n}.log").read_text().startswith("up") for n in sup.children):
        time.sleep(0.05)
    asked = time.time_ns()
    codes = sup.stop(timeout=1.0)
    assert codes == {"plant-r1": -9, "router": 0}
    log = (tmp_path / "plant-r1.log").read_text()
    assert "stuck_in_close" in log, log
    term = (tmp_path / "router.log").read_text().split()
    assert term[1] == "term" and int(term[2]) - asked >= 1.0e9  # only after the plant's 1 s
    err = capfd.readouterr().err
    assert "plant-r1 did not stop within 1 s of SIGTERM: killed" in err
    assert str(tmp_path / "plant-r1.log") in err
