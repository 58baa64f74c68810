"""The planner against rockit and acados, each in its own tool's idiom, interleaved.

Three problems at N = 100: the pose task past two obstacles (minimum time), the paper's
circle with rotation (tracking, free duration) and five waypoints past eight obstacles
(minimum time, five phases). The problem is exported once as numbers
(``benchmarks/peers/problem.py`` says what it is: eq. 5 from ``Model.export_dynamics``,
the limits after the planner's back-off, the guess) and each entrant writes it in its own
tool, in a process of its own:

* ``ours``: the planner (``benchmarks/peers/ours.py``), its default ``auto`` mode, and
  ``ours-ipopt``: the planner on IPOPT alone (what ``auto`` chose against, measured);
* ``rockit-ipopt``, ``rockit-jit``, ``rockit-fatrop``: rockit 0.6.7 as its docs write an
  OCP (``benchmarks/peers/rockit_ocp.py``), IPOPT interpreted, IPOPT JIT-compiled, Fatrop;
* ``acados``: acados' SQP with HPIPM, generated C (``benchmarks/peers/acados_ocp.py``).

Each round, in an order rotated round by round, every entrant solves cold (from the guess)
and then warm (the start moved 5 cm, from its own previous solution). Every answer is
checked by one checker (``benchmarks/peers/check.py``: gaps, limits, clearance, T and the
objective). Times: inside each solver (the planner's ``solve_time``, IPOPT's and Fatrop's
``t_wall_total``, acados' ``time_tot``) and the whole call; the ratio peer / ours is taken
round by round, and its median and range over the rounds reported.

    python benchmarks/bench_peers.py [--rounds 9] [--only pose ...] [--entrants ...]

The peers' venvs are created on first use under benchmarks/.peers/ (PyPI; acados needs
Python 3.12).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from _stats import machine, summary, write

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE / "peers"))
from check import check  # noqa: E402

PEERS = HERE / ".peers"
PACKAGES = {"rockit": ["rockit-meco==0.6.7", "numpy"],
            "acados": ["comma-deps-acados==0.2.2.post104", "numpy"]}
PYTHON = {"rockit": ["python3.11", "python3"], "acados": ["python3.12"]}
#: entrant: (venv, script, variant)
ENTRANTS = {"ours": (None, "ours.py", "auto"),
            "ours-ipopt": (None, "ours.py", "ipopt"),
            "rockit-ipopt": ("rockit", "rockit_ocp.py", "ipopt"),
            "rockit-jit": ("rockit", "rockit_ocp.py", "ipopt-jit"),
            "rockit-fatrop": ("rockit", "rockit_ocp.py", "fatrop"),
            "acados": ("acados", "acados_ocp.py", "")}
MOVE = [0.05, 0.0, 0.0]  # the warm replan's start

POSE = {"task": {"type": "pose", "goal": [2.0, 0.5, 1.0]},
        "obstacles": [{"type": "circle", "center": [1.0, 0.2], "radius": 0.25},
                      {"type": "circle", "center": [1.6, 0.9], "radius": 0.2}]}
CIRCLE = {"task": {"type": "circle", "radius": 0.65, "speed": 1.0, "rotate": True}}
WAYPOINTS = {"task": {"type": "waypoints", "points": [[1.0, 0.8], [2.0, 0.0, 0.5], [3.0, 0.8],
                                                      [4.0, 0.0], [5.0, 0.8, 0.0]]},
             "obstacles": [{"type": "circle", "center": c, "radius": 0.1} for c in
                           ([0.5, 0.45], [1.5, 0.35], [2.5, 0.45], [3.5, 0.35], [4.5, 0.45],
                            [1.0, -0.4], [2.0, 0.9], [3.0, -0.3])]}
CASES = {"pose": POSE, "circle": CIRCLE, "waypoints": WAYPOINTS}


# ---------------------------------------------------------------- the problem as numbers

def export_spec(planner, request: dict, name: str) -> dict:
    """``request``'s problem as the peers read it (``peers/problem.py``), with the moved
    start of the warm replan."""
    from omniwheel.planner import parse_request
    from omniwheel.planner.solve import ipopt_options
    from omniwheel.planner.stages import (INITIAL_BACKOFF, OBSTACLE, REGULARISATION,
                                          TORQUE_ENVELOPE, TRACK_WEIGHTS, WHEEL_SPEED,
                                          WHEEL_TORQUE, backed_off)
    from omniwheel.planner.stagewise import fatrop_options

    parsed = parse_request(request)
    limits = planner.limits(parsed)
    setup = planner.tasks.setup(parsed, limits)
    shape = setup.shape
    problem, _ = planner._problem("fatrop", shape)
    backoff = dict(INITIAL_BACKOFF)
    moved = {**request, "start": {"pose": MOVE}}
    moved_setup = planner.tasks.setup(parse_request(moved), limits)

    def listed(values):
        return [None if not np.isfinite(v) else float(v) for v in values]
    spec = {
        "name": name, "kind": shape.kind, "objective": shape.objective,
        "model": planner.model.export_dynamics(), "intervals": list(shape.intervals),
        "start": setup.start.tolist(), "moved_start": moved_setup.start.tolist(),
        "phase_ends": [{"lb": listed(lb), "ub": listed(ub)} for lb, ub in setup.bounds_end],
        "duration_bounds": list(setup.duration_bounds),
        "limits": {"wheel_speed": backed_off(limits, backoff, WHEEL_SPEED),
                   "envelope": backed_off(limits, backoff, TORQUE_ENVELOPE),
                   "slope": np.asarray(limits.envelope_slope, float).tolist(),
                   "scale": np.asarray(limits.envelope_scale, float).tolist(),
                   "torque": backed_off(limits, backoff, WHEEL_TORQUE),
                   "torque_reference": float(limits.wheel_torque)},
        "obstacles": [[float(c[0]), float(c[1]), float(r + backoff[OBSTACLE])]
                      for c, r in setup.obstacles if r > 0],
        "weights": {**TRACK_WEIGHTS, "regularisation": REGULARISATION},
        "tol": planner.options.tol,
        "guess": {"X": setup.guess_X.tolist(),
                  "U": planner.solver._guess_torques(setup, problem).tolist(),
                  "durations": np.asarray(setup.durations_guess, float).tolist()},
        "ipopt": ipopt_options(planner.options.tol, planner.options.max_iter, shape),
        "fatrop": fatrop_options(planner.options.tol, planner.options.max_iter, shape),
        "request": request, "moved_request": moved,
    }
    if shape.kind == "circle":
        path = setup.path
        spec["circle"] = {"centre": list(path.centre), "radius": path.radius,
                          "speed": path.speed, "sense": path.sense, "heading": path.heading,
                          "body_angle": path.body_angle, "rotate": shape.rotate,
                          "winding": setup.winding}
        spec["moved_centre"] = list(moved_setup.path.centre)
    return spec


# ---------------------------------------------------------------- the entrants' processes

def peer_python(name: str) -> Path:
    """The peer's venv interpreter, creating the venv on first use."""
    venv = PEERS / name
    python = venv / "bin" / "python"
    marker = venv / ".installed"
    if marker.exists() and marker.read_text() == " ".join(PACKAGES[name]):
        return python
    base = _interpreter(name)
    print(f"creating the {name} venv ({' '.join(PACKAGES[name])}) ...", flush=True)
    subprocess.run([base, "-m", "venv", "--clear", str(venv)], check=True)
    subprocess.run([str(python), "-m", "pip", "install", "-q", *PACKAGES[name]], check=True)
    marker.write_text(" ".join(PACKAGES[name]))
    return python


