"""A child process that serves one parent over a socket pair and can be stopped at once.

The planner runs work it cannot interrupt in children: Fatrop solves that may never return
(``planner.fatrop_process``) and, in the planner service, whole plans, whose symbolic build
and C compile no thread can stop (``planner.isolated``). The child is a fresh interpreter
(no copied threads or Zenoh state, no re-import of the parent's main module) running
``module._serve(conn)``; it dies with its parent however the parent ends, SIGKILL included
(``plant.lifetime``). Objects cross the pipe pickled.
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
from multiprocessing.connection import Connection

__all__ = ["Child", "child_main"]


class Child:
    """One child process running ``module._serve`` (started on first use, again after a
    kill). Not thread-safe: its owner serialises the calls."""

    def __init__(self, module: str, nice: int = 0):
        self.module = module
        self.nice = nice  # added to the child's niceness (its own children inherit it)
        self.process: subprocess.Popen | None = None
        self.conn: Connection | None = None
        self.kills = 0

    @property
    def running(self) -> bool:
        """Whether the child is started and has not ended."""
        return self.process is not None and self.process.poll() is None

    def start(self) -> Connection:
        """The connection to the running child, starting one if there is none."""
        if self.running and self.conn is not None:
            return self.conn
        self._forget()
        ours, theirs = socket.socketpair()
        fd = theirs.fileno()
        self.process = subprocess.Popen(
            [sys.executable, "-c", "from omniwheel.planner.child import child_main; "
                                   f"child_main({self.module!r}, {fd}, {os.getpid()}, "
                                   f"{self.nice})"],
            pass_fds=(fd,), stdin=subprocess.DEVNULL)
        theirs.close()
        self.conn = Connection(ours.detach())
        return self.conn

    def kill(self) -> None:
        """Stop the child now (SIGKILL) and forget it; the next :meth:`start` makes another."""
        self.kills += 1
        if self.process is not None and self.process.poll() is None:
            self.process.kill()
        self._forget()

    def close(self, wait: float = 2.0) -> None:
        """End the child: it returns when its socket closes; killed after ``wait`` s."""
        if self.conn is not None:
            self.conn.close()
            self.conn = None
        if self.process is not None:
            try:
                self.process.wait(timeout=wait)
            except subprocess.TimeoutExpired:
                self.process.kill()
        self._forget()

    def _forget(self) -> None:
        if self.conn is not None:
            self.conn.close()
        if self.process is not None:
            try:
                self.process.wait(timeout=5.0)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()
        self.process = self.conn = None

    def __del__(self):
        proc = getattr(self, "process", None)
        if proc is not None and proc.poll() is None:
            proc.kill()


def child_main(module: str, fd: int, parent: int, nice: int = 0) -> None:
    """A child's entry point: killed with its parent ``parent`` however that ends (even in a
    C call that never returns), ``nice`` added to its niceness, serve ``module._serve`` on
    the inherited socket ``fd``."""
    import importlib

    from omniwheel.plant.lifetime import die_with_parent

    die_with_parent(parent)
    if nice:
        os.nice(nice)
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    importlib.import_module(module)._serve(Connection(fd))
