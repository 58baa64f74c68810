"""The optimal control problem in stage-wise form, for Fatrop.

Fatrop (shipped with CasADi) solves an NLP by an interior-point method whose linear algebra
is a Riccati recursion over the stages: its cost per iteration is linear in the horizon,
where a general sparse solver (IPOPT with MUMPS) grows faster. It needs the problem in the
form of an optimal control problem: the variables ordered stage by stage
(``z_0, v_0, z_1, v_1, ..., z_N``), and every constraint local to one stage, the first of
each stage the gap-closing dynamics ``z_{k+1} - F(z_k, v_k) = 0``.

:mod:`omniwheel.planner.problem` has constraints that couple stages; here each is written
stage-local, with the same value at every feasible point:

* free time: the interval length ``h`` is a state, constant along a phase
  (``h_{k+1} = h_k + dh_k``, the control ``dh`` free only at the last interval of a phase:
  per-phase time states), and the minimum-time objective is the sum of ``h`` over the stages;
* a quantity at the end of an interval (torque-speed envelope, body acceleration, the
  tracking cost's trapezoid) is evaluated at ``F(z_k, v_k)``, which the gap constraint makes
  equal to ``z_{k+1}``;
* the circle's winding is an auxiliary state ``theta`` accumulating each interval's turn
  about the centre, its final value bounded to the laps' angle.

State ``z = (x, y, phi, v1, v2, omega, h[, theta])``, control ``v = (tau[, dh])``. The
dynamics are :class:`omniwheel.plant.model.Model`'s, integrated by
:func:`omniwheel.plant.model.rk4`, as in the general problem; the limits, tracking weights
and regularisation are those of :mod:`omniwheel.planner.problem`. Only the multiple-shooting
transcription has this form here; collocation stays with IPOPT.
"""

from __future__ import annotations

import casadi as ca
import numpy as np
from omniwheel.planner.nlp import Nlp
from omniwheel.planner.problem import (
    REGULARISATION,
    SHOOTING_SUBSTEPS,
    TRACK_WEIGHTS,
    Shape,
    copper_loss_per_torque2,
    knot_times,
    path_error_function,
    turn_about,
)
from omniwheel.plant.model import Model, rk4

__all__ = ["AUTO_MAX_ITER", "StageProblem", "fatrop_options", "takes"]


#: Fatrop's iterations in the planner's ``auto`` mode before IPOPT takes the request over
#: (the test tasks take 9 to 94; a struggling Fatrop is seldom going to converge after this)
AUTO_MAX_ITER = 300


def takes(shape: Shape) -> bool:
    """Whether the planner gives a shape to Fatrop: multiple shooting without the optional
    body speed and acceleration limits. Measured (docs/planner.md): on a pose task with
    those limits Fatrop needs 91 iterations for the speed limit and 592 for the
    acceleration limit, where IPOPT needs 24 and 29 (its regularisation grows and its steps
    shrink late in the solve; the squared norms, whose gradients vanish at rest, are the
    likely cause, not pinned down)."""
    return shape.transcription == "multiple_shooting" and not (
        shape.body_speed or shape.body_acceleration)


def fatrop_options(tol: float, max_iter: int, shape: Shape) -> dict:
    """Fatrop settings, measured on the benchmark problems (BENCHMARKS.md): the barrier from
    mu = 0.1 (41 iterations on the pose task against 72 from 1e-2; 1e-3 for tracking),
    constraints to 1e-9 as with IPOPT. The warm variant starts from a previous solution
    with a small barrier (29 iterations on the pose task replanned 5 cm away, against 41
    cold): Fatrop takes the primal point only, no multipliers."""
    fatrop = {"print_level": 0, "tol": tol, "max_iter": max_iter, "constr_viol_tol": 1e-9,
              "mu_init": 1e-3 if shape.objective == "track" else 1e-1}
    return {"cold": {"print_time": False, "fatrop": fatrop},
            "warm": {"print_time": False, "fatrop": {**fatrop, "mu_init": 1e-4}}}


