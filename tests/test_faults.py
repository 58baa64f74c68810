"""Faults over Zenoh: a killed MPC, a killed plant, a lossy link, shutdown by signal."""

from __future__ import annotations

import json
import signal
import threading
import time

import numpy as np
import pytest
import zenoh

from omniwheel.bridge.client import latest_state, request_plan, track
from omniwheel.bridge.wire.codec import decode_state
from omniwheel.mpc.controller import SEQUENCE_ROWS
from omniwheel.bridge.transport.net import Keys, first_reply, payload_bytes, zenoh_config
from omniwheel.bridge.services.processes import wait_alive
from omniwheel.bridge.transport.relay import LossyRelay
from omniwheel.plant.model import Model

pytestmark = pytest.mark.slow
CIRCLE = {"task": {"type": "circle", "radius": 0.65, "speed": 1.0, "rotate": True}}


@pytest.fixture
def deployment(tmp_path_factory):
    from conftest import deployment_with_client

    yield from deployment_with_client(tmp_path_factory, ids=["r1"])


class StateLog:
    """Every State of one robot, with an event per condition."""

    def __init__(self, session, keys, wheels):
        self.lock = threading.Lock()
        self.states = []
        self.wheels = wheels
        self.new = threading.Condition(self.lock)
        self.sub = session.declare_subscriber(keys.state, self._on)

    def _on(self, sample):
        st = decode_state(payload_bytes(sample), self.wheels)
        with self.new:
            self.states.append(st)
            self.new.notify_all()

    def wait(self, predicate, timeout):
        deadline = time.monotonic() + timeout
        with self.new:
            while True:
                hit = next((s for s in self.states if predicate(s)), None)
                if hit is not None:
                    return hit
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self.new.wait(left)


def start_run(session, keys, robot):
    state = latest_state(session, keys, robot.n_wheels, at_rest=True)
    traj = request_plan(session, keys, {**CIRCLE, "start": {"pose": list(state.pose)}})
    (reply,) = list(session.get(keys.track, payload=json.dumps(
        {"version": 1, "trajectory": traj.to_json()}).encode(), timeout=30.0))
    return json.loads(reply.ok.payload.to_bytes())


def wheels_at_rest(robot):
    """At rest: every wheel below 1 % of its no-load speed (0.36 rad/s). The realistic wheels
    never stop dead under a zero setpoint: their PIDs hunt by a few encoder counts."""
    limit = 0.01 * robot.no_load_wheel_speed
    K = robot.kinematic_matrix
    return lambda s: np.max(np.abs(K @ s.velocity)) < limit


def test_kill_9_the_mpc_and_the_wheels_rest_within_ttl_plus_ramp(deployment, robot):
    """After kill -9 of the MPC, the plant plays out the last setpoint it took (its rows, at
    most their 0.3 s from its stamp) and then ramps the wheels to rest. Judged on the robot's
    clock alone (stamps of the States and of the setpoints seen on the wire), so that a test
    process that is late on a busy machine cannot change the verdict."""
    from omniwheel.bridge.wire.codec import decode_setpoint

    sup, session, _ = deployment
    keys = Keys("r1")
    log = StateLog(session, keys, robot.n_wheels)
    stamps: list[float] = []
    sp_sub = session.declare_subscriber(
        keys.setpoint, lambda s: stamps.append(decode_setpoint(payload_bytes(s)).stamp))
    run = start_run(session, keys, robot)
    at_rest = wheels_at_rest(robot)
    moving = log.wait(lambda s: s.stamp > run["t0"] + 1.0, 10.0)
    assert moving is not None and not at_rest(moving)
    sup.children["mpc-r1"].send_signal(signal.SIGKILL)
    sup.children["mpc-r1"].wait()
    # the last setpoint's sequence plays out (0.3 s from its stamp), then the watchdog
    ttl = (SEQUENCE_ROWS + 1) * 0.02
    assert ttl <= robot.limits.setpoint_ttl
    expired = log.wait(lambda s: s.stamp > moving.stamp and s.expired, 30.0)
    sp_sub.undeclare()
    assert expired is not None
    # the last setpoint the plant took, by its own record (the wire may drop setpoints to a
    # loaded observer: they are sent best effort): held at most its rows' 0.3 s from its
    # stamp; the first PID tick at or past that (5 ms) is flagged in the next State (10 ms)
    taken = json.loads(first_reply(session, keys.stats("plant"), None, 5.0).ok.payload
                       .to_bytes())["last_setpoint"]
    assert taken["until"] <= taken["stamp"] + ttl + 1e-6
    assert expired.stamp - taken["until"] <= 0.005 + 0.01 + 1e-6, (expired.stamp, taken)
    rest = log.wait(lambda s: s.stamp > expired.stamp and at_rest(s), 30.0)
    assert rest is not None
    # then the torque-limited ramp of the setpoints, which the PID-controlled wheels follow
    # with their closed-loop lag (t90 of a step: 55 ms, docs/mpc.md), published every 10 ms
    decel = Model(robot).wheel_acceleration_limit(0.9 * robot.stall_wheel_torque)
    with log.lock:
        before = [st for st in log.states if st.stamp <= expired.stamp][-1]
    ramp = np.max(np.abs(robot.kinematic_matrix @ before.velocity)) / decel
    lag = 0.055 + 0.01
    assert rest.stamp - expired.stamp <= ramp + lag, (rest.stamp - expired.stamp, ramp)


