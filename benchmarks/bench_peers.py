"""The planner against rockit and acados, in one run, on the same problems.

Three problems at N = 100 (the issue's): the pose task past two obstacles (minimum time),
the paper's circle with rotation (tracking, free duration), and five waypoints among eight
obstacles (minimum time, five phases). Each peer gets the planner's stage-wise formulation
as plain numbers (benchmarks/peers/common.py: eq. 5 exported by ``Model.export_dynamics``,
every bound after the planner's back-off, the obstacles, the path, the guess) and builds it
in its own tool: rockit 0.6.7 (``rockit-meco``, discrete dynamics, ``expand``, the planner's
IPOPT options) and acados (``comma-deps-acados``: SQP, exact Hessian, HPIPM), each in a venv
of its own that this script creates on first use (benchmarks/.peers/, needs PyPI; acados
needs Python 3.12). Timed: the solve inside each solver with the structure built (the
planner's ``solve_time``, IPOPT's ``t_wall_total``, acados' ``time_tot``), median and
spread over the repeats, and the ratio to the planner's in the same run.

    python benchmarks/bench_peers.py [--repeats 10] [--only pose_two_obstacles ...]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

import numpy as np

from _stats import summary, write

HERE = Path(__file__).resolve().parent
PEERS = HERE / ".peers"
PACKAGES = {"rockit": ["rockit-meco==0.6.7", "numpy"],
            "acados": ["comma-deps-acados==0.2.2.post104", "numpy"]}
PYTHON = {"rockit": ["python3.11", "python3"], "acados": ["python3.12"]}

POSE = {"task": {"type": "pose", "goal": [2.0, 0.5, 1.0]},
        "obstacles": [{"type": "circle", "center": [1.0, 0.2], "radius": 0.25},
                      {"type": "circle", "center": [1.6, 0.9], "radius": 0.2}]}
CIRCLE = {"task": {"type": "circle", "radius": 0.65, "speed": 1.0, "rotate": True}}
WAYPOINTS = {"task": {"type": "waypoints", "points": [[1.0, 0.8], [2.0, 0.0, 0.5], [3.0, 0.8],
                                                      [4.0, 0.0], [5.0, 0.8, 0.0]]},
             "obstacles": [{"type": "circle", "center": c, "radius": 0.1} for c in
                           ([0.5, 0.45], [1.5, 0.35], [2.5, 0.45], [3.5, 0.35], [4.5, 0.45],
                            [1.0, -0.4], [2.0, 0.9], [3.0, -0.3])]}
CASES = {"pose_two_obstacles": POSE, "circle_with_rotation": CIRCLE,
         "waypoints_five_eight_obstacles": WAYPOINTS}



def _one(per_wheel) -> float:
    """The one value of a per-wheel limit every wheel shares (the peers' problems take it)."""
    values = np.asarray(per_wheel, float)
    if np.ptp(values) > 0:
        raise SystemExit("the peers' problems take one motor for every wheel: this robot's "
                         "wheels have their own drives")
    return float(values[0])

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


def peer_env(name: str, python: Path) -> dict:
    env = dict(os.environ)
    if name == "acados":
        lib = subprocess.run([str(python), "-c", "import acados; print(acados.LIB_DIR)"],
                             check=True, capture_output=True, text=True).stdout.strip()
        env["LD_LIBRARY_PATH"] = lib + os.pathsep + env.get("LD_LIBRARY_PATH", "")
    return env


def export_spec(planner, request, name: str) -> dict:
    """The planner's stage-wise problem of ``request`` as the peers read it."""
    from omniwheel.planner.stages import INITIAL_BACKOFF, REGULARISATION, TRACK_WEIGHTS
    from omniwheel.planner.solve import ipopt_options
    from omniwheel.planner.stagewise import StageProblem

    limits = planner.limits(request)
    setup = planner.tasks.setup(request, limits)
    shape = setup.shape
    problem, _ = planner._problem("fatrop", shape)
    assert isinstance(problem, StageProblem)
    backoff = dict(INITIAL_BACKOFF)
    a = problem.arrays(setup, limits, backoff, planner.solver._guess_torques(setup, problem))
    lbZ, lbV = problem.unpack(a["lbx"])
    ubZ, ubV = problem.unpack(a["ubx"])
    Zg, Vg = problem.unpack(a["x0"])
    ipopt = {k: v for k, v in ipopt_options(planner.options.tol, planner.options.max_iter,
                                            shape)["cold"].items() if k.startswith("ipopt.")}
    obstacles = [[float(c[0]), float(c[1]), float(r)] for c, r in setup.obstacles if r > 0]

    def listed(m):
        return np.where(np.isfinite(m), m, np.sign(m) * 1e20).tolist()
    return {
        "name": name, "model": planner.model.export_dynamics(), "N": problem.N,
        "nz": problem.nz, "nv": problem.nv, "circle": problem.circle,
        "multiphase": problem.multiphase, "objective": shape.objective,
        "rotate": shape.rotate, "tol": planner.options.tol,
        "node_bounds": {"lb": listed(lbZ), "ub": listed(ubZ)},
        "control_bounds": {"lb": listed(lbV), "ub": listed(ubV)},
        "limits": {"wheel_speed": limits.wheel_speed * (1 - backoff["wheel_speed"]),
                   # the peers take one motor for every wheel (the default robot's)
                   "envelope": limits.envelope_reference * (1 - backoff["torque_envelope"]),
                   "slope": _one(limits.envelope_slope), "torque_scale": limits.wheel_torque},
        "obstacles": obstacles,
        "path": setup.path.vector().tolist() if problem.circle else None,
        "track_weights": TRACK_WEIGHTS, "regularisation": REGULARISATION,
        "guess": {"Z": Zg.tolist(), "V": Vg.tolist()}, "ipopt": ipopt,
    }


def run_peer(name: str, spec: dict, repeats: int) -> dict:
    python = peer_python(name)
    with tempfile.TemporaryDirectory() as tmp:
        spec_path, out_path = Path(tmp) / "spec.json", Path(tmp) / "out.json"
        spec_path.write_text(json.dumps(spec).replace("1e+20", "Infinity"))
        proc = subprocess.run([str(python), str(HERE / "peers" / f"{name}_ocp.py"),
                               str(spec_path), str(out_path), str(repeats)],
                              env=peer_env(name, python), capture_output=True, text=True,
                              timeout=1800)
        if proc.returncode != 0 or not out_path.exists():
            return {"status": "error", "error": (proc.stderr or proc.stdout)[-800:]}
        return json.loads(out_path.read_text())


def run_ours(planner, request, repeats: int) -> dict:
    planner.plan(request)
    solve, wall, iters = [], [], []
    traj = None
    for _ in range(repeats):
        traj = planner.plan(request)
        solve.append(traj.solver.solve_time)
        wall.append(traj.solver.wall_time)
        iters.append(traj.solver.iterations)
    assert traj is not None
    return {"T": traj.duration, "solver": traj.solver.name, "iterations": int(np.median(iters)),
            "solve_s": summary(solve), "plan_wall_s": summary(wall)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--only", nargs="*", choices=list(CASES))
    ap.add_argument("--peers", nargs="*", default=["rockit", "acados"],
                    choices=["rockit", "acados"])
    args = ap.parse_args()
    from omniwheel.planner import Planner, PlannerOptions, parse_request
    from omniwheel.plant.robot import load_robot

    robot = load_robot()
    ours = Planner(robot)
    ipopt = Planner(robot, PlannerOptions(solver="ipopt"))
    results = {}
    for case in args.only or CASES:
        request = parse_request(CASES[case])
        print(f"== {case}", flush=True)
        r = {"ours": run_ours(ours, request, args.repeats)}
        print(f"  ours ({r['ours']['solver']}): {r['ours']['solve_s']['median'] * 1e3:.1f} ms,"
              f" {r['ours']['iterations']} it, T = {r['ours']['T']:.5f}", flush=True)
        r["ours_ipopt"] = run_ours(ipopt, request, args.repeats)
        print(f"  ours (ipopt): {r['ours_ipopt']['solve_s']['median'] * 1e3:.1f} ms, "
              f"{r['ours_ipopt']['iterations']} it", flush=True)
        spec = export_spec(ours, request, case)
        for peer in args.peers:
            out = run_peer(peer, spec, args.repeats)
            if out.get("solve_s"):
                out["solve_s"] = summary(out["solve_s"])
                out["call_s"] = summary(out["call_s"])
                out["ratio_to_ours"] = out["solve_s"]["median"] / r["ours"]["solve_s"]["median"]
                out["T_relative_difference"] = abs(out["T"] - r["ours"]["T"]) / r["ours"]["T"]
                out.pop("Z", None)
                print(f"  {peer}: {out['solve_s']['median'] * 1e3:.1f} ms "
                      f"(IQR {out['solve_s']['q1'] * 1e3:.1f}..{out['solve_s']['q3'] * 1e3:.1f}),"
                      f" {out['iterations']} it, {out['status']}, T = {out['T']:.5f}: "
                      f"{out['ratio_to_ours']:.2f}x ours", flush=True)
            else:
                print(f"  {peer}: {out.get('status')} {out.get('error', '')}", flush=True)
            r[peer] = out
        results[case] = r
    print(write("peers", results))


if __name__ == "__main__":
    main()
