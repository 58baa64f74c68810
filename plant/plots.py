"""Plots of the plant and its tuning. Uses matplotlib's object API: no backend is chosen."""

from __future__ import annotations

import numpy as np
from matplotlib.figure import Figure

from omniwheel.plant.robot import Robot

__all__ = ["plot_step_responses"]


def plot_step_responses(robot: Robot, preset: str, path, seed: int = 0) -> None:
    """The analogue of the paper's Figure 7: the 170 r/min step for its three gain sets."""
    from omniwheel.plant.tuning import DURATION, LOG_RATE, PAPER_FIGURE_7, SETPOINT_RPM
    from omniwheel.plant.wheel_air import WheelRig, settling, step_response

    rig = WheelRig.from_robot(robot, preset)
    kp, ki, kd = (np.array(g) for g in zip(*PAPER_FIGURE_7))
    log = step_response(rig, kp, ki, kd, SETPOINT_RPM, DURATION, LOG_RATE, seed, keep_trace=True)
    t_set, sigma = settling(log.t, log.speed_rpm, SETPOINT_RPM)
    fig = Figure(figsize=(8, 4.5), layout="constrained")
    ax = fig.add_subplot()
    assert log.tick_speed_rpm is not None  # keep_trace
    tick_t = (np.arange(log.tick_speed_rpm.shape[1]) + 1) * rig.period
    band = 0.02 * SETPOINT_RPM
    ax.axhspan(SETPOINT_RPM - band, SETPOINT_RPM + band, color="0.9", label="2 % band")
    for i, style in enumerate(("--", "-", ":")):
        label = (f"Kp {kp[i]:.1f}, Ki {ki[i]:.2f}, Kd {kd[i]:.1f}: "
                 f"t_set {t_set[i]:.1f} s, sigma {sigma[i]:.2f} r/min")
        line, = ax.plot(tick_t, log.tick_speed_rpm[i], style, lw=1, label=label)
        ax.plot(log.t, log.speed_rpm[i], "o", ms=3, color=line.get_color())
    ax.set_xlabel("t [s]")
    ax.set_ylabel("wheel speed [r/min]")
    ax.set_title(f"Step to {SETPOINT_RPM:.0f} r/min, wheel in the air ({preset} rig); "
                 "dots: 10 Hz log")
    ax.set_ylim(0, SETPOINT_RPM * 1.15)
    ax.legend(loc="lower right", fontsize=8)
    fig.savefig(path, dpi=120)
