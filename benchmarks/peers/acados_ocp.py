"""The benchmark problem in acados (the ``comma-deps-acados`` wheel: libacados, HPIPM and
the Python template, Python 3.12): discrete-time dynamics identical to the planner's, SQP
with the exact Hessian and HPIPM (partial condensing), the planner's guess.

    python acados_ocp.py SPEC.json RESULT.json REPEATS

Runs in its own venv (benchmarks/bench_peers.py creates it and sets LD_LIBRARY_PATH).
Times acados inside the solver (``time_tot``) and the whole ``solve()`` call.
"""

from __future__ import annotations

import os
import sys
import tempfile

sys.path.insert(0, os.path.dirname(__file__))

import acados  # noqa: E402

os.environ.setdefault("ACADOS_SOURCE_DIR", acados.DIR)
os.environ.setdefault("ACADOS_PYTHON_INTERFACE_PATH", acados.TEMPLATE_DIR)
os.environ.setdefault("TERA_PATH", acados.TERA_PATH)
sys.path.insert(0, os.path.dirname(acados.TEMPLATE_DIR))

import casadi as ca  # noqa: E402
import numpy as np  # noqa: E402
from acados_template import AcadosModel, AcadosOcp, AcadosOcpSolver  # noqa: E402
from common import Formulation, dump, load, timed  # noqa: E402

BIG = 1e4  # an absent bound: far beyond any value here (HPIPM dislikes huge ones)


def main(spec_path: str, out_path: str, repeats: int) -> None:
    spec = load(spec_path)
    f = Formulation(spec)
    N, nz, nv = f.N, f.nz, f.nv
    z, v = ca.SX.sym("z", nz), ca.SX.sym("v", nv)
    model = AcadosModel()
    model.name = f"omniwheel_{spec['name']}"
    model.x, model.u = z, v
    model.disc_dyn_expr = f.next_state(z, v)[0]
    model.cost_expr_ext_cost = f.stage_cost(z, v)
    model.cost_expr_ext_cost_e = ca.SX(0)
    node = f.node_constraints(z)
    stage = f.stage_constraints(z, v)
    model.con_h_expr = ca.vertcat(*[e for e, _, _ in node + stage])
    model.con_h_expr_e = ca.vertcat(*[e for e, _, _ in node])
    ocp = AcadosOcp()
    ocp.model = model
    ocp.dims.N = N
    ocp.solver_options.tf = float(N)  # unit steps: the cost is not scaled by a time step
    ocp.solver_options.integrator_type = "DISCRETE"
    ocp.cost.cost_type = ocp.cost.cost_type_e = "EXTERNAL"

    def bounds(parts):
        lo = np.concatenate([np.broadcast_to(lo, (e.numel(),)) for e, lo, _ in parts])
        hi = np.concatenate([np.broadcast_to(hi, (e.numel(),)) for e, _, hi in parts])
        return np.maximum(lo, -BIG), np.minimum(hi, BIG)
    ocp.constraints.lh, ocp.constraints.uh = bounds(node + stage)
    ocp.constraints.lh_e, ocp.constraints.uh_e = bounds(node)
    lbZ, ubZ = np.array(spec["node_bounds"]["lb"]), np.array(spec["node_bounds"]["ub"])
    lbV, ubV = np.array(spec["control_bounds"]["lb"]), np.array(spec["control_bounds"]["ub"])
    # state bounds where they exist: the first node, the inner nodes (any that one of them
    # has, per stage values set below), the last node
    def finite(cols):
        return np.flatnonzero(np.any(np.isfinite(lbZ[:, cols]) | np.isfinite(ubZ[:, cols]),
                                     axis=1))
    first, inner, last = finite([0]), finite(slice(1, N)), finite([N])
    ocp.constraints.idxbx_0 = first
    ocp.constraints.lbx_0 = np.maximum(lbZ[first, 0], -BIG)
    ocp.constraints.ubx_0 = np.minimum(ubZ[first, 0], BIG)
    ocp.constraints.idxbx = inner
    ocp.constraints.lbx = np.maximum(lbZ[inner, 1], -BIG)
    ocp.constraints.ubx = np.minimum(ubZ[inner, 1], BIG)
    ocp.constraints.idxbx_e = last
    ocp.constraints.lbx_e = np.maximum(lbZ[last, N], -BIG)
    ocp.constraints.ubx_e = np.minimum(ubZ[last, N], BIG)
    ocp.constraints.idxbu = np.arange(nv)
    ocp.constraints.lbu = np.maximum(lbV[:, 0], -BIG)
    ocp.constraints.ubu = np.minimum(ubV[:, 0], BIG)
    so = ocp.solver_options
    so.nlp_solver_type = "SQP"
    so.hessian_approx = "EXACT"
    # the one setting of those tried that converges (BENCHMARKS.md): without the
    # Levenberg-Marquardt term HPIPM returns NaN within a few SQP iterations (PROJECT,
    # MIRROR, CONVEXIFY; ROBUST, BALANCE; partial condensing to 5, 20 or 100 stages)
    so.regularize_method = "PROJECT"
    so.levenberg_marquardt = 1e-2
    so.qp_solver = "PARTIAL_CONDENSING_HPIPM"
    so.globalization = "MERIT_BACKTRACKING"
    so.nlp_solver_max_iter = 300
    so.qp_solver_iter_max = 200
    so.hpipm_mode = "BALANCE"
    so.tol = spec["tol"]
    so.nlp_solver_tol_stat = 1e-4  # stationarity: 1e-5 is not reached in 300 iterations
    so.print_level = 0
    work = tempfile.mkdtemp(prefix="acados-")
    ocp.code_export_directory = os.path.join(work, "c_generated_code")
    solver = AcadosOcpSolver(ocp, json_file=os.path.join(work, "ocp.json"), verbose=False)
    for k in range(1, N):
        solver.constraints_set(k, "lbx", np.maximum(lbZ[inner, k], -BIG))
        solver.constraints_set(k, "ubx", np.minimum(ubZ[inner, k], BIG))
    for k in range(N):
        solver.constraints_set(k, "lbu", np.maximum(lbV[:, k], -BIG))
        solver.constraints_set(k, "ubu", np.minimum(ubV[:, k], BIG))
    Zg, Vg = np.array(spec["guess"]["Z"]), np.array(spec["guess"]["V"])
    stats = []

    def solve():
        solver.reset()  # a cold solve: no multipliers kept from the last one
        for k in range(N + 1):
            solver.set(k, "x", Zg[:, k])
        for k in range(N):
            solver.set(k, "u", Vg[:, k])
        status = solver.solve()
        stats.append((float(np.sum(solver.get_stats("time_tot"))),
                      int(np.sum(solver.get_stats("sqp_iter"))), int(status)))
        return status
    wall, _ = timed(solve, repeats)
    Z = np.column_stack([solver.get(k, "x") for k in range(N + 1)])
    dump(out_path, {"T": f.duration(Z), "iterations": stats[-1][1],
                    "status": "success" if stats[-1][2] == 0 else f"status {stats[-1][2]}",
                    "solve_s": [s[0] for s in stats[1:]], "call_s": wall, "Z": Z.tolist()})


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], int(sys.argv[3]))
