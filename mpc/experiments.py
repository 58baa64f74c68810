"""The paper's experiments, open loop (as the authors ran them) and closed loop (MPC).

* the 13 lines: heading n pi/6, n = 0..12, 0.5 m/s for 2 s from rest, orientation held
  (paper, Figure 8);
* the circle with constant orientation, R = 0.65 m (Figure 9); the paper does not give its
  speed: 0.5 m/s here, the lines' speed;
* the circle with rotation, V = 1 m/s, R = 0.65 m, one turn per lap (Figure 10).

Each over three seeds of the realistic plant (seed = a different robot: motor spread,
friction, noise). Metrics are measured against the planned trajectory at every control tick;
a scenario's figure is the worst over its seeds.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from omniwheel.mpc.controller import Mpc, MpcSettings, TickMode
from omniwheel.mpc.scenario import RunResult, run_closed_loop, run_open_loop
from omniwheel.planner.planner import Planner
from omniwheel.planner.nominal import nominal_path
from omniwheel.planner.request import CircleTask, LineTask, parse_request
from omniwheel.plant.robot import Robot

__all__ = ["SCENARIOS", "ExperimentResult", "markdown_table", "run_paper_experiments"]

CIRCLE_CONSTANT_ORIENTATION_SPEED = 0.5  # m/s: not stated in the paper

SCENARIOS: dict[str, dict] = {
    **{f"line_{30 * n:03d}": {"task": {"type": "line", "heading_deg": 30.0 * n, "speed": 0.5,
                                       "duration": 2.0}} for n in range(13)},
    "circle_constant_orientation": {"task": {"type": "circle", "radius": 0.65,
                                             "speed": CIRCLE_CONSTANT_ORIENTATION_SPEED,
                                             "rotate": False}},
    "circle_with_rotation": {"task": {"type": "circle", "radius": 0.65, "speed": 1.0,
                                      "rotate": True}},
}


@dataclass
class ExperimentResult:
    """One of the paper's scenarios, run open loop and closed loop over several seeds."""

    name: str
    open_loop: list[RunResult]
    closed_loop: list[RunResult]

    def summary(self) -> dict:
        """The worst of each metric over the seeds, open and closed loop."""
        def worst(runs):
            ms = [r.metrics() for r in runs]
            return {k: max(m[k] for m in ms) for k in ms[0]}

        ticks = [tk for r in self.closed_loop for tk in r.ticks]
        total = np.array([tk.timings.get("total", np.nan) for tk in ticks])
        return {
            "name": self.name,
            "open_loop": worst(self.open_loop),
            "closed_loop": worst(self.closed_loop),
            "mpc": {"solve_time_median_s": float(np.nanmedian(total)),
                    "solve_time_p99_s": float(np.nanpercentile(total, 99)),
                    "ticks": len(ticks),
                    "failures": sum(1 for tk in ticks if tk.mode is not TickMode.MPC)},
        }


def run_paper_experiments(robot: Robot, seeds=(0, 1, 2), names=None, progress: bool = False,
                          settings: MpcSettings | None = None,
                          preset: str = "realistic") -> list[ExperimentResult]:
    """Every scenario open and closed loop on the plants of ``seeds`` (``preset``: the
    plants'; ``paper`` draws the manufacturing tolerances of a robot like the paper's)."""
    planner = Planner(robot)
    mpc = Mpc(robot, settings)
    names = list(names or SCENARIOS)
    jobs = [(name, seed) for name in names for seed in seeds]
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(jobs), desc="paper experiments", unit="run")
    results = []
    for name in names:
        request = parse_request(SCENARIOS[name])
        traj = planner.plan(request)
        opened, closed = [], []
        for seed in seeds:
            opened.append(run_open_loop(robot, request, seed=seed, trajectory=traj, name=name,
                                        preset=preset))
            closed.append(run_closed_loop(robot, request, seed=seed, planner=planner, mpc=mpc,
                                          trajectory=traj, name=name, preset=preset))
            if bar is not None:
                bar.update(1)
        results.append(ExperimentResult(name, opened, closed))
    if bar is not None:
        bar.close()
    return results


