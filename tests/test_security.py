"""Secured deployments against a real router and real processes (loopback, free ports).

Every denial is asserted where it matters: the plant's wheels (its published wheel speeds stay
at rest), the client's outcome, the router's own count; a positive control beside each shows
that the same message from the role allowed to send it does act, so that no assertion holds
merely because nothing was delivered at all.
"""

from __future__ import annotations

import datetime
import json
import math
import os
import stat
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
import zenoh

from conftest import TWO_LINES, assert_honest, track_at_once

from omniwheel.bridge.client import track
from omniwheel.bridge.wire.codec import Setpoint, encode_setpoint
from omniwheel.bridge.demo import SHOWCASE, free_endpoint
from omniwheel.bridge.transport.config import SessionConfig
from omniwheel.bridge.transport.net import Keys, open_secure, zenoh_config
from omniwheel.bridge.deployment.certificates import check_certificate
from omniwheel.bridge.deployment.denials import DenialLog
from omniwheel.bridge.deployment.access import (Identity, SecurityError, acl_config, grants,
                                       init_deployment, is_loopback, load_deployment, may)

GOAL_RMS, GOAL_HEADING = 0.01, math.radians(0.5)
WHEELS = 4


# ----------------------------------------------------------------------------- unit


def test_roles_grant_no_put_on_a_wildcard_key():
    for ident in (Identity("planner"), Identity("observer"), Identity("robot", "r1"),
                  Identity("controller", "r1"), Identity("operator", "r1"),
                  Identity("localizer", "r1")):
        for key in grants(ident)["send"].get("put", []):
            assert "*" not in key, (ident.name, key)


def test_the_ros2_roles_put_only_their_own_robots_ros2_topics():
    """rmw_zenoh's keys vary in their domain, type and hash chunks, so the ROS 2 roles' put
    grants hold wildcards there; never in the robot's name (but for /tf, which every robot
    shares), and none on omniwheel's own keys but the ros2 process' setpoints."""
    cmd = "0/r1/cmd_vel/geometry_msgs::msg::dds_::TwistStamped_/RIHS01_x"
    assert may(Identity("teleop", "r1"), "put", cmd)
    assert not may(Identity("teleop", "r2"), "put", cmd)
    assert not may(Identity("teleop", "r1"), "put", "omniwheel/r1/setpoint")
    assert not may(Identity("teleop", "r1"), "put", "0/r1/odom/nav_msgs::msg::dds_::Odometry_/h")
    assert may(Identity("ros2", "r1"), "put", "omniwheel/r1/setpoint")
    assert not may(Identity("ros2", "r1"), "put", "omniwheel/r2/setpoint")
    assert not may(Identity("ros2", "r1"), "put", cmd)  # it takes commands, sends none
    assert not may(Identity("ros2", "r1"), "liveliness_token",
                   "@ros2_lv/0/z/0/0/NN/%/%r2/omniwheel")  # no node in r2's namespace
    for role in ("ros2", "teleop"):
        for key in grants(Identity(role, "r1"))["send"].get("put", []):
            assert key == "*/tf/**" or "/r1/" in key, (role, key)
            assert not key.startswith("omniwheel/") or "*" not in key, (role, key)


def test_role_bindings_match_the_router_semantics():
    ctl = Identity("controller", "r1")
    assert may(ctl, "put", "omniwheel/r1/setpoint")
    assert not may(ctl, "put", "omniwheel/r2/setpoint")
    assert not may(ctl, "put", "omniwheel/*/setpoint")  # not included in a concrete key
    assert not may(Identity("operator", "r1"), "put", "omniwheel/r1/setpoint")
    assert may(Identity("operator", "r1"), "query", "omniwheel/r1/track")
    assert not may(Identity("observer"), "query", "omniwheel/r1/track")  # cancel acts
    assert not may(Identity("observer"), "declare_queryable", "omniwheel/r1/plan")
    assert may(Identity("planner"), "declare_queryable", "omniwheel/*/plan")


