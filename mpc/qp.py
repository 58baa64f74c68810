"""The MPC's QP in a fixed sparsity pattern: its layout, built once, and the filling of its
matrices from the linearisation along the horizon (each tick is one gather per matrix)."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import osqp
import scipy.sparse as sp

from omniwheel.mpc.prediction import NX

if TYPE_CHECKING:
    from omniwheel.mpc.controller import MpcSettings

__all__ = ["EnvelopeRows", "QpLayout"]


class EnvelopeRows:
    """The soft torque-speed envelope of the MPC's QP (issue 24 part 2): per stage ``j``
    and wheel ``i``, the net wheel torque the predicted motion needs and the wheel's back-EMF
    share, ``row = a xi_{j+1} + b xi_j + bias_j``, kept in ``[-E, E]`` up to the stage's
    slack ``s_j >= 0`` (cost ``linear s + quadratic s^2``).

    a, b : (n, 3); bound : (n,) [N m]; the torque of a body acceleration is the least-norm
    wheel torques of eq. 5 (``K (K'K)^-1 (M xi_dot + bias)``) plus any internal torque
    ``null @ lambda_j`` (``null``: (n, n - 3), the torques that move nothing, ``K' null =
    0``; ``lambda_j`` a variable of the stage): the motion is asked only if some torques
    within every wheel's envelope give it, as the planner's time-optimal plans squeeze the
    wheels against one another to use every envelope at once."""

    def __init__(self, a: np.ndarray, b: np.ndarray, torque: np.ndarray, bound: np.ndarray,
                 null: np.ndarray, linear: float, quadratic: float, internal: float = 1e-3):
        self.a, self.b, self.torque = np.asarray(a, float), np.asarray(b, float), torque
        self.bound, self.null = np.asarray(bound, float), np.asarray(null, float)
        self.linear, self.quadratic, self.internal = float(linear), float(quadratic), internal


class QpLayout:
    """The sparsity pattern of the MPC's QP for horizon ``N``, ``n`` wheels, stage weights
    ``Q`` (9x9) and setpoint weights ``R`` (n x n), built once.

    Variables ``z = (dX_1 .. dX_N, dr_0 .. dr_N-1)`` with ``dX = (pose, xi)`` (6): the
    model's ``xi-`` state is the previous stage's ``xi``, so it is not a variable; the
    dynamics rows link three stages. Rows: dynamics (6N), setpoint bounds (nN), rate
    (nN). Every stored entry is listed in a fixed order (``A_perm``, ``P_perm``), so that the
    values of a tick are one gather away from OSQP's CSC data.
    """

    def __init__(self, N: int, n: int, Q: np.ndarray, R: np.ndarray,
                 envelope: "EnvelopeRows | None" = None):
        self.N, self.n = N, n
        S = 6
        nx, nu = S * N, n * N
        self.envelope = envelope
        # per stage: a slack softening its rows, and the internal (null-space) torque the
        # wheels may add to the least-norm torques of its acceleration
        ns = N if envelope is not None else 0
        nl = N * envelope.null.shape[1] if envelope is not None else 0
        self.nz = nx + nu + ns + nl
        self.ns, self.nl = ns, nl
        rows, cols = [], []

        def block(r0, c0, h, w):
            rr, cc = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
            rows.append((r0 + rr).ravel())
            cols.append((c0 + cc).ravel())

        for j in range(N):  # identity on dX_{j+1}
            rows.append(S * j + np.arange(S))
            cols.append(S * j + np.arange(S))
        for j in range(1, N):  # -A_j[:6, :6] on dX_j
            block(S * j, S * (j - 1), S, S)
        for j in range(2, N):  # -A_j[:6, 6:9] on xi_{j-1}, the velocity part of dX_{j-1}
            block(S * j, S * (j - 2) + 3, S, 3)
        for j in range(N):  # -B_j[:6] on dr_j
            block(S * j, nx + n * j, S, n)
        m_dyn = S * N
        rows.append(m_dyn + np.arange(nu))  # setpoint bounds
        cols.append(nx + np.arange(nu))
        m_rate = m_dyn + nu
        rows.append(m_rate + np.arange(nu))  # rate: dr_0, then dr_j - dr_{j-1}
        cols.append(nx + np.arange(nu))
        rows.append(m_rate + n + np.arange(nu - n))
        cols.append(nx + np.arange(nu - n))
        self.m = m_rate + nu
        self.m_dyn, self.m_rate = m_dyn, m_rate
        fixed = [np.ones(nu), np.ones(nu), -np.ones(nu - n)]
        if envelope is not None:
            self.m_env = self.m
            fixed += self._envelope_pattern(envelope, rows, cols, nx + nu)
        self.A_perm, self.A_indices, self.A_indptr = _pattern(rows, cols, self.m, self.nz)
        self._A_fixed = np.concatenate(fixed)
        # where each listed entry lands in OSQP's data: a tick scatters the Jacobians there
        where = np.empty_like(self.A_perm)
        where[self.A_perm] = np.arange(self.A_perm.size)
        sizes = np.cumsum([0, S * N, S * S * (N - 1), S * 3 * (N - 2), S * n * N])
        self._A_dest = [where[a:b] for a, b in zip(sizes[1:-1], sizes[2:])]
        self._A_base = np.empty(self.A_perm.size)
        self._A_base[where[:S * N]] = 1.0
        self._A_base[where[sizes[-1]:]] = self._A_fixed
        self._cost_pattern(Q, R)

    def _cost_pattern(self, Q: np.ndarray, R: np.ndarray) -> None:
        """P's pattern: the stage costs, the terminal block, the setpoints' and the
        envelope's variables'."""
        N, n, S, envelope = self.N, self.n, 6, self.envelope
        nx, nu, ns, nl = S * N, n * N, self.ns, self.nl
        # cost J = sum dX'Q dX + [dX_N, xi_N-1]' P_N [..] + sum dr'R dr + 2 g'z; OSQP minimises
        # 1/2 z'Pz + q'z, so its P is twice ours. The terminal block (9x9, from the Riccati
        # equation of the 9-state model) owns the velocity diagonal of dX_N-1 as well.
        q6 = np.diag(Q)[:S]
        prow: list[np.ndarray] = []
        pcol: list[np.ndarray] = []
        stage: list[np.ndarray] = []
        for j in range(N - 1):
            keep = np.arange(S) if j < N - 2 else np.arange(3)  # dX_N-1's xi: terminal's
            prow.append(S * j + keep)
            pcol.append(S * j + keep)
            stage.append(2 * q6[keep])
        self._P_stage = np.concatenate(stage)
        self._terminal_vars = np.r_[S * (N - 1) + np.arange(S), S * (N - 2) + 3 + np.arange(3)]
        tr, tc = np.triu_indices(NX)
        va, vb = self._terminal_vars[tr], self._terminal_vars[tc]
        self._terminal_entries = (tr, tc)
        prow.append(np.minimum(va, vb))
        pcol.append(np.maximum(va, vb))
        self._terminal_extra = np.zeros(NX)
        self._terminal_extra[6:9] = np.diag(Q)[3:6]  # dX_N-1's velocity stage cost
        ru, cu = np.triu_indices(n)
        for j in range(N):
            prow.append(nx + n * j + ru)
            pcol.append(nx + n * j + cu)
        self._P_R = np.tile(2 * R[ru, cu], N)
        if envelope is not None:  # the slacks' quadratic cost, the internal torques' tiny one
            prow.append(nx + nu + np.arange(ns + nl))
            pcol.append(nx + nu + np.arange(ns + nl))
            self._P_R = np.r_[self._P_R, np.full(ns, 2 * envelope.quadratic),
                              np.full(nl, 2 * envelope.internal)]
        self.P_perm, self.P_indices, self.P_indptr = _pattern(prow, pcol, self.nz, self.nz)

    def _envelope_pattern(self, env: "EnvelopeRows", rows: list, cols: list,
                          slack0: int) -> list[np.ndarray]:
        """Append the envelope rows' entries (each stage's upper rows, then its lower rows,
        then the slacks' bounds) to ``rows``/``cols``; returns their constant values."""
        N, n, S = self.N, self.n, 6
        values = []
        r0 = self.m
        null = env.null  # (n, n - 3)
        k = null.shape[1]
        internal0 = slack0 + N
        for j in range(N):
            for side in (-1.0, 1.0):  # upper rows: row - s <= ..; lower rows: row + s >= ..
                rr, cc = np.meshgrid(np.arange(n), np.arange(3), indexing="ij")
                rows.append((r0 + rr).ravel())  # on xi_{j+1}
                cols.append((S * j + 3 + cc).ravel())
                values.append(env.a.ravel())
                if j >= 1:  # on xi_j (xi_0 is measured: in the bounds)
                    rows.append((r0 + rr).ravel())
                    cols.append((S * (j - 1) + 3 + cc).ravel())
                    values.append(env.b.ravel())
                rows.append(r0 + np.arange(n))
                cols.append(np.full(n, slack0 + j))
                values.append(np.full(n, side))
                rr, cc = np.meshgrid(np.arange(n), np.arange(k), indexing="ij")
                rows.append((r0 + rr).ravel())  # the stage's internal torques
                cols.append((internal0 + k * j + cc).ravel())
                values.append(null.ravel())
                r0 += n
        rows.append(r0 + np.arange(N))  # 0 <= s
        cols.append(slack0 + np.arange(N))
        values.append(np.ones(N))
        self.m = r0 + N
        return values

    def P_data(self, terminal: np.ndarray) -> np.ndarray:
        """OSQP's P data (upper triangle, CSC order) with the terminal cost ``terminal`` (9x9)."""
        tr, tc = self._terminal_entries
        term = terminal + np.diag(self._terminal_extra)
        ours = np.concatenate([self._P_stage, 2 * term[tr, tc], self._P_R])
        return ours[self.P_perm]

    def A_data(self, A: np.ndarray, B: np.ndarray) -> np.ndarray:
        """A (N, 9, 9), B (N, 9, n): the model's Jacobians along the horizon."""
        S = 6
        out = self._A_base.copy()
        d1, d2, d3 = self._A_dest
        out[d1] = -A[1:, :S, :S].ravel()
        out[d2] = -A[2:, :S, 6:9].ravel()
        out[d3] = -B[:, :S, :].ravel()
        return out

    def matrices(self, P_data: np.ndarray, A_data: np.ndarray) -> tuple[sp.csc_matrix,
                                                                        sp.csc_matrix]:
        """P (upper triangle) and A as CSC matrices from their data in the fixed pattern."""
        return (sp.csc_matrix((P_data, self.P_indices, self.P_indptr), shape=(self.nz, self.nz)),
                sp.csc_matrix((A_data, self.A_indices, self.A_indptr), shape=(self.m, self.nz)))

    def osqp(self, st: "MpcSettings") -> osqp.OSQP:
        """An OSQP solver set up on this pattern (every entry stored) with the settings' tolerances."""
        N, n = self.N, self.n
        P0 = self.P_data(np.eye(NX))
        A0 = self.A_data(np.ones((N, NX, NX)), np.ones((N, NX, n)))  # every entry stored
        P, A = self.matrices(P0, A0)
        solver = osqp.OSQP()
        solver.setup(
            P, np.zeros(self.nz), A,
            -np.ones(self.m), np.ones(self.m), verbose=False, warm_starting=True,
            polishing=False, eps_abs=st.eps_abs, eps_rel=st.eps_rel, max_iter=st.max_iter,
            rho=st.rho, check_termination=5, adaptive_rho=True,
            **({"time_limit": st.time_limit} if st.time_limit else {}))
        return solver


def _pattern(rows, cols, m, n):
    """CSC pattern of the listed entries, and for each CSC position the index of its entry in
    the list (so that ``values[perm]`` is the CSC data of values given in list order)."""
    rows, cols = np.concatenate(rows), np.concatenate(cols)
    tagged = sp.coo_matrix((np.arange(1, rows.size + 1, dtype=float), (rows, cols)),
                           shape=(m, n)).tocsc()
    if tagged.nnz != rows.size:
        raise AssertionError("duplicate entries in a QP pattern")
    return tagged.data.astype(int) - 1, tagged.indices.copy(), tagged.indptr.copy()
