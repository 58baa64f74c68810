"""The documents the command line prints about a robot, built here so that tests and scripts
get the same: the robot summary (``omniwheel robot show``) and the PID tuning report
(``omniwheel tune pid``). Each is a JSON-ready dict with a text rendering beside it."""

from __future__ import annotations

import math

from omniwheel.plant.model import model_for
from omniwheel.plant.robot import Robot
from omniwheel.plant.tuning import PAPER_CHOICE, PAPER_FIGURE_7, grid_search, ziegler_nichols
from omniwheel.plant.wheel_air import WheelRig

__all__ = ["robot_summary", "robot_summary_text", "tuning_report", "tuning_report_text"]


def robot_summary(robot: Robot) -> dict:
    """The robot's description and what follows from it (``omniwheel robot show --json``):
    eq. 6's kinematic matrix, eq. 5's mass matrix, limits, motor and PID. Keys: docs/cli.md."""
    model = model_for(robot)
    m = robot.motor
    return {
        "name": robot.name,
        "wheels": robot.n_wheels,
        "kinematic_matrix": robot.kinematic_matrix.tolist(),
        "wheel_speed_limit": robot.limits.wheel_speed,
        "wheel_torque_limit": robot.wheel_torque_limit,
        "no_load_wheel_speed": robot.no_load_wheel_speed,
        "stall_wheel_torque": robot.stall_wheel_torque,
        "body_speed_limit": robot.limits.body_speed,
        "body_acceleration_limit": robot.limits.body_acceleration,
        "mass": robot.total_mass,
        "mass_matrix": model.mass_matrix.tolist(),
        "center_of_mass": model.com.tolist(),
        "footprint_radius": robot.body.footprint_radius,
        "wheel": [
            {
                "name": w.name,
                "position": list(w.position),
                "axis": list(w.axis),
                "roller": list(w.roller),
                "radius": w.radius,
                "s": w.s,
                "inertia": float(robot.wheel_inertias[i]),
            }
            for i, w in enumerate(robot.wheels)
        ],
        "motor": {
            "supply_voltage": m.supply_voltage,
            "resistance": m.resistance,
            "inductance": m.inductance,
            "electrical_time_constant": m.inductance / m.resistance,
            "torque_constant": m.torque_constant,
            "back_emf_constant": m.back_emf_constant,
            "rotor_inertia": m.rotor_inertia,
            "gear_ratio": m.gear_ratio,
            "gear_efficiency": m.gear_efficiency,
        },
        "pid": {
            "kp": robot.pid.kp, "ki": robot.pid.ki, "kd": robot.pid.kd,
            "rate": robot.pid.rate, "pwm_max": robot.pid.pwm_max,
            "delay_ticks": robot.pid.delay_ticks,
        },
    }


def robot_summary_text(s: dict) -> str:
    """:func:`robot_summary` for a reader (``omniwheel robot show``)."""
    lines = [f"robot {s['name']}: {s['wheels']} wheels, mass {s['mass']:.3f} kg, "
             f"footprint radius {s['footprint_radius']} m"]
    lines.append("kinematic matrix (wheel rad/s per v1 [m/s], v2 [m/s], omega [rad/s]):")
    for w, row in zip(s["wheel"], s["kinematic_matrix"]):
        lines.append(f"  {w['name']:>14}: " + "  ".join(f"{c:+9.3f}" for c in row))
    lines.append("mass matrix (eq. 5, xi = v1, v2, omega):")
    for row in s["mass_matrix"]:
        lines.append("  " + "  ".join(f"{c:10.4f}" for c in row))
    lines.append(f"wheel speed limit   {s['wheel_speed_limit']:.3f} rad/s "
                 f"(no-load {s['no_load_wheel_speed']:.3f} rad/s)")
    lines.append(f"wheel torque limit  {s['wheel_torque_limit']:.4f} N m "
                 f"(stall {s['stall_wheel_torque']:.4f} N m)")
    m = s["motor"]
    lines.append(f"motor: {m['supply_voltage']} V, R {m['resistance']} Ohm, L {m['inductance']} H "
                 f"(L/R {m['electrical_time_constant'] * 1e3:.2f} ms), C_m {m['torque_constant']}, "
                 f"gear {m['gear_ratio']}:1 at {m['gear_efficiency']}")
    p = s["pid"]
    lines.append(f"pid: Kp {p['kp']}, Ki {p['ki']}, Kd {p['kd']} per sample at {p['rate']} Hz, "
                 f"PWM +-{p['pwm_max']}, delay {p['delay_ticks']} tick")
    return "\n".join(lines)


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
