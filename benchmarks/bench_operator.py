"""The operator's first hour, timed: what the command line does when a user is in a hurry.

Against deployments started by `omniwheel up` on free loopback ports, with the command line
as a user runs it (subprocesses), ``--tries`` times each:

- **Ctrl-C**: `omniwheel track` of a 2-lap circle, SIGINT 1 s into the run: the wheels at
  rest (every wheel below 1 % of its no-load speed, on the plant's own clock) after how long
  from the signal, against the goal 0.5 s + the stop ramp from the speed at the signal; the
  exit status; whether the next `track` runs.
- **kill -9** of the client, the same; the run's reason must be `client gone`.
- **up, then track at once**: `omniwheel up &` and immediately `omniwheel track` (no sleep):
  does it succeed, and how long from `up` to the result.
- **Ctrl-C 1 s into `up`'s start-up**: how long until `up` has exited.
- **SIGTERM** of each service of a running deployment (MPC first): how long each takes.

    python benchmarks/bench_operator.py [--tries 10] [--busy 0]

Goals (issue 20): 10 of 10 at rest within 0.5 s + the ramp and the next track succeeds, for
Ctrl-C and kill -9; 10 of 10 `up &` then `track` succeed; `up` exits within a second of
Ctrl-C; every service within a second of SIGTERM.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time

import numpy as np
from _stats import summary, write

from omniwheel.bridge.wire.codec import decode_state
from omniwheel.bridge.demo import free_endpoint
from omniwheel.bridge.wire.keys import Keys
from omniwheel.bridge.transport.net import open_client, payload_bytes, zenoh_config
from omniwheel.plant.model import model_for
from omniwheel.plant.robot import load_robot

LAPS = '{"task": {"type": "circle", "radius": 0.65, "speed": 1.0, "rotate": true, "laps": 2}}'
LINE = '{"task": {"type": "line", "heading_deg": 60, "speed": 0.5, "duration": 1.0}}'
ROBOT = load_robot()


def cli(*args) -> list[str]:
    return [sys.executable, "-m", "omniwheel", *args]


class Watch:
    """The robot's states and the MPC's statuses, as an observer sees them (wall time of
    arrival with each)."""

    def __init__(self, session, keys: Keys):
        self.lock = threading.Lock()
        self.states: list[tuple[float, object]] = []
        self.statuses: list[dict] = []
        self.subs = [session.declare_subscriber(keys.state, self._state),
                     session.declare_subscriber(keys.status, self._status)]

    def _state(self, sample):
        st = decode_state(payload_bytes(sample), ROBOT.n_wheels)
        with self.lock:
            self.states.append((time.monotonic(), st))

    def _status(self, sample):
        with self.lock:
            self.statuses.append(json.loads(payload_bytes(sample)))

    def wait(self, predicate, timeout):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with self.lock:
                hit = next((d for d in self.statuses if predicate(d)), None)
            if hit is not None:
                return hit
            time.sleep(0.02)
        return None

    def close(self):
        for s in self.subs:
            s.undeclare()


def at_rest(st) -> bool:
    return float(np.max(np.abs(ROBOT.kinematic_matrix @ st.velocity))) \
        < 0.01 * ROBOT.no_load_wheel_speed


def ramp(st) -> float:
    """The stop ramp from the wheel speeds of ``st`` [s]: the watchdog's deceleration."""
    speed = float(np.max(np.abs(ROBOT.kinematic_matrix @ st.velocity)))
    return speed / model_for(ROBOT).stop_deceleration


