"""The ``omniwheel`` command line.

Every subcommand takes ``--json`` for machine-readable output with documented, stable keys
(docs/cli.md). A bad robot file or argument prints one line naming what is wrong and exits
with status 2; no traceback. Heavy imports happen inside the subcommands, so ``--help`` is fast.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from typing import NoReturn, Sequence

__all__ = ["main"]

EXIT_USAGE = 2


class UsageError(Exception):
    """A user error: printed as one line, exit status 2."""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:  # one line, no usage dump
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message}\n")


def _emit(obj, as_json: bool, text: str) -> None:
    if as_json:
        json.dump(obj, sys.stdout, indent=2, allow_nan=False)
        sys.stdout.write("\n")
    else:
        sys.stdout.write(text.rstrip("\n") + "\n")


def _load_robot(path):
    from omniwheel.plant.robot import load_robot

    return load_robot(path)


# ----------------------------------------------------------------------------- robot show


def robot_summary(robot) -> dict:
    """The ``omniwheel robot show --json`` document."""
    from omniwheel.plant.model import model_for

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


def _robot_show_text(s: dict) -> str:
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


def cmd_robot_show(args) -> int:
    robot = _load_robot(args.robot)
    summary = robot_summary(robot)
    _emit(summary, args.json, _robot_show_text(summary))
    return 0


# ----------------------------------------------------------------------------- tune pid


def tune_pid(robot, preset: str = "realistic", seed: int = 0, progress: bool = True) -> dict:
    """The ``omniwheel tune pid --json`` document."""
    from omniwheel.plant.tuning import (PAPER_CHOICE, PAPER_FIGURE_7, grid_search, ziegler_nichols)
    from omniwheel.plant.wheel_air import WheelRig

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


def _fmt_entry(e: dict) -> str:
    t = "never" if e["t_set_s"] is None else f"{e['t_set_s']:.1f} s"
    s = "-" if e["sigma_rpm"] is None else f"{e['sigma_rpm']:.3f} r/min"
    return f"Kp {e['kp']:.1f}  Ki {e['ki']:.2f}  Kd {e['kd']:.1f}:  t_set {t}, sigma {s}"


def _tune_text(d: dict) -> str:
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
        f"  best:          {_fmt_entry(g['best'])}",
        f"  paper's choice {_fmt_entry(g['paper_choice'])}",
        "  paper's Figure 7 gain sets:",
    ]
    lines += [f"    {_fmt_entry(e)}" for e in g["figure_7"]]
    return "\n".join(lines)


def cmd_tune_pid(args) -> int:
    robot = _load_robot(args.robot)
    result = tune_pid(robot, args.preset, args.seed, progress=not args.no_progress)
    if args.plot:
        from omniwheel.plant.plots import plot_step_responses

        plot_step_responses(robot, args.preset, args.plot, seed=args.seed)
    _emit(result, args.json, _tune_text(result))
    return 0


# ----------------------------------------------------------------------------- plan


def read_request_argument(text: str):
    """REQUEST as given on the command line: ``-`` (stdin), inline JSON, or a file path."""
    if text == "-":
        return sys.stdin.read()
    if text.lstrip().startswith("{"):
        return text
    try:
        with open(text, encoding="utf-8") as f:
            return f.read()
    except OSError as exc:
        raise UsageError(f"cannot read request file {text!r}: {exc.strerror}") from None


def _plan_text(traj, request, robot, limits) -> str:
    import numpy as np

    lines = [f"{traj.status}: {request.task.type} task, duration {traj.duration:.3f} s, "
             f"{len(traj.t)} samples at dt = {request.dt:g} s"]
    lines += [f"  note: {n}" for n in traj.notes]
    if traj.solver is not None:
        s = traj.solver
        lines.append(f"  solver: {s.name} ({s.transcription}, {s.intervals} intervals), "
                     f"{s.iterations} iterations, solve {s.solve_time * 1e3:.1f} ms, "
                     f"build {s.build_time * 1e3:.0f} ms, total {s.wall_time * 1e3:.0f} ms")
    env = np.abs(traj.wheel_torque + limits.envelope_slope * traj.wheel_speed)
    lines.append(f"  peak wheel speed {np.abs(traj.wheel_speed).max():.3f} rad/s "
                 f"(limit {limits.wheel_speed:g}), peak torque {np.abs(traj.wheel_torque).max():.4f}"
                 f" N m (limit {limits.wheel_torque:.4g}), envelope use "
                 f"{env.max() / limits.envelope_torque:.1%}")
    x, y, phi = traj.pose[-1]
    lines.append(f"  end pose ({x:.4f} m, {y:.4f} m, {phi:.4f} rad)")
    timing = traj.extra.get("timing")
    if timing:
        stop = "ends moving" if timing["stop"] is None else f"stop {timing['stop']:.3f} s"
        lines.append(f"  start from rest {timing['start']:.3f} s to {timing['speed']:g} m/s, "
                     f"{stop}; nominal duration {timing['nominal_duration']:.3f} s")
    reach = robot.body.footprint_radius
    for i, o in enumerate(request.obstacles):
        gap = np.min(np.hypot(traj.pose[:, 0] - o.center[0], traj.pose[:, 1] - o.center[1]))
        lines.append(f"  obstacle {i}: closest footprint gap {gap - o.radius - reach:.4f} m")
    return "\n".join(lines)


def cmd_plan(args) -> int:
    from omniwheel.planner import Planner, PlanError, parse_request

    robot = _load_robot(args.robot)
    try:
        request = parse_request(read_request_argument(args.request))
        planner = Planner(robot)
        traj = planner.plan(request)
    except PlanError as err:
        doc = json.dumps(err.to_json())
        if args.json:
            print(doc)
        else:
            print(f"omniwheel: error: {doc}", file=sys.stderr)
        return EXIT_USAGE
    if args.plot:
        from omniwheel.planner.plots import plot_trajectory

        plot_trajectory(robot, traj, args.plot, request,
                        planner.limits(request))
    if args.json:
        json.dump(traj.to_json(), sys.stdout, allow_nan=False)
        sys.stdout.write("\n")
    else:
        print(_plan_text(traj, request, robot, planner.limits(request)))
    return 0


# ----------------------------------------------------------------------------- experiments


def cmd_experiments_paper(args) -> int:
    from pathlib import Path

    from omniwheel.mpc.experiments import markdown_table, plot_figures, run_paper_experiments

    robot = _load_robot(args.robot)
    seeds = tuple(range(args.seeds))
    results = run_paper_experiments(robot, seeds=seeds, progress=not args.no_progress)
    summaries = [r.summary() for r in results]
    table = markdown_table(summaries)
    out = Path(args.out)
    files = plot_figures(results, robot, out)
    (out / "paper_experiments.md").write_text(
        f"# The paper's experiments, {len(seeds)} seeds of the realistic plant\n\n"
        "Errors against the planned trajectory; worst over the seeds.\n\n" + table + "\n")
    (out / "paper_experiments.json").write_text(json.dumps(summaries, indent=2))
    if args.json:
        json.dump(summaries, sys.stdout, indent=2, allow_nan=False)
        sys.stdout.write("\n")
    else:
        print(table)
        print(f"\nwrote {', '.join(str(f) for f in files)}, {out / 'paper_experiments.md'}")
    return 0


def _integer_at_least(minimum: int, what: str):
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            value = None
        if value is None or value < minimum:
            raise argparse.ArgumentTypeError(f"must be a {what} integer, got {text!r}")
        return value
    return parse


_positive_int = _integer_at_least(1, "positive")
_seed = _integer_at_least(0, "non-negative")


# ----------------------------------------------------------------------------- services


def _robot_id(text: str) -> str:
    from omniwheel.bridge.net import Keys

    try:
        Keys(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return text


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}") from None
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
    return value


def _niceness(text: str):
    if text == "off":
        return None
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--nice takes an integer -20..19 or 'off', got "
                                         f"{text!r}") from None
    if not -20 <= value <= 19:
        raise argparse.ArgumentTypeError(f"--nice takes an integer -20..19 or 'off', got "
                                         f"{value}")
    return value


def _rate_factor(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a positive number, got {text!r}") from None
    if not (value > 0 and math.isfinite(value)):
        raise argparse.ArgumentTypeError(f"must be a positive number, got {text!r}")
    return value


def _zenoh_guard(fn):
    """Run a service; a bad endpoint or config file is a one-line error."""
    def run(args):
        try:
            return fn(args)
        except ValueError as exc:
            raise UsageError(str(exc)) from None
    return run


@_zenoh_guard
def cmd_router(args) -> int:
    from omniwheel.bridge.processes import run_router

    return run_router(args)


@_zenoh_guard
def cmd_plant(args) -> int:
    robot = _load_robot(args.robot)
    if args.serial:
        return _firmware(args, robot)
    from omniwheel.bridge.processes import run_plant

    return run_plant(args, robot)


def _firmware(args, robot) -> int:
    import serial

    from omniwheel.bridge.net import install_shutdown
    from omniwheel.bridge.processes import hardware_priority
    from omniwheel.bridge.serial_link import FirmwareEmulator

    hardware_priority(args.nice)

    try:
        port = serial.Serial(args.serial, baudrate=args.baud, timeout=0)
    except (serial.SerialException, OSError) as exc:
        raise UsageError(f"cannot open serial port {args.serial}: {exc}") from None
    stop = install_shutdown()
    emu = FirmwareEmulator(port, robot, args.preset, args.seed, args.rate_factor)
    print(f"omniwheel plant: firmware emulation on {args.serial}", flush=True)
    try:
        emu.run(stop)
    finally:
        port.close()
    return 0


@_zenoh_guard
def cmd_planner(args) -> int:
    from omniwheel.bridge.processes import run_planner

    return run_planner(args, _load_robot(args.robot))


@_zenoh_guard
def cmd_mpc(args) -> int:
    from omniwheel.bridge.processes import run_mpc

    return run_mpc(args, _load_robot(args.robot))


@_zenoh_guard
def cmd_robot_bridge(args) -> int:
    import serial

    from omniwheel.bridge.net import install_shutdown, open_session
    from omniwheel.bridge.processes import raise_priority
    from omniwheel.bridge.serial_link import RobotBridge

    raise_priority(args.nice)

    robot = _load_robot(args.robot)
    try:
        port = serial.Serial(args.port, baudrate=args.baud, timeout=0)
    except (serial.SerialException, OSError) as exc:
        raise UsageError(f"cannot open serial port {args.port}: {exc}") from None
    stop = install_shutdown()
    session = open_session(args)
    bridge = RobotBridge(session, port, robot, args.id, args.prefix,
                         external_pose=args.pose == "external")
    print(f"omniwheel robot-bridge {args.id} on {args.port}", flush=True)
    try:
        bridge.run(stop)
    finally:
        bridge.close()
        port.close()
        session.close()
    return 0


@_zenoh_guard
def cmd_up(args) -> int:
    from omniwheel.bridge.net import DEFAULT_ENDPOINT, install_shutdown
    from omniwheel.bridge.processes import Supervisor

    _load_robot(args.robot)  # a bad robot file is reported here, not by four children
    ids = args.id or ["r1"]
    if args.secure:
        from omniwheel.bridge.security import load_deployment

        dep = load_deployment(args.secure)
        missing = [rid for rid in ids if rid not in dep.ids]
        if missing:
            raise UsageError(f"--id {missing[0]}: the deployment {dep.root} has robots "
                             f"{', '.join(dep.ids)}; add it with `omniwheel secure init "
                             f"{dep.root} --id {missing[0]}`")
        endpoint = (args.listen or [dep.endpoint])[0]
        dep.router_config([endpoint])  # a wrong scheme or certificate: said here, once
    else:
        from omniwheel.bridge.net import check_exposure, zenoh_config

        endpoint = (args.listen or [DEFAULT_ENDPOINT])[0]
        check_exposure(zenoh_config(listen=[endpoint], mode="router"), args.insecure)
    if args.log_dir and not os.path.isdir(args.log_dir):
        raise UsageError(f"--log-dir {args.log_dir}: no such directory")
    stop = install_shutdown()
    sup = Supervisor(endpoint, ids=ids, robot_file=args.robot,
                     preset=args.preset, rate_factor=args.rate_factor, prefix=args.prefix,
                     log_dir=args.log_dir, secure=args.secure, insecure=args.insecure)
    try:
        sup.start()
    except RuntimeError as exc:
        raise UsageError(str(exc)) from None
    print(f"omniwheel up on {endpoint}" + (f", secured by {args.secure}" if args.secure else "")
          + f": {', '.join(sup.children)}; Ctrl-C stops", flush=True)
    try:
        while not stop.wait(0.2):
            for name, proc in sup.children.items():
                if proc.poll() is not None:
                    print(f"omniwheel up: {name} exited ({proc.returncode}); stopping",
                          file=sys.stderr)
                    stop.set()
    finally:
        sup.stop()
    return 0


@_zenoh_guard
def cmd_track(args) -> int:
    from omniwheel.planner import PlanError

    from omniwheel.bridge.client import track
    from omniwheel.bridge.net import Keys, open_session

    robot = _load_robot(args.robot)
    try:
        request = json.loads(read_request_argument(args.request))
    except json.JSONDecodeError as exc:
        err = {"error": {"code": "invalid_request", "message": f"malformed JSON: {exc}"}}
        print(f"omniwheel: error: {json.dumps(err)}", file=sys.stderr)
        return EXIT_USAGE
    try:
        session = open_session(args, mode="client")
    except ConnectionError as exc:
        print(f"omniwheel: error: {exc}", file=sys.stderr)
        return 1
    try:
        report = track(session, Keys(args.id, args.prefix), request, robot.n_wheels, robot=robot,
                       progress=not args.no_progress,
                       tolerances={"rms_position_error": args.rms_tolerance,
                                   "max_heading_error_deg": args.heading_tolerance_deg})
    except PlanError as err:
        print(f"omniwheel: error: {json.dumps(err.to_json())}", file=sys.stderr)
        return EXIT_USAGE
    finally:
        session.close()
    f = report.final
    doc = {"run": report.run, "state": f.get("state"), "reason": f.get("reason", ""),
           "duration": report.trajectory.duration,
           "rms_position_error": f.get("rms_position_error"),
           "max_heading_error": f.get("max_heading_error")}
    if args.plot:
        from omniwheel.bridge.demo import _plot

        _plot(robot, [("track", request, report)], args.plot)
    if args.json:
        print(json.dumps(doc))
    else:
        print(f"run {doc['run']}: {doc['state']}" + (f" ({doc['reason']})" if doc["reason"]
                                                      else "")
              + f", {doc['duration']:.2f} s, RMS position error "
                f"{1e3 * (doc['rms_position_error'] or 0):.2f} mm, max heading error "
                f"{math.degrees(doc['max_heading_error'] or 0):.3f} deg")
    return 0 if report.ok else 1


def cmd_demo(args) -> int:
    from omniwheel.bridge.demo import run_demo

    import contextlib

    robot = _load_robot(args.robot)
    human = contextlib.redirect_stdout(sys.stderr) if args.json else contextlib.nullcontext()
    with human:  # with --json, stdout carries the JSON alone
        try:
            results = run_demo(robot, out=args.out, progress=not args.no_progress,
                               robot_file=args.robot, secure=args.secure)
        except ValueError as exc:  # a deployment that cannot be used
            raise UsageError(str(exc)) from None
    if args.json:
        print(json.dumps(results))
    return 0 if all(r["state"] == "done" for r in results) else 1


def cmd_secure_init(args) -> int:
    from omniwheel.bridge.security import init_deployment

    try:
        done = init_deployment(args.dir, ids=args.id or ["r1"], tls=args.tls,
                               prefix=args.prefix, endpoint=args.listen, hosts=args.host,
                               days=args.days, force=args.force, rotate=args.rotate)
    except (ValueError, OSError) as exc:
        raise UsageError(str(exc)) from None
    if args.json:
        print(json.dumps(done))
        return 0
    kept = len(done["identities"]) - sum(1 for w in done["written"]
                                         if w.startswith("credentials/"))
    print(f"{done['root']}: {done['transport']} deployment for {', '.join(done['ids'])} on "
          f"{done['endpoint']}; {len(done['written'])} files written"
          + (f", {kept} identities' secrets kept" if kept else ""))
    print(f"  router:  omniwheel router --secure {done['root']}")
    print(f"  all:     omniwheel up --secure {done['root']}"
          + "".join(f" --id {i}" for i in done["ids"]))
    print("  secrets: credentials/ and secrets/ (mode 0600); hand each process only its own "
          "file (docs/security.md)")
    return 0


def cmd_secure_show(args) -> int:
    from omniwheel.bridge.security import ROLES, grants, identities_for, load_deployment

    try:
        dep = load_deployment(args.dir)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    rows = []
    for ident in identities_for(dep.ids):
        path = dep.root / "credentials" / f"{ident.name}.json"
        rows.append({"name": ident.name, "role": ident.role, "robot": ident.robot,
                     "credentials": str(path) if path.exists() else None,
                     "may": grants(ident, dep.prefix)["send"]})
    if args.json:
        print(json.dumps({"root": str(dep.root), "transport": dep.transport,
                          "endpoint": dep.endpoint, "prefix": dep.prefix, "ids": list(dep.ids),
                          "identities": rows}))
        return 0
    print(f"{dep.root}: {dep.transport} on {dep.endpoint}, robots {', '.join(dep.ids)}")
    for r in rows:
        acts = "; ".join(f"{m} {', '.join(k)}" for m, k in r["may"].items())
        print(f"  {r['name']:<16} {ROLES[r['role']]['doc']}"
              + ("" if r["credentials"] else "  [credentials missing]"))
        print(f"  {'':<16} may send: {acts}")
    return 0


# ----------------------------------------------------------------------------- parser


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="omniwheel", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    robot = sub.add_parser("robot", help="inspect a robot description")
    robot_sub = robot.add_subparsers(dest="robot_command", required=True, parser_class=_Parser)
    show = robot_sub.add_parser("show", help="description, kinematic matrix and limits")
    show.add_argument("--robot", metavar="FILE", help="robot TOML file (default: the paper's)")
    show.add_argument("--json", action="store_true", help="print JSON (docs/cli.md)")
    show.set_defaults(func=cmd_robot_show)

    tune = sub.add_parser("tune", help="controller tuning")
    tune_sub = tune.add_subparsers(dest="tune_command", required=True, parser_class=_Parser)
    pid = tune_sub.add_parser("pid", help="Ziegler-Nichols and the paper's 52,111-run grid")
    pid.add_argument("--robot", metavar="FILE", help="robot TOML file (default: the paper's)")
    pid.add_argument("--preset", choices=("ideal", "realistic"), default="realistic",
                     help="wheel rig of the grid (default: realistic, like the paper's bench)")
    pid.add_argument("--seed", type=_seed, default=0, help="measurement-noise seed (default 0)")
    pid.add_argument("--plot", metavar="FILE.png", help="plot the Figure 7 step responses")
    pid.add_argument("--no-progress", action="store_true", help="no progress bar")
    pid.add_argument("--json", action="store_true", help="print JSON (docs/cli.md)")
    pid.set_defaults(func=cmd_tune_pid)

    plan = sub.add_parser("plan", help="plan a trajectory in-process (PROTOCOL.md PlanRequest)")
    plan.add_argument("request", metavar="REQUEST",
                      help="a PlanRequest: a JSON file, - for stdin, or inline JSON")
    plan.add_argument("--robot", metavar="FILE", help="robot TOML file (default: the paper's)")
    plan.add_argument("--plot", metavar="FILE.png", help="plot the path, wheel speeds, torques")
    plan.add_argument("--json", action="store_true", help="print the PlanReply JSON")
    plan.set_defaults(func=cmd_plan)

    exp = sub.add_parser("experiments", help="the paper's experiments in simulation")
    exp_sub = exp.add_subparsers(dest="experiments_command", required=True, parser_class=_Parser)
    paper = exp_sub.add_parser("paper", help="13 lines and two circles, open and closed loop")
    paper.add_argument("--robot", metavar="FILE", help="robot TOML file (default: the paper's)")
    paper.add_argument("--out", metavar="DIR", default="experiments",
                       help="directory for the figures and the table (default ./experiments)")
    paper.add_argument("--seeds", type=_positive_int, default=3,
                       help="realistic-plant seeds per scenario (default 3)")
    paper.add_argument("--no-progress", action="store_true", help="no progress bar")
    paper.add_argument("--json", action="store_true", help="print JSON (docs/cli.md)")
    paper.set_defaults(func=cmd_experiments_paper)

    from omniwheel.bridge.net import add_zenoh_arguments

    def service(name, help_text, func, robot=True, robot_id=True, default_id="r1", role=None):
        p = sub.add_parser(name, help=help_text)
        if robot:
            p.add_argument("--robot", metavar="FILE", help="robot TOML file (default: the paper's)")
        if robot_id:
            p.add_argument("--id", type=_robot_id, default=default_id,
                           help=f"robot id (default {default_id})")
        add_zenoh_arguments(p)
        p.set_defaults(func=func, role=role)
        return p

    service("router", "a Zenoh router (default on tcp/127.0.0.1:7447)", cmd_router,
            robot=False, robot_id=False)
    pl = service("plant", "the simulated robot as a process (or its firmware, --serial)",
                 cmd_plant, role="robot")
    pl.add_argument("--preset", choices=("realistic", "ideal"), default="realistic")
    pl.add_argument("--seed", type=_seed, default=0, help="the simulated robot's seed")
    pl.add_argument("--rate-factor", type=_rate_factor, default=1.0,
                    help="simulated seconds per wall second (default 1)")
    pl.add_argument("--serial", metavar="DEV", help="emulate the firmware on serial port DEV")
    pl.add_argument("--baud", type=int, default=115200)
    pn = service("planner", "the PlanRequest service", cmd_planner, default_id="*",
                 role="planner")
    pn.add_argument("--workers", type=_positive_int, default=2)
    def nice_option(p):
        p.set_defaults(control_loop=True)
        p.add_argument("--nice", type=_niceness, default=-10, metavar="N",
                       help="niceness of this control process (default -10: ahead of other "
                            "work on a busy machine; needs root or CAP_SYS_NICE, else a "
                            "warning; 'off' leaves it)")

    nice_option(pl)
    mp = service("mpc", "the tracking service (TrackRequest) of one robot", cmd_mpc,
                 role="controller")
    nice_option(mp)
    mp.add_argument("--rate-factor", type=_rate_factor, default=1.0,
                    help="the robot's clock seconds per wall second: the plant's --rate-factor "
                         "(default 1; the state gate judges stamps by it)")
    rb = sub.add_parser("robot-bridge", help="a real robot on Zenoh")
    rb_sub = rb.add_subparsers(dest="bridge_kind", required=True, parser_class=_Parser)
    ser = rb_sub.add_parser("serial", help="over a serial link (frame format: docs/serial.md)")
    ser.add_argument("--port", metavar="DEV", required=True, help="serial device")
    ser.add_argument("--baud", type=int, default=115200)
    ser.add_argument("--pose", choices=("odometry", "external"), default="odometry",
                     help="pose from wheel odometry, or from <prefix>/<id>/pose (mocap)")
    ser.add_argument("--robot", metavar="FILE", help="robot TOML file (default: the paper's)")
    ser.add_argument("--id", type=_robot_id, default="r1")
    nice_option(ser)
    add_zenoh_arguments(ser)
    ser.set_defaults(func=cmd_robot_bridge, role="robot")
    up = sub.add_parser("up", help="router, plant, planner and MPC as child processes")
    up.add_argument("--robot", metavar="FILE", help="robot TOML file (default: the paper's)")
    up.add_argument("--id", type=_robot_id, action="append",
                    help="robot id (repeatable: one plant and MPC each; default r1)")
    up.add_argument("--preset", choices=("realistic", "ideal"), default="realistic")
    up.add_argument("--rate-factor", type=_rate_factor, default=1.0)
    up.add_argument("--log-dir", metavar="DIR", help="write each child's output there")
    add_zenoh_arguments(up)
    up.set_defaults(func=cmd_up, role="observer")
    tr = service("track", "plan and track a request over Zenoh, with a progress bar",
                 cmd_track, role="operator")
    tr.add_argument("request", metavar="REQUEST", help="PlanRequest: file, - or inline JSON")
    tr.add_argument("--plot", metavar="FILE.png", help="plot the plan and the robot's path")
    tr.add_argument("--no-progress", action="store_true")
    tr.add_argument("--json", action="store_true", help="print the result as JSON")
    tr.add_argument("--rms-tolerance", type=_positive_float, metavar="M", default=0.01,
                    help="RMS position error a run may have and still be done [m] "
                         "(default 0.01)")
    tr.add_argument("--heading-tolerance-deg", type=_positive_float, metavar="DEG",
                    default=0.5, help="max heading error a run may have and still be done "
                                      "[deg] (default 0.5)")
    demo = sub.add_parser("demo", help="the showcase: everything on one machine, < 1 min")
    demo.add_argument("--robot", metavar="FILE", help="robot TOML file (default: the paper's)")
    demo.add_argument("--out", metavar="FILE.png", default="demo.png",
                      help="the plot (default ./demo.png)")
    demo.add_argument("--no-progress", action="store_true")
    demo.add_argument("--json", action="store_true")
    demo.add_argument("--secure", metavar="DIR",
                      help="run secured with this deployment (written for r1 if DIR holds "
                           "none yet; docs/security.md)")
    demo.set_defaults(func=cmd_demo)

    sec = sub.add_parser("secure", help="secured deployments: credentials and access control")
    sec_sub = sec.add_subparsers(dest="secure_command", required=True, parser_class=_Parser)
    init = sec_sub.add_parser("init", help="write a deployment: router config with the ACL, "
                                           "credentials per role and robot")
    init.add_argument("dir", metavar="DIR", help="the deployment directory (created)")
    init.add_argument("--id", type=_robot_id, action="append",
                      help="robot id (repeatable; default r1; ids already there are kept)")
    init.add_argument("--tls", action="store_true",
                      help="mutual TLS: a CA, a router certificate and one client certificate "
                           "per identity, instead of user/password")
    init.add_argument("--listen", metavar="ENDPOINT",
                      help="the router's endpoint (default tcp/127.0.0.1:7447, with --tls "
                           "tls/localhost:7447)")
    init.add_argument("--host", action="append", default=[], metavar="NAME",
                      help="with --tls: a name or address the router certificate is valid for "
                           "(repeatable; localhost, 127.0.0.1 and ::1 always)")
    init.add_argument("--days", type=_positive_int, default=365,
                      help="with --tls: certificate validity (default 365)")
    init.add_argument("--rotate", action="append", default=[], metavar="NAME",
                      help="issue new credentials for this identity (repeatable), e.g. "
                           "controller-r1")
    init.add_argument("--force", action="store_true",
                      help="replace every existing secret (all credentials are re-issued)")
    init.add_argument("--prefix", default="omniwheel", help="key prefix (default omniwheel)")
    init.add_argument("--json", action="store_true", help="print what was written as JSON")
    init.set_defaults(func=cmd_secure_init)
    show = sec_sub.add_parser("show", help="a deployment's identities and what each may do")
    show.add_argument("dir", metavar="DIR")
    show.add_argument("--json", action="store_true")
    show.set_defaults(func=cmd_secure_show)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "control_loop", False):
        # before numpy loads: a control loop's matrices are small, and a BLAS call that
        # waits for a worker thread on a busy core is as late as that thread (measured under
        # load: ticks skipped, BENCHMARKS.md); set the variable to override
        os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
        os.environ.setdefault("OMP_NUM_THREADS", "1")
    from omniwheel.plant.robot import RobotFileError

    try:
        return args.func(args)
    except (RobotFileError, UsageError) as exc:
        print(f"omniwheel: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