def test_acl_denies_by_default_and_names_one_subject_per_identity():
    idents = [Identity("robot", "r1"), Identity("observer")]
    acl = acl_config(idents)
    assert acl["enabled"] and acl["default_permission"] == "deny"
    assert [s["usernames"] for s in acl["subjects"]] == [["robot-r1"], ["observer"]]
    tls = acl_config(idents, tls=True)
    assert [s["cert_common_names"] for s in tls["subjects"]] == [["robot-r1"], ["observer"]]


@pytest.mark.parametrize("endpoint, loop", [
    ("tcp/127.0.0.1:7447", True), ("tcp/[::1]:7447", True), ("tls/localhost:7447", True),
    ("tcp/0.0.0.0:7447", False), ("tcp/[::]:7447", False), ("tcp/192.168.1.5:7447", False),
    ("tcp/robot.lab:7447", False), ("unixsock-stream//tmp/z.sock", True)])
def test_loopback_endpoints(endpoint, loop):
    assert is_loopback(endpoint) is loop


def test_init_writes_secrets_0600_and_never_overwrites_them(tmp_path):
    root = tmp_path / "dep"
    first = init_deployment(root, ids=["r1"])
    assert "credentials/controller-r1.json" in first["written"]
    for sub in ("credentials", "secrets"):
        assert stat.S_IMODE(os.stat(root / sub).st_mode) == 0o700
        for f in (root / sub).iterdir():
            assert stat.S_IMODE(os.stat(f).st_mode) == 0o600, f
    before = (root / "credentials" / "controller-r1.json").read_text()
    again = init_deployment(root, ids=["r2"])  # adds r2, keeps r1 and every secret
    assert again["ids"] == ["r1", "r2"]
    assert (root / "credentials" / "controller-r1.json").read_text() == before
    assert "credentials/controller-r1.json" not in again["written"]
    rotated = init_deployment(root, rotate=["controller-r1"])
    assert rotated["written"] == ["credentials/controller-r1.json"]
    after = json.loads((root / "credentials" / "controller-r1.json").read_text())
    assert after["password"] != json.loads(before)["password"]
    # the router's dictionary follows the credentials
    assert f"controller-r1:{after['password']}\n" in (root / "secrets" / "passwords.txt").read_text()
    with pytest.raises(SecurityError, match="--force"):
        init_deployment(root, tls=True)
    with pytest.raises(SecurityError, match="no such identity"):
        init_deployment(root, rotate=["controller-r9"])


def test_missing_credentials_and_unknown_robot_are_one_line(tmp_path):
    root = tmp_path / "dep"
    init_deployment(root, ids=["r1"])
    dep = load_deployment(root)
    os.remove(root / "credentials" / "operator-r1.json")
    with pytest.raises(SecurityError, match="no credentials for operator-r1"):
        dep.session_config(Identity("operator", "r1"))
    with pytest.raises(SecurityError, match="not a secured deployment"):
        load_deployment(tmp_path / "nothing")
    out = _cli("track", "--secure", str(root), "--id", "r7",
               '{"task": {"type": "pose", "goal": [1, 0, 0]}}')
    assert out.returncode == 2 and out.stderr.count("\n") == 1
    assert "--id r7" in out.stderr and "secure init" in out.stderr


def test_certificates_expired_or_from_another_ca_are_named(tmp_path):
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec

    a, b = tmp_path / "a", tmp_path / "b"
    init_deployment(a, ids=["r1"], tls=True)
    init_deployment(b, ids=["r1"], tls=True)
    check_certificate(a / "tls" / "robot-r1.pem", a / "tls" / "ca.pem", "robot-r1")
    with pytest.raises(SecurityError, match="not issued by this deployment's CA"):
        check_certificate(b / "tls" / "robot-r1.pem", a / "tls" / "ca.pem", "robot-r1")
    with pytest.raises(SecurityError, match="is for 'robot-r1', not controller-r1"):
        check_certificate(a / "tls" / "robot-r1.pem", a / "tls" / "ca.pem", "controller-r1")
    # an expired one, signed by the right CA
    ca_key = serialization.load_pem_private_key((a / "tls" / "ca.key").read_bytes(), None)
    ca = x509.load_pem_x509_certificate((a / "tls" / "ca.pem").read_bytes())
    old = datetime.datetime.now(datetime.timezone.utc) - datetime.timedelta(days=30)
    key = ec.generate_private_key(ec.SECP256R1())
    cert = (x509.CertificateBuilder().subject_name(ca.subject).issuer_name(ca.subject)
            .public_key(key.public_key()).serial_number(1).not_valid_before(old)
            .not_valid_after(old + datetime.timedelta(days=1)).sign(ca_key, hashes.SHA256()))
    expired = tmp_path / "expired.pem"
    expired.write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    with pytest.raises(SecurityError, match="expired on"):
        check_certificate(expired, a / "tls" / "ca.pem", None)