def markdown_table(summaries: list[dict]) -> str:
    """The summaries as the Markdown table of docs/experiments.md."""
    head = ("| scenario | open loop: max heading error [deg] | RMS position error [cm] | "
            "final [cm] | closed loop: max heading error [deg] | RMS position error [cm] | "
            "final [cm] | MPC tick median / p99 [ms] | ticks | failures |")
    lines = [head, "|" + " --- |" * 10]
    for s in summaries:
        o, c, m = s["open_loop"], s["closed_loop"], s["mpc"]
        lines.append(
            f"| {s['name']} | {o['max_heading_error_deg']:.2f} | "
            f"{100 * o['rms_position_error_m']:.2f} | {100 * o['final_position_error_m']:.2f} | "
            f"{c['max_heading_error_deg']:.3f} | {100 * c['rms_position_error_m']:.3f} | "
            f"{100 * c['final_position_error_m']:.3f} | "
            f"{1e3 * m['solve_time_median_s']:.3f} / {1e3 * m['solve_time_p99_s']:.3f} | "
            f"{m['ticks']} | {m['failures']} |")
    return "\n".join(lines)


# ----------------------------------------------------------------------------- figures


def _band(ax, runs: list[RunResult], color: str, label: str | None) -> None:
    """Mean path over the runs with its pointwise 95 % band across them (t distribution),
    drawn across the path."""
    from scipy import stats

    paths = np.array([r.pose[:, :2] for r in runs])  # (seeds, m, 2)
    mean = paths.mean(axis=0)
    k = len(runs)
    tangent = np.gradient(mean, axis=0)
    norm = np.linalg.norm(tangent, axis=1, keepdims=True)
    normal = np.column_stack([-tangent[:, 1], tangent[:, 0]]) / np.maximum(norm, 1e-12)
    across = np.einsum("smi,mi->sm", paths - mean, normal)
    half = stats.t.ppf(0.975, k - 1) * across.std(axis=0, ddof=1) / math.sqrt(k) if k > 1 \
        else np.zeros(len(mean))
    upper = mean + normal * half[:, None]
    lower = mean - normal * half[:, None]
    ax.fill(np.r_[upper[:, 0], lower[::-1, 0]], np.r_[upper[:, 1], lower[::-1, 1]],
            color=color, alpha=0.3, lw=0)
    ax.plot(mean[:, 0], mean[:, 1], color=color, lw=1.2, label=label)


def _theory(name: str, t: np.ndarray) -> np.ndarray:
    """The paper's theoretical trajectory (instant start), sampled at t."""
    request = parse_request(SCENARIOS[name])
    assert isinstance(request.task, (LineTask, CircleTask))  # the paper's manoeuvres
    return nominal_path(request.task, request.start_pose, t)


def plot_figures(results: list[ExperimentResult], robot: Robot, out: Path) -> list[Path]:
    """The paths and heading errors of each scenario as PNG files in ``out``; returns their
    paths."""
    from matplotlib.figure import Figure
    from matplotlib.patches import Circle

    out.mkdir(parents=True, exist_ok=True)
    by_name = {r.name: r for r in results}
    files = []
    lines = [r for r in results if r.name.startswith("line_")]
    groups = [("figure8_lines.png", "Lines at n pi/6, 0.5 m/s, 2 s (cf. Figure 8)", lines)]
    for name, fname, title in (
            ("circle_constant_orientation", "figure9_circle_constant_orientation.png",
             "Circle R = 0.65 m, constant orientation (cf. Figure 9)"),
            ("circle_with_rotation", "figure10_circle_with_rotation.png",
             "Circle R = 0.65 m, V = 1 m/s, with rotation (cf. Figure 10)")):
        if name in by_name:
            groups.append((fname, title, [by_name[name]]))
    for fname, title, group in groups:
        if not group:
            continue
        fig = Figure(figsize=(7.5, 7), layout="constrained")
        ax = fig.add_subplot()
        for i, res in enumerate(group):
            t = res.closed_loop[0].t
            th = _theory(res.name, np.r_[0.0, t])
            _band(ax, res.open_loop, "C3", "open loop (eq. 6), mean and 95 % band"
                  if i == 0 else None)
            _band(ax, res.closed_loop, "C0", "closed loop (MPC), mean and 95 % band"
                  if i == 0 else None)
            # on top, dashed: where the closed loop lies on it, it still shows
            ax.plot(th[:, 0], th[:, 1], color="k", ls=(0, (4, 3)), lw=0.9, zorder=6,
                    label="theoretical" if i == 0 else None)
        ax.add_patch(Circle((0, 0), robot.body.footprint_radius, fill=False, color="0.5",
                            label="the robot's footprint at the start"))
        ax.set_aspect("equal")
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        ax.set_title(title)
        ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.08), ncol=2, fontsize=8,
                  frameon=False)
        path = out / fname
        fig.savefig(path, dpi=120)
        files.append(path)
    return files
