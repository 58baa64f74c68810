"""Secured against unsecured deployments, side by side in one run.

    python benchmarks/bench_security.py [--runs 6] [--plans 20]

For each mode (unsecured: peers, MPC and plant linked directly; usrpwd: every session a
client of the router, which authenticates it and filters every message by the ACL and counts
denials; usrpwd-nocount: the same without the count; tls: the same over mutual TLS) it starts `omniwheel up`'s processes on a free
loopback port and measures:

- setpoint latency: from the MPC's send to the plant's receipt, per setpoint, from both
  processes' message traces (OMNIWHEEL_TRACE_DIR; one machine, one clock);
- plan round trip: a client's plan query (a pose with an obstacle) until its reply;
- tracking: the demo's circle with rotation, ``--runs`` times: RMS position error and max
  heading error, as the MPC reports them.

Ratios are against the unsecured mode of the same run.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from _stats import summary, write  # noqa: E402

from omniwheel.bridge.client import request_plan, track  # noqa: E402
from omniwheel.bridge.demo import SHOWCASE, free_endpoint  # noqa: E402
from omniwheel.bridge.transport.net import Keys  # noqa: E402
from omniwheel.bridge.services.processes import Supervisor  # noqa: E402
from omniwheel.bridge.deployment.access import init_deployment  # noqa: E402
from omniwheel.plant.robot import load_robot  # noqa: E402

PLAN = {"task": {"type": "pose", "goal": [1.0, 0.4, 0.5]},
        "obstacles": [{"type": "circle", "center": [0.5, 0.25], "radius": 0.1}]}


def _trace(path: Path) -> dict[int, float]:
    out = {}
    if path.exists():
        for row in csv.reader(path.open()):
            out.setdefault(int(row[0]), float(row[1]))
    return out


def run_mode(mode: str, robot, runs: int, plans: int) -> dict:
    work = Path(tempfile.mkdtemp(prefix=f"omniwheel-sec-{mode}-"))
    port = free_endpoint().rsplit(":", 1)[1]
    endpoint = f"tls/localhost:{port}" if mode == "tls" else f"tcp/127.0.0.1:{port}"
    secure = None
    if mode != "unsecured":
        secure = str(work / "dep")
        init_deployment(secure, ids=["r1"], tls=mode == "tls", endpoint=endpoint)
    traces = work / "trace"
    traces.mkdir()
    os.environ["OMNIWHEEL_TRACE_DIR"] = str(traces)
    if mode == "usrpwd-nocount":  # the router without its denial count, to measure its cost
        os.environ["OMNIWHEEL_COUNT_DENIALS"] = "0"
    sup = Supervisor(endpoint, ids=["r1"], log_dir=str(work), secure=secure)
    try:
        sup.start(timeout=120)
    finally:
        del os.environ["OMNIWHEEL_TRACE_DIR"]
        os.environ.pop("OMNIWHEEL_COUNT_DENIALS", None)
    out = {"mode": mode, "runs": []}
    try:
        session = sup.client("operator", "r1")
        keys = Keys("r1")
        state = None
        from omniwheel.bridge.client import latest_state

        state = latest_state(session, keys, robot.n_wheels)
        request = {**PLAN, "start": {"pose": [float(v) for v in state.pose],
                                     "velocity": [0.0, 0.0, 0.0]}}
        request_plan(session, keys, request)  # warm the planner's cache for this shape
        trips = []
        for _ in range(plans):
            t0 = time.perf_counter()
            request_plan(session, keys, request)
            trips.append(time.perf_counter() - t0)
        out["plan_round_trip_s"] = summary(trips)
        for _ in range(runs):
            report = track(session, keys, SHOWCASE[0][1], robot.n_wheels, robot=robot)
            f = report.final
            out["runs"].append({"state": f["state"], "rms_mm": 1e3 * f["rms_position_error"],
                                "max_heading_deg": math.degrees(f["max_heading_error"])})
            print(json.dumps({"mode": mode, **out["runs"][-1]}), flush=True)
        if secure:
            for reply in session.get("omniwheel/@router/stats", timeout=3.0):
                if reply.ok is not None:
                    doc = json.loads(reply.ok.payload.to_bytes())
                    out["router"] = {k: doc[k] for k in ("denied", "withheld", "allowed")}
        session.close()
    finally:
        sup.stop()
    sent, got = _trace(traces / "mpc-r1.csv"), _trace(traces / "plant-r1.csv")
    lat = [got[s] - sent[s] for s in sent if s in got]
    out["setpoint_latency_s"] = summary(lat) if lat else None
    out["setpoints_lost"] = sum(1 for s in sent if s not in got)
    out["rms_mm"] = summary([r["rms_mm"] for r in out["runs"]])
    out["max_heading_deg"] = summary([r["max_heading_deg"] for r in out["runs"]])
    out["done"] = sum(r["state"] == "done" for r in out["runs"])
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=6, help="circles tracked per mode")
    ap.add_argument("--plans", type=int, default=20, help="plan round trips per mode")
    ap.add_argument("--modes", default="unsecured,usrpwd,usrpwd-nocount,tls",
                    help="of unsecured, usrpwd, usrpwd-nocount (no denial count), tls")
    args = ap.parse_args()
    robot = load_robot()
    result = {"modes": {}}
    for mode in args.modes.split(","):
        result["modes"][mode] = run_mode(mode, robot, args.runs, args.plans)
    base = result["modes"].get("unsecured")
    for mode, r in result["modes"].items():
        if base and r["setpoint_latency_s"] and base["setpoint_latency_s"]:
            r["latency_ratio"] = (r["setpoint_latency_s"]["median"]
                                  / base["setpoint_latency_s"]["median"])
            r["plan_ratio"] = r["plan_round_trip_s"]["median"] / base["plan_round_trip_s"]["median"]
    path = write("security", result)
    for mode, r in result["modes"].items():
        lat, plan = r["setpoint_latency_s"], r["plan_round_trip_s"]
        print(f"{mode:10s} setpoint latency median {1e3 * lat['median']:.3f} ms "
              f"(IQR {1e3 * lat['q1']:.3f}..{1e3 * lat['q3']:.3f}, max {1e3 * lat['max']:.1f}), "
              f"x{r.get('latency_ratio', 1):.2f}; plan round trip {1e3 * plan['median']:.1f} ms "
              f"(IQR {1e3 * plan['q1']:.1f}..{1e3 * plan['q3']:.1f}), x{r.get('plan_ratio', 1):.2f}; "
              f"circle {r['done']}/{len(r['runs'])} done, RMS median {r['rms_mm']['median']:.2f} mm "
              f"(max {r['rms_mm']['max']:.2f}), heading median "
              f"{r['max_heading_deg']['median']:.3f} deg (max {r['max_heading_deg']['max']:.3f})"
              f"; lost {r['setpoints_lost']}; router {r.get('router', '')}")
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
