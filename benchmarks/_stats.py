"""Timing helpers shared by the benchmarks: repeated measurements, median and spread."""

from __future__ import annotations

import json
import platform
import statistics
import time
from pathlib import Path


def repeat(fn, repeats: int, warmup: int = 1) -> list[float]:
    """Wall times [s] of ``repeats`` calls of ``fn`` after ``warmup`` untimed ones."""
    for _ in range(warmup):
        fn()
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return out


def summary(values: list[float]) -> dict:
    """Median, interquartile range, min, max, count."""
    v = sorted(values)
    q = statistics.quantiles(v, n=4) if len(v) >= 2 else [v[0]] * 3
    return {"median": statistics.median(v), "q1": q[0], "q3": q[2], "min": v[0], "max": v[-1],
            "n": len(v)}


def machine() -> dict:
    import os

    return {"python": platform.python_version(), "machine": platform.machine(),
            "cpus": os.cpu_count()}


def write(name: str, result: dict) -> Path:
    """Store the result as benchmarks/results/<name>.json and return its path."""
    out = Path(__file__).resolve().parent / "results"
    out.mkdir(exist_ok=True)
    path = out / f"{name}.json"
    path.write_text(json.dumps({"machine": machine(), **result}, indent=2))
    return path