def test_denial_log_counts_decisions_not_cache_fills():
    """Lines as Zenoh 1.10 writes them: a cache fill (every message kind for a key just seen)
    is not a message; the cached decision after it is."""
    log = DenialLog()
    zid = "8d9a45ae887d6a54"
    subject = f"Interface(lo)+Username(operator-r1)+Transport(Tcp)+{zid}"
    pre = "2026-12-14T06:27:35Z TRACE rx-0 ThreadId(08) zenoh::net::routing::interceptor::access_control: "
    lines = [pre + "ACL (ingress): caching permissions for `omniwheel/r1/setpoint` ...",
             *(pre + f"{zid} on {subject} is unauthorized to {m} (ingress) on omniwheel/r1/setpoint"
               for m in ("Query", "Reply", "Put", "Delete", "Declare/Undeclare Subscriber")),
             pre + f"Using cached result: {zid} is unauthorized to Put (ingress) on omniwheel/r1/setpoint",
             pre + f"Using cached result: {zid} is unauthorized to Put (ingress) on omniwheel/r1/setpoint",
             pre + f"Using cached result: {zid} is authorized to Put (ingress) on omniwheel/r1/state",
             pre + f"Using cached result: {zid} is unauthorized to Put (egress) on omniwheel/r1/state"]
    for line in lines:
        log.feed(line + "\n")
    snap = log.snapshot()
    assert snap["denied"] == 2 and snap["allowed"] == 1 and snap["withheld"] == 1
    assert snap["by"] == {"operator-r1 put on omniwheel/r1/setpoint": 2}


def test_non_loopback_listener_needs_secure_or_insecure():
    out = _cli("router", "--listen", "tcp/0.0.0.0:1")
    assert out.returncode == 2 and "--secure DIR" in out.stderr and "--insecure" in out.stderr
    assert out.stderr.count("\n") == 1


def test_unsecured_peers_listen_on_loopback_only():
    conf = zenoh_config(["tcp/127.0.0.1:7447"])
    assert json.loads(conf.get_json("listen/endpoints")) == ["tcp/127.0.0.1:0"]


# ----------------------------------------------------------------------------- processes


def _cli(*argv, timeout=60.0):
    return subprocess.run([sys.executable, "-m", "omniwheel", *argv], capture_output=True,
                          text=True, timeout=timeout)


def _session(root, endpoint, role, robot=None):
    cfg = SessionConfig(connect=(endpoint,), secure=str(root), role=role, robot=robot)
    return open_secure(cfg, wait=5.0)


@pytest.fixture(scope="module")
def secured(tmp_path_factory):
    """A secured deployment of two robots (user/password), `omniwheel up`'s processes."""
    from omniwheel.bridge.services.processes import Supervisor

    root = tmp_path_factory.mktemp("secure") / "dep"
    endpoint = free_endpoint()
    init_deployment(root, ids=["r1", "r2"], endpoint=endpoint)
    logs = tmp_path_factory.mktemp("logs")
    sup = Supervisor(endpoint, ids=["r1", "r2"], log_dir=str(logs), secure=str(root))
    sup.start(timeout=90)
    sessions = {}

    def get(role, robot=None):
        key = (role, robot)
        if key not in sessions:
            sessions[key] = _session(root, endpoint, role, robot)
        return sessions[key]

    try:
        yield root, endpoint, get, sup
    finally:
        for s in sessions.values():
            s.close()
        sup.stop()


