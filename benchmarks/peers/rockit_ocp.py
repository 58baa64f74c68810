"""The benchmark problem written as rockit's documentation writes an OCP (rockit-meco 0.6.7).

    python rockit_ocp.py SPEC.json ipopt|ipopt-jit|fatrop

One rockit stage per phase, each with a free duration (``FreeTime``), the ODE by
``set_der``, ``MultipleShooting`` with one RK4 step per interval (the same transcription as
every entrant), the torque box as a simple bound, the envelope at an interval's end through
``ocp.next``, the circle's winding as a state; the waypoints' phases joined by continuity.
Variants: ``ipopt`` (CasADi's interpreter on the expanded SX graph), ``ipopt-jit`` (the same,
JIT-compiled to C at -O1 on first use: rockit's compiled route), ``fatrop`` (rockit's
``ocp.solver("fatrop")``: CasADi's Fatrop on the same Opti, its structure detected).
IPOPT and Fatrop get the planner's own options (tolerances, barrier). A warm solve starts
from the previous solution (states, controls, durations) and, with IPOPT, its multipliers.

Runs in its own venv (``benchmarks/bench_peers.py`` creates it); answers on stdin/stdout
(``serve.py``).
"""

from __future__ import annotations

import os
import sys

sys.path.insert(0, os.path.dirname(__file__))

import casadi as ca  # noqa: E402
import numpy as np  # noqa: E402
from problem import Spec, fixed, load  # noqa: E402
from rockit import FreeTime, MultipleShooting, Ocp  # noqa: E402
from serve import serve  # noqa: E402


class Phase:
    """One phase in one rockit stage: its states, controls and constraints.

    ``scaled``: the phase's duration is a state on a unit horizon (the time-scaled form
    Fatrop needs: ``FreeTime`` makes it one variable shared by every stage, which its
    structure detection rejects); otherwise ``FreeTime``."""

    def __init__(self, stage, spec: Spec, i: int, first: int, centre, scaled: bool):
        self.stage, self.n = stage, spec.intervals[i]
        x = self.x = stage.state(6)
        u = self.u = stage.control(spec.n)
        if scaled:
            self.T_state = stage.state()  # the phase's duration, constant along it
            stage.set_der(self.T_state, 0)
            rate, duration = self.T_state, stage.at_t0(self.T_state)
        else:
            rate, duration = 1, stage.T
        self.duration = duration
        stage.set_der(x, rate * spec.ode(x, u))
        # the node after an interval: ocp.next, or for Fatrop (whose constraints take one
        # stage's states and controls only) that interval's RK4 step written out
        x_next = spec.rk4(x, u, self.T_state / self.n) if scaled else stage.next(x)
        tau, w, e = spec.tau_max, spec.w_max, spec.envelope_bound()
        # the controls' rows stop at the last interval (rockit would repeat them at the
        # last node with the last control)
        stage.subject_to(-tau <= (u <= tau), include_last=False)
        stage.subject_to(-w <= (spec.wheel_speeds(x) <= w), include_first=False)
        stage.subject_to(-e <= (spec.envelope_rows(u, x) <= e), include_last=False)
        stage.subject_to(-e <= (spec.envelope_rows(u, x_next) <= e), include_last=False)
        if spec.obstacles:
            stage.subject_to(spec.clearances(x[0:2]) >= 0, include_first=False)
        lo, hi = spec.duration_bounds
        stage.subject_to(lo <= (duration <= hi))
        end_lb, end_ub = spec.ends[i]
        at = fixed(end_lb, end_ub)
        if len(at):
            stage.subject_to(stage.at_tf(x)[at.tolist()] == end_lb[at])
        h = duration / self.n
        effort = spec.effort_weight() / spec.tau_ref**2 * stage.integral(
            rate * ca.sumsqr(u), grid="control")
        if spec.objective == "time":
            stage.add_objective(duration + effort)
        else:  # the trapezoid: the rectangle sum on the control grid, half its ends swapped
            s = spec.tracking(x, centre)
            stage.add_objective(stage.integral(rate * s, grid="control") + effort
                                + h / 2 * (stage.at_tf(s) - stage.at_t0(s)))
            theta = self.theta = stage.state()  # the winding about the centre
            rel = x[0:2] - centre
            vel = ca.vertcat(ca.cos(x[2]) * x[3] - ca.sin(x[2]) * x[4],
                             ca.sin(x[2]) * x[3] + ca.cos(x[2]) * x[4])
            stage.set_der(theta, rate * spec.circle["sense"] * (rel[0] * vel[1] - rel[1] * vel[0])
                          / ca.sumsqr(rel))
            stage.subject_to(stage.at_t0(theta) == 0)
            stage.subject_to(stage.at_tf(theta) == spec.circle["winding"])
            stage.subject_to(spec.turn(x[0:2], x_next[0:2], centre) >= 0,
                             include_last=False)
        stage.method(MultipleShooting(N=self.n, M=1, intg="rk"))
        nodes = slice(first, first + self.n + 1)
        stage.set_initial(x, spec.guess_X[:, nodes])
        stage.set_initial(u, spec.guess_U[:, first:first + self.n])
        self.set_duration(float(spec.guess_T[i]))

    def set_duration(self, value: float) -> None:
        """The initial value of the phase's duration."""
        if hasattr(self, "T_state"):
            self.stage.set_initial(self.T_state, value)
        else:
            self.stage.set_initial(self.stage.T, value)


