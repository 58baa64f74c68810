"""Fatrop solves in a child process, with a deadline.

Fatrop 1.1.8 (the one CasADi ships) can loop forever: in its restoration phase, when the
KKT matrix keeps being reported rank-deficient, its search-direction loop retries with the
same dual regularisation and never returns (measured: a slalom planned from where a circle
left the robot, ``tests/test_stagewise.py``; the loop is the ``while (!solved)`` of
``IpSearchDirImpl::compute_search_dir``). A C call cannot be interrupted from Python, so a
service that must always answer runs its Fatrop solves here: a child process builds the
same stage-wise problems (from the disk cache of compiled NLPs) and solves what the parent
sends; a solve that outlasts its deadline kills the child, and the parent's planner falls
back to IPOPT. The next solve starts a new child.

The child is a fresh interpreter started on first use (no copied threads or Zenoh state,
and no re-import of the parent's main module), connected by a socket pair; the arrays cross
by pickling: some 30 kB a solve, well under a millisecond. It dies with its parent, however
the parent ends (SIGKILL included: ``plant.lifetime``), so a hung solve never outlives the
planner.
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import threading
import time
from multiprocessing.connection import Connection

import numpy as np
from omniwheel.planner.request import PlanError

__all__ = ["IsolatedFatrop"]


def _serve(conn) -> None:
    """The child: build stage-wise problems on demand, solve, answer; until the pipe
    closes."""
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
    (plus the time the child needs to build a shape it has not seen: ``build_allowance``).
    Thread-safe: one solve at a time per instance."""

    def __init__(self, deadline: float = 5.0, build_allowance: float = 10.0):
        self.deadline = deadline
        self.build_allowance = build_allowance
        self._proc: subprocess.Popen | None = None
        self._conn: Connection | None = None
        self._known: set = set()
        self._lock = threading.Lock()
        self.kills = 0

    def solve(self, problem, variant: str, arrays: dict):
        """``(x, stats)`` of ``problem`` (a StageProblem of this process: its shape, model
        and options are rebuilt in the child) from ``arrays``. Raises PlanError
        (``solver_failed``) when the child fails or misses the deadline."""
        key = (problem.model.robot, problem.shape)
        job = (problem.model.robot, problem.shape, problem.nlp.options, variant, arrays)
        with self._lock:
            self._start()
            assert self._conn is not None
            allowed = self.deadline + (0.0 if key in self._known else self.build_allowance)
            try:
                self._conn.send(job)
                ready = self._conn.poll(allowed)
                reply = self._conn.recv() if ready else None
            except (EOFError, OSError):
                reply = None
                ready = True  # the child died: not a timeout
            if reply is None:
                self._kill()
                if not ready:
                    raise PlanError("solver_failed", f"Fatrop did not finish in {allowed:.0f} s "
                                                     "(stopped; a known Fatrop hang)")
                raise PlanError("solver_failed", "the Fatrop process ended unexpectedly")
            self._known.add(key)
        kind, x, stats = reply
        if kind != "ok":
            raise PlanError("solver_failed", f"Fatrop stopped: {x}")
        return x, stats

    def _start(self) -> None:
        if self._proc is not None and self._proc.poll() is None:
            return
        ours, theirs = socket.socketpair()
        fd = theirs.fileno()
        self._proc = subprocess.Popen(
            [sys.executable, "-c", "from omniwheel.planner.fatrop_process import _main; "
                                   f"_main({fd}, {os.getpid()})"],
            pass_fds=(fd,), stdin=subprocess.DEVNULL)
        theirs.close()
        self._conn = Connection(ours.detach())
        self._known = set()

    def _kill(self) -> None:
        self.kills += 1
        if self._proc is not None:
            self._proc.kill()
            self._proc.wait(timeout=5.0)
        if self._conn is not None:
            self._conn.close()
        self._proc = self._conn = None
        self._known = set()

    def close(self) -> None:
        """Stop the child (it ends when its socket closes)."""
        with self._lock:
            if self._conn is not None:
                self._conn.close()
            if self._proc is not None:
                try:
                    self._proc.wait(timeout=2.0)
                except subprocess.TimeoutExpired:
                    self._proc.kill()
                    self._proc.wait()
            self._proc = self._conn = None

    def __del__(self):
        proc = getattr(self, "_proc", None)
        if proc is not None and proc.poll() is None:
            proc.kill()


def _main(fd: int, parent: int) -> None:
    """The child's entry point: killed with its parent ``parent`` however that ends (even
    in a Fatrop call that never returns, ``plant.lifetime``), serve on the inherited socket
    ``fd``."""
    from omniwheel.plant.lifetime import die_with_parent

    die_with_parent(parent)
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    _serve(Connection(fd))
