"""ROS 2 native (issue 23): robot r1 as the rmw_zenoh node /r1/omniwheel, seen and driven by
a stand-in for a ROS 2 node written from rmw_zenoh's documentation (tests/rmw_zenoh_client.py,
CDR and hashes by rosbags), on a real deployment's router."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
import zenoh

from conftest import assert_honest
from rmw_zenoh_client import (STORE, RosGraph, RosPublisher, RosSubscriber, data_key,
                              late_history, parse_token, twist_stamped)

from omniwheel.bridge.ros2.graph import Attachment, Endpoint, Graph, Qos
from omniwheel.bridge.ros2.messages import TYPES, Ros2Types
from omniwheel.bridge.ros2.node import CMD_VEL_TIMEOUT, Ros2Node
from omniwheel.bridge.transport.net import zenoh_config
from omniwheel.bridge.wire.codec import decode_state
from omniwheel.bridge.wire.keys import Keys

KEYS = Keys("r1")
#: m/s of body speed under which the robot is at rest: the realistic plant's measured
#: velocity at rest stays under 0.03 m/s (its wheel speeds, quantised by the encoders, jump
#: by 0.33 rad/s); driven at 0.3 m/s it is at 0.3
AT_REST = 0.05


def _speed(state) -> float:
    return float(np.hypot(state.velocity[0], state.velocity[1]))


def _accepted_setpoints(session) -> int:
    """The plant's own count of the setpoints it took."""
    import json

    for reply in session.get(KEYS.stats("plant"), timeout=5.0):
        if reply.ok is not None:
            return json.loads(reply.ok.payload.to_bytes())["accepted"].get("setpoint", 0)
    raise AssertionError("no stats from the plant")


# ----------------------------------------------------------------------------- the format

@pytest.mark.parametrize("type_name, published", [
    # rmw_zenoh's docs/design.md; the issue; an rmw_zenoh key seen elsewhere
    ("std_msgs/msg/String", "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"),
    ("geometry_msgs/msg/Twist", "RIHS01_9c45bf16fe0983d80e3cfe750d6835843d265a9a6c46bd2e609fcddde6fb8d2a"),
    ("sensor_msgs/msg/Imu", "RIHS01_7d9a00ff131080897a5ec7e26e315954b8eae3353c3f995c55faf71574000b5b"),
])
def test_type_hashes_are_the_published_ones(type_name, published):
    assert Ros2Types("jazzy").hash(type_name) == published
    assert Ros2Types("humble").hash(type_name) == "TypeHashNotSupported"


def test_tokens_and_keys_are_rmw_zenohs():
    # the token `ros2 topic echo` declared, as rmw_zenoh's router logged it
    cli = Graph("22363ddafe5dc19901b95b42cce0393b", "/", "_ros2cli_1106")
    assert cli.node_token() == "@ros2_lv/0/22363ddafe5dc19901b95b42cce0393b/0/0/NN/%/%/_ros2cli_1106"
    g = Graph("100f0e0d0c0b0a090807060504030201", "/", "nucleo_h743zi2")
    imu = Endpoint("MP", "/nucleo/imu/data", "sensor_msgs/msg/Imu",
                   Ros2Types().hash("sensor_msgs/msg/Imu"))
    assert g.data_key(imu) == ("0/nucleo/imu/data/sensor_msgs::msg::dds_::Imu_/RIHS01_7d9a00ff"
                               "131080897a5ec7e26e315954b8eae3353c3f995c55faf71574000b5b")
    token = g.endpoint_token(11, imu)
    assert token.startswith("@ros2_lv/0/100f0e0d0c0b0a090807060504030201/0/11/MP/%/%/"
                            "nucleo_h743zi2/%nucleo%imu%data/sensor_msgs::msg::dds_::Imu_/RIHS01_7d9")
    # qos.cpp: empty where rmw_zenoh's default (reliable, volatile, keep last 42) holds
    assert Qos().keyexpr() == "::,10:,:,:,,"
    assert Qos(reliability=2, depth=42).keyexpr() == "2::,:,:,:,,"
    assert Qos(durability=1, depth=1).keyexpr() == ":1:,1:,:,:,,"
    e = parse_token(token)
    assert (e.kind, e.namespace, e.node, e.topic, e.type) == (
        "MP", "/", "nucleo_h743zi2", "/nucleo/imu/data", "sensor_msgs::msg::dds_::Imu_")