class Wheels:
    """The largest measured wheel speed of a robot over a window, from its State stream."""

    def __init__(self, session, robot_id):
        self.peak = 0.0
        self.latest = None
        self._sub = session.declare_subscriber(Keys(robot_id).state, self._on)

    def _on(self, sample):
        from omniwheel.bridge.wire.codec import decode_state

        st = decode_state(sample.payload.to_bytes(), WHEELS)
        self.latest = st
        self.peak = max(self.peak, float(np.max(np.abs(st.wheel_speed))))

    def window(self, seconds):
        self.peak = 0.0
        time.sleep(seconds)
        return self.peak

    def close(self):
        self._sub.undeclare()


def _setpoint(stamp, speed=10.0, seq=1):
    return encode_setpoint(Setpoint(np.full(WHEELS, speed), stamp, 0.3, seq))


def _accepted(get, rid):
    """Setpoints the plant of ``rid`` accepted, by its own count."""
    for reply in get("observer").get(Keys(rid).stats("plant"), timeout=3.0):
        if reply.ok is not None:
            return json.loads(reply.ok.payload.to_bytes())["accepted"].get("setpoint", 0)
    raise AssertionError(f"no plant stats from {rid}")


def _router_stats(get):
    for reply in get("observer").get("omniwheel/@router/stats", timeout=3.0):
        if reply.ok is not None:
            return json.loads(reply.ok.payload.to_bytes())
    raise AssertionError("no router stats")




@pytest.mark.slow
def test_anonymous_and_wrong_password_sessions_are_refused(secured, tmp_path):
    root, endpoint, get, _ = secured
    with pytest.raises(zenoh.ZError):
        zenoh.open(zenoh_config([endpoint], mode="client"))
    pose = '{"task": {"type": "pose", "goal": [1, 0, 0]}}'
    out = _cli("track", "--connect", endpoint, "--id", "r1", "--no-progress", "--wait", "0",
               pose)
    assert out.returncode == 4 and "refused an unauthenticated session" in out.stderr
    other = tmp_path / "other"  # same names, other passwords
    init_deployment(other, ids=["r1", "r2"], endpoint=endpoint)
    with pytest.raises(ConnectionError, match="refused operator-r1: wrong password"):
        _session(other, endpoint, "operator", "r1")
    # a refused credential is a router that will not serve us: exit 4 (docs/cli.md), not 2
    out = _cli("track", "--secure", str(other), "--connect", endpoint, "--id", "r1",
               "--no-progress", pose)
    assert out.returncode == 4 and "wrong password" in out.stderr, out.stderr
    # the right credentials do open
    assert get("operator", "r1") is not None


@pytest.mark.slow
def test_only_the_robots_controller_moves_its_wheels(secured):
    root, endpoint, get, _ = secured
    wheels = {rid: Wheels(get("observer"), rid) for rid in ("r1", "r2")}
    try:
        time.sleep(0.3)
        stamp = {rid: w.latest.stamp for rid, w in wheels.items()}
        pose = {rid: w.latest.pose.copy() for rid, w in wheels.items()}
        accepted = {rid: _accepted(get, rid) for rid in wheels}
        denied_before = _router_stats(get)["denied"]
        attempts = [(get("observer"), "omniwheel/r1/setpoint"),
                    (get("operator", "r1"), "omniwheel/r1/setpoint"),
                    (get("robot", "r1"), "omniwheel/r1/setpoint"),
                    (get("controller", "r1"), "omniwheel/r2/setpoint"),
                    (get("controller", "r1"), "omniwheel/*/setpoint")]
        for k in range(10):  # half a second of 50 Hz setpoints from each
            for session, key in attempts:
                rid = "r2" if "r2" in key else "r1"
                session.put(key, _setpoint(stamp[rid] + 0.02 * k, seq=100 + k))
            time.sleep(0.02)
        time.sleep(0.3)
        assert _accepted(get, "r1") == accepted["r1"] and _accepted(get, "r2") == accepted["r2"]
        for rid, w in wheels.items():  # not one setpoint applied: the robots did not move
            # (a realistic plant at rest creeps by its encoder noise, 0.13 mm in a second
            # measured; one forged setpoint of 10 rad/s for its 0.3 s would move it ~15 cm)
            assert np.hypot(*(w.latest.pose[:2] - pose[rid][:2])) < 1e-3, rid
        denied = _router_stats(get)["denied"] - denied_before
        assert denied >= 5 * 10 - 5  # counted by the router (a put or two may race a cache)
        # positive control: the same setpoint from r1's controller turns r1's wheels only
        ctl = get("controller", "r1")
        stamp1 = wheels["r1"].latest.stamp
        for k in range(10):
            ctl.put("omniwheel/r1/setpoint", _setpoint(stamp1 + 0.02 * k, 5.0, seq=500 + k))
            time.sleep(0.02)
        assert wheels["r1"].window(0.1) > 2.0
        assert _accepted(get, "r1") >= accepted["r1"] + 5
        assert _accepted(get, "r2") == accepted["r2"]
    finally:
        for w in wheels.values():
            w.close()
        time.sleep(1.0)  # the ramp to rest after the ttl


