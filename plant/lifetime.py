"""Processes that die with their parent.

A child the package starts (a Fatrop solve in its own process, the services under
``omniwheel up``) must not outlive the process that started it, however that one ends:
SIGTERM, SIGINT, or a SIGKILL that gives it no chance to clean up. On Linux the kernel sees
to it: ``prctl(PR_SET_PDEATHSIG, sig)`` in the child sends it ``sig`` when its parent
dies. Elsewhere, a watcher thread polls the parent's pid and sends the signal itself.

The kernel's signal is tied to the parent *thread* that started the child: a child started
from a thread that then ends is signalled at that moment. The package starts its children
from threads that live as long as the parent's work does (a planner's worker, ``up``'s main
thread); one that is signalled early is started again on next use.
"""

from __future__ import annotations

import ctypes
import os
import signal
import sys
import threading
import time

__all__ = ["PARENT_VARIABLE", "die_with_parent", "die_with_parent_from_environment"]

#: the environment variable through which a parent passes its pid to a child
#: (``omniwheel up`` to its services); the child takes it out of its environment
PARENT_VARIABLE = "OMNIWHEEL_PARENT_PID"
_PR_SET_PDEATHSIG = 1


def die_with_parent(parent: int, sig: int = signal.SIGKILL) -> str:
    """Receive ``sig`` when process ``parent`` ends; if it has ended already, receive it now.
    Returns how: ``"prctl"`` (the kernel's parent-death signal) or ``"watcher"`` (a thread
    polling the parent every 0.2 s)."""
    how = "watcher"
    if sys.platform.startswith("linux"):
        try:
            libc = ctypes.CDLL(None, use_errno=True)
            if libc.prctl(_PR_SET_PDEATHSIG, int(sig), 0, 0, 0) == 0:
                how = "prctl"
        except (OSError, AttributeError):
            pass
    if os.getppid() != parent:  # the parent ended before the request took hold
        os.kill(os.getpid(), sig)
    if how == "watcher":
        def watch():
            while os.getppid() == parent:
                time.sleep(0.2)
            os.kill(os.getpid(), sig)

        threading.Thread(target=watch, name="parent-watch", daemon=True).start()
    return how


def die_with_parent_from_environment(sig: int = signal.SIGTERM) -> int | None:
    """:func:`die_with_parent` for the pid in ``$OMNIWHEEL_PARENT_PID``, if a parent set it
    (the variable is removed, so that this process' own children do not inherit it).
    Returns that pid, or None."""
    value = os.environ.pop(PARENT_VARIABLE, None)
    if not value:
        return None
    try:
        parent = int(value)
    except ValueError:
        return None
    die_with_parent(parent, sig)
    return parent
