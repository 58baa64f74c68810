"""The benchmark problem in rockit (rockit-meco), tuned: discrete-time dynamics identical to
the planner's (``set_next``), the NLP expanded to SX, the planner's IPOPT options and guess.

    python rockit_ocp.py SPEC.json RESULT.json REPEATS

Runs in its own venv (benchmarks/bench_peers.py creates it). Times IPOPT inside the solver
(``t_wall_total``, as the planner's ``solve_time``) and the whole ``solve()`` call.
"""

from __future__ import annotations

import os
import sys

sys.path.insert(0, os.path.dirname(__file__))

import casadi as ca  # noqa: E402
import numpy as np  # noqa: E402
from common import Formulation, dump, load, timed  # noqa: E402
from rockit import MultipleShooting, Ocp  # noqa: E402


def main(spec_path: str, out_path: str, repeats: int) -> None:
    spec = load(spec_path)
    f = Formulation(spec)
    N, nz, nv = f.N, f.nz, f.nv
    ocp = Ocp(t0=0, T=float(N))  # the index: one unit per interval (time is the state h)
    z = ocp.state(nz)
    v = ocp.control(nv)
    zs, vs = ca.SX.sym("z", nz), ca.SX.sym("v", nv)
    step = ca.Function("step", [zs, vs], [f.next_state(zs, vs)[0]])
    ocp.set_next(z, step(z, v))
    lbZ, ubZ = np.array(spec["node_bounds"]["lb"]), np.array(spec["node_bounds"]["ub"])
    lbV, ubV = np.array(spec["control_bounds"]["lb"]), np.array(spec["control_bounds"]["ub"])
    # start and end as boundary constraints; h and the torques as constant bounds; the
    # bounds of the waypoint nodes (multi-phase) as parameters on the grid
    start = lbZ[:, 0] == ubZ[:, 0]
    ocp.subject_to(ocp.at_t0(z)[np.flatnonzero(start)] == lbZ[start, 0])
    last = np.isfinite(lbZ[:, N]) & (lbZ[:, N] == ubZ[:, N])
    ocp.subject_to(ocp.at_tf(z)[np.flatnonzero(last)] == lbZ[last, N])
    ocp.subject_to(lbZ[6, 1] <= (z[6] <= ubZ[6, 1]))
    ocp.subject_to(lbV[:f.n, 0] <= (v[:f.n] <= ubV[:f.n, 0]))
    if f.multiphase:
        big = 1e9
        zl = ocp.parameter(2, grid="control", include_last=True)
        zu = ocp.parameter(2, grid="control", include_last=True)
        lo, hi = np.maximum(lbZ[0:2], -big), np.minimum(ubZ[0:2], big)
        lo[:, [0, N]], hi[:, [0, N]] = -big, big  # held by the boundary constraints
        ocp.set_value(zl, lo)
        ocp.set_value(zu, hi)
        ocp.subject_to(zl <= (z[0:2] <= zu), include_last=True)
        dl = ocp.parameter(1, grid="control")
        du = ocp.parameter(1, grid="control")
        ocp.set_value(dl, np.maximum(lbV[f.n:], -big))
        ocp.set_value(du, np.minimum(ubV[f.n:], big))
        ocp.subject_to(dl <= (v[f.n] <= du))
        heading = np.isfinite(lbZ[2, 1:N]) & (lbZ[2, 1:N] == ubZ[2, 1:N])
        if heading.any():
            pl = ocp.parameter(1, grid="control", include_last=True)
            pu = ocp.parameter(1, grid="control", include_last=True)
            lo, hi = np.maximum(lbZ[2:3], -big), np.minimum(ubZ[2:3], big)
            lo[:, [0, N]], hi[:, [0, N]] = -big, big
            ocp.set_value(pl, lo)
            ocp.set_value(pu, hi)
            ocp.subject_to(pl <= (z[2] <= pu), include_last=True)
    if f.circle:
        ocp.subject_to(ocp.at_tf(z[7]) == lbZ[7, N])
    for expr, lo, hi in f.node_constraints(zs):
        g = ca.Function("node", [zs], [expr])(z)
        ocp.subject_to(_bounded(g, lo, hi), include_last=True)
    for expr, lo, hi in f.stage_constraints(zs, vs):
        g = ca.Function("stage", [zs, vs], [expr])(z, v)
        ocp.subject_to(_bounded(g, lo, hi), include_last=False)
    cost = ca.Function("cost", [zs, vs], [f.stage_cost(zs, vs)])
    ocp.add_objective(ocp.sum(cost(z, v)))
    ocp.method(MultipleShooting(N=N))
    options = {"expand": True, "print_time": False, "record_time": True, **spec["ipopt"]}
    ocp.solver("ipopt", options)
    ocp.set_initial(z, np.array(spec["guess"]["Z"]))
    ocp.set_initial(v, np.array(spec["guess"]["V"]))
    stats = []

    def solve():
        sol = ocp.solve()
        st = sol.stats
        stats.append((st["t_wall_total"], st["iter_count"], st["return_status"]))
        return sol
    wall, sol = timed(solve, repeats)
    _, Z = sol.sample(z, grid="control")
    Z = np.asarray(Z).T
    dump(out_path, {"T": f.duration(Z), "iterations": stats[-1][1], "status": stats[-1][2],
                    "solve_s": [s[0] for s in stats[1:]], "call_s": wall, "Z": Z.tolist()})


def _bounded(g, lo, hi):
    if np.isinf(hi):
        return g >= lo
    return lo <= (g <= hi)


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], int(sys.argv[3]))
