"""The paper's PID tuning: Ziegler-Nichols on the wheel-in-air model, then the fine-tuning grid.

Ziegler-Nichols as the paper states it: with Ki = Kd = 0 raise Kp to the ultimate gain K at
which the loop oscillates undamped with period T, then

* the paper's formulas:  Kp = 0.6 K, Ki = 0.83 T / K, Kd = 0.075 K T
* classic ZN:            Kp = 0.6 K, Ki = 1.2 K / T,  Kd = 0.075 K T

with T in samples, since the gains are per sample. K is found exactly from the eigenvalues of
the sampled closed loop (the ideal rig is linear) and confirmed by simulation: just below K the
oscillation decays, just above it grows, and its period is measured from the simulated trace.

The fine-tuning experiment is the paper's: a step of one wheel to 170 r/min for 3 s, logged
at 10 Hz, settling time t_set and RMS deviation sigma after t_set, over the full grid
Kp = 14.2..18.2 (0.1), Ki = 0.10..0.40 (0.01), Kd = 17.5..21.5 (0.1): 52,111 runs.
The best run minimises t_set, ties (t_set is quantised by the 10 Hz log) broken by sigma.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
from omniwheel.plant.pid import RPM_PER_RAD_S
from omniwheel.plant.robot import Robot
from omniwheel.plant.wheel_air import WheelRig, settling, step_response

__all__ = [
    "tuning_report",
    "tuning_report_text",
    "PAPER_CHOICE",
    "PAPER_FIGURE_7",
    "PAPER_GRID",
    "GridResult",
    "ZieglerNichols",
    "grid_search",
    "ultimate_gain",
    "ziegler_nichols",
]

#: The gains the paper chose after its grid: (Kp, Ki, Kd).
PAPER_CHOICE = (17.1, 0.160, 19.3)
#: The three gain sets of the paper's Figure 7 (dashed, solid, dotted).
PAPER_FIGURE_7 = ((14.2, 0.1, 17.5), (17.1, 0.16, 19.3), (18.2, 0.4, 21.5))
#: The paper's grid: (start, stop, count) for Kp, Ki, Kd.
PAPER_GRID = ((14.2, 18.2, 41), (0.10, 0.40, 31), (17.5, 21.5, 41))

SETPOINT_RPM = 170.0
DURATION = 3.0
LOG_RATE = 10.0


def _closed_loop(rig: WheelRig, kp: float) -> np.ndarray:
    """Sampled closed loop under P control, state (I, psi_dot, delta psi, pending duty).

    ``delta psi`` (the angle advance over the last tick) replaces the angle, whose pure
    integration is not seen by the speed measurement.
    """
    Ad, Bd = rig.without_imperfections().discretisation()
    gain = kp * RPM_PER_RAD_S / (rig.period * rig.pwm_max)  # duty per rad of angle advance
    A = np.zeros((4, 4))
    A[:2, :2] = Ad[:2, :2]
    A[2, :2] = Ad[2, :2]
    b = Bd[:3, 0]
    if rig.delay_ticks:
        A[:3, 3] = b
        A[3, 2] = -gain
        return A
    A[:3, 2] -= gain * b
    return A[:3, :3]


def ultimate_gain(rig: WheelRig, tol: float = 1e-10) -> tuple[float, float]:
    """Ultimate gain K [PWM counts per r/min] and period T [samples] of the P-controlled wheel."""
    def radius(kp):
        return np.max(np.abs(np.linalg.eigvals(_closed_loop(rig, kp))))

    lo, hi = 0.0, 1.0
    while radius(hi) < 1.0:
        lo, hi = hi, hi * 2.0
        if hi > 1e9:
            raise RuntimeError("no ultimate gain: the P loop is stable for every gain")
    while hi - lo > tol * hi:
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if radius(mid) < 1.0 else (lo, mid)
    eig = np.linalg.eigvals(_closed_loop(rig, hi))
    critical = eig[np.argmax(np.abs(eig))]
    angle = abs(np.angle(critical))
    return hi, (2.0 * np.pi / angle if angle > 0 else np.inf)


@dataclass(frozen=True)
class ZieglerNichols:
    """The closed-loop Ziegler-Nichols experiment's result: the ultimate gain and period, and
    the gains they give."""

    ultimate_gain: float  # K [counts per r/min]
    period_samples: float  # T [samples]
    period_s: float  # T [s]
    simulated_period_s: float  # from the simulated oscillation at K
    decay_below: float  # peak-amplitude ratio (last/first) at 0.95 K: < 1
    growth_above: float  # the same at 1.05 K: > 1
    paper: tuple[float, float, float]  # (Kp, Ki, Kd) by the paper's formulas
    classic: tuple[float, float, float]  # (Kp, Ki, Kd) by classic ZN


def _oscillation(rig: WheelRig, kp: float, duration: float = 2.0):
    """Per-tick speed of a tiny P-controlled step: the ideal rig is linear, so the step is
    scaled down until no variable reaches its limit, as the ZN procedure requires."""
    log = step_response(rig.without_imperfections(), kp, 0.0, 0.0, setpoint_rpm=0.01,
                        duration=duration, keep_trace=True)
    assert log.duty is not None and log.tick_speed_rpm is not None  # keep_trace
    if np.max(np.abs(log.duty)) >= 1.0:
        raise RuntimeError("the ZN test step saturated the PWM; use a smaller step")
    return log.tick_speed_rpm[0]


def _amplitude_ratio(trace: np.ndarray) -> float:
    half = trace.size // 2
    first = np.ptp(trace[half // 2: half])
    last = np.ptp(trace[-half // 2:])
    return float(last / first)


def _period(trace: np.ndarray, period: float) -> float:
    x = trace[trace.size // 4:] - np.mean(trace[trace.size // 4:])
    ups = np.flatnonzero((x[:-1] < 0) & (x[1:] >= 0))
    # linear interpolation of the upward zero crossings
    frac = -x[ups] / (x[ups + 1] - x[ups])
    crossings = (ups + frac) * period
    return float(np.mean(np.diff(crossings)))


def ziegler_nichols(rig: WheelRig) -> ZieglerNichols:
    """Ziegler-Nichols on the (ideal) wheel-in-air model, both formula sets."""
    K, T = ultimate_gain(rig)
    return ZieglerNichols(
        ultimate_gain=K,
        period_samples=T,
        period_s=T * rig.period,
        simulated_period_s=_period(_oscillation(rig, K), rig.period),
        decay_below=_amplitude_ratio(_oscillation(rig, 0.95 * K)),
        growth_above=_amplitude_ratio(_oscillation(rig, 1.05 * K)),
        paper=(0.6 * K, 0.83 * T / K, 0.075 * K * T),
        classic=(0.6 * K, 1.2 * K / T, 0.075 * K * T),
    )


@dataclass(frozen=True)
class GridResult:
    """The fine-tuning grid. Arrays have shape (runs,); t_set [s] (inf: never settled),
    sigma [r/min] (nan: never settled)."""

    kp: np.ndarray
    ki: np.ndarray
    kd: np.ndarray
    t_set: np.ndarray
    sigma: np.ndarray
    elapsed_s: float

    @property
    def runs(self) -> int:
        """The number of gain sets tried."""
        return self.kp.size

    def best_index(self) -> int:
        """Minimal t_set, ties broken by minimal sigma."""
        order = np.lexsort((np.nan_to_num(self.sigma, nan=np.inf), self.t_set))
        return int(order[0])

    def index_of(self, kp: float, ki: float, kd: float) -> int:
        """The index of the gain set ``(kp, ki, kd)``; ValueError if it was not tried."""
        hit = np.flatnonzero(
            np.isclose(self.kp, kp) & np.isclose(self.ki, ki) & np.isclose(self.kd, kd)
        )
        if hit.size == 0:
            raise KeyError(f"({kp}, {ki}, {kd}) is not on the grid")
        return int(hit[0])

    def entry(self, i: int) -> dict:
        """Gain set ``i`` and its step-response measures, as a dict."""
        t_set = float(self.t_set[i])
        sigma = float(self.sigma[i])
        return {
            "kp": round(float(self.kp[i]), 6),
            "ki": round(float(self.ki[i]), 6),
            "kd": round(float(self.kd[i]), 6),
            "t_set_s": t_set if np.isfinite(t_set) else None,
            "sigma_rpm": sigma if np.isfinite(sigma) else None,
        }


def paper_grid() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The flattened 41 x 31 x 41 grid (Kp, Ki, Kd), each of shape (52111,)."""
    axes = [np.round(np.linspace(a, b, n), 6) for a, b, n in PAPER_GRID]
    kp, ki, kd = np.meshgrid(*axes, indexing="ij")
    return kp.ravel(), ki.ravel(), kd.ravel()


