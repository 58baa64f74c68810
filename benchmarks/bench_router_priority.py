"""The router's priority on a busy machine (issue 24, part 4): the same run with the router
at the control processes' niceness (-10, the default) and at normal priority, interleaved.

For each round and each condition, a fresh deployment of processes on loopback with
``--busy`` CPU-bound processes beside it tracks the paper's circle with rotation; from the
MPC's record of the run: its outcome, late ticks, and the receive stage (the State's
delivery beyond the fastest seen: plant, router and the MPC's Zenoh thread) median, p99 and
max.

    .venv/bin/python benchmarks/bench_router_priority.py [--rounds 8] [--busy 2]
"""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from _stats import summary, write  # noqa: E402
from bench_tick_stages import KEYS, _run_doc  # noqa: E402

from omniwheel.bridge.client import track  # noqa: E402
from omniwheel.bridge.demo import SHOWCASE, free_endpoint  # noqa: E402
from omniwheel.bridge.services.processes import Supervisor  # noqa: E402
from omniwheel.plant.robot import load_robot  # noqa: E402


class _NormalRouter(Supervisor):
    """A deployment whose router is left at normal priority (``--nice off``)."""

    def spawn(self, name, argv):
        if name == "router":
            argv = [*argv, "--nice", "off"]
        return super().spawn(name, argv)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rounds", type=int, default=8)
    ap.add_argument("--busy", type=int, default=2)
    args = ap.parse_args()
    robot = load_robot()
    request = SHOWCASE[0][1]
    out: dict = {"busy": args.busy, "raised": [], "normal": []}
    for k in range(args.rounds):
        order = ("raised", "normal") if k % 2 == 0 else ("normal", "raised")
        for condition in order:
            hogs = [subprocess.Popen([sys.executable, "-c", "while True: pass"])
                    for _ in range(args.busy)]
            cls = Supervisor if condition == "raised" else _NormalRouter
            sup = cls(free_endpoint())
            try:
                sup.start(timeout=90)
                session = sup.client()
                try:
                    report = track(session, KEYS, request, robot.n_wheels)
                    doc = _run_doc(session, report.run)
                finally:
                    session.close()
            finally:
                sup.stop()
                for h in hogs:
                    h.kill()
                    h.wait()
            row = {"state": doc["state"], "late_ticks": doc["late_ticks"],
                   "receive": doc["tick_stages"]["receive"],
                   "max_heading_deg": 57.29578 * doc["max_heading_error"]}
            out[condition].append(row)
            print(f"round {k} {condition}: {row['state']}, {row['late_ticks']} late, receive "
                  f"p99 {1e3 * row['receive']['p99']:.2f} max {1e3 * row['receive']['max']:.2f}"
                  f" ms, heading {row['max_heading_deg']:.2f} deg", flush=True)
    for condition in ("raised", "normal"):
        rows = out[condition]
        out[f"{condition}_summary"] = {
            "done": [r["state"] for r in rows].count("done"), "runs": len(rows),
            "late_ticks": sum(r["late_ticks"] for r in rows),
            "receive_p99_s": summary([r["receive"]["p99"] for r in rows]),
            "receive_max_s": summary([r["receive"]["max"] for r in rows])}
        s = out[f"{condition}_summary"]
        print(f"{condition}: done {s['done']} of {s['runs']}, late ticks {s['late_ticks']}, "
              f"receive p99 median {1e3 * s['receive_p99_s']['median']:.2f} ms, max median "
              f"{1e3 * s['receive_max_s']['median']:.2f} (worst "
              f"{1e3 * s['receive_max_s']['max']:.2f}) ms")
    print("wrote", write(f"router-priority-busy{args.busy}", out))


if __name__ == "__main__":
    main()