@pytest.mark.slow
def test_observer_cannot_answer_a_plan_query(secured):
    root, endpoint, get, _ = secured
    bogus = get("observer").declare_queryable(
        "omniwheel/r1/plan", lambda q: q.reply(q.key_expr, b'{"version": 1, "forged": true}'))
    try:
        time.sleep(0.3)
        body = json.dumps({"task": {"type": "pose", "goal": [0.3, 0.0, 0.0]}}).encode()
        replies = [r.ok.payload.to_bytes() for r in
                   get("operator", "r1").get("omniwheel/r1/plan", payload=body, timeout=30.0)
                   if r.ok is not None]
        assert replies and all(b"forged" not in r for r in replies)
        assert all(json.loads(r)["status"] in ("optimal", "limited") for r in replies)
    finally:
        bogus.undeclare()


@pytest.mark.slow
def test_the_observer_plans_on_its_own_lane_only_with_its_lower_budget(secured):
    """Issue 22: the read-only observer could submit any planning work on the robots' own
    lane. Its plan requests now go on ``plan/as/observer`` only (the router drops them on
    ``plan``, and on another identity's lane), where the planner gives them the observer's
    budget: work over it is refused at once, naming the budget; a small plan is answered."""
    from omniwheel.bridge.services.planner_node import BUDGET

    root, endpoint, get, _ = secured
    keys = Keys("r1")
    small = json.dumps({"task": {"type": "pose", "goal": [0.3, 0.0, 0.0]}}).encode()
    observer = get("observer")

    def answers(key, body):
        return [json.loads(r.ok.payload.to_bytes()) if r.ok is not None else
                json.loads(r.err.payload.to_bytes()) for r in
                observer.get(key, payload=body, timeout=30.0)]

    assert answers(keys.plan, small) == []
    assert answers(keys.plan_as("operator-r1"), small) == []
    # the planner answers there: a plan (or, on a machine too busy for the observer's
    # budget, a timeout: an answer of the planner's, where the router gave none above)
    mine = answers(keys.plan_as("observer"), small)
    assert len(mine) == 1 and (mine[0].get("status") in ("optimal", "limited")
                               or mine[0]["error"]["code"] == "timeout"), mine
    big = json.dumps({"task": {"type": "pose", "goal": [0.3, 0.0, 0.0]}, "intervals": 400,
                      "transcription": "collocation"}).encode()
    refused = answers(keys.plan_as("observer"), big)
    assert refused[0]["error"]["code"] == "invalid_request", refused
    assert f"budget of {BUDGET['observer']:g} s" in refused[0]["error"]["message"]
    # the same request within the operator's budget is admitted on its lane (planned, or
    # stopped by the budget on a busy machine: not refused unsolved)
    operator = [json.loads((r.ok or r.err).payload.to_bytes()) for r in
                get("operator", "r1").get(keys.plan_as("operator-r1"), payload=big,
                                          timeout=90.0)]
    assert len(operator) == 1 and (operator[0].get("status") in ("optimal", "limited")
                                   or operator[0]["error"]["code"] == "timeout"), operator