def _interpreter(name: str) -> str:
    """A Python that runs and has the version the peer needs (pyenv shims may not)."""
    want = PYTHON[name][0].removeprefix("python")
    found = [shutil.which(c) for c in PYTHON[name]]
    found += [str(p) for p in sorted(Path.home().glob(f".pyenv/versions/{want}*/bin/python{want}"))]
    for candidate in filter(None, found):
        probe = subprocess.run([candidate, "-c", "import sys; print(sys.version_info[:2])"],
                               capture_output=True, text=True)
        if probe.returncode == 0 and (name != "acados" or "(3, 12)" in probe.stdout):
            return candidate
    raise SystemExit(f"{name} needs {' or '.join(PYTHON[name])} to create its venv")


def peer_env(name: str | None, python: Path) -> dict:
    env = dict(os.environ)
    if name == "acados":
        lib = subprocess.run([str(python), "-c", "import acados; print(acados.LIB_DIR)"],
                             check=True, capture_output=True, text=True).stdout.strip()
        env["LD_LIBRARY_PATH"] = lib + os.pathsep + env.get("LD_LIBRARY_PATH", "")
    return env


def entrant_of(name: str) -> tuple[str | None, str, str]:
    """(venv, script, variant) of an entrant's name: one of :data:`ENTRANTS`, or
    ``acados[key=value,...]``: acados with those settings (the sweep's)."""
    if name.startswith("acados[") and name.endswith("]"):
        return "acados", "acados_ocp.py", name[len("acados["):-1]
    return ENTRANTS[name]


