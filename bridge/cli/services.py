"""The long-running processes: ``router``, ``plant`` (or its firmware on a serial port),
``planner``, ``mpc``, ``robot-bridge serial`` and ``up`` (all of them as child processes)."""

from __future__ import annotations

import functools
import json
import sys

from omniwheel.bridge.cli.common import (
    Unavailable,
    add_json,
    UsageError,
    add_nice,
    add_robot,
    add_zenoh,
    baud,
    existing_directory,
    load_robot,
    positive_float,
    positive_int,
    rate_factor,
    refuse_exposure,
    robot_id,
    ros_domain,
    seed,
    session_config,
)

__all__ = ["register", "session_errors"]


def session_errors(fn):
    """A service's or client's session failures as one line: a bad endpoint or config file is
    a usage error (2); a router, port or device that cannot be reached or opened, exit 4."""
    @functools.wraps(fn)
    def run(args):
        import zenoh
        from omniwheel.plant.robot import RobotFileError

        try:
            return fn(args)
        except RobotFileError:
            raise
        except ValueError as exc:
            raise UsageError(str(exc)) from None
        except (OSError, zenoh.ZError) as exc:  # ConnectionError is an OSError
            raise Unavailable(str(exc).splitlines()[0] if str(exc) else repr(exc)) from None
    return run


def client_session(args, wait: float = 0.0, stop=None):
    """A client-mode session for a command (``track``, ``record``, ``identify excite``),
    waiting up to ``wait`` s for the router (or until ``stop`` is set): a router that cannot
    be reached is :class:`Unavailable` (exit 4)."""
    import logging

    from omniwheel.bridge.transport.net import open_session

    def waiting(endpoints):
        if getattr(args, "json", False):  # stderr stays quiet for a machine reader
            return
        print(f"omniwheel: waiting up to {wait:g} s for the zenoh router at "
              f"{', '.join(endpoints)} (--wait)", file=sys.stderr, flush=True)

    try:
        session = open_session(session_config(args, "client"), mode="client", wait=wait,
                               stop=stop, on_wait=waiting)
    except ConnectionError as exc:
        raise Unavailable(str(exc)) from None
    from omniwheel.bridge.wire.keys import default_endpoint

    secure = getattr(args, "secure", None)
    logging.getLogger("omniwheel.bridge").info(
        "connected to %s (client session%s)",
        ", ".join(args.connect or ["the deployment's router" if secure else default_endpoint()]),
        f", secured by {secure}" if secure else "")
    return session


def _open_serial(device: str, rate: int):
    import serial

    try:
        return serial.Serial(device, baudrate=rate, timeout=0)
    except (serial.SerialException, OSError) as exc:
        raise Unavailable(f"cannot open serial port {device}: {exc}") from None


@session_errors
def cmd_router(args) -> int:
    """``omniwheel router``."""
    from omniwheel.bridge.services.processes import run_router

    return run_router(session_config(args, "router"), args.nice)


@session_errors
def cmd_plant(args) -> int:
    """``omniwheel plant``: the simulated robot (or its firmware on a serial port)."""
    robot = load_robot(args.robot)
    if args.serial and args.fleet:
        raise UsageError("--fleet and --serial exclude each other: the firmware emulates one "
                         "robot's controller")
    if args.serial:
        return _firmware(args, robot)
    from omniwheel.bridge.transport.config import PlantConfig
    from omniwheel.bridge.services.processes import run_plant

    if args.fleet and args.secure:
        raise UsageError("--fleet and --secure exclude each other: a secured robot process "
                         "holds one robot's credentials (run one plant per robot)")
    if args.id in (args.fleet or []):
        raise UsageError(f"--fleet {args.id}: that is this plant's own --id")
    return run_plant(PlantConfig(session_config(args), args.id, args.preset, args.seed,
                                 args.rate_factor, tuple(args.fleet or ()), args.nice), robot)


