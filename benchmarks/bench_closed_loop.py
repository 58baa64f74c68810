"""Closed loop over Zenoh, idle and on a loaded machine, side by side in one run.

For each condition (idle; ``--busy`` CPU-bound processes beside it) and each plant seed, a
fresh deployment (router, planner, plant, MPC as processes on a free loopback port) tracks:

- ``pose``: a time-optimal pose task past two obstacles (the planner benchmark's);
- ``waypoints``: a time-optimal waypoints task with an obstacle, one nobody tuned for;
- the demo's two manoeuvres (the paper's circle with rotation, the slalom).

It records each run's verdict (done within 1 cm RMS and 0.5 deg, degraded, aborted), its
metrics, and from the services' counters: MPC tick lateness (ticks it skipped), the measured
state-to-setpoint delay, setpoint gaps (wall time between a run's setpoints, at the MPC) and
state loss (State seq gaps seen by the client).

    python benchmarks/bench_closed_loop.py [--seeds 3] [--busy 2] [--soak 300]

``--soak S`` adds an S-second soak per condition: the demo's circle repeated for S seconds.
Results: benchmarks/results/closed_loop.json; figures in BENCHMARKS.md.
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import tempfile
import time


from _stats import machine, summary, write

from omniwheel.bridge.client import track
from omniwheel.bridge.wire.codec import CodecError, decode_state
from omniwheel.bridge.demo import SHOWCASE, free_endpoint
from omniwheel.bridge.transport.net import Keys, first_reply, open_client, payload_bytes, zenoh_config
from omniwheel.bridge.services.processes import Supervisor
from omniwheel.plant.robot import load_robot

POSE = {"task": {"type": "pose", "goal": [2.0, 0.5, 1.0]},
        "obstacles": [{"type": "circle", "center": [1.0, 0.2], "radius": 0.25},
                      {"type": "circle", "center": [1.6, 0.9], "radius": 0.2}]}
WAYPOINTS = {"task": {"type": "waypoints",
                      "points": [[0.6, 0.3], [1.2, 0.0, 1.5708], [0.6, -0.3, 3.1416]]},
             "obstacles": [{"type": "circle", "center": [0.9, 0.55], "radius": 0.1}]}
CASES = [("pose", POSE), ("waypoints", WAYPOINTS),
         ("circle", SHOWCASE[0][1]), ("slalom", SHOWCASE[1][1])]


def busy(count: int) -> list[subprocess.Popen]:
    return [subprocess.Popen([sys.executable, "-c", "while True: pass"])
            for _ in range(count)]


def stats(session, keys: Keys, role: str) -> dict:
    reply = first_reply(session, keys.stats(role), None, 5.0)
    return json.loads(reply.ok.payload.to_bytes()) if reply is not None and reply.ok else {}


class SeqWatch:
    """State seq gaps and arrival gaps seen by a client."""

    def __init__(self, session, keys, wheels):
        self.last, self.lost, self.count, self.gaps = None, 0, 0, []
        self._wall = None
        self._sub = session.declare_subscriber(keys.state, self._on)
        self.wheels = wheels

    def _on(self, sample):
        try:
            st = decode_state(payload_bytes(sample), self.wheels)
        except CodecError:
            return
        now = time.monotonic()
        if self.last is not None and st.seq > self.last:
            self.lost += st.seq - self.last - 1
            self.gaps.append(now - self._wall)
        self.last, self._wall = st.seq, now
        self.count += 1

    def close(self):
        self._sub.undeclare()


def run_condition(robot, seeds, load: int, soak: float) -> dict:
    out = {"busy_processes": load, "runs": [], "soak": None}
    hogs = busy(load)
    try:
        for seed in seeds:
            logs = tempfile.mkdtemp(prefix="omniwheel-bench-")
            endpoint = free_endpoint()
            sup = Supervisor(endpoint, seeds=[seed], log_dir=logs)
            sup.start(timeout=120)
            try:
                session = open_client(zenoh_config([endpoint], mode="client"), wait=5.0)
                keys = Keys("r1")
                watch = SeqWatch(session, keys, robot.n_wheels)
                cases = CASES if soak == 0 else [("circle", SHOWCASE[0][1])]
                t_end = time.monotonic() + soak
                while True:
                    for name, request in cases:
                        try:
                            report = track(session, keys, request, robot.n_wheels, robot=robot)
                            f = report.final
                            row = {"case": name, "seed": seed, "state": f["state"],
                                   "reason": f.get("reason", ""),
                                   "rms_mm": 1e3 * f["rms_position_error"],
                                   "max_heading_deg": math.degrees(f["max_heading_error"]),
                                   "duration_s": report.trajectory.duration}
                        except Exception as exc:  # a failed run is a result, not a crash
                            row = {"case": name, "seed": seed, "state": "failed",
                                   "reason": str(exc)}
                        out["runs"].append(row)
                        print(json.dumps({"busy": load, **row}), flush=True)
                    if time.monotonic() >= t_end:
                        break
                mpc, plant = stats(session, keys, "mpc"), stats(session, keys, "plant")
                watch.close()
                session.close()
            finally:
                sup.stop()
            out.setdefault("services", []).append({
                "seed": seed, "late_ticks": mpc.get("late_ticks"),
                "tick_modes": mpc.get("tick_modes"),
                "delay_median_ms": 1e3 * mpc.get("delay_median", math.nan),
                "delay_max_ms": 1e3 * mpc.get("delay_max", math.nan),
                "state_gate": mpc.get("state_gate"),
                "setpoints_accepted": plant.get("accepted", {}).get("setpoint"),
                "setpoint_gap_p99_ms": 1e3 * mpc.get("send_gap_p99", math.nan),
                "setpoint_gap_max_ms": 1e3 * mpc.get("send_gap_max", math.nan),
                "watchdog_expirations": plant.get("watchdog_expirations"),
                "plant_dropped": plant.get("dropped"),
                "states_seen": watch.count, "states_lost": watch.lost,
                "state_gap_max_ms": 1e3 * max(watch.gaps) if watch.gaps else None})
    finally:
        for h in hogs:
            h.kill()
            h.wait()
    return out


def digest(cond: dict) -> dict:
    runs = [r for r in cond["runs"] if "rms_mm" in r]
    by = {}
    for r in runs:
        by.setdefault(r["case"], []).append(r)
    return {case: {"done": sum(r["state"] == "done" for r in rs), "runs": len(rs),
                   "rms_mm": summary([r["rms_mm"] for r in rs]),
                   "max_heading_deg": summary([r["max_heading_deg"] for r in rs])}
            for case, rs in by.items()}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--busy", type=int, default=2, help="CPU-bound processes beside the loop")
    ap.add_argument("--soak", type=float, default=0.0, help="s of repeated circles instead")
    args = ap.parse_args()
    robot = load_robot()
    seeds = list(range(args.seeds))
    result = {"machine": machine(), "seeds": seeds, "soak_s": args.soak}
    for label, load in (("idle", 0), ("loaded", args.busy)):
        cond = run_condition(robot, seeds, load, args.soak)
        cond["digest"] = digest(cond)
        result[label] = cond
    name = "closed_loop" if args.soak == 0 else "closed_loop_soak"
    path = write(name, result)
    print(json.dumps({k: result[k]["digest"] for k in ("idle", "loaded")}, indent=1))
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