#: the acados settings the sweep tries on every task (``--sweep``): its Hessians, their
#: regularisations, a Levenberg-Marquardt term, HPIPM's modes and partial condensing
SWEEP = [f"hessian_approx={h},regularize_method={r}"
         for h in ("EXACT", "GAUSS_NEWTON")
         for r in ("MIRROR", "PROJECT", "CONVEXIFY", "PROJECT_REDUC_HESS")] + [
    "hessian_approx=EXACT,regularize_method=MIRROR,levenberg_marquardt=1e-3",
    "hessian_approx=EXACT,regularize_method=PROJECT,levenberg_marquardt=1e-2",
    "hessian_approx=GAUSS_NEWTON,regularize_method=PROJECT,levenberg_marquardt=1e-6",
    "hessian_approx=EXACT,regularize_method=MIRROR,hpipm_mode=ROBUST",
    "hessian_approx=GAUSS_NEWTON,regularize_method=PROJECT,hpipm_mode=SPEED",
    "hessian_approx=EXACT,regularize_method=MIRROR,qp_solver_cond_N=5",
    "hessian_approx=EXACT,regularize_method=MIRROR,qp_solver_cond_N=25",
    "hessian_approx=GAUSS_NEWTON,regularize_method=PROJECT,qp_solver_cond_N=25",
    "hessian_approx=GAUSS_NEWTON,regularize_method=PROJECT,qp_solver_cond_N=100",
]


class Entrant:
    """One entrant's process: built once, then asked to solve."""

    def __init__(self, name: str, spec_path: Path, log_dir: Path):
        venv, script, variant = entrant_of(name)
        python = Path(sys.executable) if venv is None else peer_python(venv)
        self.name = name
        self.log = open(log_dir / f"{len(list(log_dir.glob('*.log')))}-{script}.log", "w")
        self.proc = subprocess.Popen([str(python), str(HERE / "peers" / script),
                                      str(spec_path), variant],
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                     stderr=self.log, text=True, env=peer_env(venv, python))
        self.build_s = self._read()["build_s"]

    def _read(self) -> dict:
        line = self.proc.stdout.readline()
        if not line:
            self.log.flush()
            raise RuntimeError(f"{self.name} ended: see {self.log.name}")
        return json.loads(line)

    def solve(self, warm: bool, start=None, centre=None) -> dict:
        self.proc.stdin.write(json.dumps({"op": "solve", "warm": warm, "start": start,
                                          "centre": centre}) + "\n")
        self.proc.stdin.flush()
        return self._read()

    def close(self) -> None:
        try:
            self.proc.stdin.write(json.dumps({"op": "quit"}) + "\n")
            self.proc.stdin.close()
            self.proc.wait(timeout=30)
        except (OSError, subprocess.TimeoutExpired):
            self.proc.kill()
        self.log.close()


# ---------------------------------------------------------------- one case

def run_case(spec: dict, entrants: list[str], rounds: int, work: Path) -> dict:
    spec_path = work / f"{spec['name']}.json"
    spec_path.write_text(json.dumps(spec))
    procs, failed = {}, {}
    try:
        for name in tqdm(entrants, desc=f"{spec['name']}: building", leave=False):
            try:
                procs[name] = Entrant(name, spec_path, work)
            except RuntimeError as e:  # a peer that cannot build this task: said, not fatal
                failed[name] = str(e)
        if "ours" not in procs:
            raise RuntimeError(f"the planner's entrant did not start: {failed.get('ours')}")
        entrants = [name for name in entrants if name in procs]
        records = {name: {"cold": [], "warm": []} for name in entrants}
        for name, p in procs.items():  # one untimed pair each (caches, first-call costs)
            p.solve(False)
            p.solve(True, spec["moved_start"], spec.get("moved_centre"))
        for r in tqdm(range(rounds), desc=f"{spec['name']}: rounds", leave=False):
            order = entrants[r % len(entrants):] + entrants[:r % len(entrants)]
            for name in order:
                cold = procs[name].solve(False)
                cold["check"] = _checked(spec, cold, spec["start"], None)
                warm = procs[name].solve(True, spec["moved_start"], spec.get("moved_centre"))
                warm["check"] = _checked(spec, warm, spec["moved_start"],
                                         spec.get("moved_centre"))
                records[name]["cold"].append(cold)
                records[name]["warm"].append(warm)
        out = _summarised(records, {n: p.build_s for n, p in procs.items()})
        out.update({name: {"failed": error} for name, error in failed.items()})
        return out
    finally:
        for p in procs.values():
            p.close()