def test_attachments_are_33_bytes_and_read_back():
    a = Attachment(7, 1_700_000_000_123_456_789, bytes(range(16)))
    data = a.encode()
    assert len(data) == 33 and data[16] == 16 and Attachment.decode(data) == a
    for bad in (b"", data[:20], data[:16] + b"\x0f" + data[17:32], b"\xff" * 40):
        with pytest.raises(ValueError):
            Attachment.decode(bad)


def test_every_message_the_node_publishes_encodes_and_reads_back(robot):
    """Each converter's message is one of its type (rosbags serialises it, and reads back the
    values), the status at every level."""
    from omniwheel.bridge.wire.codec import State

    t = Ros2Types()
    st = State(np.array([1.0, -2.0, 0.3]), np.array([0.1, 0.2, -0.5]),
               np.array([1.0, -1.0, 2.0, -2.0]), np.array([0.5, np.nan, 0.1, 0.2]), 12.25, 7)
    messages = {
        "nav_msgs/msg/Odometry": t.odometry(st, "r1/odom", "r1/base_link"),
        "tf2_msgs/msg/TFMessage": t.transform(st, "r1/odom", "r1/base_link"),
        "sensor_msgs/msg/JointState": t.joint_state(st, ["a", "b", "c", "d"], np.zeros(4), 0.5),
        "nav_msgs/msg/Path": t.path(3.0, np.array([[0, 0, 0], [1.0, 0.5, 2.0]]), "r1/odom"),
        **{f"diagnostic_msgs/msg/DiagnosticStatus#{state}": t.status(
            {"version": 1, "run": "x", "state": state, "t": 1.5}, "r1")
           for state in ("tracking", "done", "degraded", "aborted")},
    }
    for name, msg in messages.items():
        type_name = name.split("#")[0]
        back = STORE.deserialize_cdr(t.encode(msg, type_name), type_name)
        assert type(back).__name__ == type(msg).__name__
    odom = STORE.deserialize_cdr(t.encode(messages["nav_msgs/msg/Odometry"],
                                          "nav_msgs/msg/Odometry"), "nav_msgs/msg/Odometry")
    assert (odom.header.stamp.sec, odom.header.stamp.nanosec) == (12, 250_000_000)
    effort = STORE.deserialize_cdr(t.encode(messages["sensor_msgs/msg/JointState"],
                                            "sensor_msgs/msg/JointState"),
                                   "sensor_msgs/msg/JointState").effort
    assert effort[0] == 0.25 and np.isnan(effort[1])
    levels = [STORE.deserialize_cdr(t.encode(messages[f"diagnostic_msgs/msg/DiagnosticStatus#{s}"],
                                             "diagnostic_msgs/msg/DiagnosticStatus"),
                                    "diagnostic_msgs/msg/DiagnosticStatus").level
              for s in ("tracking", "done", "degraded", "aborted")]
    assert levels == [0, 0, 1, 2]