def interrupt_once(endpoint, session, how: str) -> dict:
    """One run of 2 laps, interrupted 1 s in by SIGINT (``how="int"``) or SIGKILL."""
    env = dict(os.environ, OMNIWHEEL_ENDPOINT=endpoint)
    keys = Keys("r1")
    watch = Watch(session, keys)
    try:
        proc = subprocess.Popen(cli("track", LAPS, "--no-progress", "--json"), env=env,
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        start = watch.wait(lambda d: d["state"] == "tracking" and d.get("t", 0) >= 1.0, 60)
        if start is None:
            proc.kill()
            return {"ok": False, "why": "the run did not start", "stderr": proc.stderr.read()}
        with watch.lock:
            signal_wall, signal_state = time.monotonic(), watch.states[-1][1]
        proc.send_signal(signal.SIGINT if how == "int" else signal.SIGKILL)
        out, err = proc.communicate(timeout=60)
        final = watch.wait(lambda d: d["run"] == start["run"] and d["state"] != "tracking", 30)
        deadline = time.monotonic() + 10
        rest = None
        while rest is None and time.monotonic() < deadline:
            with watch.lock:
                rest = next(((w, s) for w, s in watch.states
                             if w > signal_wall and at_rest(s)), None)
            time.sleep(0.02)
    finally:
        watch.close()
    goal = 0.5 + ramp(signal_state)
    rest_robot = rest[1].stamp - signal_state.stamp if rest else float("nan")
    nxt = subprocess.run(cli("track", LINE, "--no-progress"), env=env, capture_output=True,
                         text=True, timeout=120)
    reason = (final or {}).get("reason", "")
    expected = "cancelled" if how == "int" else "client gone"
    return {"ok": bool(rest) and rest_robot <= goal and reason.startswith(expected)
            and nxt.returncode in (0, 1) and (how != "int" or proc.returncode == 130),
            "exit": proc.returncode, "reason": reason, "rest_robot_s": rest_robot,
            "rest_wall_s": (rest[0] - signal_wall) if rest else float("nan"), "goal_s": goal,
            "next_exit": nxt.returncode, "next": nxt.stdout.strip()[:100]}


def up_then_track(tmp) -> dict:
    """`omniwheel up &`, then `omniwheel track` at once, as docs/services.md says."""
    endpoint = free_endpoint()
    env = dict(os.environ, OMNIWHEEL_ENDPOINT=endpoint)
    t0 = time.monotonic()
    up = subprocess.Popen(cli("up", "--log-dir", tmp), env=env, stdout=subprocess.DEVNULL,
                          stderr=subprocess.DEVNULL)
    try:
        proc = subprocess.run(cli("track", LINE, "--no-progress"), env=env,
                              capture_output=True, text=True, timeout=180)
        elapsed = time.monotonic() - t0
    finally:
        up.send_signal(signal.SIGINT)
        up.wait(timeout=60)
    return {"ok": proc.returncode in (0, 1) and proc.stdout.startswith("run "),
            "exit": proc.returncode, "s": elapsed, "out": (proc.stdout or proc.stderr)[:160]}


def ctrl_c_in_start_up() -> dict:
    up = subprocess.Popen(cli("up", "--listen", free_endpoint()), stdout=subprocess.DEVNULL,
                          stderr=subprocess.DEVNULL)
    time.sleep(1.0)
    t0 = time.monotonic()
    up.send_signal(signal.SIGINT)
    code = up.wait(timeout=60)
    return {"s": time.monotonic() - t0, "exit": code}


def sigterm_each(tmp) -> dict:
    from omniwheel.bridge.services.processes import Supervisor

    sup = Supervisor(free_endpoint(), log_dir=tmp)
    sup.start(timeout=120)
    out = {}
    for name in ("mpc-r1", "plant-r1", "planner", "router"):
        proc = sup.children[name]
        t0 = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=30)
        out[name] = time.monotonic() - t0
    sup.stop()
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--tries", type=int, default=10)
    ap.add_argument("--busy", type=int, default=0, help="CPU-bound processes beside it")
    args = ap.parse_args()
    hogs = [subprocess.Popen([sys.executable, "-c", "while True: pass"])
            for _ in range(args.busy)]
    tmp = tempfile.mkdtemp(prefix="bench-operator-")
    result: dict = {"tries": args.tries, "busy": args.busy}
    try:
        endpoint = free_endpoint()
        up = subprocess.Popen(cli("up", "--listen", endpoint, "--log-dir", tmp),
                              stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
        up.stdout.readline()  # ready
        session = open_client(zenoh_config([endpoint], mode="client"), wait=10)
        for how in ("int", "kill"):
            rows = []
            for k in range(args.tries):
                rows.append(interrupt_once(endpoint, session, how))
                print(how, k, rows[-1], flush=True)
            result[how] = {"ok": sum(r["ok"] for r in rows), "rows": rows,
                           "rest_robot_s": summary([r["rest_robot_s"] for r in rows]),
                           "rest_wall_s": summary([r["rest_wall_s"] for r in rows]),
                           "goal_s": summary([r["goal_s"] for r in rows])}
        session.close()
        up.send_signal(signal.SIGINT)
        up.wait(timeout=60)
        rows = []
        for k in range(args.tries):
            rows.append(up_then_track(tmp))
            print("up&track", k, rows[-1], flush=True)
        result["up_then_track"] = {"ok": sum(r["ok"] for r in rows), "rows": rows,
                                   "s": summary([r["s"] for r in rows])}
        rows = [ctrl_c_in_start_up() for _ in range(args.tries)]
        print("ctrl-c in start-up", rows, flush=True)
        result["ctrl_c_start_up"] = {"s": summary([r["s"] for r in rows]),
                                     "exit": sorted({r["exit"] for r in rows})}
        rows = [sigterm_each(tmp) for _ in range(min(args.tries, 3))]
        result["sigterm"] = {name: summary([r[name] for r in rows]) for name in rows[0]}
        print("sigterm", result["sigterm"], flush=True)
    finally:
        for h in hogs:
            h.kill()
    print(json.dumps({k: v for k, v in result.items() if k != "rows"}, indent=1, default=str))
    print("wrote", write(f"operator-busy{args.busy}", result))


if __name__ == "__main__":
    main()
