"""How fast the MPC answers cancel while it works: idle and loaded, in one run.

A deployment (router, planner, plant, MPC as processes) on a free loopback port. For each
condition (idle; ``--busy`` CPU-bound processes beside it) and ``--repeats`` times: a run of
the paper's circle is started, then a 60 s trajectory is sent so that the MPC's worker is busy
preparing it (with ``preempt``), and 50 ms later a cancel: the wall time from the cancel's
get to its reply. Baseline, same run: the round trip of a get to the MPC's stats queryable.

    python benchmarks/bench_cancel.py [--repeats 10] [--busy 2]

Goal (issue 9): cancel answered within 0.2 s whatever else goes on.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import threading
import time

from _stats import summary, write

from omniwheel.bridge.client import latest_state, request_plan
from omniwheel.bridge.demo import free_endpoint
from omniwheel.bridge.transport.net import Keys, open_client, zenoh_config
from omniwheel.bridge.services.processes import Supervisor
from omniwheel.plant.robot import load_robot

CIRCLE = {"task": {"type": "circle", "radius": 0.65, "speed": 1.0, "rotate": True}}
KEYS = Keys("r1")


def get_time(session, key, payload=None) -> tuple[float, bool]:
    t0 = time.perf_counter()
    ok = False
    for reply in session.get(key, payload=payload, timeout=10.0):
        ok = reply.ok is not None
        break
    return time.perf_counter() - t0, ok


def one(session, robot) -> dict:
    state = latest_state(session, KEYS, robot.n_wheels, timeout=20.0, at_rest=True)
    traj = request_plan(session, KEYS, {**CIRCLE, "start": {"pose": list(state.pose)}})
    get_time(session, KEYS.track, json.dumps({"version": 1,
                                              "trajectory": traj.to_json()}).encode())
    p = [float(v) for v in state.pose]
    long = {"version": 1, "preempt": True, "trajectory": {
        "version": 1, "status": "optimal", "duration": 60.0, "t": [0.0, 60.0], "pose": [p, p],
        "velocity": [[0, 0, 0]] * 2, "wheel_speed": [[0] * 4] * 2, "wheel_torque": [[0] * 4] * 2}}
    worker = threading.Thread(target=get_time, args=(session, KEYS.track,
                                                     json.dumps(long).encode()))
    time.sleep(0.5)  # the circle is running
    worker.start()
    time.sleep(0.05)  # the preparation is under way
    cancel, ok = get_time(session, KEYS.track, json.dumps({"version": 1,
                                                           "cancel": True}).encode())
    worker.join(30)
    get_time(session, KEYS.track, json.dumps({"version": 1, "cancel": True}).encode())
    stats, _ = get_time(session, KEYS.stats("mpc"))
    return {"cancel_s": cancel, "cancel_ok": ok, "stats_get_s": stats}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--busy", type=int, default=2)
    args = ap.parse_args()
    robot = load_robot()
    endpoint = free_endpoint()
    sup = Supervisor(endpoint, log_dir=tempfile.mkdtemp(prefix="omniwheel-bench-"))
    sup.start(timeout=120)
    result = {}
    try:
        session = open_client(zenoh_config([endpoint], mode="client"), wait=5.0)
        for label, load in (("idle", 0), ("loaded", args.busy)):
            hogs = [subprocess.Popen([sys.executable, "-c", "while True: pass"])
                    for _ in range(load)]
            try:
                rows = [one(session, robot) for _ in range(args.repeats)]
            finally:
                for h in hogs:
                    h.kill()
                    h.wait()
            result[label] = {"cancel_s": summary([r["cancel_s"] for r in rows]),
                             "baseline_stats_get_s": summary([r["stats_get_s"] for r in rows]),
                             "all_answered": all(r["cancel_ok"] for r in rows)}
            c, b = result[label]["cancel_s"], result[label]["baseline_stats_get_s"]
            print(f"{label}: cancel median {c['median'] * 1e3:.1f} ms (IQR {c['q1'] * 1e3:.1f}.."
                  f"{c['q3'] * 1e3:.1f}, max {c['max'] * 1e3:.1f}); stats get median "
                  f"{b['median'] * 1e3:.1f} ms; ratio {c['median'] / b['median']:.2f}",
                  flush=True)
        session.close()
    finally:
        sup.stop()
    print(f"wrote {write('cancel', result)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
