"""The one loop every entrant runs: build once, then solve on request (JSON lines).

    python ENTRANT.py SPEC.json [VARIANT]

prints ``{"ready": true, "build_s": ...}`` when its problem is built, then answers each line
on stdin: ``{"op": "solve", "warm": false}`` (cold, from the spec's guess) or
``{"op": "solve", "warm": true, "start": [...], "centre": [...]}`` (the start moved, and a
circle's centre with it, from the entrant's previous solution, as its tool warm-starts), one
line each: the solver's own time (``solve_s``), the whole call's (``call_s``), iterations,
status, and the solution (node states ``X``, torques ``U``, phase durations ``T``), which
``benchmarks/bench_peers.py`` checks itself. ``{"op": "quit"}`` ends it.
"""

from __future__ import annotations

import json
import os
import sys
import time
import traceback

# the answers keep the process's stdout to themselves: whatever a solver prints (IPOPT's
# banner, acados' code generation) goes to stderr
_ANSWERS = os.fdopen(os.dup(1), "w")
os.dup2(2, 1)


def serve(build) -> None:
    """``build(spec_path, variant)`` returns ``solve(warm, start, centre) -> dict``."""
    variant = sys.argv[2] if len(sys.argv) > 2 else ""
    t0 = time.perf_counter()
    solve = build(sys.argv[1], variant)
    _say({"ready": True, "build_s": time.perf_counter() - t0})
    for line in sys.stdin:
        request = json.loads(line)
        if request["op"] == "quit":
            break
        t0 = time.perf_counter()
        try:
            out = solve(request["warm"], request.get("start"), request.get("centre"))
        except Exception as e:  # a peer that fails answers so, the run goes on
            out = {"status": f"error: {type(e).__name__}: {e}",
                   "trace": traceback.format_exc()[-600:]}
        out["call_s"] = time.perf_counter() - t0
        _say(out)


def _say(message: dict) -> None:
    _ANSWERS.write(json.dumps(message) + "\n")
    _ANSWERS.flush()
