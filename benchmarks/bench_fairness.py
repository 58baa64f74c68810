"""The planner service under abuse (issue 22): one identity's flood against another's plans.

A deployment of `Supervisor` (router, plant, planner, MPC as processes on a free loopback
port). One client keeps ``--flood`` plan requests in flight on its own lane
(``plan/as/flooder``), each answered one resubmitted at once, cycling through the issue's
abusive requests: the hung Fatrop solve (``tests/fatrop_hang_request.json``), the energy
objective over 0.01 s, 32 obstacles on 400 collocation intervals, 32 obstacles on 400
multiple-shooting intervals. Meanwhile another client asks ``--normal`` ordinary pose plans
(random goals, one after the other) on the robot's lane: how many are answered with a plan,
and their latency (median, p99), against the same plans asked with no flood first (the
baseline, in the same run). Then the abandonment: a hung plan asked with a client token
that goes 2 s into its solve; the time from the token's going to the end of the planning
process that was solving it (its CPU freed).

    .venv/bin/python benchmarks/bench_fairness.py [--flood 50] [--normal 100] [--busy 2]
"""

from __future__ import annotations

import argparse
import itertools
import json
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from _stats import summary, write  # noqa: E402

from omniwheel.bridge.demo import free_endpoint  # noqa: E402
from omniwheel.bridge.services.processes import Supervisor  # noqa: E402
from omniwheel.bridge.wire.keys import Keys  # noqa: E402

