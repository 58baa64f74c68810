"""Where a control tick's time goes, against the load beside it (issue 24, part 4: measured).

One deployment of processes on loopback (router, planner, realistic plant, MPC); the paper's
circle with rotation tracked ``--runs`` times per load, the loads {0, 2, 4} CPU-bound
processes started beside it run by run, their order rotated round by round. For each run the
MPC's own per-stage tick times (its stats, ``tick_stages``):

* **receive**: how much later than the fastest delivery seen the tick's State arrived (the
  plant, the router and the MPC's Zenoh thread, as one);
* **wake**: from the State's arrival in the MPC to its control loop starting the tick;
* **solve**: linearise, QP, gate, setpoint (the tick's compute);
* **send**: encoding and putting the setpoint;

with the run's late ticks (control periods whose State came after the tick was due) and its
outcome. Prints, per load, the median over runs of each stage's per-run median and p99.

    .venv/bin/python benchmarks/bench_tick_stages.py [--runs 4] [--loads 0 2 4] [--case slalom]

Each run's line gives its outcome and max heading error, its late ticks, and each stage's
median / p99 / max.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from _stats import summary, write  # noqa: E402

from omniwheel.bridge.client import track  # noqa: E402
from omniwheel.bridge.demo import SHOWCASE, free_endpoint  # noqa: E402
from omniwheel.bridge.services.processes import Supervisor  # noqa: E402
from omniwheel.bridge.transport.net import first_reply  # noqa: E402
from omniwheel.bridge.wire.keys import Keys  # noqa: E402
from omniwheel.mpc.tracking import TICK_STAGES  # noqa: E402
from omniwheel.plant.robot import load_robot  # noqa: E402

KEYS = Keys("r1")


def _run_doc(session, run: str) -> dict:
    """The MPC's record of ``run`` (kept just after its final status went out)."""
    for _ in range(50):
        reply = first_reply(session, KEYS.stats("mpc"), None, 5.0)
        runs = json.loads(reply.ok.payload.to_bytes())["runs"]
        if run in runs:
            return runs[run]
        time.sleep(0.1)
    raise RuntimeError(f"the MPC kept no record of run {run}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=4, help="runs per load")
    ap.add_argument("--loads", type=int, nargs="+", default=[0, 2, 4])
    ap.add_argument("--case", choices=("circle", "slalom"), default="circle",
                    help="the demo's manoeuvre tracked (default the paper's circle)")
    args = ap.parse_args()
    robot = load_robot()
    request = SHOWCASE[0 if args.case == "circle" else 1][1]
    sup = Supervisor(free_endpoint())
    sup.start(timeout=90)
    session = sup.client()
    out: dict = {str(load): [] for load in args.loads}
    try:
        track(session, KEYS, request, robot.n_wheels)  # warm-up
        for k in range(args.runs):
            order = args.loads[k % len(args.loads):] + args.loads[:k % len(args.loads)]
            for load in order:
                hogs = [subprocess.Popen([sys.executable, "-c", "while True: pass"])
                        for _ in range(load)]
                try:
                    time.sleep(0.5 if load else 0.0)
                    report = track(session, KEYS, request, robot.n_wheels)
                    loadavg = os.getloadavg()[0]
                finally:
                    for h in hogs:
                        h.kill()
                        h.wait()
                doc = _run_doc(session, report.run)
                row = {"state": doc["state"], "late_ticks": doc.get("late_ticks"),
                       "ticks": doc["tick_wall"]["count"], "loadavg_1min": loadavg,
                       "stages": doc["tick_stages"],
                       "max_heading_deg": float(np.degrees(doc["max_heading_error"]))}
                out[str(load)].append(row)
                print(f"load {load} run {k}: {row['state']} ({row['max_heading_deg']:.2f} "
                      f"deg), {row['late_ticks']} late of {row['ticks']}; " + ", ".join(
                          f"{s} {1e3 * row['stages'][s]['median']:.2f}/"
                          f"{1e3 * row['stages'][s]['p99']:.2f}/"
                          f"{1e3 * row['stages'][s]['max']:.1f} ms" for s in TICK_STAGES),
                      flush=True)
    finally:
        session.close()
        sup.stop()
    table = {}
    for load, rows in out.items():
        table[load] = {s: {q: summary([r["stages"][s][q] for r in rows])["median"]
                           for q in ("median", "p99", "max")} for s in TICK_STAGES}
        table[load]["late_ticks"] = summary([r["late_ticks"] for r in rows])
        table[load]["done"] = [r["state"] for r in rows].count("done"), len(rows)
    out["table"] = table
    for load, t in table.items():
        print(f"load {load}: " + ", ".join(
            f"{s} median {1e3 * t[s]['median']:.2f} p99 {1e3 * t[s]['p99']:.2f} ms"
            for s in TICK_STAGES) + f"; late ticks median {t['late_ticks']['median']:.0f}, "
            f"done {t['done'][0]} of {t['done'][1]}")
    print("wrote", write("tick-stages", out))


if __name__ == "__main__":
    np.seterr(all="ignore")
    main()