@pytest.mark.slow
def test_the_ros2_node_takes_cmd_vel_from_its_robots_teleop_only(secured, robot):
    """Issue 23, secured: robot r1's ROS 2 node (identity ros2-r1) takes cmd_vel from r1's
    teleop identity, which also reads r1's odometry; r2's teleop can neither send r1 a
    command (the router drops it: the node never sees it) nor read r1's odometry."""
    from rmw_zenoh_client import RosPublisher, RosSubscriber, twist_stamped

    from omniwheel.bridge.ros2.node import Ros2Node

    root, endpoint, get, _ = secured
    node = Ros2Node(get("ros2", "r1"), robot, "r1")
    twist = "geometry_msgs/msg/TwistStamped"
    foreign = RosPublisher(get("teleop", "r2"), "/r1/cmd_vel", twist)
    own = RosPublisher(get("teleop", "r1"), "/r1/cmd_vel", twist)
    odom_own = RosSubscriber(get("teleop", "r1"), "/r1/odom", "nav_msgs/msg/Odometry")
    odom_foreign = RosSubscriber(get("teleop", "r2"), "/r1/odom", "nav_msgs/msg/Odometry")
    try:
        deadline = time.monotonic() + 20
        while node._robot_clock() is None or not odom_own.taken():
            assert time.monotonic() < deadline, "no State reached the ros2 node, or no odometry"
            time.sleep(0.05)
        before = _accepted(get, "r1")
        for _ in range(10):
            foreign.put(twist_stamped(0.1, 0.0, 0.0))
            time.sleep(0.05)
        time.sleep(1.0)
        assert node.stats["cmd_vel"]["accepted"] == 0 and not node.stats["dropped"], node.stats
        assert _accepted(get, "r1") == before
        assert odom_foreign.taken() == []
        for _ in range(10):  # the positive control: r1's teleop drives r1
            own.put(twist_stamped(0.1, 0.0, 0.0))
            time.sleep(0.05)
        time.sleep(0.5)
        assert node.stats["cmd_vel"]["accepted"] >= 5, node.stats
        assert _accepted(get, "r1") >= before + 5
    finally:
        for x in (foreign, own, odom_own, odom_foreign):
            x.close()
        node.close()
        time.sleep(1.5)  # the last command's ttl and the ramp to rest


@pytest.mark.slow
def test_forged_status_and_foreign_cancel_leave_the_run_alone(secured, robot):
    """While operator-r1's run goes, an observer, r1's robot and r2's operator forge an
    `aborted` status for it and try to cancel it; r2's controller forges one on r1's key.
    The client reports the run's real end, `done`, and the robot completed the plan."""
    root, endpoint, get, _ = secured
    forgers = [get("observer"), get("robot", "r1"), get("operator", "r2"),
               get("controller", "r2")]
    stop = threading.Event()
    cancel = json.dumps({"version": 1, "cancel": True}).encode()
    cancel_answers = []

    def forge(reply):
        def loop():
            doc = json.dumps({"version": 1, "run": reply["run"], "state": "aborted",
                              "t": 0.5, "position_error": 0.0, "heading_error": 0.0,
                              "reason": "forged", "rms_position_error": 0.0,
                              "max_heading_error": 0.0}).encode()
            while not stop.is_set():
                for s in forgers:
                    s.put("omniwheel/r1/status", doc)
                for s in (get("observer"), get("operator", "r2")):
                    cancel_answers.extend(r for r in s.get("omniwheel/r1/track", payload=cancel,
                                                            timeout=0.2))
                time.sleep(0.05)
        threading.Thread(target=loop, daemon=True).start()

    try:
        report = track(get("operator", "r1"), Keys("r1"), SHOWCASE[0][1], WHEELS, robot=robot,
                       on_start=forge)
    finally:
        stop.set()
    # the client's outcome is the MPC's own record of the run, never a forged one
    from omniwheel.bridge.client import run_outcome

    truth = run_outcome(get("operator", "r1"), Keys("r1"), report.run)
    assert truth is not None and truth["state"] in ("done", "degraded"), truth
    assert report.final["state"] == truth["state"], (report.final, truth)
    assert report.final.get("reason", "") == truth.get("reason", "") != "forged"
    assert report.final["rms_position_error"] == truth["rms_position_error"]
    assert report.duration - report.final["t"] < 0.05  # it ran to its end
    assert cancel_answers == []  # no MPC answered them: the router never delivered them