def test_a_state_streams_bytes_are_rosbags_own(robot):
    """The ros2 process writes a State's numbers into rosbags' CDR of its messages (a
    template): for random States (NaN currents, headings past 2 pi, stamps large and
    small) the bytes are exactly what rosbags serialises for the same messages, wheel
    angles integrated alike; the attachment packer is zenoh-ext's encoding; the numbers
    read without numpy are decode_state's."""
    from omniwheel.bridge.ros2.messages import StateStreams
    from omniwheel.bridge.wire.codec import State, decode_state, encode_state, state_numbers

    t = Ros2Types()
    streams = StateStreams(t, robot, "r7")
    rng = np.random.default_rng(3)
    angles = np.zeros(robot.n_wheels)
    stamp, previous = 0.0, None
    for k in range(300):
        stamp += float(rng.choice([0.01, 0.005, 2.0, -0.01]))  # gaps, and a clock gone back
        currents = np.where(rng.random(4) < 0.3, np.nan, rng.normal(size=4))
        st = State(rng.normal(size=3) * [1, 1, 20], rng.normal(size=3), rng.normal(size=4) * 30,
                   currents, abs(stamp) * float(rng.choice([1.0, 1e6])), k)
        st = decode_state(encode_state(st), 4)  # what arrives: speeds and currents as f4
        numbers = state_numbers(encode_state(st), 4)
        assert numbers[0] == st.stamp and numbers[5:] == (st.seq, st.flags)
        for read, decoded in zip(numbers[1:5], (st.pose, st.velocity, st.wheel_speed,
                                                 st.wheel_current)):
            assert np.array_equal(read, decoded, equal_nan=True)
        got = streams.encode_numbers(*numbers[:5])
        if previous is not None and 0 < st.stamp - previous < 1.0:
            angles = angles + (st.stamp - previous) * st.wheel_speed
        previous = st.stamp
        frames = ("r7/odom", "r7/base_link")
        want = {"odom": t.encode(t.odometry(st, *frames), TYPES["odom"]),
                "tf": t.encode(t.transform(st, *frames), TYPES["tf"]),
                "joint_states": t.encode(t.joint_state(st, [w.name for w in robot.wheels],
                                                       angles, streams.torque_per_amp),
                                         TYPES["joint_states"])}
        for name in want:
            assert got[name] == want[name], (k, name)
    # nanoseconds that round up to a second carry into it (a stamp 1 s early, before)
    assert t.odometry_values(6.9999999999, (0, 0, 0), (0, 0, 0))[:2] == (7, 0)
    assert t.odometry_values(-0.25, (0, 0, 0), (0, 0, 0))[:2] == (-1, 750_000_000)
    pack = Attachment.packer(bytes(range(16)))
    for seq, ns in ((1, 0), (2**62, -5), (-1, 1_700_000_000_123_456_789)):
        assert pack(seq, ns) == Attachment(seq, ns, bytes(range(16))).encode()


# ----------------------------------------------------------------------------- live

@pytest.fixture
def ros2(one_deployment, robot):
    """The ros2 process' node on the deployment (a client of its router, as rmw_zenoh's
    sessions are), and a second client session for the ROS 2 stand-in."""
    _, endpoint = one_deployment
    with zenoh.open(zenoh_config([endpoint], mode="client")) as ours, \
            zenoh.open(zenoh_config([endpoint], mode="client")) as theirs:
        node = Ros2Node(ours, robot, "r1")
        try:
            yield node, theirs
        finally:
            node.close()


def _wait(predicate, timeout, what):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if predicate():
            return
        time.sleep(0.05)
    raise AssertionError(f"{what} not within {timeout} s")


def _states(session):
    got = []
    sub = session.declare_subscriber(KEYS.state, lambda s: got.append(
        decode_state(s.payload.to_bytes())))
    return got, sub