def grid_search(rig: WheelRig, kp=None, ki=None, kd=None, seed: int = 0,
                chunk: int = 8192, progress: bool = False) -> GridResult:
    """Run the fine-tuning experiment over a grid (default: the paper's 52,111 runs).

    Parameters
    ----------
    rig : the wheel rig (the realistic one reproduces the paper's physical experiment)
    kp, ki, kd : flat arrays of equal length; default :func:`paper_grid`
    seed : measurement noise seed, shared by all runs
    chunk : runs simulated together
    progress : show a progress bar (tqdm) on stderr
    """
    if kp is None:
        kp, ki, kd = paper_grid()
    kp, ki, kd = (np.asarray(a, float) for a in (kp, ki, kd))
    t_set = np.empty(kp.size)
    sigma = np.empty(kp.size)
    starts = range(0, kp.size, chunk)
    if progress:
        from tqdm import tqdm

        starts = tqdm(starts, desc="PID grid", unit="chunk", total=len(starts))
    t0 = time.perf_counter()
    for s in starts:
        sl = slice(s, s + chunk)
        log = step_response(rig, kp[sl], ki[sl], kd[sl], SETPOINT_RPM, DURATION, LOG_RATE, seed)
        t_set[sl], sigma[sl] = settling(log.t, log.speed_rpm, SETPOINT_RPM)
    return GridResult(kp, ki, kd, t_set, sigma, time.perf_counter() - t0)


