"""What reading a long recording costs: `replay` and `identify` in bounded memory (issue 22).

Writes a recording of ``--states`` States at 100 Hz (with setpoints at 50 Hz and a status
every second), then, each in a fresh process: the full reading (every message kept, as
`replay` read before: the baseline), `omniwheel replay FILE --json`, and `omniwheel replay
FILE --plot`; the peak RSS and the wall time of each. With ``--identify N``, a second file
of N States, the closed-loop excitation manoeuvre of `identify excite` repeated on the
simulated plant, is fitted by `omniwheel identify FILE --out` (peak RSS, wall, how many
states it fitted).

    .venv/bin/python benchmarks/bench_reading.py [--states 1000000] [--identify 100000]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent / "tests"))
from _stats import write  # noqa: E402

from omniwheel.bridge.recording import RecordingWriter  # noqa: E402
from omniwheel.bridge.wire.codec import Setpoint, State, encode_setpoint, encode_state  # noqa: E402

FULL = ("import sys; from omniwheel.bridge.recording import read_recording; "
        "r = read_recording(sys.argv[1]); print(r.count('state'))")


def _pace(w: RecordingWriter) -> None:
    while w._queued > 16 << 20:  # the writer's queue drops past 64 MiB: let it catch up
        time.sleep(0.01)


def write_synthetic(path: Path, states: int) -> None:
    """``states`` States of a robot on a circle, setpoints, statuses and a final one."""
    w = RecordingWriter(path, "r1")
    t0 = 1_700_000_000_000_000_000
    for k in range(states):
        t = 0.01 * k
        w.put("state", encode_state(State(
            np.array([np.cos(0.1 * t), np.sin(0.1 * t), 0.1 * t]), np.array([0.1, 0.0, 0.1]),
            np.array([1.0, -1.0, 1.0, -1.0]) * np.sin(t), np.full(4, 0.3), t, k)),
            log_ns=t0 + 10_000_000 * k)
        if k % 2 == 0:
            w.put("setpoint", encode_setpoint(Setpoint(np.full(4, np.sin(t)), t, 0.2, k)),
                  log_ns=t0 + 10_000_000 * k)
        if k % 100 == 0:
            w.put("status", {"version": 1, "run": "a", "state": "tracking", "t": t,
                             "position_error": 0.001, "heading_error": 0.001},
                  log_ns=t0 + 10_000_000 * k)
            _pace(w)
    w.put("status", {"version": 1, "run": "a", "state": "done", "t": 0.01 * states,
                     "position_error": 0.001, "heading_error": 0.001,
                     "rms_position_error": 0.002, "max_heading_error": 0.003},
          log_ns=t0 + 10_000_000 * states)
    w.close()


def write_excitation(path: Path, states: int) -> None:
    """``states`` States of the excitation manoeuvre, run in closed loop on a plant unlike
    its file (``tests/test_identification.true_robot``), repeated."""
    from test_identification import REST, true_robot

    from omniwheel.mpc.scenario import run_closed_loop
    from omniwheel.planner import Planner
    from omniwheel.planner.excitation import excitation
    from omniwheel.plant.robot import load_robot

    robot = load_robot()
    run = run_closed_loop(robot, REST, trajectory=excitation(Planner(robot)),
                          plant_robot=true_robot(robot), sample_period=0.01, seed=1)
    s = run.samples
    n, span = len(s["t"]), float(s["t"][-1] - s["t"][0]) + 1.0
    w = RecordingWriter(path, "r1")
    for k in range(states):
        i, lap = k % n, k // n
        t = float(s["t"][i]) + lap * span
        w.put("state", encode_state(State(np.zeros(3), s["velocity"][i], s["wheel_speed"][i],
                                          s["wheel_current"][i], t, k)),
              log_ns=int(1.7e18 + t * 1e9))
        if k % 1000 == 0:
            _pace(w)
    w.close()


def measured(argv: list[str]) -> dict:
    """Peak RSS [MB] and wall [s] of one process (GNU time), its exit status and output."""
    t0 = time.perf_counter()
    proc = subprocess.run(["/usr/bin/time", "-f", "%M", *argv], capture_output=True,
                          text=True)
    wall = time.perf_counter() - t0
    *said, rss_kb = proc.stderr.strip().splitlines()
    return {"rss_mb": int(rss_kb) / 1024, "wall_s": wall, "exit": proc.returncode,
            "stdout": proc.stdout, "stderr": "\n".join(said)[-600:]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--states", type=int, default=1_000_000)
    ap.add_argument("--identify", type=int, default=0, help="states of the fitted file")
    args = ap.parse_args()
    py = sys.executable
    out: dict = {"states": args.states}
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "long.mcap"
        t0 = time.perf_counter()
        write_synthetic(path, args.states)
        out["file_mb"] = path.stat().st_size / 2**20
        print(f"{args.states} states: {out['file_mb']:.0f} MB written in "
              f"{time.perf_counter() - t0:.0f} s", flush=True)
        runs = {"every message kept (the old replay)": [py, "-c", FULL, str(path)],
                "replay --json": [py, "-m", "omniwheel", "replay", str(path), "--json"],
                "replay --plot": [py, "-m", "omniwheel", "replay", str(path), "--json",
                                  "--plot", str(Path(tmp) / "long.png")]}
        for name, argv in runs.items():
            r = measured(argv)
            r["stdout"] = r["stdout"][-400:]
            out[name] = r
            print(f"  {name:38s} peak RSS {r['rss_mb']:7.0f} MB, {r['wall_s']:6.1f} s, "
                  f"exit {r['exit']}", flush=True)
        if args.identify:
            fit = Path(tmp) / "excite.mcap"
            write_excitation(fit, args.identify)
            r = measured([py, "-m", "omniwheel", "identify", str(fit), "--out",
                          str(Path(tmp) / "fitted.toml"), "--json"])
            doc = json.loads(r["stdout"].strip().splitlines()[-1]) if r["exit"] == 0 else {}
            r["samples"] = doc.get("samples")
            r["stdout"] = r["stdout"][-400:]
            out["identify"] = r
            print(f"  identify of {args.identify} states: peak RSS {r['rss_mb']:.0f} MB, "
                  f"{r['wall_s']:.1f} s, exit {r['exit']}, fitted {r['samples']} states "
                  f"{r['stderr']}",
                  flush=True)
    write("reading", out)


if __name__ == "__main__":
    main()
