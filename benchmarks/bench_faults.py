"""Faults named, and no process left behind (issue 22), as a user meets them.

`omniwheel track` (the command line, `--json`) of the paper's circle on a deployment of
`Supervisor` (a fresh one per try), and 1 s into the run:

* **MPC kill -9**: the time from the kill to `track`'s exit, its exit status and whether its
  reason names the MPC;
* **router restart**: the router killed, started again 2 s later on the same endpoint; the
  time from the restart to `track`'s exit, and whether what it reports is the outcome the
  MPC kept (its stats);
* **up SIGKILL during a hung Fatrop solve**: `omniwheel up`, the plan of
  `tests/fatrop_hang_request.json` asked, SIGKILL of `up` 2 s after the Fatrop child
  appears; the time until every process of the deployment is gone.

    .venv/bin/python benchmarks/bench_faults.py [--tries 10] [--busy 2]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent / "tests"))
from _stats import summary, write  # noqa: E402

from omniwheel.bridge.client import run_outcome  # noqa: E402
from omniwheel.bridge.demo import free_endpoint  # noqa: E402
from omniwheel.bridge.services.processes import Supervisor  # noqa: E402
from omniwheel.bridge.wire.keys import Keys  # noqa: E402

CIRCLE = json.dumps({"task": {"type": "circle", "radius": 0.65, "speed": 1.0,
                              "rotate": True, "laps": 2}})


def _track(endpoint: str) -> subprocess.Popen:
    env = dict(os.environ, OMNIWHEEL_ENDPOINT=endpoint)
    return subprocess.Popen([sys.executable, "-m", "omniwheel", "track", CIRCLE, "--json",
                             "--no-progress"], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def _wait_tracking(session, keys, timeout=60.0) -> bool:
    seen = threading.Event()

    def on(sample):
        try:
            doc = json.loads(sample.payload.to_bytes())
        except ValueError:
            return
        if doc.get("state") == "tracking" and doc.get("t", 0) >= 1.0:
            seen.set()

    sub = session.declare_subscriber(keys.status, on)
    try:
        return seen.wait(timeout)
    finally:
        sub.undeclare()


@contextlib.contextmanager
def _a_run():
    """A fresh deployment, a client session and `omniwheel track` 1 s into its run: yields
    (supervisor, session, the track process), or None when the run did not start."""
    sup = Supervisor(free_endpoint())
    sup.start()
    session = sup.client()
    try:
        proc = _track(sup.endpoint)
        if not _wait_tracking(session, Keys("r1")):
            proc.kill()
            yield None
        else:
            yield sup, session, proc
    finally:
        session.close()
        sup.stop()


def mpc_kill_once() -> dict:
    with _a_run() as running:
        if running is None:
            return {"ok": False, "why": "no run"}
        sup, _, proc = running
        t0 = time.monotonic()
        sup.children["mpc-r1"].send_signal(signal.SIGKILL)
        out, _ = proc.communicate(timeout=120)
        took = time.monotonic() - t0
    try:
        reason = json.loads(out).get("reason", "")
    except (ValueError, AttributeError):
        reason = out.strip()[-200:]
    return {"ok": reason.startswith("MPC gone"), "s": took, "exit": proc.returncode,
            "reason": reason[:80]}


def router_restart_once() -> dict:
    with _a_run() as running:
        if running is None:
            return {"ok": False, "why": "no run"}
        sup, session, proc = running
        router = sup.children["router"]
        router.send_signal(signal.SIGKILL)
        router.wait()
        time.sleep(2.0)
        sup.spawn("router", ["router", "--listen", sup.endpoint, "--prefix", "omniwheel"])
        t0 = time.monotonic()
        out, _ = proc.communicate(timeout=120)
        took = time.monotonic() - t0
        final = json.loads(out) if out.strip().startswith("{") else {}
        kept = None
        for _ in range(20):
            kept = run_outcome(session, Keys("r1"), final.get("run", ""))
            if kept is not None:
                break
    real = kept is not None and final.get("state") == kept.get("state") \
        and final.get("reason") == kept.get("reason")
    return {"ok": real, "s": took, "exit": proc.returncode, "state": final.get("state"),
            "reason": (final.get("reason") or "")[:60]}


def orphans_once() -> dict:
    from test_orphans import _descendants, _hang_the_planner, _up, _alive

    endpoint = free_endpoint()
    up = _up(endpoint)
    _hang_the_planner(endpoint)
    deadline = time.monotonic() + 150
    while not any("fatrop_process" in a for a in _descendants(up.pid).values()):
        if time.monotonic() > deadline:
            up.kill()
            return {"ok": False, "why": "no Fatrop child"}
        time.sleep(0.1)
    time.sleep(2.0)
    tree = _descendants(up.pid)
    t0 = time.monotonic()
    up.send_signal(signal.SIGKILL)
    up.wait()
    while _alive(tree) and time.monotonic() - t0 < 30:
        time.sleep(0.02)
    left = _alive(tree)
    took = time.monotonic() - t0
    for pid in left:
        os.kill(pid, signal.SIGKILL)
    return {"ok": not left, "s": took, "processes": len(tree),
            "left": [tree[p][:70] for p in left]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--tries", type=int, default=10)
    ap.add_argument("--busy", type=int, default=0, help="CPU-bound processes beside it")
    ap.add_argument("--only", nargs="*", choices=["mpc_kill", "router_restart", "orphans"])
    args = ap.parse_args()
    hogs = [subprocess.Popen([sys.executable, "-c", "while True: pass"])
            for _ in range(args.busy)]
    result: dict = {"tries": args.tries, "busy": args.busy}
    try:
        for name, once in (("mpc_kill", mpc_kill_once), ("router_restart", router_restart_once),
                           ("orphans", orphans_once)):
            if args.only and name not in args.only:
                continue
            rows = []
            for k in range(args.tries):
                rows.append(once())
                print(name, k, rows[-1], flush=True)
            times = [r["s"] for r in rows if "s" in r]
            result[name] = {"ok": sum(r["ok"] for r in rows), "rows": rows,
                            "s": summary(times) if times else None}
    finally:
        for h in hogs:
            h.kill()
    print(json.dumps({k: ({kk: vv for kk, vv in v.items() if kk != "rows"}
                          if isinstance(v, dict) else v) for k, v in result.items()},
                     indent=1, default=str))
    print("wrote", write(f"faults-busy{args.busy}", result))


if __name__ == "__main__":
    main()
