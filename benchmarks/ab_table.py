"""The table of an A/B run (benchmarks/ab.py): each timed figure's median over the rounds,
before and after, and their ratio.

    .venv/bin/python benchmarks/ab_table.py benchmarks/results/ab_scaling.json
"""

from __future__ import annotations

import json
import statistics
import sys


def figures(result, path=""):
    """(path, median) of every summary (a dict with median and q1) in a result."""
    if isinstance(result, dict):
        if "median" in result and "q1" in result:
            yield path, result["median"]
            return
        for key, value in result.items():
            yield from figures(value, f"{path}/{key}")
    elif isinstance(result, list):
        for i, value in enumerate(result):
            yield from figures(value, f"{path}[{i}]")


def main(path: str) -> None:
    data = json.loads(open(path).read())
    rows: dict = {}
    for side in ("before", "after"):
        for result in data[side]:
            for name, median in figures(result):
                rows.setdefault(name, {}).setdefault(side, []).append(median)
    print(f"{'figure':58s} {'before':>10s} {'after':>10s} {'ratio':>7s}  (rounds)")
    for name, sides in rows.items():
        if "before" not in sides or "after" not in sides:
            continue
        b, a = statistics.median(sides["before"]), statistics.median(sides["after"])
        print(f"{name:58s} {b:10.4g} {a:10.4g} {a / b:7.3f}  ({len(sides['after'])})")


if __name__ == "__main__":
    main(sys.argv[1])