def _firmware(args, robot) -> int:
    from omniwheel.bridge.robot_io.firmware import FirmwareEmulator
    from omniwheel.bridge.transport.net import install_shutdown
    from omniwheel.bridge.services.processes import hardware_priority

    hardware_priority(args.nice)
    port = _open_serial(args.serial, args.baud)
    stop = install_shutdown()
    emu = FirmwareEmulator(port, robot, args.preset, args.seed, args.rate_factor)
    print(f"omniwheel plant: firmware emulation on {args.serial}", flush=True)
    try:
        emu.run(stop)
    finally:
        port.close()
    return stop.exit_code


@session_errors
def cmd_planner(args) -> int:
    """``omniwheel planner``."""
    from omniwheel.bridge.transport.config import PlannerConfig
    from omniwheel.bridge.services.processes import run_planner

    return run_planner(PlannerConfig(session_config(args), args.id, args.workers),
                       load_robot(args.robot))


@session_errors
def cmd_ros2(args) -> int:
    """``omniwheel ros2``."""
    from omniwheel.bridge.services.processes import run_ros2
    from omniwheel.bridge.transport.config import Ros2Config

    return run_ros2(Ros2Config(session_config(args), args.id, args.domain, args.ros_distro,
                               args.cmd_vel == "stamped", args.cmd_vel_timeout),
                    load_robot(args.robot))


@session_errors
def cmd_mpc(args) -> int:
    """``omniwheel mpc``."""
    from omniwheel.bridge.transport.config import MpcConfig
    from omniwheel.bridge.services.processes import run_mpc

    return run_mpc(MpcConfig(session_config(args), args.id, args.rate_factor, args.nice),
                   load_robot(args.robot))


@session_errors
def cmd_robot_bridge(args) -> int:
    """``omniwheel robot-bridge serial``: a real robot's serial link on Zenoh."""
    from omniwheel.bridge.transport.net import install_shutdown, open_session
    from omniwheel.bridge.services.processes import raise_priority
    from omniwheel.bridge.robot_io.serial_link import RobotBridge

    raise_priority(args.nice)
    robot = load_robot(args.robot)
    port = _open_serial(args.port, args.baud)
    stop = install_shutdown()
    try:
        cfg = session_config(args)
        with open_session(cfg) as session:
            bridge = RobotBridge(session, port, robot, args.id, cfg.prefix,
                                 external_pose=args.pose == "external")
            print(f"omniwheel robot-bridge {args.id} on {args.port}", flush=True)
            try:
                bridge.run(stop)
            finally:
                bridge.close()
    finally:
        port.close()
    return stop.exit_code


@session_errors
def cmd_up(args) -> int:
    """``omniwheel up``: a whole deployment as child processes, stopped together."""
    from omniwheel.bridge.wire.keys import default_endpoint
    from omniwheel.bridge.transport.net import install_shutdown, port_in_use
    from omniwheel.bridge.services.processes import Supervisor

    if args.fleet and args.secure:
        raise UsageError("--fleet and --secure exclude each other: a secured robot process "
                         "holds one robot's credentials")
    robot = load_robot(args.robot)  # a bad robot file is reported here, not by four children
    if args.plant_robot:
        plant_robot = load_robot(args.plant_robot)
        if plant_robot.n_wheels != robot.n_wheels:
            raise UsageError(f"--plant-robot {args.plant_robot}: {plant_robot.n_wheels} "
                             f"wheels, the robot file {robot.n_wheels}", "plant_robot")
    ids = args.id or ["r1"]
    if args.secure:
        from omniwheel.bridge.deployment.access import load_deployment

        dep = load_deployment(args.secure)
        for rid in ids:
            wrong = dep.mismatch(args.prefix, rid)
            if wrong is not None:
                which, value, why = wrong
                raise UsageError(f"--{'id' if which == 'robot' else which} {value}: {why}")
        endpoint = (args.listen or [dep.endpoint])[0]
        dep.router_config([endpoint])  # a wrong scheme or certificate: said here, once
    else:
        from omniwheel.bridge.transport.net import zenoh_config

        endpoint = (args.listen or [default_endpoint()])[0]
        refuse_exposure(zenoh_config(listen=[endpoint], mode="router"), "router", args.insecure)
    busy = port_in_use(endpoint)
    if busy:
        raise Unavailable(busy)
    stop = install_shutdown()
    sup = Supervisor(endpoint, ids=ids, robot_file=args.robot,
                     preset=args.preset, rate_factor=args.rate_factor, prefix=args.prefix,
                     log_dir=args.log_dir, secure=args.secure, insecure=args.insecure,
                     fleet=args.fleet, plant_robot_file=args.plant_robot,
                     ros2=args.ros2)
    print(f"omniwheel up: starting router, planner, plant and MPC of {', '.join(ids)} on "
          f"{endpoint}" + (f", secured by {args.secure}" if args.secure else "") + " ...",
          file=sys.stderr, flush=True)
    try:
        services = sup.start(stop=stop)
    except RuntimeError as exc:
        raise Unavailable(str(exc)) from None
    if args.json:
        print(json.dumps({"ready": True, "endpoint": endpoint, "secure": args.secure,
                          "services": [{"name": n, "key": k} for n, k in services]}),
              flush=True)
    else:
        print("omniwheel up: ready: " + ", ".join(f"{n} {k}" for n, k in services)
              + "; Ctrl-C stops", flush=True)
    try:
        while not stop.wait(0.2):
            dead = sup.dead()
            if dead:
                name, code = next(iter(dead.items()))
                log = f" (its log: {args.log_dir}/{name}.log)" if args.log_dir else ""
                raise Unavailable(f"{name} exited with status {code}{log}; stopped the "
                                  "others")
    finally:
        sup.stop()
    return stop.exit_code