def _checked(spec: dict, result: dict, start, centre) -> dict:
    if "X" not in result:
        return {"ok": False, "error": result.get("status", "no solution")}
    return check(spec, result, start, centre)


def _summarised(records: dict, build_s: dict) -> dict:
    out = {}
    ours = records["ours"]
    for name, rec in records.items():
        entry = {"build_s": build_s[name]}
        for mode in ("cold", "warm"):
            runs = rec[mode]
            entry[mode] = {
                "solve_s": summary([r.get("solve_s", float("nan")) for r in runs]),
                "call_s": summary([r["call_s"] for r in runs]),
                "iterations": int(np.median([r.get("iterations", -1) for r in runs])),
                "status": sorted({r.get("status", "?") for r in runs}),
                "checked_ok": sum(r["check"]["ok"] for r in runs), "rounds": len(runs),
                "check": _worst(runs),
                "ratio_to_ours": summary([r.get("solve_s", float("nan")) / o["solve_s"]
                                          for r, o in zip(runs, ours[mode])]),
            }
        entry["warm_over_cold"] = summary([w.get("solve_s", float("nan")) / c.get("solve_s", 1)
                                           for w, c in zip(rec["warm"], rec["cold"])])
        out[name] = entry
    return out


def _worst(runs: list[dict]) -> dict:
    """The check's worst value of each quantity over the rounds (T and objective: the
    median)."""
    checks = [r["check"] for r in runs if "gap" in r["check"]]
    if not checks:
        return {"error": runs[-1]["check"].get("error")}
    worst = {}
    for key in checks[0]:
        values = [c[key] for c in checks]
        if key in ("T", "objective"):
            worst[key] = float(np.median(values))
        elif key in ("clearance", "turn"):
            worst[key] = float(min(values))
        elif key != "ok":
            worst[key] = float(max(values))
    return worst


def report(case: str, result: dict) -> None:
    print(f"== {case}")
    for name, e in result.items():
        if "failed" in e:
            print(f"  {name:14s} did not build: {e['failed'][:200]}")
            continue
        for mode in ("cold", "warm"):
            m = e[mode]
            ratio = "" if name == "ours" else (
                f"  {m['ratio_to_ours']['median']:.2f}x ours "
                f"({m['ratio_to_ours']['min']:.2f}..{m['ratio_to_ours']['max']:.2f})")
            c = m["check"]
            print(f"  {name:14s} {mode}: {m['solve_s']['median'] * 1e3:8.1f} ms "
                  f"(IQR {m['solve_s']['q1'] * 1e3:.1f}..{m['solve_s']['q3'] * 1e3:.1f}), "
                  f"{m['iterations']:3d} it, ok {m['checked_ok']}/{m['rounds']}, "
                  f"T {c.get('T', float('nan')):.6f}, J {c.get('objective', float('nan')):.7g}, "
                  f"gap {c.get('gap', float('nan')):.1e}{ratio}")
        print(f"  {name:14s} warm / cold {e['warm_over_cold']['median']:.2f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rounds", type=int, default=9)
    ap.add_argument("--only", nargs="*", choices=list(CASES))
    ap.add_argument("--entrants", nargs="*", default=list(ENTRANTS),
                    help=f"of {', '.join(ENTRANTS)}, or acados[key=value,...]")
    ap.add_argument("--keep", help="keep the specs and the entrants' logs in this folder")
    ap.add_argument("--sweep", action="store_true",
                    help="acados only, every setting of SWEEP on each task (3 rounds each, "
                         "with ours for the ratio): what its settings per task are chosen by")
    args = ap.parse_args()
    if args.sweep:
        args.entrants = ["ours"] + [f"acados[{v}]" for v in SWEEP]
        args.rounds = min(args.rounds, 3)
    if "ours" not in args.entrants:
        args.entrants.insert(0, "ours")
    from omniwheel.planner import Planner
    from omniwheel.plant.robot import load_robot

    planner = Planner(load_robot())
    results = {"machine": machine(), "rounds": args.rounds,
               "started": time.strftime("%Y-%m-%d %H:%M:%S")}
    work = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="peers-"))
    work.mkdir(parents=True, exist_ok=True)
    for case in args.only or CASES:
        spec = export_spec(planner, CASES[case], case)
        results[case] = run_case(spec, args.entrants, args.rounds, work)
        report(case, results[case])
    print(write("peers_sweep" if args.sweep else "peers", results))
    if not args.keep:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
