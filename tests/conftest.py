"""Shared fixtures: the paper's robot, its model and plants (built once per session)."""

from __future__ import annotations

import copy
import os
import sys

import pytest

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

from importlib import resources

from omniwheel.plant.model import Model
from omniwheel.plant.robot import DEFAULT_ROBOT, load_robot


@pytest.fixture(scope="session")
def robot():
    return load_robot()


@pytest.fixture(scope="session")
def model(robot):
    return Model(robot)


@pytest.fixture(scope="session")
def robot_table():
    """The default robot file as parsed TOML (a fresh deep copy per use via ``copy``)."""
    text = resources.files("omniwheel.plant.robots").joinpath(f"{DEFAULT_ROBOT}.toml").read_text()
    return tomllib.loads(text)


@pytest.fixture
def table(robot_table):
    return copy.deepcopy(robot_table)


@pytest.fixture(scope="session")
def ideal_plant(robot):
    from omniwheel.plant.simulator import Plant

    return Plant(robot, "ideal", seed=0)


@pytest.fixture(scope="session")
def realistic_plant(robot):
    from omniwheel.plant.simulator import Plant

    return Plant(robot, "realistic", seed=0)


@pytest.fixture(scope="session")
def planner(robot):
    from omniwheel.planner import Planner

    return Planner(robot)


@pytest.fixture(scope="session")
def ipopt_planner(robot):
    """A planner on IPOPT only (the general form): the reference the Fatrop path is
    compared with, and the solver of transcription comparisons. On CasADi's VM: each of its
    shapes is solved once or twice in the suite, and compiling them costs more than it saves
    (the circle's general form: 34 s of gcc for a 7 MB source, against seconds on the VM)."""
    from omniwheel.planner import PlannerOptions

    return VmPlanner(robot, PlannerOptions(solver="ipopt"))


class VmPlanner:
    """A planner whose problems run on CasADi's VM, not compiled: for problem shapes that one
    test alone solves once, where compiling (10 to 20 s the first time on this machine) costs
    more than it saves (a 0.8 s VM solve against 0.3 s compiled). Only its own problems:
    ``OMNIWHEEL_JIT=0`` is set while it plans, never around the shared planner."""

    def __init__(self, robot, options=None):
        from omniwheel.planner import Planner

        self.planner = Planner(robot, options)
        self.robot = robot

    def plan(self, request, **kwargs):
        before = os.environ.get("OMNIWHEEL_JIT")
        os.environ["OMNIWHEEL_JIT"] = "0"
        try:
            return self.planner.plan(request, **kwargs)
        finally:
            if before is None:
                del os.environ["OMNIWHEEL_JIT"]
            else:
                os.environ["OMNIWHEEL_JIT"] = before


@pytest.fixture(scope="session")
def vm_planner(robot):
    return VmPlanner(robot)


@pytest.fixture(scope="session")
def plan_limits(robot, planner):
    """The limits the planner keeps for a request without limits of its own."""
    return planner.limits


# ----------------------------------------------------------------------------- services


@pytest.fixture(scope="module")
def free_endpoint():
    from omniwheel.bridge.demo import free_endpoint as pick

    return pick()


def deployment_with_client(tmp_path_factory, **kw):
    """A deployment on a free loopback port and a client-mode session to it, for a fixture to
    yield: (supervisor, session, endpoint); both are closed when the generator finishes."""
    import zenoh

    from omniwheel.bridge.demo import free_endpoint
    from omniwheel.bridge.transport.net import zenoh_config

    endpoint = free_endpoint()
    sup = start_deployment(endpoint, tmp_path_factory, **kw)
    session = zenoh.open(zenoh_config([endpoint], mode="client"))
    try:
        yield sup, session, endpoint
    finally:
        session.close()
        sup.stop()