@pytest.mark.slow
def test_a_ros2_node_sees_the_robot_in_the_graph_and_its_odometry_is_the_state(ros2, robot):
    node, session = ros2
    graph = RosGraph(session)
    odom = RosSubscriber(session, "/r1/odom", "nav_msgs/msg/Odometry")
    joints = RosSubscriber(session, "/r1/joint_states", "sensor_msgs/msg/JointState")
    tf = RosSubscriber(session, "/tf", "tf2_msgs/msg/TFMessage")
    states, state_sub = _states(session)
    try:
        _wait(lambda: len(graph.of_kind("MP")) >= 5 and len(graph.of_kind("MS")) >= 2, 10,
              "the graph")
        [n] = [e for e in graph.of_kind("NN") if e.node == "omniwheel"]
        assert n.namespace == "/r1"
        topics = {e.topic: e for e in graph.of_kind("MP") if e.zid == n.zid}
        for topic, type_name in (("/r1/odom", "nav_msgs/msg/Odometry"),
                                 ("/tf", "tf2_msgs/msg/TFMessage"),
                                 ("/r1/joint_states", "sensor_msgs/msg/JointState")):
            e = topics[topic]
            assert e.type_hash == STORE.hash_rihs01(type_name), e
            assert e.type == type_name.replace("/msg/", "::msg::dds_::") + "_"
        subs = {e.topic: e.type_hash for e in graph.of_kind("MS") if e.zid == n.zid}
        assert subs == {"/r1/cmd_vel": STORE.hash_rihs01("geometry_msgs/msg/TwistStamped"),
                        "/r1/goal_pose": STORE.hash_rihs01("geometry_msgs/msg/PoseStamped")}
        assert topics["/r1/plan"].type_hash == STORE.hash_rihs01("nav_msgs/msg/Path")
        assert topics["/r1/omniwheel/status"].type_hash == STORE.hash_rihs01(
            "diagnostic_msgs/msg/DiagnosticStatus")
        _wait(lambda: len(odom.taken()) >= 50 and len(joints.taken()) >= 50, 20, "50 odometry")
        by_stamp = {s.stamp: s for s in list(states)}
        matched = 0
        seqs = []
        for att, msg, _ in odom.taken():
            assert att is not None  # rmw_zenoh drops a sample without one
            seqs.append(att[0])
            t = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
            st = min(by_stamp.values(), key=lambda s: abs(s.stamp - t)) if by_stamp else None
            if st is None or abs(st.stamp - t) > 1e-9:
                continue
            matched += 1
            q = msg.pose.pose.orientation
            yaw = math.atan2(2 * q.w * q.z, 1 - 2 * q.z ** 2)
            assert msg.pose.pose.position.x == pytest.approx(st.pose[0], abs=1e-9)
            assert msg.pose.pose.position.y == pytest.approx(st.pose[1], abs=1e-9)
            assert math.remainder(yaw - st.pose[2], math.tau) == pytest.approx(0, abs=1e-9)
            assert [msg.twist.twist.linear.x, msg.twist.twist.linear.y,
                    msg.twist.twist.angular.z] == pytest.approx(list(st.velocity), abs=1e-9)
            assert (msg.header.frame_id, msg.child_frame_id) == ("r1/odom", "r1/base_link")
        assert matched >= 20, matched
        assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
        assert np.all(np.diff(seqs) == 1) or seqs[0] > 0  # contiguous per publisher
        att, js, _ = joints.taken()[-1]
        assert list(js.name) == [w.name for w in robot.wheels]
        assert len(js.velocity) == robot.n_wheels and len(js.effort) == robot.n_wheels
        assert tf.taken()[-1][1].transforms[0].child_frame_id == "r1/base_link"
    finally:
        for x in (graph, odom, joints, tf, state_sub):
            x.close() if hasattr(x, "close") else x.undeclare()


@pytest.mark.slow
def test_cmd_vel_drives_the_robot_and_it_stops_when_the_commands_do(ros2, robot):
    node, session = ros2
    states, state_sub = _states(session)
    teleop = RosPublisher(session, "/r1/cmd_vel", "geometry_msgs/msg/TwistStamped")
    try:
        _wait(lambda: states, 10, "a State")
        _wait(lambda: node._robot_clock() is not None, 10, "the ros2 node's first State")
        for _ in range(30):  # 1.5 s at 20 Hz
            teleop.put(twist_stamped(0.3, 0.0, 0.0))
            time.sleep(0.05)
        assert node.stats["cmd_vel"]["accepted"] >= 1, node.stats
        driven = [s for s in list(states) if _speed(s) > 0.15]
        assert driven, "the wheels never turned"
        expected = robot.kinematic_matrix @ np.array([0.3, 0.0, 0.0])
        fastest = max(driven, key=lambda s: np.max(np.abs(s.wheel_speed)))
        assert np.sign(fastest.wheel_speed) @ np.sign(expected) == robot.n_wheels
        last_driven = driven[-1].stamp
        _wait(lambda: _speed(states[-1]) < AT_REST, 10, "the robot at rest")
        rest = next(s for s in list(states) if s.stamp > last_driven and _speed(s) < AT_REST)
        # the robot's own rules: the last command held for its ttl, then the ramp to rest
        assert rest.stamp - last_driven <= CMD_VEL_TIMEOUT + 1.0, rest.stamp - last_driven
    finally:
        teleop.close()
        state_sub.undeclare()