class StageProblem:
    """One problem shape in stage-wise form: its NLP and the maps to and from the plan."""

    solver_name = "fatrop"

    def __init__(self, shape: Shape, model: Model, options: dict):
        """``options``: nlpsol options per variant (``cold``, ``warm``), as
        :func:`fatrop_options` gives them. Any multiple-shooting shape has the form (the
        planner gives Fatrop only those :func:`takes` accepts)."""
        if shape.transcription != "multiple_shooting":
            raise ValueError(f"no stage-wise form for the {shape.transcription} transcription")
        self.shape = shape
        self.model = model
        n = self.n = model.n
        N = self.N = shape.total_intervals
        S = shape.obstacle_slots
        self.circle = shape.kind == "circle"
        self.multiphase = shape.phases > 1
        nz = self.nz = 7 + (1 if self.circle else 0)
        nv = self.nv = n + (1 if self.multiphase else 0)
        self.phase_of = np.repeat(np.arange(shape.phases), shape.intervals)
        self.node_of_phase_end = np.cumsum(shape.intervals)

        # parameters, one vector: envelope slope, torque scale, obstacles, path geometry
        path = path_error_function(shape) if shape.kind in ("line", "circle") else None
        sizes = {"envelope_slope": 1, "torque_scale": 1, "obstacle_center": 2 * S,
                 "obstacle_clearance": S}
        if path is not None:
            sizes[shape.kind] = path.size1_in(1)
        self.parameters: dict[str, slice] = {}
        start = 0
        for name, size in sizes.items():
            self.parameters[name] = slice(start, start + size)
            start += size
        self.np = start
        p = ca.SX.sym("p", self.np)
        ke = p[self.parameters["envelope_slope"]]
        tau_max = p[self.parameters["torque_scale"]]
        centres = ca.reshape(p[self.parameters["obstacle_center"]], 2, S)
        clearance = p[self.parameters["obstacle_clearance"]]
        geometry = p[self.parameters[shape.kind]] if path is not None else None

        z, v = ca.SX.sym("z", nz), ca.SX.sym("v", nv)
        x, h, u = z[:6], z[6], v[:n]
        ode = ca.Function("ode", [x, u], [model.ode_fn(x, u)])
        K = ca.DM(model.kinematic_matrix)
        x_next = rk4(ode, x, h, u, steps=SHOOTING_SUBSTEPS)
        z_next = [x_next, h + v[n] if self.multiphase else h]
        if self.circle:
            assert geometry is not None
            c0, sense = geometry[0:2], geometry[4]
            a, b = x[0:2] - c0, x_next[0:2] - c0
            turn = turn_about(a, b, sense)
            z_next.append(z[7] + turn)
        F = ca.vertcat(*z_next)

        def node(xn, final=False):
            """Constraints on one node's state, in the order of ``_bounds_template``'s.

            On the path, the last node of a line has no path rows: its pose is fixed by its
            bounds. The last node of a circle keeps only its cross-track row: its position
            is left to that row and to the winding (a fixed end position fixes the winding
            up to whole laps too, a dependent pair), and its heading to the heading rows of
            the nodes before it and the rest at the end (a heading row there as well, with
            the rest, is a dependent pair at the last stage). Fatrop stalls on a
            rank-deficient constraint Jacobian, where IPOPT regularises it."""
            rows = [K @ xn[3:6]]
            if shape.body_speed:
                rows.append(xn[3] ** 2 + xn[4] ** 2)
            for j in range(S):
                rows.append(ca.sumsqr(xn[0:2] - centres[:, j]) - clearance[j] ** 2)
            if shape.path_constrained and not final:
                assert path is not None and geometry is not None
                rows.append(path(xn, geometry)[0:2])
            elif shape.path_constrained and self.circle:
                assert path is not None and geometry is not None
                rows.append(path(xn, geometry)[0])
            return rows

        stage = node(x)
        stage.append(ca.vertcat(u + ke * (K @ x[3:6]), u + ke * (K @ x_next[3:6])))
        if shape.body_acceleration:
            def acc(xs):
                return ca.sumsqr(model.body_acceleration(xs[3:6], ode(xs, u)[3:6]))
            stage.append(ca.vertcat(acc(x), acc(x_next)))
        if self.circle:
            stage.append(turn)

        reg = h * ca.sumsqr(u) / tau_max**2
        node_cost = ca.SX(0)  # weighted by the node's share of the trapezoid, below
        if shape.objective == "time":
            cost = h + REGULARISATION * reg
        elif shape.objective == "energy":
            cost = h * ca.sumsqr(u) * copper_loss_per_torque2(model.robot) \
                + REGULARISATION * reg
        else:
            assert path is not None and geometry is not None
            weights = ca.DM([TRACK_WEIGHTS["cross"], TRACK_WEIGHTS["heading"],
                             TRACK_WEIGHTS["speed"]])
            # the trapezoid sum_k h/2 (s_k + s_k+1) node by node: h s_k, half at both ends
            # (one phase, h constant along it); no cost through F, which keeps its Hessian
            # to the dynamics' own
            node_cost = h * ca.dot(weights, path(x, geometry) ** 2)
            cost = TRACK_WEIGHTS["torque"] * reg
        share = ca.SX.sym("share")

        znext_sym = ca.SX.sym("zn", nz)
        stage_fn = ca.Function("stage", [z, v, znext_sym, p, share],
                               [ca.vertcat(znext_sym - F, *stage), cost + share * node_cost])
        final_fn = ca.Function("final", [z, p], [ca.vertcat(*node(z[:6], final=True)),
                                                 0.5 * node_cost])

        # the variable vector, stage by stage, and the constraints in the same order
        W = ca.MX.sym("w", N * (nz + nv) + nz)
        P = ca.MX.sym("p", self.np)
        blocks = ca.reshape(W[:N * (nz + nv)], nz + nv, N)
        Z = ca.horzcat(blocks[:nz, :], W[N * (nz + nv):])
        V = blocks[nz:, :]
        shares = ca.DM(np.r_[0.5, np.ones(N - 1)]).T
        G, C = stage_fn.map(N)(Z[:, :-1], V, Z[:, 1:], ca.repmat(P, 1, N), shares)
        G_final, C_final = final_fn(Z[:, -1], P)
        g = ca.vertcat(ca.vec(G), G_final)
        self.stage_rows = stage_fn.size1_out(0)
        self.final_rows = final_fn.size1_out(0)
        self._row_bounds = self._bounds_template(nz, n, S)
        nlp = {"x": W, "f": ca.sum2(C) + C_final, "g": g, "p": P}
        equality = np.r_[np.tile(np.r_[np.ones(nz), self._on_path_rows()], N),
                         np.zeros(self.final_rows)].astype(bool)
        # the first node is the start, fixed by its bounds: nothing the solver chooses moves
        # it, so its own rows (limits, obstacles, path) are free. Held, a start on a limit
        # (a replan from the middle of a plan) would be infeasible against the back-off, and
        # two path equalities there would make the constraint Jacobian rank-deficient
        stage_rows, _ = self._row_bounds
        node_names = {"wheel_speed", "body_speed", "obstacle", "on_path"}
        self._first_free = np.flatnonzero(np.concatenate(
            [np.full(size, name in node_names) for name, size in stage_rows]))
        equality[nz + self._first_free] = False
        structure = {"structure_detection": "auto", "equality": [bool(e) for e in equality]}
        self.nlp = Nlp(None, nlp, "fatrop", {variant: {**opts, **structure}
                                             for variant, opts in options.items()},
                       derivatives=lambda reference: self._derivatives(
                           reference, stage_fn, final_fn, shares))
        self.nw, self.ng = W.numel(), g.numel()

    # ------------------------------------------------------------------ derivatives

    def _derivatives(self, reference: ca.Function, stage_fn: ca.Function,
                     final_fn: ca.Function, shares: ca.DM) -> dict[str, ca.Function]:
        """The Lagrangian's Hessian and the constraint Jacobian stage by stage.

        CasADi derives them from the whole NLP's MX graph; the stage structure makes them
        block-banded, one SX block per stage: the Hessian of ``sigma C_k + lam_k' G_k`` in
        ``(z_k, v_k)`` (the gap is linear in ``z_k+1``, so there is nothing else), and the
        Jacobian of ``G_k`` in ``(z_k, v_k, z_k+1)``. Evaluated that way they take 0.4 of
        the time (BENCHMARKS.md). Each must have the reference's sparsity exactly (checked
        here; a function that does not is left to CasADi)."""
        N, nz, nb = self.N, self.nz, self.nz + self.nv
        rows, rows_final = self.stage_rows, self.final_rows
        nlp = self.nlp.nlp
        W, P = nlp["x"], nlp["p"]
        y, zn = ca.SX.sym("y", nb), ca.SX.sym("zn", nz)
        p, share, sigma = ca.SX.sym("p", self.np), ca.SX.sym("share"), ca.SX.sym("sigma")
        lam, lam_end = ca.SX.sym("lam", rows), ca.SX.sym("lam_end", rows_final)
        G, C = stage_fn(y[:nz], y[nz:], zn, p, share)
        z_end = ca.SX.sym("z_end", nz)
        G_end, C_end = final_fn(z_end, p)
        hess_ref = reference.get_function("nlp_hess_l")
        jac_ref = reference.get_function("nlp_jac_g")
        full = ca.DM(hess_ref.sparsity_out(1), 1)
        stage_pattern = full[0:nb, 0:nb].sparsity()
        end_pattern = full[N * nb:, N * nb:].sparsity()
        hess_stage = ca.Function("hess_stage", [y, zn, p, share, lam, sigma], [ca.project(
            ca.hessian(sigma * C + ca.dot(lam, G), y)[0], stage_pattern)])
        hess_end = ca.Function("hess_end", [z_end, p, lam_end, sigma], [ca.project(
            ca.hessian(sigma * C_end + ca.dot(lam_end, G_end), z_end)[0], end_pattern)])
        jac_stage = ca.Function("jac_stage", [y, zn, p, share],
                                [G, ca.jacobian(G, ca.vertcat(y, zn))])
        jac_end = ca.Function("jac_end", [z_end, p], [G_end, ca.jacobian(G_end, z_end)])

        blocks = ca.reshape(W[:N * nb], nb, N)
        Z_next = ca.horzcat(blocks[:nz, 1:], W[N * nb:])
        P_all = ca.repmat(P, 1, N)
        lam_f, lam_g = ca.MX.sym("lam_f"), ca.MX.sym("lam_g", self.ng)
        lam_stage = ca.reshape(lam_g[:N * rows], rows, N)
        H = hess_stage.map(N)(blocks, Z_next, P_all, shares, lam_stage, lam_f)
        H = ca.diagcat(*ca.horzsplit(H, nb), hess_end(W[N * nb:], P, lam_g[N * rows:], lam_f))
        grad = ca.gradient(lam_f * nlp["f"] + ca.dot(lam_g, nlp["g"]), W)
        g_stage, J_stage = jac_stage.map(N)(blocks, Z_next, P_all, shares)
        g_end, J_end = jac_end(W[N * nb:], P)
        width = N * nb + nz
        parts = []
        for k, Jk in enumerate(ca.horzsplit(J_stage, nb + nz)):
            parts.append(ca.horzcat(ca.MX(rows, k * nb), Jk, ca.MX(rows, width - k * nb - nb - nz)))
        parts.append(ca.horzcat(ca.MX(rows_final, N * nb), J_end))
        J = ca.vertcat(*parts)
        out = {}
        if H.sparsity() == hess_ref.sparsity_out(1):
            out["nlp_hess_l"] = ca.Function("nlp_hess_l", [W, P, lam_f, lam_g], [grad, H],
                                            hess_ref.name_in(), hess_ref.name_out())
        if J.sparsity() == jac_ref.sparsity_out(1):
            out["nlp_jac_g"] = ca.Function("nlp_jac_g", [W, P],
                                           [ca.vertcat(ca.vec(g_stage), g_end), J],
                                           jac_ref.name_in(), jac_ref.name_out())
        return out

    # ------------------------------------------------------------------ bounds

    def _bounds_template(self, nz, n, S):
        """Names of the rows of one stage's constraints after the gap, in order."""
        shape = self.shape
        rows = [("wheel_speed", n)]
        if shape.body_speed:
            rows.append(("body_speed", 1))
        if S:
            rows.append(("obstacle", S))
        if shape.path_constrained:
            rows.append(("on_path", 2))
        node_rows = [r for r in rows if r[0] != "on_path"]
        if shape.path_constrained and self.circle:
            node_rows.append(("on_path", 1))
        rows.append(("envelope", 2 * n))
        if shape.body_acceleration:
            rows.append(("body_acceleration", 2))
        if self.circle:
            rows.append(("turn", 1))
        return rows, node_rows

    def _on_path_rows(self) -> np.ndarray:
        """Mask of the path rows among one stage's rows after the gap."""
        stage_rows, _ = self._row_bounds
        return np.concatenate([np.full(size, name == "on_path") for name, size in stage_rows])

    def arrays(self, setup, limits, backoff: dict, guess_U: np.ndarray | None) -> dict:
        """x0, bounds and parameters of one solve (the guess from ``setup`` and ``guess_U``)."""
        shape, N, n, nz, nv = self.shape, self.N, self.n, self.nz, self.nv
        lbZ = np.full((nz, N + 1), -np.inf)
        ubZ = np.full((nz, N + 1), np.inf)
        lbZ[:6, 0] = ubZ[:6, 0] = setup.start
        for (lb, ub), k in zip(setup.bounds_end, self.node_of_phase_end):
            lbZ[:6, k] = np.maximum(lbZ[:6, k], lb)
            ubZ[:6, k] = np.minimum(ubZ[:6, k], ub)
        if shape.path_constrained and self.circle:  # see node(): the path rows hold it
            lbZ[:3, N], ubZ[:3, N] = -np.inf, np.inf
        counts = np.array(shape.intervals, float)
        phase_at_node = np.append(self.phase_of, self.phase_of[-1])
        if shape.free_time:
            lo, hi = setup.duration_bounds
            lbZ[6] = lo / counts[phase_at_node]
            ubZ[6] = hi / counts[phase_at_node]
            durations = setup.durations_guess
        else:
            lbZ[6] = ubZ[6] = setup.fixed_durations[phase_at_node] / counts[phase_at_node]
            durations = setup.fixed_durations
        h = np.asarray(durations, float)[phase_at_node] / counts[phase_at_node]
        if self.circle:
            lbZ[7, 0] = ubZ[7, 0] = 0.0
            lbZ[7, N] = ubZ[7, N] = setup.params["winding"]
        tau = limits.wheel_torque * (1 - backoff["wheel_torque"])
        lbV = np.full((nv, N), -tau)
        ubV = np.full((nv, N), tau)
        if self.multiphase:
            lbV[n] = ubV[n] = 0.0
            boundary = self.node_of_phase_end[:-1] - 1
            lbV[n, boundary], ubV[n, boundary] = -np.inf, np.inf

        # constraint rows of a stage: the gap, then the named groups
        w = limits.wheel_speed * (1 - backoff["wheel_speed"])
        e = limits.envelope_torque * (1 - backoff["torque_envelope"])
        values = {"wheel_speed": (-w, w), "envelope": (-e, e), "obstacle": (0.0, np.inf),
                  "on_path": (0.0, 0.0), "turn": (0.0, np.inf)}
        if shape.body_speed:
            values["body_speed"] = (-np.inf, (limits.body_speed
                                              * (1 - backoff["body_speed"])) ** 2)
        if shape.body_acceleration:
            values["body_acceleration"] = (-np.inf, (limits.body_acceleration
                                                     * (1 - backoff["body_acceleration"])) ** 2)
        stage_rows, node_rows = self._row_bounds

        def rows(groups):
            lo = [np.broadcast_to(values[name][0], (size,)) for name, size in groups]
            hi = [np.broadcast_to(values[name][1], (size,)) for name, size in groups]
            return np.concatenate(lo), np.concatenate(hi)
        lo_s, hi_s = rows(stage_rows)
        lo_f, hi_f = rows(node_rows)
        lbg = np.r_[np.tile(np.r_[np.zeros(nz), lo_s], N), lo_f]
        ubg = np.r_[np.tile(np.r_[np.zeros(nz), hi_s], N), hi_f]
        lbg[nz + self._first_free] = -np.inf
        ubg[nz + self._first_free] = np.inf

        p = np.zeros(self.np)
        p[self.parameters["envelope_slope"]] = limits.envelope_slope
        p[self.parameters["torque_scale"]] = limits.wheel_torque
        if shape.obstacle_slots:
            p[self.parameters["obstacle_center"]] = np.column_stack(
                [c for c, r in setup.obstacles]).ravel(order="F")
            p[self.parameters["obstacle_clearance"]] = [
                r + backoff["obstacle"] if r > 0 else 0.0 for c, r in setup.obstacles]
        if shape.kind in ("line", "circle"):
            p[self.parameters[shape.kind]] = setup.params[shape.kind]

        Zg = np.zeros((nz, N + 1))
        Zg[:6] = setup.guess_X
        Zg[6] = h
        if self.circle:
            Zg[7] = self._winding_guess(setup.guess_X, setup.params["circle"])
        Vg = np.zeros((nv, N))
        if guess_U is not None:
            Vg[:n] = guess_U
        if self.multiphase:
            Vg[n] = np.diff(h)
        return {"x0": self.pack(Zg, Vg), "lbx": self.pack(lbZ, lbV),
                "ubx": self.pack(ubZ, ubV), "lbg": lbg, "ubg": ubg, "p": p}

    @staticmethod
    def _winding_guess(X: np.ndarray, circle: np.ndarray) -> np.ndarray:
        rel = X[0:2] - circle[0:2, None]
        angle = np.unwrap(np.arctan2(rel[1], rel[0]))
        return circle[4] * (angle - angle[0])

    # ------------------------------------------------------------------ layout

    def pack(self, Z: np.ndarray, V: np.ndarray) -> np.ndarray:
        """The variable vector of stage states ``Z`` (nz, N+1) and controls ``V`` (nv, N)."""
        N = self.N
        return np.r_[np.vstack([Z[:, :N], V]).ravel(order="F"), Z[:, N]]

    def unpack(self, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        N, nz, nv = self.N, self.nz, self.nv
        blocks = np.asarray(w[:N * (nz + nv)]).reshape(N, nz + nv).T
        Z = np.column_stack([blocks[:nz], w[N * (nz + nv):]])
        return Z, blocks[nz:]

    def solution(self, w: np.ndarray) -> dict:
        """The plan in the general problem's terms: node states X (6, N+1), torques U (n, N),
        phase durations T."""
        Z, V = self.unpack(np.asarray(w, float).ravel())
        h = Z[6, :self.N]
        T = np.array([h[self.phase_of == i].sum() for i in range(self.shape.phases)])
        return {"X": Z[:6], "U": V[:self.n], "T": T}

    def knot_times(self, durations: np.ndarray) -> np.ndarray:
        return knot_times(self.shape, durations)
