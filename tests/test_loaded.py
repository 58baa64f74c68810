"""The running system on a loaded machine: two CPU-bound processes beside the whole loop.

The busy processes are started by the test and always stopped. Asserted: the run completes
(never aborted), every MPC tick is a solved QP, the plant drops no setpoint, the MPC skips
few ticks, and the verdict is honest: `done` only within the tolerances, otherwise
`degraded` with the tolerance named. Accuracy under load is *not* asserted here: it is not
met reliably (BENCHMARKS.md, "Five minutes, idle and loaded": 6 of 40 loaded runs over 1 cm,
from a transient at the start of a run; the issue 9 note). Times are not asserted.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys

import pytest
import zenoh

from omniwheel.bridge.client import track
from omniwheel.bridge.net import Keys, first_reply, zenoh_config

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


def test_the_paper_circle_tracks_on_a_busy_machine(busy_machine, tmp_path_factory, robot):
    from conftest import start_deployment

    from omniwheel.bridge.demo import free_endpoint

    endpoint = free_endpoint()
    sup = start_deployment(endpoint, tmp_path_factory, ids=["r1"])
    session = zenoh.open(zenoh_config([endpoint], mode="client"))
    try:
        keys = Keys("r1")
        assert all(h.poll() is None for h in busy_machine)  # still busy
        report = track(session, keys, CIRCLE, robot.n_wheels, robot=robot,
                       tolerances={"rms_position_error": 0.01, "max_heading_error_deg": 1.0})
        final = report.final
        assert final["state"] in ("done", "degraded"), (final["state"], final.get("reason"))
        if final["state"] == "done":
            assert final["rms_position_error"] <= 0.01
            assert final["max_heading_error"] <= math.radians(1.0)
        else:
            assert "above the" in final["reason"] and "tolerance" in final["reason"]
        mpc = json.loads(first_reply(session, keys.stats("mpc"), None, 5.0).ok.payload.to_bytes())
        plant = json.loads(first_reply(session, keys.stats("plant"), None, 5.0)
                           .ok.payload.to_bytes())
        ticks = report.trajectory.duration / 0.02
        assert set(mpc["tick_modes"]) == {"mpc"}  # every tick a solved QP: no fallback
        assert sum(mpc["tick_modes"].values()) >= 0.95 * ticks
        assert mpc["late_ticks"] <= 0.05 * ticks  # at most 5 % of the ticks skipped
        assert not plant["dropped"]  # the robot took every setpoint
        assert plant["behind_max"] < 0.1  # the simulated robot kept (nearly) its own time
        assert all(h.poll() is None for h in busy_machine)
    finally:
        session.close()
        sup.stop()