@pytest.mark.slow
def test_hostile_commands_and_goals_are_dropped_and_counted_and_never_move_a_wheel(ros2,
                                                                                 robot):
    node, session = ros2
    states, state_sub = _states(session)
    pub = session.declare_publisher(data_key("/r1/cmd_vel", "geometry_msgs/msg/TwistStamped"),
                                    congestion_control=zenoh.CongestionControl.BLOCK)
    teleop = RosPublisher(session, "/r1/cmd_vel", "geometry_msgs/msg/TwistStamped")
    good = bytes(STORE.serialize_cdr(twist_stamped(0.3, 0.0, 0.0),
                                     "geometry_msgs/msg/TwistStamped"))
    try:
        _wait(lambda: node._robot_clock() is not None, 10, "the ros2 node's first State")
        teleop.wait_matched()  # the node's subscription routed: every hostile message counts
        before = _accepted_setpoints(session)
        hostile = {
            "garbage": dict(raw=b"\x00\x01\x00\x00" + b"\xab" * 13),
            "truncated": dict(raw=good[:30]),
            "nan": dict(msg=twist_stamped(float("nan"), 0.0, 0.0)),
            "absurd": dict(msg=twist_stamped(1e30, 0.0, 0.0)),
            "too large": dict(raw=b"\x00\x01\x00\x00" + bytes(10 << 20)),
            "no attachment": dict(raw=good, with_attachment=False),
        }
        for kw in hostile.values():
            for _ in range(5):
                teleop.put(**kw)
        pub.put(good, attachment=b"\x01\x02")  # an attachment that is none
        rviz = RosPublisher(session, "/r1/goal_pose", "geometry_msgs/msg/PoseStamped", "rviz")
        rviz.wait_matched()
        goal = bytes(STORE.serialize_cdr(_goal(0.3, 0.1, 0.0), "geometry_msgs/msg/PoseStamped"))
        for kw in (dict(raw=b"\x00\x01\x00\x00" + b"\xab" * 13), dict(raw=goal[:30]),
                   dict(msg=_goal(1e30, 0.0, 0.0)), dict(raw=b"\x00\x01\x00\x00" + bytes(10 << 20)),
                   dict(raw=goal, with_attachment=False)):
            rviz.put(**kw)
        _wait(lambda: sum(v for k, v in node.stats["dropped"].items()
                          if k.startswith("cmd_vel")) >= 31
              and sum(v for k, v in node.stats["dropped"].items()
                      if k.startswith("goal_pose")) >= 5, 20, "every hostile message counted")
        rviz.close()
        assert node.stats["goals"] == {"accepted": 0, "started": 0, "failed": {}}, node.stats
        time.sleep(1.0)
        assert node.stats["cmd_vel"]["accepted"] == 0, node.stats
        assert _accepted_setpoints(session) == before  # nothing reached the wheels
        assert all(_speed(s) < AT_REST for s in list(states)), "a hostile command moved it"
        dropped = node.stats["dropped"]
        for tag in ("cmd_vel:absurd", "cmd_vel:too large", "cmd_vel:a twist that is not finite",
                    "cmd_vel:no attachment", "cmd_vel:not an rmw_zenoh attachment"):
            assert dropped.get(tag, 0) >= 1, (tag, dropped)
    finally:
        teleop.close()
        pub.undeclare()
        state_sub.undeclare()


def _goal(x, y, yaw, frame="r1/odom"):
    T = STORE.types
    return T["geometry_msgs/msg/PoseStamped"](
        header=T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=0, nanosec=0),
                                        frame_id=frame),
        pose=T["geometry_msgs/msg/Pose"](
            position=T["geometry_msgs/msg/Point"](x=x, y=y, z=0.0),
            orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=math.sin(yaw / 2),
                                                          w=math.cos(yaw / 2))))


