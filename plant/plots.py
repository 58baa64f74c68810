"""Plots of the plant and its tuning. Uses matplotlib's object API: no backend is chosen."""

from __future__ import annotations

import numpy as np
from matplotlib.figure import Figure
from omniwheel.plant.robot import Robot

__all__ = ["plot_identification", "plot_step_responses"]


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


def plot_identification(fit, path) -> None:
    """Measured against predicted after the fit: the body velocities against the fitted
    model run free over half-second windows (from the measured velocity, driven by the
    measured currents), one wheel's speed against eq. 3, and the estimates with their 95 %
    intervals as a change from the robot file."""
    fig = Figure(figsize=(12, 8), layout="constrained")
    grid = fig.add_gridspec(3, 2, width_ratios=(1.6, 1))
    t = fit.t - fit.t[0]
    labels = ("v1 [m/s]", "v2 [m/s]", "omega [rad/s]")
    for row in range(3):
        ax = fig.add_subplot(grid[row, 0])
        ax.plot(t, fit.measured_velocity[:, row], lw=1.2, label="measured")
        ax.plot(t, fit.predicted_velocity[:, row], "--", lw=0.8,
                label="the fit's model, run free for 0.5 s from each window's start")
        ax.set_ylabel(labels[row])
        if row == 0:
            ax.legend(fontsize=8, loc="lower right", bbox_to_anchor=(1.0, 1.0), ncol=2,
                      frameon=False)
    v1, v2, om = fit.residual_rms["dynamic"]
    fig.suptitle(f"{fit.samples} states over {fit.duration:.1f} s; velocity residual RMS "
                 f"{v1:.1e} m/s, {v2:.1e} m/s, {om:.1e} rad/s", fontsize=10)
    ax.set_xlabel("t [s]")
    est = fig.add_subplot(grid[:2, 1])
    names = list(fit.estimates)
    change = np.array([100 * fit.estimates[k].relative_change for k in names])
    err = np.array([100 * fit.estimates[k].ci95 / fit.estimates[k].nominal for k in names])
    y = np.arange(len(names))
    est.errorbar(change, y, xerr=err, fmt="o", ms=4, capsize=2)
    est.axvline(0, color="0.6", lw=0.8)
    est.set_yticks(y, names, fontsize=7)
    est.invert_yaxis()
    est.set_xlabel("change from the robot file [%] (95 % interval)")
    wheel = fig.add_subplot(grid[2, 1])
    k = slice(0, min(len(fit.measured_wheel_speed), 1500))  # the first 15 s at 100 Hz
    wheel.plot(t[k], fit.measured_wheel_speed[k, 0], lw=0.6, label="measured (wheel 1)")
    wheel.plot(t[k], fit.predicted_wheel_speed[k, 0], lw=1.0,
               label="eq. 3 of the measured velocity, fitted radii")
    wheel.set_xlabel("t [s]")
    wheel.set_ylabel("wheel speed [rad/s]")
    wheel.legend(fontsize=7, loc="lower left", bbox_to_anchor=(0.0, 1.0), frameon=False,
                 title="wheel speed residual RMS "
                       + ", ".join(f"{v:.3f}" for v in fit.residual_rms["kinematic"])
                       + " rad/s", title_fontsize=7)
    fig.savefig(path, dpi=110)
