"""Transport over Zenoh on loopback: setpoint latency, missed periods, plan round trips.

In one run, through one router (all on this machine):

1. a 60 s tracking run (the circle with rotation, 15 laps) by the real processes, traced
   (``OMNIWHEEL_TRACE_DIR``): the latency of each setpoint from the MPC's ``put`` to the
   plant's callback (wall clocks of two processes on one host), and the control periods in
   which no setpoint went out;
2. the baseline: a bare zenoh-python publisher and subscriber in two processes, same payload
   size, same QoS (drop, express, real-time), 50 Hz for 20 s;
3. plan request round trips (a cached pose problem) against a bare get/reply echo.

    python benchmarks/bench_transport.py [--seconds 60]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

import numpy as np

from _stats import summary, write

_BARE_SUB = r"""
import sys, time, zenoh, json, threading
conf = zenoh.Config(); conf.insert_json5("mode", '"peer"')
conf.insert_json5("scouting/multicast/enabled", "false")
conf.insert_json5("connect/endpoints", json.dumps([sys.argv[1]]))
s = zenoh.open(conf)
lat = []
def cb(sample):
    sent = float(sample.payload.to_bytes()[:24].decode())
    lat.append(time.time() - sent)
sub = s.declare_subscriber("bench/echo", cb)
q = s.declare_queryable("bench/get", lambda q: q.reply(q.key_expr, b"x" * 64))
tok = s.liveliness().declare_token("bench/alive")
end = time.time() + float(sys.argv[2])
while time.time() < end:
    time.sleep(0.05)