def register(sub, parser_class) -> None:
    """The services' commands (router, plant, planner, mpc, robot-bridge, up)."""
    def service(name, help_text, description, func, robot=True, robot_id_default="r1",
                role=None):
        p = sub.add_parser(name, help=help_text, description=description)
        if robot:
            add_robot(p)
        if robot_id_default is not None:
            p.add_argument("--id", type=robot_id, default=robot_id_default,
                           help=f"robot id (default {robot_id_default})")
        add_zenoh(p)
        p.set_defaults(func=func, role=role)
        return p

    rt = service("router", "a Zenoh router (default on tcp/127.0.0.1:7447, or "
                           "$OMNIWHEEL_ENDPOINT)",
                 "A Zenoh router: the rendezvous of every process (with --secure, the "
                 "deployment's access control). Every State and setpoint goes through it, "
                 "so it runs at the control processes' priority.", cmd_router, robot=False,
                 robot_id_default=None)
    add_nice(rt)
    pl = service("plant", "the simulated robot as a process (or its firmware, --serial)",
                 "The simulated robot: PID-controlled wheels on eq. 5, receiving Setpoint and "
                 "publishing State at 100 Hz, like the real robot would.", cmd_plant,
                 role="robot")
    pl.add_argument("--preset", choices=("realistic", "ideal", "paper"), default="realistic",
                    help="realistic (friction, noise, encoder, motor spread) or ideal "
                         "(default realistic)")
    pl.add_argument("--seed", type=seed, default=0,
                    help="the simulated robot's seed: its motor spread and noise (default 0)")
    pl.add_argument("--rate-factor", type=rate_factor, default=1.0,
                    help="simulated seconds per wall second (default 1)")
    pl.add_argument("--serial", metavar="DEV", help="emulate the firmware on serial port DEV "
                                                    "instead of publishing on Zenoh")
    pl.add_argument("--baud", type=baud, default=115200, help="with --serial: baud rate "
                                                              "(default 115200)")
    pl.add_argument("--fleet", type=robot_id, action="append", metavar="ID",
                    help="simulate this robot too, in this process (repeatable; seeds count "
                         "up from --seed; all stepped in one native call per PID tick)")
    add_nice(pl)
    pn = service("planner", "the PlanRequest service",
                 "The PlanRequest service: plans for one robot id, or for all (*).",
                 cmd_planner, robot_id_default="*", role="planner")
    pn.add_argument("--workers", type=positive_int, default=2,
                    help="requests planned at once (default 2; more wait in a queue, 64 per "
                         "identity and 256 in all, then 'busy')")
    mp = service("mpc", "the tracking service (TrackRequest) of one robot",
                 "The tracking service of one robot: plans a TrackRequest's trajectory and "
                 "tracks it with the MPC, sending wheel-speed setpoints.", cmd_mpc,
                 role="controller")
    add_nice(mp)
    mp.add_argument("--rate-factor", type=rate_factor, default=1.0,
                    help="the robot's clock seconds per wall second: the plant's --rate-factor "
                         "(default 1; the state gate judges stamps by it)")
    _register_ros2(service)
    _register_robot_bridge(sub, parser_class)
    _register_up(sub)