def start_deployment(endpoint, tmp_path_factory, **kw):
    from omniwheel.bridge.services.processes import Supervisor

    logs = tmp_path_factory.mktemp("logs")
    sup = Supervisor(endpoint, log_dir=str(logs), **kw)
    sup.start(timeout=90)
    return sup


def _deployment(tmp_path_factory, ids):
    from omniwheel.bridge.demo import free_endpoint as pick

    endpoint = pick()
    sup = start_deployment(endpoint, tmp_path_factory, ids=ids)
    yield sup, endpoint
    codes = sup.stop()
    assert all(c == 0 for c in codes.values()), codes


@pytest.fixture
def one_deployment(tmp_path_factory):
    """A deployment of robot r1 on a free loopback port for this test alone: (supervisor,
    endpoint); stopped after it, every process with status 0. (A deployment starts in about
    2 s and 4 s of CPU, and idles at about 20 % of a core: one kept for a whole module or
    session costs more than one per test that needs it.)"""
    yield from _deployment(tmp_path_factory, ["r1"])


@pytest.fixture(scope="module")
def client_session(free_endpoint):
    import zenoh

    from omniwheel.bridge.transport.net import zenoh_config

    session = zenoh.open(zenoh_config([free_endpoint], mode="client"))
    yield session
    session.close()


# the two robots' lines of the cross-talk tests (tests/test_services.py, secured in
# tests/test_security.py): r1 along x, r2 along y, at once
TWO_LINES = {"r1": {"task": {"type": "line", "heading_deg": 0, "speed": 0.5, "duration": 2.0}},
             "r2": {"task": {"type": "line", "heading_deg": 90, "speed": 0.5, "duration": 2.0}}}


def track_at_once(session_of, requests: dict, wheels: int, timeout: float = 120.0, **kw):
    """Track ``requests`` ({robot id: request}) at the same time, each from the session
    ``session_of(rid)`` (one thread per robot); returns ({rid: RunReport}, [exceptions])."""
    import threading

    from omniwheel.bridge.client import track
    from omniwheel.bridge.transport.net import Keys

    reports, errors = {}, []

    def run(rid):
        try:
            reports[rid] = track(session_of(rid), Keys(rid), requests[rid], wheels, **kw)
        except Exception as exc:  # reported by the caller
            errors.append(exc)

    threads = [threading.Thread(target=run, args=(rid,)) for rid in requests]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=timeout)
    return reports, errors


def assert_honest(final: dict, completes: bool = True) -> None:
    """A run's final TrackStatus tells the truth: ``done`` only within the tolerances it
    carries, ``degraded`` only outside them and naming the one missed, ``aborted`` naming
    its cause (with ``completes``, a run that must not abort: the verdict is done or
    degraded). This, not ``done``, is what a test over Zenoh asserts: accuracy on a busy
    machine is a scheduling outcome, measured in benchmarks (BENCHMARKS.md)."""
    import math

    state, reason = final["state"], final.get("reason", "")
    assert state in ("done", "degraded", "aborted"), final
    if completes:
        assert state != "aborted", final
    if state == "aborted":
        assert reason, final
        return
    rms, head = final["rms_position_error"], final["max_heading_error"]
    assert math.isfinite(rms) and math.isfinite(head), final
    tol = final["tolerances"]
    within = rms <= tol["rms_position_error"] and head <= tol["max_heading_error"]
    assert (state == "done") == within, final
    if state == "degraded":
        assert "above the" in reason and "tolerance" in reason, final


def pytest_collection_modifyitems(config, items):
    """With xdist's ``--dist loadgroup`` (pyproject.toml): the tests of a module that use a
    module-scoped fixture (a deployment, a planned manoeuvre) run on one worker, so that it is
    made once; every other test goes to whichever worker is free."""
    for item in items:
        info = getattr(item, "_fixtureinfo", None)
        if info is None:
            continue
        if any(d.scope == "module" for defs in info.name2fixturedefs.values() for d in defs):
            item.add_marker(pytest.mark.xdist_group(item.module.__name__))