print(json.dumps(lat))
s.close()
"""


def bare_pubsub(endpoint: str, seconds: float):
    import zenoh

    from omniwheel.bridge.transport.net import zenoh_config
    from omniwheel.bridge.services.processes import wait_alive

    proc = subprocess.Popen([sys.executable, "-c", _BARE_SUB, endpoint, str(seconds + 8)],
                            stdout=subprocess.PIPE, text=True)
    s = zenoh.open(zenoh_config([endpoint]))
    assert not wait_alive(s, ["bench/alive"], 30.0)
    pub = s.declare_publisher("bench/echo", congestion_control=zenoh.CongestionControl.DROP,
                              priority=zenoh.Priority.REAL_TIME, express=True)
    time.sleep(0.5)
    n = int(seconds * 50)
    next_t = time.monotonic()
    for _ in range(n):
        pub.put(f"{time.time():<24.6f}".encode() + b"\0" * 12)  # 36 bytes: a 4-wheel setpoint
        next_t += 0.02
        time.sleep(max(0.0, next_t - time.monotonic()))
    rtt = []
    for _ in range(50):
        t0 = time.perf_counter()
        for r in s.get("bench/get", timeout=5.0):
            pass
        rtt.append(time.perf_counter() - t0)
    s.close()
    out, _ = proc.communicate(timeout=30)
    return np.array(json.loads(out.strip().splitlines()[-1])), np.array(rtt), n


def read_trace(path):
    rows = np.loadtxt(path, delimiter=",", ndmin=2)
    return {int(seq): (wall, stamp) for seq, wall, stamp in rows}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=60.0)
    args = ap.parse_args()
    import zenoh

    from omniwheel.bridge.client import request_plan, track
    from omniwheel.bridge.demo import free_endpoint
    from omniwheel.bridge.transport.net import Keys, zenoh_config
    from omniwheel.bridge.services.processes import Supervisor
    from omniwheel.plant.robot import load_robot

    robot = load_robot()
    trace_dir = tempfile.mkdtemp(prefix="omniwheel-trace-")
    os.environ["OMNIWHEEL_TRACE_DIR"] = trace_dir
    endpoint = free_endpoint()
    sup = Supervisor(endpoint, ids=["r1"])
    sup.start()
    session = zenoh.open(zenoh_config([endpoint], mode="client"))
    try:
        laps = max(1, round(args.seconds / (2 * np.pi * 0.65)))
        report = track(session, Keys("r1"), {"task": {"type": "circle", "radius": 0.65,
                                                      "speed": 1.0, "rotate": True,
                                                      "laps": laps}}, robot.n_wheels)
        rtt = []
        rng = np.random.default_rng(0)
        request_plan(session, Keys("r1"), {"task": {"type": "pose", "goal": [1.0, 0.5, 0.0]}})
        for _ in range(50):
            goal = [float(v) for v in rng.uniform([-1, -1, -1], [1, 1, 1])]
            t0 = time.perf_counter()
            request_plan(session, Keys("r1"), {"task": {"type": "pose", "goal": goal},
                                               "start": {"pose": [0, 0, 0]}})
            rtt.append(time.perf_counter() - t0)
        base_lat, base_rtt, base_n = bare_pubsub(endpoint, min(20.0, args.seconds))
    finally:
        session.close()
        sup.stop()
    os.environ.pop("OMNIWHEEL_TRACE_DIR")
    sent = read_trace(os.path.join(trace_dir, "mpc-r1.csv"))
    got = read_trace(os.path.join(trace_dir, "plant-r1.csv"))
    lat = np.array([got[s][0] - sent[s][0] for s in sent if s in got])
    stamps = np.array(sorted(v[1] for v in sent.values()))
    t0 = report.t0
    run = stamps[(stamps >= t0 - 1e-9) & (stamps <= t0 + report.trajectory.duration)]
    dt = 0.02
    expected = int(round(report.trajectory.duration / dt))
    gaps = np.diff(run)
    missed = int(np.sum(np.maximum(0, np.round(gaps / dt) - 1)))
    result = {
        "run": {"duration_s": report.trajectory.duration, "state": report.final["state"],
                "rms_position_error_m": report.final.get("rms_position_error"),
                "max_heading_error_rad": report.final.get("max_heading_error")},
        "setpoint_latency_s": {**summary(lat), "p99": float(np.percentile(lat, 99))},
        "setpoints_sent": len(sent), "setpoints_received": int(np.sum([s in got for s in sent])),
        "control_periods": expected, "missed_control_periods": missed,
        "baseline_pubsub_latency_s": {**summary(base_lat),
                                      "p99": float(np.percentile(base_lat, 99))},
        "baseline_sent": base_n, "baseline_received": int(base_lat.size),
        "plan_rtt_s": {**summary(rtt), "p99": float(np.percentile(rtt, 99))},
        "baseline_get_rtt_s": {**summary(base_rtt), "p99": float(np.percentile(base_rtt, 99))},
    }
    result["latency_ratio"] = (result["setpoint_latency_s"]["median"]
                               / result["baseline_pubsub_latency_s"]["median"])
    result["rtt_ratio"] = result["plan_rtt_s"]["median"] / result["baseline_get_rtt_s"]["median"]
    path = write("transport", result)
    L, B = result["setpoint_latency_s"], result["baseline_pubsub_latency_s"]
    print(f"run: {result['run']}")
    print(f"setpoint latency MPC -> plant: median {L['median'] * 1e3:.3f} ms, p99 "
          f"{L['p99'] * 1e3:.3f} ms, max {L['max'] * 1e3:.3f} ms "
          f"({result['setpoints_received']}/{result['setpoints_sent']} received)")
    print(f"bare pub/sub baseline:        median {B['median'] * 1e3:.3f} ms, p99 "
          f"{B['p99'] * 1e3:.3f} ms ({result['baseline_received']}/{base_n})")
    print(f"missed control periods: {missed} of {expected}")
    P, G = result["plan_rtt_s"], result["baseline_get_rtt_s"]
    print(f"plan round trip: median {P['median'] * 1e3:.1f} ms, p99 {P['p99'] * 1e3:.1f} ms; "
          f"bare get/reply {G['median'] * 1e3:.3f} ms (p99 {G['p99'] * 1e3:.3f})")
    print(path)


if __name__ == "__main__":
    main()