def test_kill_9_the_mpc_and_track_says_the_mpc_is_gone(deployment, robot):
    """Issue 22: after kill -9 of the MPC, ``track`` waited 22 s and said "timeout". It
    watches the MPC's liveliness token: the run ends aborted, the reason naming the MPC.
    How soon is measured (benchmarks/bench_operator.py), not asserted."""
    from omniwheel.bridge.client import track

    sup, session, _ = deployment
    keys = Keys("r1")

    def kill(reply):
        time.sleep(1.0)
        sup.children["mpc-r1"].send_signal(signal.SIGKILL)

    report = track(session, keys, CIRCLE, robot.n_wheels, robot=robot,
                   on_start=lambda reply: threading.Thread(target=kill, args=(reply,),
                                                           daemon=True).start())
    assert report.final["state"] == "aborted", report.final
    assert report.final["reason"].startswith("MPC gone"), report.final


def test_a_router_restarted_during_a_run_and_track_reports_the_real_outcome(deployment,
                                                                             robot):
    """Issue 22: after the router was killed and restarted during a run, ``track`` said
    "timeout". The client's sessions reconnect, and it reports the outcome the MPC kept
    (its stats), not one of its own. (Which outcome: the MPC ends a run whose client's
    token went with the router, "client gone".)"""
    from omniwheel.bridge.client import run_outcome, track

    sup, session, endpoint = deployment
    keys = Keys("r1")

    def bounce(reply):
        time.sleep(1.0)
        router = sup.children["router"]
        router.send_signal(signal.SIGKILL)
        router.wait()
        time.sleep(2.0)
        sup.spawn("router", ["router", "--listen", endpoint, "--prefix", keys.prefix])

    report = track(session, keys, CIRCLE, robot.n_wheels, robot=robot,
                   on_start=lambda reply: threading.Thread(target=bounce, args=(reply,),
                                                           daemon=True).start())
    kept = None
    for _ in range(20):
        kept = run_outcome(session, keys, report.run)
        if kept is not None:
            break
    assert kept is not None and report.final["state"] == kept["state"]
    assert report.final.get("reason") == kept.get("reason"), (report.final, kept)


def test_kill_the_plant_and_the_mpc_aborts_and_says_so(deployment, robot):
    sup, session, _ = deployment
    keys = Keys("r1")
    finals, got = [], threading.Event()

    def on_status(sample):
        doc = json.loads(payload_bytes(sample))
        if doc.get("state") in ("done", "aborted"):
            finals.append(doc)
            got.set()

    sub = session.declare_subscriber(keys.status, on_status)
    log = StateLog(session, keys, robot.n_wheels)
    run = start_run(session, keys, robot)
    assert log.wait(lambda s: s.stamp > run["t0"] + 0.5, 10.0) is not None
    sup.children["plant-r1"].send_signal(signal.SIGKILL)
    assert got.wait(30.0)  # how fast is measured in BENCHMARKS.md, not asserted
    sub.undeclare()
    final = finals[0]
    assert final["run"] == run["run"] and final["state"] == "aborted"
    assert "plant silent" in final["reason"]
    assert "rms_position_error" in final and "max_heading_error" in final


def test_a_run_completes_with_20_percent_of_the_setpoints_lost(tmp_path_factory, robot):
    from conftest import assert_honest, start_deployment

    from omniwheel.bridge.demo import free_endpoint

    endpoint = free_endpoint()
    sup = start_deployment(endpoint, tmp_path_factory, ids=["r1"], mpc=False)
    session = zenoh.open(zenoh_config([endpoint], mode="client"))
    relay = LossyRelay(session, "r1", outer="omniwheel", inner="lossy", drop=0.2, seed=3)
    try:
        sup.spawn("mpc-lossy", ["mpc", "--id", "r1", "--prefix", "lossy", "--connect", endpoint])
        assert not wait_alive(session, [Keys("r1", "lossy").alive("mpc")], 60.0)
        line = {"task": {"type": "line", "heading_deg": 45, "speed": 0.5, "duration": 2.0}}
        report = track(session, Keys("r1", "lossy"), line, robot.n_wheels)
        assert_honest(report.final)  # it completes (measured: 2-4 mm RMS, BENCHMARKS.md)
        lost = relay.dropped / (relay.dropped + relay.forwarded)
        assert 0.12 < lost < 0.28
    finally:
        relay.close()
        session.close()
        sup.stop()


