"""The robot summary the command line prints (``omniwheel robot show``), built here so that
tests and scripts get the same: a JSON-ready dict with a text rendering beside it. (The PID
tuning report of ``omniwheel tune pid`` is :func:`omniwheel.plant.tuning.tuning_report`.)"""

from __future__ import annotations

from omniwheel.plant.model import model_for
from omniwheel.plant.robot import Robot

__all__ = ["robot_summary", "robot_summary_text"]


def robot_summary(robot: Robot, plan_limits: dict | None = None) -> dict:
    """The robot's description and what follows from it (``omniwheel robot show --json``):
    eq. 6's kinematic matrix, eq. 5's mass matrix, limits, motor and PID. Keys: docs/cli.md.

    plan_limits : what the planner's plans keep of the limits, ``{"wheel_speed": rad/s,
        "speed_fraction": 1, "supply_fraction": 1}`` (the planner's tracking reserve: the
        caller knows the planner; this layer does not), or None."""
    model = model_for(robot)
    m = robot.motor
    extra = {} if plan_limits is None else {"plan_limits": dict(plan_limits)}
    return {
        **extra,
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
                "stall_torque": float(robot.stall_wheel_torques[i]),
                "friction_coulomb": float(robot.wheel_friction[0][i]),
                "friction_viscous": float(robot.wheel_friction[1][i]),
                "drive": w.drive.given(),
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
    plan = s.get("plan_limits")
    if plan:
        lines.append(f"plans keep {plan['speed_fraction']:.0%} of the wheel speed limit "
                     f"({plan['wheel_speed']:g} rad/s) and {plan['supply_fraction']:.0%} of "
                     "the supply voltage for their torque envelope: the rest is the MPC's "
                     "tracking reserve (docs/planner.md)")
    for w in s["wheel"]:
        if w["drive"]:
            own = ", ".join(f"{k} {v:.6g}" for k, v in w["drive"].items())
            lines.append(f"  {w['name']}'s own drive: {own} (stall {w['stall_torque']:.4f} N m)")
    m = s["motor"]
    lines.append(f"motor: {m['supply_voltage']} V, R {m['resistance']} Ohm, L {m['inductance']} H "
                 f"(L/R {m['electrical_time_constant'] * 1e3:.2f} ms), C_m {m['torque_constant']}, "
                 f"gear {m['gear_ratio']}:1 at {m['gear_efficiency']}")
    p = s["pid"]
    lines.append(f"pid: Kp {p['kp']}, Ki {p['ki']}, Kd {p['kd']} per sample at {p['rate']} Hz, "
                 f"PWM +-{p['pwm_max']}, delay {p['delay_ticks']} tick")
    return "\n".join(lines)