KEYS = Keys("r1")
HANG = json.loads((HERE.parent / "tests" / "fatrop_hang_request.json").read_text())
WALL = [{"type": "circle", "center": [0.3 + 0.25 * (i % 8), -1.0 + 0.6 * (i // 8)],
         "radius": 0.05} for i in range(32)]
ABUSIVE = {
    "hung Fatrop solve": HANG,
    "energy over 0.01 s": {"task": {"type": "pose", "goal": [2.0, 1.0, 3.0],
                                    "duration": 0.01}, "objective": "energy"},
    "32 obstacles, 400 collocation intervals": {
        "task": {"type": "pose", "goal": [2.5, 1.5, 1.0]}, "obstacles": WALL,
        "intervals": 400, "transcription": "collocation"},
    "32 obstacles, 400 shooting intervals": {
        "task": {"type": "pose", "goal": [2.5, 1.5, 1.0]}, "obstacles": WALL,
        "intervals": 400},
}


def _ask(session, key, request, timeout=60.0):
    for r in session.get(key, payload=json.dumps(request), timeout=timeout):
        return json.loads((r.ok or r.err).payload.to_bytes())
    return None


def flood(session, n: int, stop: threading.Event, tally: dict) -> list[threading.Thread]:
    """``n`` threads, each asking abusive requests one after the other until ``stop``."""
    kinds = itertools.cycle(ABUSIVE.items())
    lock = threading.Lock()

    def one(name, request):
        while not stop.is_set():
            doc = _ask(session, KEYS.plan_as("flooder"), request, 60.0)
            code = "no reply" if doc is None else doc.get("error", {}).get("code", "plan")
            with lock:
                tally.setdefault(name, {}).setdefault(code, 0)
                tally[name][code] += 1
            if code in ("busy", "invalid_request"):
                time.sleep(0.05)  # answered at once: ask again, at 20 Hz

    threads = [threading.Thread(target=one, args=next(kinds), daemon=True) for _ in range(n)]
    for t in threads:
        t.start()
    return threads


def normal_plans(session, n: int, seed: int = 0) -> list[dict]:
    rng = np.random.default_rng(seed)
    rows = []
    for goal in rng.uniform([-1.5, -1.5, -3.0], [1.5, 1.5, 3.0], (n, 3)):
        t0 = time.monotonic()
        doc = _ask(session, KEYS.plan, {"task": {"type": "pose",
                                                 "goal": [float(g) for g in goal]}}, 30.0)
        solver = (doc or {}).get("solver", {})
        rows.append({"s": time.monotonic() - t0,
                     "ok": doc is not None and doc.get("status") in ("optimal", "limited"),
                     "error": None if doc is None else doc.get("error"),
                     "wall_time": solver.get("wall_time"), "build_time": solver.get("build_time")})
    return rows


def _normal_summary(rows: list[dict]) -> dict:
    times = [r["s"] for r in rows]
    return {"answered": sum(r["ok"] for r in rows), "of": len(rows), "s": summary(times),
            "p99_s": float(np.percentile(times, 99)),
            "errors": [r["error"] for r in rows if not r["ok"]][:5],
            "slowest": sorted(rows, key=lambda r: -r["s"])[:3]}


def _descendants(pid: int) -> list[int]:
    """Every process below ``pid`` (the planner's planning processes and their Fatrop
    children)."""
    out, todo = [], [pid]
    while todo:
        ps = subprocess.run(["ps", "-o", "pid=", "--ppid", str(todo.pop())],
                            capture_output=True, text=True).stdout.split()
        out += [int(p) for p in ps]
        todo += [int(p) for p in ps]
    return out


def _running(pid: int) -> bool:
    """Whether ``pid`` can still use CPU: it exists and is no zombie (a killed process whose
    parent died waits as a zombie until init reaps it, here up to 2 s later)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] not in "ZX"
    except OSError:
        return False


def _cpu(pid: int) -> float:
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return -1.0
    return (int(fields[11]) + int(fields[12])) / 100.0  # utime + stime, clock ticks


def abandonment(sup: Supervisor, session) -> dict:
    """A hung plan whose client token goes 2 s into the solve: seconds until every process
    that was solving it (using CPU) is gone."""
    planner = sup.children["planner"].pid
    token_key = KEYS.client("abandoning")
    token = session.liveliness().declare_token(token_key)
    reply: dict = {}
    th = threading.Thread(target=lambda: reply.update(
        doc=_ask(session, KEYS.plan, {**HANG, "client": token_key}, 60.0)))
    th.start()
    time.sleep(2.5)  # into the Fatrop solve, which never returns
    before = {p: _cpu(p) for p in _descendants(planner)}
    time.sleep(0.5)
    busy = [p for p in before if _cpu(p) - before[p] > 0.2]  # solving: up to 0.5 s of CPU
    t0 = time.monotonic()
    token.undeclare()
    while any(_running(p) for p in busy) and time.monotonic() - t0 < 30:
        time.sleep(0.01)
    took = time.monotonic() - t0
    th.join(60)
    error = (reply.get("doc") or {}).get("error", {})
    return {"ok": bool(busy) and took < 1.0 and "client has gone" in error.get("message", ""),
            "s": took, "solving": busy, "reply": error.get("message", "")[:100]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--flood", type=int, default=50)
    ap.add_argument("--normal", type=int, default=100)
    ap.add_argument("--abandon", type=int, default=5, help="abandonment tries")
    ap.add_argument("--busy", type=int, default=0, help="CPU-bound processes beside it")
    args = ap.parse_args()
    hogs = [subprocess.Popen([sys.executable, "-c", "while True: pass"])
            for _ in range(args.busy)]
    result: dict = {"flood": args.flood, "busy": args.busy}
    sup = Supervisor(free_endpoint())
    sup.start()
    flooder, user = sup.client(), sup.client()
    try:
        normal_plans(user, 3)  # the workers' problems built for the normal shape
        alone = normal_plans(user, args.normal, seed=1)  # the baseline: no flood
        result["alone"] = _normal_summary(alone)
        stop, tally = threading.Event(), {}
        threads = flood(flooder, args.flood, stop, tally)
        time.sleep(5.0)  # the flood in full
        rows = normal_plans(user, args.normal, seed=1)
        stop.set()
        result["normal"] = _normal_summary(rows)
        result["flood_answers"] = tally
        print(json.dumps(result, indent=1, default=str), flush=True)
        for t in threads:
            t.join(90)
        tries = [abandonment(sup, user) for _ in range(args.abandon)]
        for k, row in enumerate(tries):
            print("abandon", k, row, flush=True)
        result["abandon"] = {"ok": sum(r["ok"] for r in tries), "of": len(tries),
                             "s": summary([r["s"] for r in tries]), "rows": tries}
    finally:
        flooder.close()
        user.close()
        sup.stop()
        for h in hogs:
            h.kill()
    print(json.dumps({k: v for k, v in result.items() if k != "abandon"}, default=str))
    print("abandon", {k: v for k, v in result["abandon"].items() if k != "rows"})
    print("wrote", write(f"fairness-busy{args.busy}", result))


if __name__ == "__main__":
    main()
