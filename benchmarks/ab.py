"""A benchmark of ours before and after a change, in one run: the same script from two
checkouts, run alternately (before, after, before, ...), each round a fresh process.

    .venv/bin/python benchmarks/ab.py --before <rev> --rounds 3 bench_scaling.py --repeats 5

The ``before`` checkout is a git worktree of ``<rev>`` (in /tmp), imported through
PYTHONPATH ahead of the installed package. Each round's JSON result (benchmarks/results/
of that checkout) is collected into results/ab_<script>.json: per side, the list of results.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent


def worktree(rev: str) -> Path:
    """A checkout of ``rev`` (made once per revision)."""
    sha = subprocess.run(["git", "rev-parse", "--short", rev], cwd=ROOT, check=True,
                         capture_output=True, text=True).stdout.strip()
    path = Path("/tmp") / f"omniwheel-ab-{sha}"
    if not path.exists():
        subprocess.run(["git", "worktree", "add", "--detach", str(path), sha], cwd=ROOT,
                       check=True, capture_output=True)
    return path


def run(tree: Path, script: str, args: list[str], result: str) -> dict:
    """One run of ``script`` from ``tree``; its JSON result."""
    env = {**os.environ, "PYTHONPATH": str(tree)}
    subprocess.run([sys.executable, str(tree / "benchmarks" / script), *args], cwd=tree,
                   env=env, check=True)
    return json.loads((tree / "benchmarks" / "results" / f"{result}.json").read_text())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--before", required=True, help="the revision to compare against")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--result", help="the script's result name (default: the script's "
                                     "name without bench_ and .py)")
    ap.add_argument("script")
    ap.add_argument("args", nargs=argparse.REMAINDER)
    a = ap.parse_args()
    result = a.result or Path(a.script).stem.removeprefix("bench_")
    sides = {"before": worktree(a.before), "after": ROOT}
    out: dict = {"before": [], "after": [], "revision_before": a.before}
    for r in range(a.rounds):
        for side, tree in sides.items():
            print(f"== round {r + 1}/{a.rounds}: {side}", flush=True)
            out[side].append(run(tree, a.script, a.args, result))
    path = HERE / "results" / f"ab_{result}.json"
    path.parent.mkdir(exist_ok=True)
    path.write_text(json.dumps(out, indent=1))
    print(path)


if __name__ == "__main__":
    main()
