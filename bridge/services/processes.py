"""The long-running processes (router, plant, planner, MPC) and the ``up`` supervisor.

Each ``run_*`` opens its Zenoh session, serves until SIGINT or SIGTERM, then closes cleanly
within a second (the MPC commands rest first).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import signal
import subprocess
import sys
import threading
import time

import zenoh
from omniwheel.plant.lifetime import PARENT_VARIABLE
from omniwheel.bridge.transport.config import (MpcConfig, PlannerConfig, PlantConfig,
                                              Ros2Config, SessionConfig)
from omniwheel.bridge.wire.keys import default_endpoint
from omniwheel.bridge.transport.net import (
    CLIENT_LEASE_MS,
    SERVICE_WAIT,
    Keys,
    install_shutdown,
    open_client,
    open_secure,
    open_session,
    port_in_use,
    session_conf,
    zenoh_config,
)

__all__ = ["CONTROL_NICE", "Supervisor", "hardware_priority", "raise_priority", "run_mpc", "run_plant", "run_planner",
           "run_router", "wait_alive"]

log = logging.getLogger(__name__)


def _serve(stop: threading.Event, close) -> None:
    try:
        while not stop.wait(0.1):
            pass
    finally:
        close()


#: the control path's niceness (router, plant, MPC, robot bridge, firmware)
CONTROL_NICE = -10


def run_router(cfg: SessionConfig, nice: int | None = CONTROL_NICE) -> int:
    """The router; with ``cfg.secure`` the deployment's (authentication and the access
    control policy of docs/security.md), anywhere it is told to listen; without, on loopback
    unless ``cfg.insecure``. It is on the control path (every State and setpoint crosses
    it), so it runs at ``nice`` as the control processes do (its Zenoh threads, started
    after, inherit it): it was the one process on that path left at normal priority
    (BENCHMARKS.md, issue 24, measures both)."""
    raise_priority(nice)
    dep, denials = None, None
    if cfg.secure:
        from omniwheel.bridge.deployment.denials import DenialLog
        from omniwheel.bridge.deployment.access import load_deployment

        dep = load_deployment(cfg.secure)
        doc = dep.router_config(list(cfg.listen))
        denials = DenialLog()
        if os.environ.get("OMNIWHEEL_COUNT_DENIALS", "1") != "0":  # 0: measure without
            denials.install()
        listen = doc["listen"]["endpoints"]
        conf = zenoh.Config.from_json5(json.dumps(doc))
        what = f"secured ({dep.transport}, {len(dep.ids)} robots: {', '.join(dep.ids)})"
    else:
        cfg = dataclasses.replace(cfg, listen=cfg.listen or (default_endpoint(),))
        listen = list(cfg.listen)
        conf = session_conf(cfg, mode="router")
        what = "unsecured"
    for endpoint in listen:
        busy = port_in_use(endpoint)
        if busy:
            raise ConnectionError(busy)
    stop = install_shutdown()
    try:
        session = zenoh.open(conf)
    except zenoh.ZError as exc:
        raise ConnectionError(f"the router cannot listen on {', '.join(listen)}: "
                              f"{port_in_use(listen[0]) or str(exc).split(' at ')[0]}") from None
    with session:
        stats = None
        if dep is not None and denials is not None:
            from omniwheel.bridge.transport.net import reply_json
            from omniwheel.bridge.deployment.access import ROUTER_STATS

            key = f"{dep.prefix}/{ROUTER_STATS}"
            snapshot = denials.snapshot
            stats = session.declare_queryable(
                key, lambda q: reply_json(q, key, {"role": "router", **snapshot()}))
        print(f"omniwheel router listening on {', '.join(listen)}, {what}", flush=True)
        _serve(stop, stats.undeclare if stats is not None else (lambda: None))
    return stop.exit_code




def _threads() -> list[int]:
    """Every thread of this process. A priority is a thread's on Linux, and some exist before
    the process asks for one (the BLAS worker threads numpy starts on import): a control loop
    that waits on a thread left at normal priority is as late as that thread."""
    try:
        return [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:  # no procfs: the calling thread, and those it starts later
        return [0]


def raise_priority(nice: int | None = CONTROL_NICE) -> bool:
    """Run this process at ``nice`` (lower is more urgent), as a robot computer runs its
    control loops: on a busy machine the CPU goes to them first. Needs the privilege to
    lower a niceness (root, or CAP_SYS_NICE); without it, one warning line and the process
    goes on at its normal priority. None: leave it."""
    if nice is None:
        return False
    try:
        for tid in _threads():
            os.setpriority(os.PRIO_PROCESS, tid, nice)
        return True
    except (PermissionError, OSError) as exc:
        print(f"omniwheel: warning: cannot set niceness {nice} ({exc.strerror}): the control "
              "loop runs at normal priority and may be late on a busy machine",
              file=sys.stderr, flush=True)
        return False


def hardware_priority(nice: int | None = CONTROL_NICE) -> str:
    """For the processes that stand in for the robot's own hardware (the simulated plant, the
    firmware emulator): a real robot's motor controller runs on its own microcontroller,
    which no load on the host delays, so these ask for real-time scheduling (SCHED_FIFO,
    priority 10: they sleep between 5 ms PID ticks and use a few per cent of a core). Where
    that is not permitted, the niceness of :func:`raise_priority`. Returns what was set."""
    if nice is None:
        return "normal"
    try:
        for tid in _threads():
            os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(10))
        return "SCHED_FIFO 10"
    except (AttributeError, PermissionError, OSError):
        return f"nice {nice}" if raise_priority(nice) else "normal"


def run_plant(cfg: PlantConfig, robot) -> int:
    """One simulated robot, or with ``cfg.fleet`` several in this process (seeds counting up
    from ``cfg.seed``), stepped together."""
    from omniwheel.bridge.services.plant_node import FleetNode, PlantNode

    if cfg.fleet and cfg.session.secure:
        raise ValueError("a fleet and a secured deployment exclude each other: a secured "
                         "robot process holds one robot's credentials (run one plant per "
                         "robot)")
    if cfg.id in cfg.fleet:
        raise ValueError(f"fleet robot {cfg.id}: that is this plant's own id")
    hardware_priority(cfg.nice)
    stop = install_shutdown()
    ids = [cfg.id, *cfg.fleet]
    with open_session(cfg.session) as session:
        node: PlantNode | FleetNode
        if cfg.fleet:
            node = FleetNode(session, robot, ids, cfg.preset,
                             [cfg.seed + k for k in range(len(ids))], cfg.rate_factor,
                             cfg.session.prefix)
        else:
            node = PlantNode(session, robot, cfg.id, cfg.preset, cfg.seed, cfg.rate_factor,
                             cfg.session.prefix)
        print(f"omniwheel plant {', '.join(ids)} ({cfg.preset}, x{cfg.rate_factor:g})",
              flush=True)
        try:
            node.run(stop)
        finally:
            node.close()
    return stop.exit_code


def _run_node(cfg: SessionConfig, make, banner: str, mode: str = "peer") -> int:
    """Open the session (``mode``), build the node, serve until a signal, close both. A
    client-mode service waits for its router as a peer would (``up`` starts them together):
    ``SERVICE_WAIT`` s."""
    stop = install_shutdown()
    wait = SERVICE_WAIT if mode == "client" else 0.0
    with open_session(cfg, mode, wait, stop) as session:
        node = make(session)
        print(banner, flush=True)
        _serve(stop, node.close)
    return stop.exit_code


def run_planner(cfg: PlannerConfig, robot) -> int:
    """The planner service of ``cfg.id`` (``*``: every robot)."""
    from omniwheel.bridge.services.planner_node import PlannerNode

    return _run_node(cfg.session, lambda s: PlannerNode(s, robot, cfg.id, workers=cfg.workers,
                                                        prefix=cfg.session.prefix,
                                                        secured=cfg.session.secure is not None),
                     f"omniwheel planner for {cfg.id} ({cfg.workers} workers)")


def run_mpc(cfg: MpcConfig, robot) -> int:
    """The MPC service of robot ``cfg.id``."""
    from omniwheel.bridge.services.mpc_node import MpcNode

    raise_priority(cfg.nice)
    return _run_node(cfg.session, lambda s: MpcNode(s, robot, cfg.id, cfg.session.prefix,
                                                    clock_rate=cfg.rate_factor),
                     f"omniwheel mpc {cfg.id}")


def run_ros2(cfg: Ros2Config, robot) -> int:
    """Robot ``cfg.id`` as a ROS 2 node: a client of the router, as rmw_zenoh's sessions are
    (its routers do not broker between peers)."""
    from omniwheel.bridge.recording import yield_to_control
    from omniwheel.bridge.ros2.node import Ros2Node

    yield_to_control()  # a teleop's command waits a little; the control loop never does
    return _run_node(cfg.session, lambda s: Ros2Node(
        s, robot, cfg.id, cfg.session.prefix, cfg.domain, cfg.distro, cfg.stamped,
        cfg.cmd_vel_timeout), f"omniwheel ros2 {cfg.id}: node /{cfg.id}/omniwheel on ROS 2 "
                              f"domain {cfg.domain} ({cfg.distro})", mode="client")


def wait_alive(session: zenoh.Session, keys: list[str], timeout: float) -> set[str]:
    """Wait until a liveliness token exists on every key; returns the missing ones."""
    missing = set(keys)
    found = threading.Event()
    lock = threading.Lock()

    def on_token(sample):
        if sample.kind == zenoh.SampleKind.PUT:
            with lock:
                missing.discard(str(sample.key_expr))
                if not missing:
                    found.set()

    subs = [session.liveliness().declare_subscriber(k, on_token, history=True) for k in keys]
    try:
        found.wait(timeout)
    finally:
        for s in subs:
            s.undeclare()
    return set(missing)


class Supervisor:
    """Child processes of one deployment: started in order, stopped together.

    ``omniwheel up`` and ``omniwheel demo`` use it; tests too."""

    def __init__(self, endpoint: str, ids=("r1",), robot_file: str | None = None,
                 preset: str = "realistic", rate_factor: float = 1.0, prefix: str = "omniwheel",
                 router: bool = True, log_dir: str | None = None, seeds=None,
                 mpc: bool = True, secure: str | None = None, insecure: bool = False,
                 fleet: bool = False, plant_robot_file: str | None = None,
                 ros2: bool = False):
        self.endpoint = endpoint
        self.secure = secure  # a deployment directory: every child opens a secured session
        self.insecure = insecure  # the router may listen beyond loopback unsecured
        self.ids = list(ids)
        self.robot_file = robot_file
        self.preset = preset
        self.rate_factor = rate_factor
        self.prefix = prefix
        self.router = router
        self.log_dir = log_dir
        self.seeds = list(seeds) if seeds is not None else list(range(len(self.ids)))
        self.mpc = mpc
        self.fleet = fleet  # one plant process for every robot (consecutive seeds)
        # the robot the plants simulate, when it is not the one planned for (identification)
        self.plant_robot_file = plant_robot_file
        self.ros2 = ros2  # each robot as a ROS 2 node too (``omniwheel ros2``)
        self.children: dict[str, subprocess.Popen] = {}

    def _common(self, robot_file: str | None = None) -> list[str]:
        out = ["--connect", self.endpoint, "--prefix", self.prefix]
        if self.secure:
            out += ["--secure", str(self.secure)]
        robot = robot_file or self.robot_file
        if robot:
            out += ["--robot", robot]
        return out

    def spawn(self, name: str, argv: list[str]) -> subprocess.Popen:
        """Start ``omniwheel <argv>`` as child ``name`` (its output to its log, when there is
        a log directory). The child is sent SIGTERM when this process ends, however it ends
        (``plant.lifetime``: a SIGKILL of ``up`` leaves no service behind)."""
        cmd = [sys.executable, "-m", "omniwheel", *argv]
        env = {**os.environ, PARENT_VARIABLE: str(os.getpid())}
        if self.log_dir:  # the child writes to its own copy of the descriptor
            with open(os.path.join(self.log_dir, f"{name}.log"), "w") as log_file:
                proc = subprocess.Popen(cmd, stdout=log_file, stderr=subprocess.STDOUT,
                                        start_new_session=True, env=env)
        else:
            proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT,
                                    start_new_session=True, env=env)
        self.children[name] = proc
        return proc

    def start(self, timeout: float = 60.0, stop: threading.Event | None = None
              ) -> list[tuple[str, str]]:
        """Spawn every process and wait until each answers (:meth:`services`); on any failure
        (a child that exits, no router, the timeout) stop whatever was started, then raise
        RuntimeError naming what did not come up; when ``stop`` is set meanwhile (Ctrl-C),
        stop everything and raise KeyboardInterrupt."""
        try:
            self._spawn_all()
            self._wait_up(timeout, stop)
        except BaseException:
            self.stop()
            raise
        return self.services()

    def _spawn_all(self) -> None:
        if self.router:
            self.spawn("router", ["router", "--listen", self.endpoint, "--prefix", self.prefix,
                                  *(["--secure", str(self.secure)] if self.secure else []),
                                  *(["--insecure"] if self.insecure else [])])
        common = self._common()
        plant_common = self._common(self.plant_robot_file)
        self.spawn("planner", ["planner", "--id", "*", *common])
        if self.fleet:
            more = [a for rid in self.ids[1:] for a in ("--fleet", rid)]
            self.spawn("plant", ["plant", "--id", self.ids[0], *more, "--preset", self.preset,
                                 "--seed", str(self.seeds[0]), "--rate-factor",
                                 str(self.rate_factor), *plant_common])
        for rid, seed in zip(self.ids, self.seeds):
            if not self.fleet:
                self.spawn(f"plant-{rid}", ["plant", "--id", rid, "--preset", self.preset,
                                            "--seed", str(seed), "--rate-factor",
                                            str(self.rate_factor), *plant_common])
            if self.mpc:
                self.spawn(f"mpc-{rid}", ["mpc", "--id", rid, "--rate-factor",
                                          str(self.rate_factor), *common])
            if self.ros2:
                self.spawn(f"ros2-{rid}", ["ros2", "--id", rid, *common])

    def services(self) -> list[tuple[str, str]]:
        """(name, key) of every service of the deployment, in start order: the router (its
        endpoint), the planner (its plan key), each robot's plant (its state key) and MPC
        (its track key)."""
        out = [("router", self.endpoint)] if self.router else []
        out.append(("planner", Keys("*", self.prefix).plan))
        for rid in self.ids:
            k = Keys(rid, self.prefix)
            out.append((f"plant {rid}", k.state))
            if self.mpc:
                out.append((f"mpc {rid}", k.track))
            if self.ros2:
                out.append((f"ros2 {rid}", f"/{rid}/omniwheel"))
        return out

    def _checks(self) -> dict[str, str]:
        """What answers for each service once it serves: its stats key."""
        checks = {"planner": Keys(self.ids[0], self.prefix).stats("planner")}
        for rid in self.ids:
            k = Keys(rid, self.prefix)
            checks[f"plant {rid}"] = k.stats("plant")
            if self.mpc:
                checks[f"mpc {rid}"] = k.stats("mpc")
            if self.ros2:
                checks[f"ros2 {rid}"] = k.stats("ros2")
        return checks

    def _wait_up(self, timeout: float, stop: threading.Event | None = None) -> None:
        deadline = time.monotonic() + timeout

        def interrupted():
            if stop is not None and stop.is_set():
                raise KeyboardInterrupt
            self._check_children()

        session = self.client(wait=timeout, stop=stop)
        try:
            waiting = self._checks()
            while waiting and time.monotonic() < deadline:
                interrupted()
                for name, key in list(waiting.items()):
                    if any(r.ok is not None for r in session.get(key, timeout=0.3)):
                        del waiting[name]
                if waiting:
                    time.sleep(0.1)
        finally:
            session.close()
        interrupted()
        if waiting:
            raise RuntimeError(f"{', '.join(waiting)} did not answer within {timeout:g} s"
                               + (f" (their logs: {self.log_dir})" if self.log_dir else ""))

    def client(self, role: str = "observer", robot: str | None = None, wait: float = 5.0,
               stop: threading.Event | None = None):
        """A client session of this deployment: with ``secure``, with the credentials of
        ``role`` (for ``robot``; default the first id); else unauthenticated."""
        if not self.secure:
            return open_client(zenoh_config([self.endpoint], mode="client"), wait=wait,
                               stop=stop)
        from omniwheel.bridge.deployment.access import ROLES

        cfg = SessionConfig(connect=(self.endpoint,), secure=self.secure, prefix=self.prefix,
                            role=role,
                            robot=(robot or self.ids[0]) if ROLES[role]["bound"] else None)
        return open_secure(cfg, wait=wait, stop=stop, lease_ms=CLIENT_LEASE_MS)

    def dead(self) -> dict[str, int]:
        """The children that have exited, with their status."""
        return {name: proc.returncode for name, proc in self.children.items()
                if proc.poll() is not None}

    def _check_children(self) -> None:
        for name, code in self.dead().items():
            log = f" (its log: {os.path.join(self.log_dir, name + '.log')})" if self.log_dir \
                else ""
            raise RuntimeError(f"{name} exited with status {code} at start-up{log}")

    def stop(self, timeout: float = 3.0) -> dict[str, int]:
        """SIGTERM to every child: the MPCs first (they command rest while the plants still
        listen), then the planner and the plants, the router last, once the others have
        closed their sessions. A child still running ``timeout`` s after its SIGTERM is sent
        SIGUSR1 first (a service then writes every thread's stack to its log: where it hung)
        and SIGKILL; its status is then -9."""
        def term(names):
            for name in names:
                if self.children[name].poll() is None:
                    self.children[name].send_signal(signal.SIGTERM)

        def wait(names, limit):
            deadline = time.monotonic() + limit
            for name in names:
                proc = self.children[name]
                try:
                    codes[name] = proc.wait(timeout=max(0.0, deadline - time.monotonic()))
                except subprocess.TimeoutExpired:
                    if proc.poll() is None:
                        proc.send_signal(signal.SIGUSR1)
                        time.sleep(0.2)
                    proc.kill()
                    codes[name] = proc.wait()
                    log = f"; its stacks are in {os.path.join(self.log_dir, name + '.log')}" \
                        if self.log_dir else ""
                    print(f"omniwheel: {name} did not stop within {limit:g} s of SIGTERM: "
                          f"killed{log}", file=sys.stderr, flush=True)

        codes: dict[str, int] = {}
        mpcs = [n for n in self.children if n.startswith("mpc")]
        routers = [n for n in self.children if n.startswith("router")]
        rest = [n for n in self.children if n not in mpcs and n not in routers]
        term(mpcs)
        wait(mpcs, timeout)
        term(rest)
        wait(rest, timeout)
        term(routers)
        wait(routers, timeout)
        return {name: codes[name] for name in self.children}

    def __enter__(self):
        self.start()
        return self

    def __exit__(self, *exc):
        self.stop()
