"""Fatrop solves in a child process, with a deadline.

Fatrop 1.1.8 (the one CasADi ships) can loop forever: in its restoration phase, when the
KKT matrix keeps being reported rank-deficient, its search-direction loop retries with the
same dual regularisation and never returns (the loop is the ``while (!solved)`` of
``IpSearchDirImpl::compute_search_dir``). It gets there when a constraint cannot reach its
tolerance: a row of 2e12 (an obstacle 1e6 m away, ``tests/fatrop_hang_request.json``),
whose slack's rounding alone (2.4e-4) exceeds the 1e-9 asked. The planner's own unused
obstacle slots were such a row until they moved within reach (``planner.tasks``): one demo
slalom in five hung on them. A C call cannot be interrupted from Python, so a
service that must always answer runs its Fatrop solves here: a child process builds the
same stage-wise problems (from the disk cache of compiled NLPs) and solves what the parent
sends; a solve that outlasts its deadline kills the child, and the parent's planner falls
back to IPOPT. The next solve starts a new child.

The child (``planner.child``) is a fresh interpreter started on first use, connected by a
socket pair; the arrays cross by pickling: some 30 kB a solve, well under a millisecond. It
dies with its parent, however the parent ends, so a hung solve never outlives the planner.
"""

from __future__ import annotations

import threading
import time

import numpy as np
from omniwheel.planner.child import Child
from omniwheel.planner.request import PlanError

__all__ = ["IsolatedFatrop"]


def _serve(conn) -> None:
    """The child: build stage-wise problems on demand, say ``built``, solve, answer; until
    the pipe closes."""
    from omniwheel.planner.stagewise import StageProblem
    from omniwheel.plant.model import model_for

    problems: dict = {}
    while True:
        try:
            job = conn.recv()
        except (EOFError, OSError):
            return
        robot, shape, options, variant, arrays = job
        try:
            key = (robot, shape)
            problem = problems.get(key)
            if problem is None:
                problem = problems[key] = StageProblem(shape, model_for(robot), options)
            solver = problem.nlp.solver(variant)
            conn.send(("built", None, None))
            t0 = time.perf_counter()
            res = solver(**arrays)
            elapsed = time.perf_counter() - t0
            st = solver.stats()
            conn.send(("ok", np.array(res["x"]).ravel(), {
                "success": bool(st.get("success", False)),
                "iter_count": int(st.get("iter_count", 0)),
                "return_status": str(st.get("return_status", "")),
                "unified_return_status": str(st.get("unified_return_status", "")),
                "solve_time": elapsed}))
        except Exception as exc:  # Fatrop asserts on what it cannot factorise
            conn.send(("error", f"{type(exc).__name__}: {str(exc).splitlines()[-1] if str(exc) else ''}", None))


class IsolatedFatrop:
    """Runs stage-wise Fatrop solves in a child process, each within ``deadline`` seconds
    from the moment the child has its solver (built within ``build_allowance`` seconds: a
    shape it has not seen is built first; a child started after a kill builds again).
    Thread-safe: one solve at a time per instance."""

    def __init__(self, deadline: float = 5.0, build_allowance: float = 10.0):
        self.deadline = deadline
        self.build_allowance = build_allowance
        self._child = Child(__name__)
        self._known: set = set()
        self._lock = threading.Lock()

    @property
    def kills(self) -> int:
        """Children stopped for missing their deadline (or ending on their own)."""
        return self._child.kills

    def solve(self, problem, variant: str, arrays: dict):
        """``(x, stats)`` of ``problem`` (a StageProblem of this process: its shape, model
        and options are rebuilt in the child) from ``arrays``. Raises PlanError
        (``solver_failed``) when the child fails or misses the deadline."""
        job = (problem.model.robot, problem.shape, problem.nlp.options, variant, arrays)
        with self._lock:
            conn = self._child.start()
            phase, allowed = "build its solver", self.build_allowance
            try:
                conn.send(job)
                reply = conn.recv() if conn.poll(allowed) else None
                if reply is not None and reply[0] == "built":
                    phase, allowed = "finish", self.deadline
                    reply = conn.recv() if conn.poll(allowed) else None
                timed_out = reply is None
            except (EOFError, OSError):
                reply, timed_out = None, False  # the child died: not a timeout
            if reply is None:
                self._child.kill()
                if timed_out:
                    raise PlanError("solver_failed", f"Fatrop did not {phase} in "
                                                     f"{allowed:.0f} s (stopped)")
                raise PlanError("solver_failed", "the Fatrop process ended unexpectedly")
        kind, x, stats = reply
        if kind != "ok":
            raise PlanError("solver_failed", f"Fatrop stopped: {x}")
        return x, stats

    def close(self) -> None:
        """Stop the child (it ends when its socket closes)."""
        with self._lock:
            self._child.close()
