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
stage functions (dynamics step, constraints, costs), the constraint names and the bounds
are :mod:`omniwheel.planner.stages`', shared with the general form. Only the multiple-shooting
transcription has this form here; collocation stays with IPOPT.
"""

from __future__ import annotations

import casadi as ca
import numpy as np
from omniwheel.planner.nlp import Nlp
from omniwheel.planner.stages import (
    BODY_ACCELERATION,
    BODY_SPEED,
    DYNAMICS,
    OBSTACLE,
    ON_PATH,
    TORQUE_ENVELOPE,
    TURN,
    WHEEL_SPEED,
    WHEEL_TORQUE,
    Shape,
    StageFunctions,
    backed_off,
    constraint_bounds,
    knot_times,
    parameter_sizes,
    parameter_values,
    state_bounds,
)
from omniwheel.plant.model import Model

__all__ = ["AUTO_MAX_ITER", "StageProblem", "fatrop_options", "takes"]


#: Fatrop's iterations in the planner's ``auto`` mode before IPOPT takes the request over
#: (the test tasks take 9 to 94; a struggling Fatrop is seldom going to converge after this)
AUTO_MAX_ITER = 300


def takes(shape: Shape) -> bool:
    """Whether the planner gives a shape to Fatrop: multiple shooting without the optional
    body speed and acceleration limits, and not a line at minimum time. Measured
    (docs/planner.md): on a pose task with those limits Fatrop needs 91 iterations for the
    speed limit and 592 for the acceleration limit, where IPOPT needs 24 and 29 (its
    regularisation grows and its steps shrink late in the solve; the squared norms, whose
    gradients vanish at rest, are the likely cause, not pinned down). On 14 random lines at
    minimum time Fatrop needed 21 to 417 iterations (4.24 s in all) where IPOPT needed 15 to
    18 (0.92 s): the line's path rows (cross-track and heading held at every node) leave it
    little room, and it crawls."""
    return shape.transcription == "multiple_shooting" and not (
        shape.body_speed or shape.body_acceleration) and not (
        shape.kind == "line" and shape.objective == "time")


def fatrop_options(tol: float, max_iter: int, shape: Shape) -> dict:
    """Fatrop settings, measured on the benchmark problems (BENCHMARKS.md): the barrier from
    mu = 0.1 for minimum time and energy (41 iterations on the pose task against 72 from
    1e-2; over 50 random poses 2124 in all, against 2445 from 1e-2 and 3060 from 0.3; from
    2e-3, 23 % fewer over 792 random requests, but a worse local optimum on 60 of 191 of
    them, up to 2.2 % longer: BENCHMARKS.md, "Fatrop's first barrier"), from
    1e-4 for tracking (16 on the paper's circle against 19 from 1e-3, 153 against 161 over
    12 random tracked lines and circles), constraints to 1e-9 as with IPOPT. The warm
    variant starts from a previous solution with a small barrier, 1e-4 (the pose task
    replanned 5 cm away), 1e-6 for tracking (the circle moved 5 cm): Fatrop takes the
    primal point only, no multipliers. The interval length stays in seconds: in units of
    50 ms (every variable of order one) the pose task took 35 iterations, but Fatrop failed
    on 12 of 300 random poses against 1 of 300 (BENCHMARKS.md, "The interval length,
    undone")."""
    track = shape.objective == "track"
    fatrop = {"print_level": 0, "tol": tol, "max_iter": max_iter, "constr_viol_tol": 1e-9,
              "mu_init": 1e-4 if track else 1e-1}
    return {"cold": {"print_time": False, "fatrop": fatrop},
            "warm": {"print_time": False,
                     "fatrop": {**fatrop, "mu_init": 1e-6 if track else 1e-4}}}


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
        self.n = model.n
        N = self.N = shape.total_intervals
        self.circle = shape.kind == "circle"
        self.multiphase = shape.phases > 1
        nz = self.nz = 7 + (1 if self.circle else 0)
        self.nv = self.n + (1 if self.multiphase else 0)
        self.phase_of = np.repeat(np.arange(shape.phases), shape.intervals)
        self.node_of_phase_end = np.cumsum(shape.intervals)
        self.fn = StageFunctions(shape, model)
        self.parameters: dict[str, slice] = {}
        start = 0
        for name, (rows, cols) in parameter_sizes(shape, self.n).items():
            self.parameters[name] = slice(start, start + rows * cols)
            start += rows * cols
        self.np = start
        stage_fn, final_fn = self._stage_functions()
        # the variable vector, stage by stage, and the constraints in the same order
        W = ca.MX.sym("w", N * (nz + self.nv) + nz)
        P = ca.MX.sym("p", self.np)
        blocks = ca.reshape(W[:N * (nz + self.nv)], nz + self.nv, N)
        Z = ca.horzcat(blocks[:nz, :], W[N * (nz + self.nv):])
        V = blocks[nz:, :]
        shares = ca.DM(np.r_[0.5, np.ones(N - 1)]).T
        G, C = stage_fn.map(N)(Z[:, :-1], V, Z[:, 1:], ca.repmat(P, 1, N), shares)
        G_final, C_final = final_fn(Z[:, -1], P)
        g = ca.vertcat(ca.vec(G), G_final)
        self.stage_rows = stage_fn.size1_out(0)
        self.final_rows = final_fn.size1_out(0)
        nlp = {"x": W, "f": ca.sum2(C) + C_final, "g": g, "p": P}
        self.nw, self.ng = W.numel(), g.numel()
        structure = {"structure_detection": "auto",
                     "equality": [bool(e) for e in self._equality()]}
        self.nlp = Nlp(None, nlp, "fatrop", {variant: {**opts, **structure}
                                             for variant, opts in options.items()},
                       derivatives=lambda reference: self._derivatives(
                           reference, stage_fn, final_fn, shares))

    def _params(self, p):
        """The named parameters in the parameter vector ``p``."""
        S = self.shape.obstacle_slots
        named = {name: p[rows] for name, rows in self.parameters.items()}
        named["obstacle_center"] = ca.reshape(named["obstacle_center"], 2, S)
        return named

    def _node_rows(self, x, p, final: bool = False) -> list[tuple[str, ca.SX]]:
        """The constraints on one node's state, named, in order (:meth:`_row_groups`).

        On the path, the last node of a line has no path rows: its pose is fixed by its
        bounds. The last node of a circle keeps only its cross-track row: its position is
        left to that row and to the winding (a fixed end position fixes the winding up to
        whole laps too, a dependent pair), and its heading to the heading rows of the nodes
        before it and the rest at the end (a heading row there as well, with the rest, is a
        dependent pair at the last stage). Fatrop stalls on a rank-deficient constraint
        Jacobian, where IPOPT regularises it."""
        shape, fn = self.shape, self.fn
        rows = [(WHEEL_SPEED, fn.wheel_speed(x))]
        if shape.body_speed:
            rows.append((BODY_SPEED, fn.body_speed(x)))
        if shape.obstacle_slots:
            rows.append((OBSTACLE, fn.obstacle(x[0:2], p["obstacle_center"],
                                               p["obstacle_clearance"])))
        if shape.path_constrained and (not final or self.circle):
            assert fn.path_errors is not None
            errors = fn.path_errors(x, p[shape.kind])
            rows.append((ON_PATH, errors[0:1] if final else errors[0:2]))
        return rows

    def _stage_functions(self) -> tuple[ca.Function, ca.Function]:
        """``stage(z, v, z_next, p, share)``: the gap and the stage's constraints, and its
        cost; ``final(z, p)``: the last node's constraints and cost."""
        shape, fn, n = self.shape, self.fn, self.n
        z, v = ca.SX.sym("z", self.nz), ca.SX.sym("v", self.nv)
        p_vector = ca.SX.sym("p", self.np)
        p = self._params(p_vector)
        x, h, u = z[:6], z[6], v[:n]
        x_next = fn.step(x, u, h)
        z_next = [x_next, h + v[n] if self.multiphase else h]
        rows = self._node_rows(x, p)
        rows.append((TORQUE_ENVELOPE, fn.torque_envelope(x, u, x_next, p["envelope_slope"],
                                                         p["envelope_scale"])))
        if shape.body_acceleration:
            rows.append((BODY_ACCELERATION, fn.body_acceleration(x, u, x_next)))
        if self.circle:
            turn = fn.turn(x[0:2], x_next[0:2], p["circle"])
            z_next.append(z[7] + turn)
            rows.append((TURN, turn))
        self._row_groups = [(name, expr.numel()) for name, expr in rows]
        cost = fn.running_cost(u, h, p["torque_scale"])
        if shape.objective == "time":
            cost += h
        node_cost = ca.SX(0)  # weighted by the node's share of the trapezoid, below
        if fn.tracking_cost is not None:
            # the trapezoid sum_k h/2 (s_k + s_k+1) node by node: h s_k, half at both ends
            # (one phase, h constant along it); no cost through F, which keeps its Hessian
            # to the dynamics' own
            node_cost = h * fn.tracking_cost(x, p[shape.kind])
        share = ca.SX.sym("share")
        znext_sym = ca.SX.sym("zn", self.nz)
        gap = znext_sym - ca.vertcat(*z_next)
        stage_fn = ca.Function("stage", [z, v, znext_sym, p_vector, share],
                               [ca.vertcat(gap, *[e for _, e in rows]),
                                cost + share * node_cost])
        final = self._node_rows(z[:6], p, final=True)
        self._final_groups = [(name, expr.numel()) for name, expr in final]
        final_fn = ca.Function("final", [z, p_vector],
                               [ca.vertcat(*[e for _, e in final]), 0.5 * node_cost])
        return stage_fn, final_fn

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
        H = _gathered(lambda Hs, He: ca.diagcat(*ca.horzsplit(Hs, nb), He),
                      hess_stage.map(N)(blocks, Z_next, P_all, shares, lam_stage, lam_f),
                      hess_end(W[N * nb:], P, lam_g[N * rows:], lam_f))
        grad = ca.gradient(lam_f * nlp["f"] + ca.dot(lam_g, nlp["g"]), W)
        g_stage, J_stage = jac_stage.map(N)(blocks, Z_next, P_all, shares)
        g_end, J_end = jac_end(W[N * nb:], P)
        width = N * nb + nz

        def banded(Js, Je):
            parts = [ca.horzcat(ca.MX(rows, k * nb), Jk, ca.MX(rows, width - k * nb - nb - nz))
                     for k, Jk in enumerate(ca.horzsplit(Js, nb + nz))]
            return ca.vertcat(*parts, ca.horzcat(ca.MX(rows_final, N * nb), Je))
        J = _gathered(banded, J_stage, J_end)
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

    def _free_at_start(self) -> np.ndarray:
        """Rows (among a stage's after the gap) that the first stage leaves free.

        The first node is the start, fixed by its bounds: nothing the solver chooses moves
        it, so its own rows (limits, obstacles, path) are free. Held, a start on a limit (a
        replan from the middle of a plan) would be infeasible against the back-off, and two
        path equalities there would make the constraint Jacobian rank-deficient."""
        node = {WHEEL_SPEED, BODY_SPEED, OBSTACLE, ON_PATH}
        return np.flatnonzero(np.concatenate([np.full(size, name in node)
                                              for name, size in self._row_groups]))

    def _equality(self) -> np.ndarray:
        """Which constraint rows are equalities (Fatrop's structure detection takes them)."""
        on_path = np.concatenate([np.full(size, name == ON_PATH)
                                  for name, size in self._row_groups])
        equality = np.r_[np.tile(np.r_[np.ones(self.nz), on_path], self.N),
                         np.zeros(self.final_rows)].astype(bool)
        equality[self.nz + self._free_at_start()] = False
        return equality

    def arrays(self, setup, limits, backoff: dict, guess_U: np.ndarray | None) -> dict:
        """x0, bounds and parameters of one solve (the guess from ``setup`` and ``guess_U``)."""
        shape, N, nz = self.shape, self.N, self.nz
        lbZ, ubZ = np.full((nz, N + 1), -np.inf), np.full((nz, N + 1), np.inf)
        lbZ[:6], ubZ[:6] = state_bounds(setup, self.node_of_phase_end)
        if shape.path_constrained and self.circle:  # see _node_rows(): the path rows hold it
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
            lbZ[7, N] = ubZ[7, N] = setup.winding
        lbV, ubV = self._control_bounds(limits, backoff)
        lbg, ubg = self._row_bounds(setup, limits, backoff)
        p = np.zeros(self.np)
        for name, value in parameter_values(shape, setup, limits, backoff).items():
            p[self.parameters[name]] = np.asarray(value, float).ravel(order="F")
        Zg = np.zeros((nz, N + 1))
        Zg[:6] = setup.guess_X
        Zg[6] = h
        if self.circle:
            Zg[7] = self._winding_guess(setup.guess_X, setup.path)
        Vg = np.zeros((self.nv, N))
        if guess_U is not None:
            Vg[:self.n] = guess_U
        if self.multiphase:
            Vg[self.n] = np.diff(h)
        return {"x0": self.pack(Zg, Vg), "lbx": self.pack(lbZ, lbV),
                "ubx": self.pack(ubZ, ubV), "lbg": lbg, "ubg": ubg, "p": p}

    def _control_bounds(self, limits, backoff: dict) -> tuple[np.ndarray, np.ndarray]:
        """The torque box, and the step of the interval length free only where a phase
        ends."""
        tau = backed_off(limits, backoff, WHEEL_TORQUE)
        lbV, ubV = np.full((self.nv, self.N), -tau), np.full((self.nv, self.N), tau)
        if self.multiphase:
            lbV[self.n] = ubV[self.n] = 0.0
            boundary = self.node_of_phase_end[:-1] - 1
            lbV[self.n, boundary], ubV[self.n, boundary] = -np.inf, np.inf
        return lbV, ubV

    def _row_bounds(self, setup, limits, backoff: dict) -> tuple[np.ndarray, np.ndarray]:
        """``lbg``, ``ubg``: the gap's zeros, then each stage's named groups."""
        bounds = constraint_bounds(self.shape, limits, backoff, setup.winding)

        def rows(groups):
            lo = [np.broadcast_to(bounds[name][0], (size,)) for name, size in groups]
            hi = [np.broadcast_to(bounds[name][1], (size,)) for name, size in groups]
            return np.concatenate(lo), np.concatenate(hi)
        lo_s, hi_s = rows([(DYNAMICS, self.nz)] + self._row_groups)
        lo_f, hi_f = rows(self._final_groups)
        lbg, ubg = np.r_[np.tile(lo_s, self.N), lo_f], np.r_[np.tile(hi_s, self.N), hi_f]
        free = self.nz + self._free_at_start()
        lbg[free], ubg[free] = -np.inf, np.inf
        return lbg, ubg

    @staticmethod
    def _winding_guess(X: np.ndarray, circle) -> np.ndarray:
        rel = X[0:2] - np.asarray(circle.centre)[:, None]
        angle = np.unwrap(np.arctan2(rel[1], rel[0]))
        return circle.sense * (angle - angle[0])

    # ------------------------------------------------------------------ layout

    def pack(self, Z: np.ndarray, V: np.ndarray) -> np.ndarray:
        """The variable vector of stage states ``Z`` (nz, N+1) and controls ``V`` (nv, N)."""
        N = self.N
        return np.r_[np.vstack([Z[:, :N], V]).ravel(order="F"), Z[:, N]]

    def unpack(self, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Stage states ``Z`` (nz, N+1) and controls ``V`` (nv, N) of the variable vector
        ``w``."""
        N, nz, nv = self.N, self.nz, self.nv
        blocks = np.asarray(w[:N * (nz + nv)]).reshape(N, nz + nv).T
        Z = np.column_stack([blocks[:nz], w[N * (nz + nv):]])
        return Z, np.array(blocks[nz:])

    def solution(self, w: np.ndarray) -> dict:
        """The plan in the general problem's terms: node states X (6, N+1), torques U (n, N),
        phase durations T."""
        Z, V = self.unpack(np.asarray(w, float).ravel())
        h = Z[6, :self.N]
        T = np.array([h[self.phase_of == i].sum() for i in range(self.shape.phases)])
        return {"X": Z[:6], "U": V[:self.n], "T": T}

    def knot_times(self, durations: np.ndarray) -> np.ndarray:
        """Times of the N+1 nodes for phase durations ``durations`` [s]."""
        return knot_times(self.shape, durations)


def _gathered(assemble, *parts: ca.MX) -> ca.MX:
    """``assemble(*parts)`` (a sparse matrix put together from blocks: MX concatenations,
    which evaluate as copies and, stacked vertically, as transposes of the whole matrix) as
    one gather of the parts' nonzeros into the result's sparsity. The gather's indices are
    read off ``assemble`` applied to the parts' own nonzero numbers."""
    symbols = [ca.MX.sym(f"part{i}", part.sparsity()) for i, part in enumerate(parts)]
    numbering = ca.Function("numbering", symbols, [assemble(*symbols)])
    offsets = np.cumsum([0] + [part.nnz() for part in parts])
    numbered = numbering(*[ca.DM(part.sparsity(), np.arange(1, part.nnz() + 1) + offset)
                           for part, offset in zip(parts, offsets)])
    order = np.asarray(numbered.nonzeros(), dtype=int) - 1
    assert len(order) == offsets[-1] and sorted(order) == list(range(offsets[-1]))
    source = ca.vertcat(*[part.nz[:] for part in parts])
    return ca.MX(numbered.sparsity(), source[order.tolist()])