def _register_ros2(service) -> None:
    r2 = service("ros2", "one robot as a ROS 2 node (rmw_zenoh's wire format, no bridge)",
                 "Robot ID as the ROS 2 node /ID/omniwheel on the deployment's router: "
                 "odometry, TF, joint states and the run's status out; cmd_vel in "
                 "(docs/ros2.md).", cmd_ros2, role="ros2")
    r2.add_argument("--domain", type=ros_domain, default=0,
                    help="ROS 2 domain id (ROS_DOMAIN_ID; default 0)")
    r2.add_argument("--ros-distro", choices=("jazzy", "kilted", "humble"), default="jazzy",
                    help="the rmw_zenoh wire format of this distribution (humble: no type "
                         "hashes; default jazzy)")
    r2.add_argument("--cmd-vel", choices=("stamped", "twist"), default="stamped",
                    help="cmd_vel as geometry_msgs/TwistStamped (Jazzy's controllers, the "
                         "default) or Twist")
    r2.add_argument("--cmd-vel-timeout", type=positive_float, default=0.5,
                    help="s a cmd_vel command holds the wheels (default 0.5, as ros2_control)")


def _register_robot_bridge(sub, parser_class) -> None:
    rb = sub.add_parser("robot-bridge", help="a real robot on Zenoh",
                        description="A real robot on Zenoh.")
    rb_sub = rb.add_subparsers(dest="bridge_kind", required=True, metavar="LINK",
                               parser_class=parser_class)
    ser = rb_sub.add_parser("serial", help="over a serial link (frame format: docs/serial.md)",
                            description="A robot whose motor controller speaks the serial "
                                        "frames of docs/serial.md.")
    ser.add_argument("--port", metavar="DEV", required=True, help="serial device")
    ser.add_argument("--baud", type=baud, default=115200, help="baud rate (default 115200)")
    ser.add_argument("--pose", choices=("odometry", "external"), default="odometry",
                     help="pose from wheel odometry, or from <prefix>/<id>/pose (mocap)")
    add_robot(ser)
    ser.add_argument("--id", type=robot_id, default="r1", help="robot id (default r1)")
    add_nice(ser)
    add_zenoh(ser)
    ser.set_defaults(func=cmd_robot_bridge, role="robot")


def _register_up(sub) -> None:
    up = sub.add_parser("up", help="router, plant, planner and MPC as child processes",
                        description="Router, plant, planner and MPC as child processes on "
                                    "this machine, stopped together.")
    add_robot(up)
    up.add_argument("--id", type=robot_id, action="append",
                    help="robot id (repeatable: one plant and MPC each; default r1)")
    up.add_argument("--preset", choices=("realistic", "ideal", "paper"), default="realistic",
                    help="the simulated robots' preset (default realistic)")
    up.add_argument("--rate-factor", type=rate_factor, default=1.0,
                    help="simulated seconds per wall second (default 1)")
    up.add_argument("--log-dir", metavar="DIR", type=existing_directory,
                    help="write each child's output there (an existing directory)")
    up.add_argument("--fleet", action="store_true",
                    help="simulate every robot in one plant process (plant --fleet) instead of "
                         "one process per robot")
    up.add_argument("--plant-robot", metavar="FILE",
                    help="the robot file the plants simulate, where it is not --robot (a "
                         "robot unlike its file: try omniwheel identify on it)")
    up.add_argument("--ros2", action="store_true",
                    help="each robot as a ROS 2 node too (omniwheel ros2, docs/ros2.md)")
    add_json(up, "print the ready line as JSON: every service and its key")
    add_zenoh(up)
    up.set_defaults(func=cmd_up, role="observer")
