"""What recording costs the control loop: the MPC's tick wall time with and without a recorder.

One deployment (router, planner, realistic plant, MPC as processes on a free loopback port).
The paper's circle with rotation is tracked ``--runs`` times per condition, the conditions
interleaved (the host drifts): without a recorder, and with ``omniwheel record`` subscribed
to the robot's state (100 Hz), setpoints (50 Hz) and status, writing to a file. For each run
the MPC's own per-run tick wall times (its stats, ``tick_wall``) give the p99; the figure is
the ratio of the medians of the per-run p99 between conditions.

    python benchmarks/bench_recording.py [--runs 6]
"""

from __future__ import annotations

import argparse
import json
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from _stats import machine, summary, write

from omniwheel.bridge.client import track
from omniwheel.bridge.demo import SHOWCASE, free_endpoint
from omniwheel.bridge.transport.net import Keys, first_reply, open_client, zenoh_config
from omniwheel.bridge.services.processes import Supervisor
from omniwheel.bridge.recording import read_recording
from omniwheel.plant.robot import load_robot


def run_stats(session, keys: Keys, run: str) -> dict:
    reply = first_reply(session, keys.stats("mpc"), None, 5.0)
    return json.loads(reply.ok.payload.to_bytes())["runs"][run]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=6)
    args = ap.parse_args()
    robot = load_robot()
    keys = Keys("r1")
    request = SHOWCASE[0][1]
    endpoint = free_endpoint()
    out: dict = {"plain": [], "recorded": []}
    files = []
    with tempfile.TemporaryDirectory() as tmp:
        sup = Supervisor(endpoint, log_dir=tmp)
        sup.start(timeout=90)
        session = open_client(zenoh_config([endpoint], mode="client"), wait=5.0)
        try:
            track(session, keys, request, robot.n_wheels)  # warm-up: caches, first plan
            for k in range(args.runs):
                for condition in ("plain", "recorded"):
                    recorder = None
                    if condition == "recorded":
                        path = Path(tmp) / f"run{k}.mcap"
                        recorder = subprocess.Popen(
                            [sys.executable, "-m", "omniwheel", "record", str(path),
                             "--connect", endpoint, "--json"], stdout=subprocess.PIPE,
                            text=True)
                        time.sleep(2.0)  # subscribed (its imports and session)
                    report = track(session, keys, request, robot.n_wheels)
                    if recorder is not None:
                        recorder.send_signal(signal.SIGINT)
                        recorder.communicate(timeout=30)
                        rec = read_recording(path)
                        files.append({"states": rec.count("state"),
                                      "setpoints": rec.count("setpoint"),
                                      "bytes": path.stat().st_size})
                    walls = run_stats(session, keys, report.run)["tick_wall"]
                    out[condition].append({"p99": walls["p99"], "median": walls["median"],
                                           "ticks": walls["count"],
                                           "state": report.final["state"]})
                    print(condition, k, f"p99 {1e3 * walls['p99']:.3f} ms",
                          f"median {1e3 * walls['median']:.3f} ms", report.final["state"],
                          flush=True)
        finally:
            session.close()
            sup.stop()
    p99 = {c: summary([r["p99"] for r in rows]) for c, rows in out.items()}
    med = {c: summary([r["median"] for r in rows]) for c, rows in out.items()}
    result = {"machine": machine(), "runs": out, "files": files,
              "p99_s": p99, "median_s": med,
              "p99_ratio": p99["recorded"]["median"] / p99["plain"]["median"],
              "median_ratio": med["recorded"]["median"] / med["plain"]["median"]}
    write("recording", result)
    print(json.dumps({k: result[k] for k in ("p99_ratio", "median_ratio")}))
    print("p99 [ms]:", {c: round(1e3 * v["median"], 3) for c, v in p99.items()},
          "IQR:", {c: [round(1e3 * v["q1"], 3), round(1e3 * v["q3"], 3)]
                   for c, v in p99.items()})
    if files:
        print("recorded per run (median): states", int(np.median([f["states"] for f in files])),
              "setpoints", int(np.median([f["setpoints"] for f in files])),
              "bytes", int(np.median([f["bytes"] for f in files])))


if __name__ == "__main__":
    main()