def test_sigterm_stops_every_process_wheels_to_rest_first(deployment, robot):
    """SIGTERM stops each process with status 0, the MPC first sending "stop now". How long
    each takes is measured (benchmarks/bench_operator.py), not asserted."""
    from omniwheel.bridge.wire.codec import decode_setpoint

    sup, session, _ = deployment
    keys = Keys("r1")
    log = StateLog(session, keys, robot.n_wheels)
    stops, finals = [], []
    subs = [session.declare_subscriber(keys.setpoint, lambda s: stops.append(
                decode_setpoint(payload_bytes(s)).stop)),
            session.declare_subscriber(keys.status, lambda s: finals.append(
                json.loads(payload_bytes(s))))]
    run = start_run(session, keys, robot)
    assert log.wait(lambda s: s.stamp > run["t0"] + 1.0, 10.0) is not None
    mpc = sup.children["mpc-r1"]
    assert not any(stops)
    mpc.send_signal(signal.SIGTERM)
    assert mpc.wait(timeout=30.0) == 0
    # the MPC ended its run (aborted: shutdown) and sent "stop now", and the plant ramped
    # the wheels to rest on it
    final = next(d for d in finals if d.get("state") == "aborted")
    assert final["run"] == run["run"] and final["reason"] == "shutdown"
    assert any(stops)
    with log.lock:
        t_signal = log.states[-1].stamp
    assert log.wait(lambda s: s.stamp > t_signal and wheels_at_rest(robot)(s), 30.0)
    for sub in subs:
        sub.undeclare()
    for name in ("plant-r1", "planner", "router"):
        proc = sup.children[name]
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=30.0) == 0, name


def test_a_failed_start_leaves_no_process_behind(tmp_path):
    """A child that dies at start-up (here: a robot file that does not exist) makes start()
    raise, and the router and every other child it had started are stopped."""
    from omniwheel.bridge.demo import free_endpoint
    from omniwheel.bridge.services.processes import Supervisor

    sup = Supervisor(free_endpoint(), robot_file=str(tmp_path / "missing.toml"),
                     log_dir=str(tmp_path))
    with pytest.raises(RuntimeError, match="exited with status"):
        sup.start(timeout=60)
    assert "router" in sup.children
    assert all(proc.poll() is not None for proc in sup.children.values())


class FreezableLink:
    """A TCP relay to a router that can go silent without closing (a network that is lost,
    not a process that exits): while ``frozen``, nothing passes either way."""

    def __init__(self, target: int):
        import socket

        self.target = target
        self.frozen = threading.Event()
        self.server = socket.socket()
        self.server.bind(("127.0.0.1", 0))
        self.server.listen()
        self.endpoint = f"tcp/127.0.0.1:{self.server.getsockname()[1]}"
        self.sockets = [self.server]
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self):
        import socket

        while True:
            try:
                near, _ = self.server.accept()
            except OSError:
                return
            far = socket.create_connection(("127.0.0.1", self.target))
            self.sockets += [near, far]
            for a, b in ((near, far), (far, near)):
                threading.Thread(target=self._pipe, args=(a, b), daemon=True).start()

    def _pipe(self, a, b):
        while True:
            try:
                data = a.recv(65536)
            except OSError:
                return
            if not data:
                return
            while self.frozen.is_set():
                time.sleep(0.05)
            try:
                b.sendall(data)
            except OSError:
                return

    def close(self):
        self.frozen.clear()
        for s in self.sockets:
            try:
                s.close()
            except OSError:
                pass


def test_a_client_that_loses_its_network_loses_its_run(one_deployment, robot):
    """The client's session announces a short lease (net.CLIENT_LEASE_MS): when its network
    goes silent, the router drops it, its liveliness token goes, and the MPC aborts the run
    it owned: reason `client gone`, the wheels brought to rest."""
    from omniwheel.bridge.transport.net import CLIENT_LEASE_MS

    _, endpoint = one_deployment
    session = zenoh.open(zenoh_config([endpoint], mode="client"))
    link = FreezableLink(int(endpoint.rsplit(":", 1)[1]))
    far = zenoh.open(zenoh_config([link.endpoint], mode="client"))
    keys = Keys("r1")
    finals, got = [], threading.Event()

    def on_status(sample):
        doc = json.loads(payload_bytes(sample))
        if doc.get("state") in ("done", "degraded", "aborted"):
            finals.append(doc)
            got.set()

    sub = session.declare_subscriber(keys.status, on_status)
    log = StateLog(session, keys, robot.n_wheels)
    done = threading.Event()

    def client():
        try:
            track(far, keys, CIRCLE, robot.n_wheels, on_start=lambda r: started.set())
        except Exception:  # its session is cut: what it says is not the point here
            pass
        done.set()

    started = threading.Event()
    threading.Thread(target=client, daemon=True).start()
    try:
        assert started.wait(60.0)
        assert log.wait(lambda s: np.hypot(*s.velocity[:2]) > 0.3, 10.0) is not None
        link.frozen.set()
        assert got.wait(CLIENT_LEASE_MS / 1e3 + 10.0)  # bounded wait, not a timing claim
        assert finals[0]["state"] == "aborted"
        assert finals[0]["reason"].startswith("client gone"), finals[0]
        with log.lock:
            aborted_at = log.states[-1].stamp
        assert log.wait(lambda s: s.stamp > aborted_at and wheels_at_rest(robot)(s), 10.0)
    finally:
        sub.undeclare()
        log.sub.undeclare()
        link.close()
        far.close()
        session.close()
