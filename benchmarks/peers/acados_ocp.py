"""The benchmark problem written as acados' examples write an OCP (``comma-deps-acados``:
libacados, HPIPM and the Python template, Python 3.12), solved by its SQP in generated C.

    python acados_ocp.py SPEC.json [key=value,...]

Time scaling with each phase's duration ``T`` as a state (``T_k+1 = T_k + dT_k``, ``dT``
free only where a phase ends), the step ``h = T / n`` inside the dynamics: one RK4 step per
interval written as acados' ``DISCRETE`` dynamics (the transcription every entrant shares;
acados' own ERK would be the same step). The previous torques are a state too
(``u_prev``), so that the envelope at an interval's end is a linear row of the next stage:
the wheel speeds and the envelope at both ends are linear rows (``C x + D u``), the torque
box and the durations simple bounds, only the obstacles and a circle's turn nonlinear.
Costs: minimum time as an external cost; the circle's tracking as a nonlinear
least-squares cost, the trapezoid's halves as the first and last stages' weights; the
Hessian (exact or Gauss-Newton) per task, as the sweep found fastest (``SETTINGS``). SQP
with HPIPM (partial condensing), a merit backtracking line search. A warm solve starts from the solver's own last iterate, multipliers included
(acados keeps them): only the start (and a circle's centre) change.

Settings (the variant's ``key=value`` pairs override the defaults below; the benchmark's
``--sweep`` tries them) are acados' option names.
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
from problem import Spec, finite_or, fixed, load  # noqa: E402
from serve import serve  # noqa: E402

BIG = 1e4  # an absent bound (HPIPM takes no infinity)

#: the settings per task: swept (``python benchmarks/bench_peers.py --sweep``, BENCHMARKS.md)
#: over the Hessian (exact, Gauss-Newton), its regularisation (PROJECT, MIRROR, CONVEXIFY,
#: PROJECT_REDUC_HESS, a Levenberg-Marquardt term), HPIPM's mode and partial condensing; the
#: fastest that solves each task kept (the circle's from a run of its five best, 9 rounds).
#: No one setting is best on all three: the exact Hessian fails its QPs on the waypoints,
#: Gauss-Newton takes 93 iterations on the pose against the exact Hessian's 19.
SETTINGS = {
    "pose": {"hessian_approx": "EXACT", "regularize_method": "MIRROR"},
    "waypoints": {"hessian_approx": "GAUSS_NEWTON", "regularize_method": "PROJECT"},
    "circle": {"hessian_approx": "EXACT", "regularize_method": "PROJECT",
               "qp_solver_cond_N": "25"},
}
COMMON = {"levenberg_marquardt": "0", "globalization": "MERIT_BACKTRACKING",
          "qp_solver_cond_N": "10", "hpipm_mode": "BALANCE"}


class Layout:
    """Where each part of the state and control sits."""

    def __init__(self, spec: Spec):
        n = spec.n
        self.T = 6
        self.theta = 7 if spec.circle else None
        self.u_prev = slice(7 + (1 if spec.circle else 0), 7 + (1 if spec.circle else 0) + n)
        self.nx = self.u_prev.stop
        self.nu = n + (1 if len(spec.intervals) > 1 else 0)


def model_of(spec: Spec, lay: Layout) -> AcadosModel:
    n = spec.n
    x, u = ca.SX.sym("x", lay.nx), ca.SX.sym("u", lay.nu)
    centre = ca.SX.sym("centre", 2)
    tau = u[:n]
    T = x[lay.T]
    h = T / spec.intervals[0]  # every phase has as many intervals (checked in build)
    x6 = x[:6]
    x6_next = spec.rk4(x6, tau, h)
    parts = [x6_next, T + (u[n] if lay.nu > n else 0)]
    if spec.circle:
        parts.append(x[lay.theta] + spec.turn(x6[0:2], x6_next[0:2], centre))
    parts.append(tau)
    model = AcadosModel()
    model.name = f"omniwheel_{spec.raw['name']}"
    model.x, model.u, model.p = x, u, centre
    model.disc_dyn_expr = ca.vertcat(*parts)
    h_rows, h_rows_e = [], []
    if spec.obstacles:
        h_rows.append(spec.clearances(x6[0:2]))
        h_rows_e.append(spec.clearances(x6[0:2]))
    if spec.circle:
        h_rows.append(spec.turn(x6[0:2], x6_next[0:2], centre))
    if h_rows:
        model.con_h_expr = ca.vertcat(*h_rows)
    if h_rows_e:
        model.con_h_expr_e = ca.vertcat(*h_rows_e)
    effort = spec.effort_weight() / spec.tau_ref**2
    if spec.objective == "time":
        model.cost_expr_ext_cost = h * (1 + effort * ca.sumsqr(tau))
        model.cost_expr_ext_cost_e = ca.SX(0)
    else:  # y' W y / 2 = h (w . e^2 + w_u |u|^2 / tau_ref^2), W = 2 I (halved at the ends)
        w = spec.weights
        e = spec.path_errors(x6, centre)
        root = ca.sqrt(h)
        y_path = root * ca.vertcat(np.sqrt(w["cross"]) * e[0], np.sqrt(w["heading"]) * e[1],
                                   np.sqrt(w["speed"]) * e[2])
        model.cost_y_expr = ca.vertcat(y_path, root * np.sqrt(effort) * tau)
        model.cost_y_expr_e = y_path
    return model


def linear_rows(spec: Spec, lay: Layout, terminal: bool):
    """``C``, ``D``, bounds: the wheel speeds, the envelope at the interval's start (this
    stage's torques) and at the previous interval's end (``u_prev``)."""
    n = spec.n
    K = spec.K
    slope = np.diag(spec.slope) @ K
    rows_C, rows_D, lo, hi = [], [], [], []

    def add(C, D, bound):
        rows_C.append(C)
        rows_D.append(D)
        lo.append(-bound)
        hi.append(bound)
    speed = np.zeros((n, lay.nx))
    speed[:, 3:6] = K
    add(speed, np.zeros((n, lay.nu)), np.full(n, spec.w_max))
    end = np.zeros((n, lay.nx))
    end[:, 3:6] = slope
    end[:, lay.u_prev] = np.eye(n)
    add(end, np.zeros((n, lay.nu)), spec.envelope_bound())
    if not terminal:
        start = np.zeros((n, lay.nx))
        start[:, 3:6] = slope
        D = np.zeros((n, lay.nu))
        D[:, :n] = np.eye(n)
        add(start, D, spec.envelope_bound())
    return (np.vstack(rows_C), np.vstack(rows_D), np.concatenate(lo), np.concatenate(hi))


def options_of(variant: str, kind: str) -> dict:
    options = {**COMMON, **SETTINGS[kind]}
    for pair in filter(None, variant.split(",")):
        key, value = pair.split("=")
        options[key] = value
    return options


def build(spec_path: str, variant: str):
    spec = Spec(load(spec_path))
    if len(set(spec.intervals)) != 1:
        raise ValueError("the acados entrant takes phases of equal interval counts")
    lay = Layout(spec)
    N, n = spec.N, spec.n
    settings = options_of(variant, spec.kind)
    ocp = AcadosOcp()
    ocp.model = model_of(spec, lay)
    ocp.parameter_values = np.asarray(spec.circle["centre"] if spec.circle else [0.0, 0.0])
    ocp.dims.N = N
    so = ocp.solver_options
    so.tf = float(N)  # unit steps: acados scales a stage's cost by its step
    so.integrator_type = "DISCRETE"
    if spec.objective == "time":
        ocp.cost.cost_type = ocp.cost.cost_type_e = "EXTERNAL"
    else:
        ocp.cost.cost_type = ocp.cost.cost_type_e = "NONLINEAR_LS"
        ny, ny_e = 3 + n, 3
        ocp.cost.W = 2 * np.eye(ny)
        ocp.cost.W_e = np.eye(ny_e)  # the trapezoid's half at the last node
        ocp.cost.yref, ocp.cost.yref_e = np.zeros(ny), np.zeros(ny_e)
    c = ocp.constraints
    c.C, c.D, c.lg, c.ug = linear_rows(spec, lay, terminal=False)
    c.C_e, _, c.lg_e, c.ug_e = linear_rows(spec, lay, terminal=True)
    if spec.obstacles or spec.circle:
        k = len(spec.obstacles) + (1 if spec.circle else 0)
        c.lh, c.uh = np.zeros(k), np.full(k, BIG)
    if spec.obstacles:
        c.lh_e, c.uh_e = np.zeros(len(spec.obstacles)), np.full(len(spec.obstacles), BIG)
    # the start: pose and velocity (and a circle's winding) fixed, T and u_prev free
    first = list(range(6)) + ([lay.theta] if spec.circle else [])
    c.idxbx_0 = np.array(first)
    c.lbx_0 = c.ubx_0 = np.r_[spec.start, [0.0] if spec.circle else []]
    # every stage: the durations' bounds, and the positions (and headings) a phase end fixes
    lo, hi = spec.duration_bounds
    c.idxbx = np.array([0, 1, 2, lay.T])
    c.lbx, c.ubx = np.array([-BIG, -BIG, -BIG, lo]), np.array([BIG, BIG, BIG, hi])
    end_lb, end_ub = spec.ends[-1]
    last = fixed(end_lb, end_ub).tolist() + ([lay.theta] if spec.circle else [])
    c.idxbx_e = np.array(last)
    values = np.r_[end_lb[fixed(end_lb, end_ub)], [spec.circle["winding"]] if spec.circle else []]
    c.lbx_e = c.ubx_e = values
    c.idxbu = np.arange(lay.nu)
    c.lbu = np.r_[np.full(n, -spec.tau_max), [0.0] * (lay.nu - n)]
    c.ubu = np.r_[np.full(n, spec.tau_max), [0.0] * (lay.nu - n)]
    so.nlp_solver_type = "SQP"
    so.qp_solver = "PARTIAL_CONDENSING_HPIPM"
    so.hessian_approx = settings["hessian_approx"]
    so.regularize_method = settings["regularize_method"]
    so.levenberg_marquardt = float(settings["levenberg_marquardt"])
    so.globalization = settings["globalization"]
    so.qp_solver_cond_N = int(settings["qp_solver_cond_N"])
    so.hpipm_mode = settings["hpipm_mode"]
    so.nlp_solver_max_iter = 300
    so.qp_solver_iter_max = 200
    so.tol = spec.tol
    so.print_level = 0
    work = tempfile.mkdtemp(prefix="acados-")
    ocp.code_export_directory = os.path.join(work, "c_generated_code")
    solver = AcadosOcpSolver(ocp, json_file=os.path.join(work, "ocp.json"), verbose=False)
    _stage_bounds(solver, spec, lay)
    if spec.objective == "track":
        W0 = 2 * np.eye(3 + n)
        W0[:3, :3] = np.eye(3)  # the trapezoid's half at the first node
        solver.cost_set(0, "W", W0)
    guess = _guess(spec, lay)

    def solve(warm: bool, start, centre):
        if not warm:
            solver.reset()  # a cold solve: nothing kept from the last one
            for k in range(N + 1):
                solver.set(k, "x", guess["x"][:, k])
            for k in range(N):
                solver.set(k, "u", guess["u"][:, k])
        x0 = np.r_[spec.start if start is None else start, [0.0] if spec.circle else []]
        solver.constraints_set(0, "lbx", x0)
        solver.constraints_set(0, "ubx", x0)
        p = np.asarray(spec.circle["centre"] if spec.circle and centre is None else
                       centre if centre is not None else [0.0, 0.0], float)
        for k in range(N + 1):
            solver.set(k, "p", p)
        status = solver.solve()
        X = np.column_stack([solver.get(k, "x") for k in range(N + 1)])
        U = np.column_stack([solver.get(k, "u") for k in range(N)])
        T = [float(X[lay.T, (i + 1) * spec.intervals[0] - 1]) for i in range(len(spec.intervals))]
        return {"solve_s": float(np.sum(solver.get_stats("time_tot"))),
                "iterations": int(np.sum(solver.get_stats("sqp_iter"))),
                "status": "success" if status == 0 else f"status {status}",
                "success": status == 0, "X": X[:6].tolist(), "U": U[:n].tolist(), "T": T,
                "parts_s": {part: float(np.sum(solver.get_stats(part)))
                            for part in ("time_lin", "time_reg", "time_qp", "time_qp_xcond", "time_glob")},
                "qp_iterations": int(np.sum(solver.get_stats("qp_iter")))}
    return solve


def _stage_bounds(solver, spec: Spec, lay: Layout) -> None:
    """The phase ends' positions (and headings) and where the duration may step."""
    lo, hi = spec.duration_bounds
    node = 0
    for i, (lb, ub) in enumerate(spec.ends[:-1]):
        node += spec.intervals[i]
        held = fixed(lb, ub)
        lbx, ubx = np.array([-BIG, -BIG, -BIG, lo]), np.array([BIG, BIG, BIG, hi])
        for j in held:
            if j < 3:
                lbx[j] = ubx[j] = lb[j]
        solver.constraints_set(node, "lbx", finite_or(lbx, BIG))
        solver.constraints_set(node, "ubx", finite_or(ubx, BIG))
        solver.constraints_set(node - 1, "lbu", np.r_[np.full(spec.n, -spec.tau_max), -BIG])
        solver.constraints_set(node - 1, "ubu", np.r_[np.full(spec.n, spec.tau_max), BIG])


def _guess(spec: Spec, lay: Layout) -> dict:
    N = spec.N
    x = np.zeros((lay.nx, N + 1))
    x[:6] = spec.guess_X
    x[lay.T] = np.repeat(spec.guess_T, spec.intervals[0]).tolist() + [spec.guess_T[-1]]
    if spec.circle:
        rel = spec.guess_X[0:2] - np.asarray(spec.circle["centre"])[:, None]
        angle = np.unwrap(np.arctan2(rel[1], rel[0]))
        x[lay.theta] = spec.circle["sense"] * (angle - angle[0])
    x[lay.u_prev, 1:] = spec.guess_U
    u = np.zeros((lay.nu, N))
    u[:spec.n] = spec.guess_U
    if lay.nu > spec.n:
        u[spec.n] = np.diff(x[lay.T])
    return {"x": x, "u": u}


if __name__ == "__main__":
    serve(build)