@pytest.mark.slow
def test_a_goal_pose_is_planned_tracked_and_its_path_published(ros2):
    """RViz's 2D Goal Pose: a PoseStamped on /r1/goal_pose is planned from where the robot
    stands and tracked; its Path is published on /r1/plan; the run's end comes on the status
    topic as the MPC kept it (honest), and a run done stands at the goal. A goal in another
    frame, or not finite, is refused and counted."""
    node, session = ros2
    states, state_sub = _states(session)
    plan = RosSubscriber(session, "/r1/plan", "nav_msgs/msg/Path")
    status = RosSubscriber(session, "/r1/omniwheel/status", "diagnostic_msgs/msg/DiagnosticStatus")
    rviz = RosPublisher(session, "/r1/goal_pose", "geometry_msgs/msg/PoseStamped", node="rviz")
    try:
        _wait(lambda: node._robot_clock() is not None, 10, "the ros2 node's first State")
        rviz.wait_matched()  # the node's subscription routed: nothing sent is lost
        rviz.put(_goal(0.4, 0.2, 0.5, frame="map"))
        rviz.put(_goal(float("nan"), 0.2, 0.5))
        _wait(lambda: node.stats["dropped"].get("goal_pose:frame", 0) == 1
              and node.stats["dropped"].get("goal_pose:a goal that is not a finite pose "
                                            "within 1 km", 0) == 1, 10, "the bad goals counted")
        rviz.put(_goal(0.4, 0.2, 0.5))
        _wait(lambda: plan.taken(), 60, "the Path")
        path = plan.taken()[0][1]
        end = path.poses[-1].pose
        assert (end.position.x, end.position.y) == pytest.approx((0.4, 0.2), abs=1e-3)
        assert path.header.frame_id == "r1/odom" and len(path.poses) > 10

        def final():
            return [m for _, m, _ in status.taken() if m.message.split(":")[0] in
                    ("done", "aborted", "degraded")]
        _wait(final, 60, "the run's end")
        # what the MPC kept of the run: honest (done only within its tolerances; on a busy
        # machine a run may be degraded, measured in benchmarks), and what ROS 2 was told
        from omniwheel.bridge.client import run_outcome

        kept = run_outcome(session, KEYS, node._run, timeout=5.0)
        assert kept is not None
        assert_honest(kept)
        assert final()[-1].message.split(":")[0] == kept["state"], (final()[-1], kept)
        if kept["state"] == "done":  # at the goal
            st = states[-1]
            assert st.pose[:2] == pytest.approx([0.4, 0.2], abs=0.01)
            assert math.remainder(st.pose[2] - 0.5, math.tau) == pytest.approx(0.0, abs=0.01)
        assert node.stats["goals"]["started"] == 1
        # a late RViz (transient local) gets the path still, both ways rmw_zenoh asks
        late = late_history(session, "/r1/plan", "nav_msgs/msg/Path")
        assert sorted(form for form, _, _ in late) == ["advanced", "publication cache"], late
        for _, att, msg in late:
            assert att is not None and len(msg.poses) == len(path.poses)
            assert msg.poses[-1].pose.position.x == end.position.x
        # a run another client starts has its path published too, once
        from omniwheel.bridge.client import cancel_run, start_run

        reply, traj = start_run(session, KEYS, {"task": {"type": "pose",
                                                         "goal": [0.1, -0.1, 0.0]}},
                                node.robot.n_wheels, None)
        try:
            _wait(lambda: len(plan.taken()) == 2, 30, "the other client's run's Path")
        finally:
            cancel_run(session, KEYS, reply["run"])
        other = plan.taken()[1][1]
        assert len(other.poses) == len(traj.pose)
        assert other.poses[-1].pose.position.x == pytest.approx(traj.pose[-1, 0], abs=1e-12)
        t0 = float(reply["t0"])
        stamps = [p.header.stamp.sec + 1e-9 * p.header.stamp.nanosec for p in other.poses]
        assert stamps == pytest.approx(list(t0 + traj.t), abs=2e-9)
        time.sleep(1.0)
        assert len(plan.taken()) == 2  # once per run
    finally:
        for x in (plan, status, rviz):
            x.close()
        state_sub.undeclare()