# ----------------------------------------------------------------------------- report


def tuning_report(robot: Robot, preset: str = "realistic", seed: int = 0,
                  progress: bool = True) -> dict:
    """The paper's PID tuning redone on ``robot`` (``omniwheel tune pid --json``): Ziegler-Nichols
    on the ideal wheel-in-air rig, then the 52,111-run grid on the ``preset`` rig. Keys:
    docs/cli.md."""
    zn = ziegler_nichols(WheelRig.from_robot(robot, "ideal"))
    grid = grid_search(WheelRig.from_robot(robot, preset), seed=seed, progress=progress)
    figure = [grid.entry(grid.index_of(*gains)) for gains in PAPER_FIGURE_7]
    gains3 = ("kp", "ki", "kd")
    return {
        "ziegler_nichols": {
            "rig": "ideal",
            "ultimate_gain": zn.ultimate_gain,
            "period_s": zn.period_s,
            "period_samples": zn.period_samples,
            "simulated_period_s": zn.simulated_period_s,
            "amplitude_ratio_below": zn.decay_below,
            "amplitude_ratio_above": zn.growth_above,
            "paper": dict(zip(gains3, zn.paper)),
            "classic": dict(zip(gains3, zn.classic)),
        },
        "grid": {
            "rig": preset,
            "seed": seed,
            "runs": grid.runs,
            "settled_runs": int(sum(1 for t in grid.t_set if math.isfinite(t))),
            "criterion": "min t_set (2 % band, 10 Hz log), ties by min sigma",
            "best": grid.entry(grid.best_index()),
            "paper_choice": grid.entry(grid.index_of(*PAPER_CHOICE)),
            "figure_7": figure,
            "elapsed_s": grid.elapsed_s,
        },
    }


def _entry_text(e: dict) -> str:
    t = "never" if e["t_set_s"] is None else f"{e['t_set_s']:.1f} s"
    s = "-" if e["sigma_rpm"] is None else f"{e['sigma_rpm']:.3f} r/min"
    return f"Kp {e['kp']:.1f}  Ki {e['ki']:.2f}  Kd {e['kd']:.1f}:  t_set {t}, sigma {s}"


def tuning_report_text(d: dict) -> str:
    """:func:`tuning_report` for a reader (``omniwheel tune pid``)."""
    z, g = d["ziegler_nichols"], d["grid"]
    lines = [
        "Ziegler-Nichols on the ideal wheel-in-air model:",
        f"  ultimate gain K = {z['ultimate_gain']:.3f} counts per r/min, "
        f"period T = {z['period_s'] * 1e3:.2f} ms ({z['period_samples']:.2f} samples)",
        "  paper's formulas: Kp {kp:.3f}  Ki {ki:.4f}  Kd {kd:.3f}".format(**z["paper"]),
        "  classic ZN:       Kp {kp:.3f}  Ki {ki:.4f}  Kd {kd:.3f}".format(**z["classic"]),
        "  (the paper got    Kp 16.2    Ki 0.307   Kd 19.5)",
        f"Fine-tuning grid on the {g['rig']} rig: {g['runs']} runs of a 3 s step to 170 r/min "
        f"in {g['elapsed_s']:.2f} s ({g['settled_runs']} settled)",
        f"  best:          {_entry_text(g['best'])}",
        f"  paper's choice {_entry_text(g['paper_choice'])}",
        "  paper's Figure 7 gain sets:",
    ]
    lines += [f"    {_entry_text(e)}" for e in g["figure_7"]]
    return "\n".join(lines)
