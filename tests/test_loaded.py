"""The running system on a loaded machine: two CPU-bound processes beside the whole loop.

The busy processes are started by the test and always stopped. Asserted is what must hold
whatever the load: the run ends with an honest verdict (`done` only within its tolerances,
`degraded` naming the tolerance it missed, `aborted` naming its cause), the wheels are at
rest after it, every process is still up and answers, and the busy processes ran beside it
all along. How many ticks ran late, how far the simulated robot fell behind and how accurate
the loop stays under load are scheduling outcomes: measured in benchmarks
(bench_closed_loop.py, BENCHMARKS.md "Closed loop over Zenoh, idle and loaded"), never
asserted here.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest
import zenoh

from omniwheel.bridge.client import latest_state, track
from omniwheel.bridge.transport.net import Keys, first_reply, zenoh_config

pytestmark = pytest.mark.slow
CIRCLE = {"task": {"type": "circle", "radius": 0.65, "speed": 1.0, "rotate": True}}


@pytest.fixture
def busy_machine():
    hogs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(2)]
    try:
        yield hogs
    finally:
        for h in hogs:
            h.kill()
            h.wait()


def test_the_paper_circle_ends_honestly_on_a_busy_machine(busy_machine, tmp_path_factory,
                                                          robot):
    from conftest import start_deployment

    from omniwheel.bridge.demo import free_endpoint

    endpoint = free_endpoint()
    sup = start_deployment(endpoint, tmp_path_factory, ids=["r1"])
    session = zenoh.open(zenoh_config([endpoint], mode="client"))
    try:
        keys = Keys("r1")
        assert all(h.poll() is None for h in busy_machine)  # still busy
        tolerances = {"rms_position_error": 0.01, "max_heading_error_deg": 0.5}
        report = track(session, keys, CIRCLE, robot.n_wheels, robot=robot,
                       tolerances=tolerances)
        final = report.final
        rms, head = final["rms_position_error"], final["max_heading_error"]
        if final["state"] == "done":
            assert rms <= 0.01 and head <= math.radians(0.5)
        elif final["state"] == "degraded":
            assert rms > 0.01 or head > math.radians(0.5)
            assert "above the" in final["reason"] and "tolerance" in final["reason"]
        else:
            assert final["state"] == "aborted" and final["reason"], final
        assert np.isfinite(rms) and np.isfinite(head)
        # the wheels are at rest after the run, and everything still answers
        latest_state(session, keys, robot.n_wheels, timeout=10.0, at_rest=True)
        for role in ("mpc", "plant", "planner"):
            reply = first_reply(session, keys.stats(role), None, 10.0)
            assert reply is not None and reply.ok is not None, role
            json.loads(reply.ok.payload.to_bytes())
        assert not sup.dead()
        assert all(h.poll() is None for h in busy_machine)
    finally:
        session.close()
        sup.stop()
