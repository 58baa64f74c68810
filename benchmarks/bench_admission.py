"""What a plan's size costs: the measurements behind the planner service's admission caps.

For each size (intervals N, obstacles K, transcription) one time-optimal pose plan past K
obstacles, in a fresh process with an empty compile cache (the cold cost an attacker can
force with a shape never seen before): the time to build the problem (symbolic form, C code,
its compile), the IPOPT or Fatrop iterations and the time per iteration. The fit of
``planner.admission.estimate`` is compared with these points in BENCHMARKS.md. First, the
admission's own cost: parsing a request and estimating its work, in microseconds.

    .venv/bin/python benchmarks/bench_admission.py [--quick] [--timing]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from _stats import write  # noqa: E402

CHILD = r"""
import json, sys, time
from omniwheel.planner import Planner, PlannerOptions, PlanError
from omniwheel.plant.robot import load_robot
n, k, tr = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3]
obstacles = [{"type": "circle", "center": [0.3 + 0.25 * (i % 8), -1.0 + 0.6 * (i // 8)],
              "radius": 0.05} for i in range(k)]
request = {"task": {"type": "pose", "goal": [2.5, 1.5, 1.0]}, "obstacles": obstacles,
           "intervals": n, "transcription": tr}
planner = Planner(load_robot(), PlannerOptions(budget=float(sys.argv[4])))
t0 = time.perf_counter()
try:
    s = planner.plan(request).solver
    out = {"ok": True, "build": s.build_time, "iterations": s.iterations,
           "solve": s.solve_time, "solver": s.name}
except PlanError as exc:
    out = {"ok": False, "error": exc.code, "message": exc.message}
out["wall"] = time.perf_counter() - t0
print(json.dumps(out))
"""


def measure(n: int, k: int, tr: str, budget: float) -> dict:
    """One cold plan of the size in a fresh process."""
    with tempfile.TemporaryDirectory() as cache:
        env = {"OMNIWHEEL_CACHE": cache, "PATH": "/usr/bin:/bin", "OPENBLAS_NUM_THREADS": "1"}
        t0 = time.perf_counter()
        proc = subprocess.run([sys.executable, "-c", CHILD, str(n), str(k), tr, str(budget)],
                              capture_output=True, text=True, env=env, timeout=budget + 120)
        wall = time.perf_counter() - t0
    line = proc.stdout.strip().splitlines()[-1] if proc.stdout.strip() else "{}"
    out = json.loads(line)
    out.update(intervals=n, obstacles=k, transcription=tr, process_wall=wall)
    return out


def admission_timing(repeats: int = 2000) -> dict:
    """Microseconds to parse a request and estimate its work: the ordinary pose, and the
    largest the caps admit (50 waypoints, 32 obstacles, 400 collocation intervals)."""
    import json as _json

    from omniwheel.planner import parse_request
    from omniwheel.planner.admission import estimate
    from _stats import summary

    wall = [{"type": "circle", "center": [0.1 * i, 2.0], "radius": 0.05} for i in range(32)]
    requests = {
        "pose": {"task": {"type": "pose", "goal": [1.0, 0.5, 0.0]}},
        "largest": {"task": {"type": "waypoints", "points": [[0.1 * i, 0.0] for i in range(50)]},
                    "obstacles": wall, "intervals": 400, "transcription": "collocation"}}
    out = {}
    for name, doc in requests.items():
        data = _json.dumps(doc).encode()
        parse, est = [], []
        for _ in range(repeats):
            t0 = time.perf_counter()
            req = parse_request(data)
            t1 = time.perf_counter()
            estimate(req)
            t2 = time.perf_counter()
            parse.append(1e6 * (t1 - t0))
            est.append(1e6 * (t2 - t1))
        out[name] = {"bytes": len(data), "parse_us": summary(parse), "estimate_us": summary(est)}
        print(f"admission of the {name} request ({len(data)} B): parse "
              f"{out[name]['parse_us']['median']:.1f} us, estimate "
              f"{out[name]['estimate_us']['median']:.2f} us (medians of {repeats})", flush=True)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="three sizes only")
    ap.add_argument("--timing", action="store_true", help="the admission's own time only")
    ap.add_argument("--budget", type=float, default=200.0)
    args = ap.parse_args()
    timing = admission_timing()
    if args.timing:
        write("admission-timing", timing)
        return
    sizes = [(n, k, tr) for tr in ("multiple_shooting", "collocation")
             for n in (100, 200, 400) for k in (0, 8, 32)]
    if args.quick:
        sizes = [(100, 0, "multiple_shooting"), (200, 8, "collocation"),
                 (400, 32, "multiple_shooting")]
    rows = []
    for n, k, tr in sizes:
        row = measure(n, k, tr, args.budget)
        rows.append(row)
        per = row["solve"] / max(row["iterations"], 1) if row.get("ok") else float("nan")
        print(f"{tr:18s} N={n:3d} K={k:2d}: build {row.get('build', float('nan')):6.2f} s, "
              f"{row.get('iterations', 0):4d} iterations of {1e3 * per:7.1f} ms "
              f"({row.get('solver', row.get('error'))}), wall {row['wall']:6.1f} s", flush=True)
    write("admission", {"rows": rows, "timing": timing})


if __name__ == "__main__":
    main()