@pytest.mark.slow
def test_two_secured_robots_track_at_once(secured, robot):
    """The unsecured two-robot test of tests/test_services.py, secured: the same lines at once
    on r1 and r2, each tracked by its own operator, each its own way, each verdict honest."""
    root, endpoint, get, _ = secured
    out, errors = track_at_once(lambda rid: get("operator", rid), TWO_LINES, WHEELS,
                                robot=robot, tolerances={"rms_position_error": GOAL_RMS,
                                                         "max_heading_error_deg": 1.0})
    assert not errors, errors
    assert set(out) == {"r1", "r2"}
    for rid, report in out.items():
        assert_honest(report.final)
    d1 = out["r1"].path[-1, :2] - out["r1"].trajectory.pose[0, :2]
    d2 = out["r2"].path[-1, :2] - out["r2"].trajectory.pose[0, :2]
    assert abs(d1[0]) > 0.8 and abs(d1[1]) < 0.05  # each its own way
    assert abs(d2[1]) > 0.8 and abs(d2[0]) < 0.05


@pytest.mark.slow
def test_tls_refuses_anonymous_and_foreign_certificates(tmp_path):
    port = free_endpoint().rsplit(":", 1)[1]
    endpoint = f"tls/localhost:{port}"
    root, foreign = tmp_path / "dep", tmp_path / "foreign"
    init_deployment(root, ids=["r1"], tls=True, endpoint=endpoint)
    init_deployment(foreign, ids=["r1"], tls=True, endpoint=endpoint)
    router = subprocess.Popen([sys.executable, "-m", "omniwheel", "router", "--secure",
                               str(root)], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                              text=True)
    try:
        assert "secured (tls" in router.stdout.readline()
        robot_session = _session(root, endpoint, "robot", "r1")  # its own certificate: opens
        robot_session.close()

        def raw(cert_dir, with_cert=True):
            c = zenoh.Config()
            c.insert_json5("mode", '"client"')
            c.insert_json5("connect/endpoints", json.dumps([endpoint]))
            c.insert_json5("transport/link/tls/root_ca_certificate",
                           json.dumps(str(root / "tls" / "ca.pem")))
            if with_cert:
                c.insert_json5("transport/link/tls/enable_mtls", "true")
                c.insert_json5("transport/link/tls/connect_certificate",
                               json.dumps(str(cert_dir / "tls" / "robot-r1.pem")))
                c.insert_json5("transport/link/tls/connect_private_key",
                               json.dumps(str(cert_dir / "tls" / "robot-r1.key")))
            return zenoh.open(c)

        with pytest.raises(zenoh.ZError):
            raw(root, with_cert=False)  # no client certificate
        with pytest.raises(zenoh.ZError):
            raw(foreign)  # a certificate of another CA, trusted by nobody here
        # our own session names it before Zenoh is asked
        os.replace(foreign / "tls" / "robot-r1.pem", root / "tls" / "robot-r1.pem")
        os.replace(foreign / "tls" / "robot-r1.key", root / "tls" / "robot-r1.key")
        with pytest.raises(SecurityError, match="not issued by this deployment's CA"):
            _session(root, endpoint, "robot", "r1")
    finally:
        router.terminate()
        router.wait(timeout=10)


def test_insecure_allows_a_network_listener_with_a_warning(capsys):
    """Checked on the configuration alone: no test process listens beyond loopback."""
    from omniwheel.bridge.transport.net import check_exposure

    conf = zenoh_config(listen=["tcp/0.0.0.0:7447"], mode="router")
    with pytest.raises(SecurityError, match="would let anyone who reaches it drive"):
        check_exposure(conf, insecure=False)
    check_exposure(conf, insecure=True)
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "warning" in err and "tcp/0.0.0.0:7447" in err
    check_exposure(zenoh_config(["tcp/10.0.0.5:7447"], mode="client"), insecure=False)  # a
    # client listens on nothing, wherever its router is