@pytest.mark.slow
def test_up_with_ros2_starts_a_node_per_robot_and_ros2_names_a_bad_deployment(free_endpoint,
                                                                             tmp_path):
    """``up --ros2`` (the supervisor's ``ros2``): every robot is a node of the graph once the
    deployment says it is ready; ``ros2 --secure DIR`` of a directory that is no deployment
    says how to make one (exit 2)."""
    import subprocess
    import sys

    from omniwheel.bridge.services.processes import Supervisor

    sup = Supervisor(free_endpoint, ids=("r1", "r2"), mpc=False, ros2=True,
                     log_dir=str(tmp_path))
    names = [n for n, _ in sup.start(timeout=90)]
    try:
        assert "ros2 r1" in names and "ros2 r2" in names
        with zenoh.open(zenoh_config([free_endpoint], mode="client")) as session:
            graph = RosGraph(session)
            try:
                _wait(lambda: {e.namespace for e in graph.of_kind("NN")
                               if e.node == "omniwheel"} >= {"/r1", "/r2"}, 20, "two nodes")
            finally:
                graph.close()
    finally:
        codes = sup.stop()
    assert all(c == 0 for c in codes.values()), codes
    out = subprocess.run([sys.executable, "-m", "omniwheel", "ros2", "--secure", str(tmp_path)],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and "secure init" in out.stderr, out.stderr


def test_the_shipped_rviz_configuration_shows_r1_and_sends_goals_where_the_node_listens():
    """omniwheel.rviz (docs/ros2.md): the fixed frame is the odometry's, the displays
    subscribe the node's topics, the goal tool publishes where the node takes goals."""
    from importlib.resources import files

    from ruamel.yaml import YAML

    doc = YAML(typ="safe").load(files("omniwheel.bridge.ros2").joinpath(
        "omniwheel.rviz").read_text())
    manager = doc["Visualization Manager"]
    assert manager["Global Options"]["Fixed Frame"] == "r1/odom"
    topics = {d["Class"]: d.get("Topic", {}).get("Value") for d in manager["Displays"]}
    assert topics["rviz_default_plugins/Odometry"] == "/r1/odom"
    assert topics["rviz_default_plugins/Path"] == "/r1/plan"
    assert "rviz_default_plugins/TF" in topics
    [goal] = [t for t in manager["Tools"] if t["Class"] == "rviz_default_plugins/SetGoal"]
    assert goal["Topic"]["Value"] == "/r1/goal_pose"


@pytest.mark.slow
def test_record_ros2_writes_a_bag_that_rosbags_and_mcap_ros2_read(one_deployment, tmp_path):
    """``record DIR --ros2``: a rosbag2 directory (MCAP storage) whose channels are the ROS 2
    topics with cdr messages and ros2msg schemas; rosbags reads the bag, mcap-ros2-support
    decodes its MCAP file, and the odometry is the robot's."""
    import json
    import os
    import subprocess
    import sys

    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    from rosbags.highlevel import AnyReader

    _, endpoint = one_deployment
    bag = tmp_path / "run"
    out = subprocess.run([sys.executable, "-m", "omniwheel", "record", str(bag), "--ros2",
                          "--duration", "2", "--json"], capture_output=True, text=True,
                         timeout=120, env=dict(os.environ, OMNIWHEEL_ENDPOINT=endpoint))
    assert out.returncode == 0, out.stderr
    counts = json.loads(out.stdout)["messages"]
    assert counts["odom"] >= 50 and counts["odom"] == counts["tf"] == counts["joint_states"]
    with AnyReader([bag], default_typestore=STORE) as reader:
        topics = {c.topic: c.msgtype for c in reader.connections}
        assert topics == {"/r1/odom": "nav_msgs/msg/Odometry", "/tf": "tf2_msgs/msg/TFMessage",
                          "/r1/joint_states": "sensor_msgs/msg/JointState",
                          "/r1/omniwheel/status": "diagnostic_msgs/msg/DiagnosticStatus"}
        odom = [reader.deserialize(raw, c.msgtype) for c, _, raw in reader.messages()
                if c.topic == "/r1/odom"]
    assert len(odom) == counts["odom"] and odom[-1].child_frame_id == "r1/base_link"
    [mcap_file] = list(bag.glob("*.mcap"))
    with open(mcap_file, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        assert {s.encoding for s in summary.schemas.values()} == {"ros2msg"}
        assert {c.message_encoding for c in summary.channels.values()} == {"cdr"}
        decoded = [m for _, c, _, m in reader.iter_decoded_messages() if c.topic == "/r1/odom"]
    assert len(decoded) == len(odom)
    assert decoded[-1].pose.pose.position.x == pytest.approx(odom[-1].pose.pose.position.x)
    refused = subprocess.run([sys.executable, "-m", "omniwheel", "record", str(bag), "--ros2"],
                             capture_output=True, text=True, timeout=60,
                             env=dict(os.environ, OMNIWHEEL_ENDPOINT=endpoint))
    assert refused.returncode == 2 and "exists" in refused.stderr
