"""The running system on a loaded machine: two CPU-bound processes beside the whole loop.

The busy processes are started by the test and always stopped. Asserted: the run ends
within its tolerances, the MPC skipped (almost) no tick and the plant's watchdog never had
to step in mid-run. Times are not asserted (BENCHMARKS.md has the figures).
"""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
import zenoh

from bridge.client import track
from bridge.net import Keys, first_reply, zenoh_config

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

    from bridge.demo import free_endpoint

    endpoint = free_endpoint()
    sup = start_deployment(endpoint, tmp_path_factory, ids=["r1"])
    session = zenoh.open(zenoh_config([endpoint], mode="client"))
    try:
        keys = Keys("r1")
        assert all(h.poll() is None for h in busy_machine)  # still busy
        report = track(session, keys, CIRCLE, robot.n_wheels, robot=robot,
                       tolerances={"rms_position_error": 0.01, "max_heading_error_deg": 1.0})
        assert report.final["state"] == "done", (report.final["state"],
                                                 report.final.get("reason"))
        assert report.final["rms_position_error"] <= 0.01
        mpc = json.loads(first_reply(session, keys.stats("mpc"), None, 5.0).ok.payload.to_bytes())
        plant = json.loads(first_reply(session, keys.stats("plant"), None, 5.0)
                           .ok.payload.to_bytes())
        ticks = report.trajectory.duration / 0.02
        assert mpc["late_ticks"] <= 0.05 * ticks  # at most 5 % of the ticks skipped
        assert plant["watchdog_expirations"] <= 1  # once: the rest after the run
        assert all(h.poll() is None for h in busy_machine)
    finally:
        session.close()
        sup.stop()