def test_the_secured_demo_writes_its_deployment_and_picks_its_scheme(tmp_path):
    """`omniwheel demo --secure DIR` (docs/security.md): a DIR without a deployment gets one
    for r1; the endpoint is a free loopback port in the deployment's scheme; a deployment
    without r1 is refused by name. (The demo's runs are those of docs/services.md, and its
    secured sessions those of the quick start: both run in tests/test_examples.py.)"""
    from omniwheel.bridge.demo import secure_endpoint

    fresh = tmp_path / "fresh"
    endpoint = secure_endpoint(str(fresh))
    assert endpoint.startswith("tcp/127.0.0.1:") and load_deployment(fresh).ids == ("r1",)
    init_deployment(tmp_path / "tls", ids=["r1"], tls=True)
    assert secure_endpoint(str(tmp_path / "tls")).startswith("tls/localhost:")
    init_deployment(tmp_path / "other", ids=["r2"])
    with pytest.raises(ValueError, match="drives robot r1"):
        secure_endpoint(str(tmp_path / "other"))


def test_denials_cost_bounded_memory_and_log_whatever_a_peer_sends(tmp_path):
    """Issue 22: 200,000 denied puts on ever new keys grew the router's count and log with
    each key. Counted per identity and key pattern, at most MAX_ENTRIES of them; the log
    rate-limited."""
    import os as _os

    log = DenialLog()
    r, w = _os.pipe()
    log._out = w
    zid = "8d9a45ae887d6a54"
    pre = "TRACE rx-0 ThreadId(08) zenoh::net::routing::interceptor::access_control: "
    for k in range(20000):
        log.feed(pre + f"Using cached result: {zid} is unauthorized to Put (ingress) on "
                       f"omniwheel/r1/x{k}\n")
        log.feed(pre + f"Using cached result: {zid} is unauthorized to Put (ingress) on "
                       f"omniwheel/r{k}/setpoint\n")
    _os.close(w)
    with _os.fdopen(r) as f:
        printed = f.read().splitlines()
    snap = log.snapshot()
    assert snap["denied"] == 40000 and sum(snap["by"].values()) == 40000
    assert len(snap["by"]) <= DenialLog.MAX_ENTRIES + 1 and snap["by"]["other"] > 0
    assert snap["by"][f"{zid} put on omniwheel/r1/**"] == 20000
    assert len(json.dumps(snap)) < 64_000
    assert len(printed) <= DenialLog.LINES + 1, len(printed)


@pytest.mark.slow
def test_every_runs_path_reaches_its_robots_teleop_and_a_late_one(secured, robot):
    """Issue 23, secured: a run the operator starts has its Path published by r1's ROS 2
    node (it asks r1's MPC for the run's poses: ros2-r1 may, the controller answers); r1's
    teleop gets it live and, joining late, from the plan's history both ways rmw_zenoh asks;
    r2's teleop gets neither."""
    from rmw_zenoh_client import RosSubscriber, late_history

    from omniwheel.bridge.client import cancel_run, start_run
    from omniwheel.bridge.ros2.node import Ros2Node

    _, _, get, _ = secured
    node = Ros2Node(get("ros2", "r1"), robot, "r1")
    path = "nav_msgs/msg/Path"
    own = RosSubscriber(get("teleop", "r1"), "/r1/plan", path)
    foreign = RosSubscriber(get("teleop", "r2"), "/r1/plan", path)
    operator = get("operator", "r1")
    try:
        deadline = time.monotonic() + 20
        while node._robot_clock() is None:
            assert time.monotonic() < deadline, "no State reached the ros2 node"
            time.sleep(0.05)
        reply, traj = start_run(operator, Keys("r1"), {"task": {"type": "pose",
                                                                "goal": [0.1, 0.05, 0.0]}},
                                WHEELS, None)
        try:
            deadline = time.monotonic() + 30
            while not own.taken():
                assert time.monotonic() < deadline, f"no Path reached r1's teleop: {node.stats}"
                time.sleep(0.05)
        finally:
            cancel_run(operator, Keys("r1"), reply["run"])
        assert len(own.taken()[0][1].poses) == len(traj.pose)
        late = late_history(get("teleop", "r1"), "/r1/plan", path)
        assert sorted(form for form, _, _ in late) == ["advanced", "publication cache"], late
        assert late_history(get("teleop", "r2"), "/r1/plan", path, timeout=2.0) == []
        assert foreign.taken() == []
    finally:
        for x in (own, foreign):
            x.close()
        node.close()
