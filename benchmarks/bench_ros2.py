"""What the ROS 2 node costs and how fast it drives (issue 23).

One deployment (router, planner, realistic plant, MPC as processes on a free loopback port).

* **cmd_vel to setpoint**: a stand-in ROS 2 node (``tests/rmw_zenoh_client.py``) publishes
  TwistStamped commands at 20 Hz; the time from each put to the Setpoint the ros2 process
  sends for it, both seen by this process' clock (one session publishes, another
  subscribes to the setpoints).
* **the node's CPU**: its process' CPU time over a tracked run (States at 100 Hz, status at
  10 Hz), as a share of one core.
* **the MPC's tick**: the paper's circle tracked ``--runs`` times with the ros2 process
  running and without it, interleaved; the p99 of the MPC's own tick wall times per run
  (its stats), the ratio of the medians between conditions.

    .venv/bin/python benchmarks/bench_ros2.py [--runs 4] [--commands 200] [--busy 2]
"""

from __future__ import annotations

import argparse
import json
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent / "tests"))
from _stats import summary, write  # noqa: E402
from rmw_zenoh_client import RosPublisher, twist_stamped  # noqa: E402

from omniwheel.bridge.client import track  # noqa: E402
from omniwheel.bridge.demo import SHOWCASE, free_endpoint  # noqa: E402
from omniwheel.bridge.services.processes import Supervisor  # noqa: E402
from omniwheel.bridge.transport.net import first_reply  # noqa: E402
from omniwheel.bridge.wire.keys import Keys  # noqa: E402
from omniwheel.plant.robot import load_robot  # noqa: E402

KEYS = Keys("r1")


def _cpu(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / 100.0


def _stats(session, role: str) -> dict:
    reply = first_reply(session, KEYS.stats(role), None, 5.0)
    return json.loads(reply.ok.payload.to_bytes())


def start_ros2(sup: Supervisor) -> subprocess.Popen:
    proc = sup.spawn("ros2-r1", ["ros2", "--id", "r1", *sup._common()])
    deadline = time.monotonic() + 60
    session = sup.client()
    try:
        while time.monotonic() < deadline:
            if any(r.ok is not None for r in session.get(KEYS.stats("ros2"), timeout=0.5)):
                return proc
            time.sleep(0.1)
    finally:
        session.close()
    raise RuntimeError("the ros2 process did not answer")


def stop_ros2(sup: Supervisor, proc: subprocess.Popen) -> None:
    proc.send_signal(signal.SIGTERM)
    proc.wait(10)
    sup.children.pop("ros2-r1", None)


def command_latency(sup: Supervisor, n: int) -> list[float]:
    """Seconds from each TwistStamped put to the Setpoint the ros2 process sent for it."""
    sent: list[float] = []
    got: list[float] = []
    lock = threading.Lock()
    teleop_session, listener = sup.client(), sup.client()

    def on_setpoint(sample):
        with lock:
            got.append(time.perf_counter())

    sub = listener.declare_subscriber(KEYS.setpoint, on_setpoint)
    teleop = RosPublisher(teleop_session, "/r1/cmd_vel", "geometry_msgs/msg/TwistStamped")
    try:
        time.sleep(1.0)  # the subscriptions known to the router
        for k in range(n):
            with lock:
                before = len(got)
            t0 = time.perf_counter()
            teleop.put(twist_stamped(0.05, 0.0, 0.0))
            while time.perf_counter() - t0 < 0.05:
                with lock:
                    if len(got) > before:
                        sent.append(got[before] - t0)
                        break
                time.sleep(0.0002)
            time.sleep(max(0.0, 0.05 - (time.perf_counter() - t0)))
    finally:
        teleop.close()
        sub.undeclare()
        teleop_session.close()
        listener.close()
    return sent


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=4)
    ap.add_argument("--commands", type=int, default=200)
    ap.add_argument("--busy", type=int, default=0, help="CPU-bound processes beside it")
    args = ap.parse_args()
    hogs = [subprocess.Popen([sys.executable, "-c", "while True: pass"])
            for _ in range(args.busy)]
    robot = load_robot()
    request = SHOWCASE[0][1]
    sup = Supervisor(free_endpoint())
    sup.start(timeout=90)
    session = sup.client()
    out: dict = {"busy": args.busy, "with": [], "without": [], "cpu": []}
    try:
        track(session, KEYS, request, robot.n_wheels)  # warm-up
        ros2 = start_ros2(sup)
        latency = command_latency(sup, args.commands)
        time.sleep(1.0)  # the last command's ttl, the ramp to rest
        out["cmd_vel_to_setpoint_s"] = summary(latency)
        out["cmd_vel_p99_s"] = float(np.percentile(latency, 99))
        out["cmd_vel_answered"] = [len(latency), args.commands]
        stop_ros2(sup, ros2)
        for k in range(args.runs):
            for condition in ("without", "with"):
                proc = start_ros2(sup) if condition == "with" else None
                cpu0, t0 = (_cpu(proc.pid), time.monotonic()) if proc else (0.0, 0.0)
                report = track(session, KEYS, request, robot.n_wheels)
                if proc is not None:
                    out["cpu"].append((_cpu(proc.pid) - cpu0) / (time.monotonic() - t0))
                    stop_ros2(sup, proc)
                walls = _stats(session, "mpc")["runs"][report.run]["tick_wall"]
                out[condition].append({"p99": walls["p99"], "median": walls["median"],
                                       "state": report.final["state"]})
                print(condition, k, f"tick p99 {1e3 * walls['p99']:.3f} ms",
                      report.final["state"], flush=True)
    finally:
        session.close()
        sup.stop()
        for h in hogs:
            h.kill()
    p99 = {c: summary([r["p99"] for r in out[c]]) for c in ("with", "without")}
    out["tick_p99_s"] = p99
    out["tick_p99_ratio"] = p99["with"]["median"] / p99["without"]["median"]
    out["cpu_share"] = summary(out["cpu"])
    print(json.dumps({k: out[k] for k in ("cmd_vel_to_setpoint_s", "cmd_vel_p99_s",
                                          "cmd_vel_answered", "tick_p99_ratio", "cpu_share")},
                     indent=1))
    print("wrote", write(f"ros2-busy{args.busy}", out))


if __name__ == "__main__":
    main()