class Problem:
    """The whole OCP in rockit with one set of solver options."""

    def __init__(self, spec: Spec, variant: str, warm: bool):
        self.spec, self.variant = spec, variant
        count = len(spec.intervals)
        scaled = variant == "fatrop"

        def horizon(i):
            return 1.0 if scaled else FreeTime(float(spec.guess_T[i]))
        ocp = self.ocp = Ocp() if count > 1 else Ocp(T=horizon(0))
        self.start = ocp.parameter(6)
        self.centre = ocp.parameter(2) if spec.circle else None
        ocp.set_value(self.start, spec.start)
        if self.centre is not None:
            ocp.set_value(self.centre, spec.circle["centre"])
        stages = [ocp] if count == 1 else [
            ocp.stage(t0=0, T=horizon(i)) for i in range(count)]
        self.phases, first = [], 0
        for i, stage in enumerate(stages):
            self.phases.append(Phase(stage, spec, i, first, self.centre, scaled))
            first += spec.intervals[i]
        ocp.subject_to(stages[0].at_t0(self.phases[0].x) == self.start)
        for a, b in zip(self.phases, self.phases[1:]):
            ocp.subject_to(a.stage.at_tf(a.x) == b.stage.at_t0(b.x))
        variant_options = spec.raw["fatrop" if variant == "fatrop" else "ipopt"]
        options = {"expand": True, "print_time": False, "record_time": True,
                   **variant_options["warm" if warm else "cold"]}
        if variant == "fatrop":
            ocp.solver("fatrop", {**options, "structure_detection": "auto"})
        else:
            if variant == "ipopt-jit":
                options.update({"jit": True, "compiler": "shell",
                                "jit_options": {"flags": ["-O1"], "verbose": False}})
            ocp.solver("ipopt", options)

    def solve(self, start, centre):
        self.ocp.set_value(self.start, start)
        if self.centre is not None:
            self.ocp.set_value(self.centre, centre)
        return self.ocp.solve_limited()

    def result(self, sol) -> dict:
        """The solution in the checker's terms, and the solver's statistics."""
        phases = self.phases
        X = np.hstack([_sampled(sol, p.stage, p.x)[:, (i > 0):] for i, p in enumerate(phases)])
        U = np.hstack([_sampled(sol, p.stage, p.u)[:, :-1] for p in phases])
        stats = sol.stats
        return {"solve_s": stats["t_wall_total"], "iterations": int(stats["iter_count"]),
                "status": str(stats["return_status"]), "success": bool(stats["success"]),
                "X": X.tolist(), "U": U.tolist(),
                "T": [float(sol(p.stage).value(p.duration)) for p in phases]}

    def start_from(self, other: "Problem", sol) -> None:
        """Initial values from ``other``'s solution ``sol`` (the same OCP, built with the
        cold options): its primal point and, with IPOPT, its multipliers."""
        for p, q in zip(self.phases, other.phases):
            p.stage.set_initial(p.x, _sampled(sol, q.stage, q.x))
            p.stage.set_initial(p.u, _sampled(sol, q.stage, q.u)[:, :-1])
            p.set_duration(float(sol(q.stage).value(q.duration)))
            if hasattr(p, "theta"):
                p.stage.set_initial(p.theta, _sampled(sol, q.stage, q.theta))
        if self.variant != "fatrop":
            opti = self.ocp._transcribed._method.opti
            opti.set_initial(opti.lam_g, sol.sol.value(other.ocp._transcribed._method.opti.lam_g))


def build(spec_path: str, variant: str):
    spec = Spec(load(spec_path))
    cold = Problem(spec, variant, warm=False)
    warm = Problem(spec, variant, warm=True)
    centre = spec.circle["centre"] if spec.circle else None
    last = {}

    def solve(is_warm: bool, new_start, new_centre):
        if not is_warm:
            last["sol"] = sol = cold.solve(spec.start, centre)
            return cold.result(sol)
        warm.start_from(cold, last["sol"])
        sol = warm.solve(new_start, new_centre if new_centre is not None else centre)
        return warm.result(sol)
    return solve


def _sampled(sol, stage, expr) -> np.ndarray:
    return np.atleast_2d(np.asarray(sol(stage).sample(expr, grid="control")[1]).T)


if __name__ == "__main__":
    serve(build)
