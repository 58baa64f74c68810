"""Wire-contract (docs/protocol.md) conformance: binary layouts byte by byte, JSON schemas, error codes."""

from __future__ import annotations

import json
import math
import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from omniwheel.bridge.wire.codec import (SETPOINT_STOP, STATE_EXPIRED, STATE_SATURATED, CodecError, Setpoint,
                          State, decode_setpoint, decode_state, encode_setpoint, encode_state)
from omniwheel.bridge.transport.net import Keys
from omniwheel.planner import PlanError, Trajectory, parse_request


def test_setpoint_layout_byte_by_byte():
    sp = Setpoint(np.array([1.5, -2.25, 3.0, -0.5]), stamp=12.5, ttl=0.1, seq=7,
                  flags=SETPOINT_STOP)
    data = encode_setpoint(sp)
    expected = (bytes([1, 4]) + (1).to_bytes(2, "little") + (7).to_bytes(4, "little")
                + struct.pack("<d", 12.5) + struct.pack("<f", 0.1)
                + struct.pack("<4f", 1.5, -2.25, 3.0, -0.5))
    assert data == expected
    assert len(data) == 20 + 4 * 4
    back = decode_setpoint(expected, wheels=4)
    assert back.seq == 7 and back.stop and back.stamp == 12.5
    np.testing.assert_array_equal(back.wheel_speed, [1.5, -2.25, 3.0, -0.5])
    assert back.ttl == pytest.approx(0.1)


def test_setpoint_version_2_layout_byte_by_byte():
    rows = np.array([[1.0, 2.0, 3.0, 4.0], [5.0, 6.0, 7.0, 8.0]])
    sp = Setpoint(np.array([1.5, -2.25, 3.0, -0.5]), stamp=12.5, ttl=0.22, seq=7, flags=0,
                  sequence=rows, step=0.02)
    data = encode_setpoint(sp)
    expected = (bytes([2, 4]) + (0).to_bytes(2, "little") + (7).to_bytes(4, "little")
                + struct.pack("<d", 12.5) + struct.pack("<f", 0.22) + struct.pack("<f", 0.02)
                + bytes([2]) + struct.pack("<4f", 1.5, -2.25, 3.0, -0.5)
                + struct.pack("<8f", *rows.ravel()))
    assert data == expected and len(data) == 25 + 4 * 4 * 3
    back = decode_setpoint(data, wheels=4)
    np.testing.assert_array_equal(back.sequence, rows)
    assert back.step == pytest.approx(0.02) and back.seq == 7 and not back.stop
    # without a sequence the encoder writes version 1, exactly version 1's layout
    assert encode_setpoint(Setpoint(sp.wheel_speed, 12.5, 0.22, 7))[0] == 1


@pytest.mark.parametrize("mutate, reason", [
    (lambda b: b[:24] + bytes([3]) + b[25:], "length"),  # k says 3 rows, 2 are there
    (lambda b: b[:24] + bytes([51]) + b[25:], "sequence"),  # more rows than allowed
    (lambda b: b[:20] + struct.pack("<f", 0.0) + b[24:], "step"),
    (lambda b: b[:20] + struct.pack("<f", float("nan")) + b[24:], "non_finite"),
    (lambda b: b[:-4] + struct.pack("<f", float("inf")), "non_finite"),
    (lambda b: b[:1] + bytes([3]) + b[2:], "length"),
])
def test_bad_version_2_setpoints_are_dropped_with_a_reason(mutate, reason):
    good = encode_setpoint(Setpoint(np.ones(4), 1.0, 0.2, sequence=np.ones((2, 4)), step=0.02))
    with pytest.raises(CodecError) as info:
        decode_setpoint(mutate(good), wheels=4)
    assert info.value.reason == reason


@settings(max_examples=100, deadline=None)
@given(st.integers(1, 8), st.integers(1, 50), st.floats(1e-3, 1.0),
       st.floats(-1e3, 1e3, width=32), st.integers(0, 2**32 - 1))
def test_version_2_round_trip(n, k, step, value, seq):
    rows = np.full((k, n), value)
    sp = Setpoint(np.full(n, value), 3.0, 0.2, seq, 0, rows, step)
    back = decode_setpoint(encode_setpoint(sp), wheels=n)
    np.testing.assert_array_equal(back.sequence, rows.astype(np.float32))
    assert back.seq == seq and back.step == pytest.approx(step, rel=1e-6)


def test_state_layout_byte_by_byte():
    st_ = State(pose=np.array([1.0, -2.0, 0.5]), velocity=np.array([0.25, 0.0, -1.0]),
                wheel_speed=np.array([1.0, 2.0, 3.0, 4.0]),
                wheel_current=np.array([0.5, np.nan, 0.25, 1.0]), stamp=3.25, seq=99,
                flags=STATE_EXPIRED | STATE_SATURATED)
    data = encode_state(st_)
    head = bytes([1, 4]) + (3).to_bytes(2, "little") + (99).to_bytes(4, "little")
    head += struct.pack("<d", 3.25) + struct.pack("<3d", 1.0, -2.0, 0.5)
    head += struct.pack("<3d", 0.25, 0.0, -1.0)
    assert data[:len(head)] == head
    assert data[len(head):len(head) + 16] == struct.pack("<4f", 1, 2, 3, 4)
    currents = struct.unpack("<4f", data[len(head) + 16:])
    assert currents[0] == 0.5 and math.isnan(currents[1])
    assert len(data) == 64 + 8 * 4
    back = decode_state(data, wheels=4)
    assert back.expired and back.saturated and back.seq == 99
    np.testing.assert_array_equal(back.pose, [1.0, -2.0, 0.5])


@pytest.mark.parametrize("mutate, reason", [
    (lambda b: b[:-1], "length"),
    (lambda b: b + b"\0", "length"),
    (lambda b: b[:10], "truncated"),
    (lambda b: bytes([3]) + b[1:], "version"),
    (lambda b: bytes([2]) + b[1:], "length"),  # read as version 2: no room for its rows
    (lambda b: b[:8] + struct.pack("<d", float("nan")) + b[16:], "non_finite"),
    (lambda b: b[:16] + struct.pack("<f", float("inf")) + b[20:], "non_finite"),
    (lambda b: b[:20] + struct.pack("<f", float("nan")) + b[24:], "non_finite"),
    (lambda b: b[:1] + bytes([3]) + b[2:-4], "wheels"),
])
def test_bad_setpoints_are_dropped_with_a_reason(mutate, reason):
    good = encode_setpoint(Setpoint(np.ones(4), 1.0, 0.1))
    with pytest.raises(CodecError) as info:
        decode_setpoint(mutate(good), wheels=4)
    assert info.value.reason == reason


def test_state_with_nan_pose_is_dropped_but_nan_currents_are_fine():
    good = State(np.zeros(3), np.zeros(3), np.zeros(4), np.full(4, np.nan), 0.0)
    decode_state(encode_state(good), 4)
    data = bytearray(encode_state(good))
    data[16:24] = struct.pack("<d", float("nan"))
    with pytest.raises(CodecError, match="non_finite"):
        decode_state(bytes(data), 4)


@settings(max_examples=3000, deadline=None, derandomize=True)
@given(st.binary(max_size=200))
def test_any_bytes_decode_or_raise_codec_error(data):
    for decode in (decode_setpoint, decode_state):
        try:
            decode(data, wheels=4)
        except CodecError:
            pass


@settings(max_examples=500, deadline=None, derandomize=True)
@given(st.lists(st.floats(-1e3, 1e3, width=32), min_size=1, max_size=12),
       st.floats(-1e6, 1e6), st.floats(0, 10, width=32), st.integers(0, 2**32 - 1),
       st.integers(0, 2**16 - 1))
def test_setpoint_round_trip(speeds, stamp, ttl, seq, flags):
    sp = Setpoint(np.array(speeds), stamp, ttl, seq, flags)
    back = decode_setpoint(encode_setpoint(sp))
    np.testing.assert_array_equal(back.wheel_speed, np.array(speeds, dtype=np.float32))
    assert (back.stamp, back.seq, back.flags) == (stamp, seq, flags)


def test_keys_follow_the_protocol():
    k = Keys("r1")
    assert (k.plan, k.track, k.status, k.setpoint, k.state) == (
        "omniwheel/r1/plan", "omniwheel/r1/track", "omniwheel/r1/status",
        "omniwheel/r1/setpoint", "omniwheel/r1/state")
    assert k.alive("plant") == "omniwheel/r1/alive/plant"
    for bad in ("", "a/b", "x y", "r*"):
        with pytest.raises(ValueError):
            Keys(bad)


def test_protocol_examples_parse():
    """The PlanRequest of the contract (docs/protocol.md), verbatim, and a PlanReply of the planner."""
    example = {
        "version": 1,
        "start": {"pose": [0, 0, 0], "velocity": [0, 0, 0]},
        "task": {"type": "circle", "radius": 0.65, "speed": 1.0, "rotate": True, "laps": 1},
        "objective": "track",
        "obstacles": [{"type": "circle", "center": [1.0, 0.0], "radius": 0.3}],
        "limits": {"wheel_speed": 30.0, "wheel_torque": 0.5},
        "dt": 0.01,
    }
    # accepted as the contract defines it (before issue 11 the obstacles of this very example
    # were refused: the planner took them on pose and waypoints tasks only)
    req = parse_request(json.dumps(example))
    assert req.task.radius == 0.65 and req.limits.wheel_torque == 0.5
    assert req.obstacles[0].center == (1.0, 0.0) and req.obstacles[0].radius == 0.3
    reply = {"version": 1, "status": "optimal", "duration": 0.01, "t": [0.0, 0.01],
             "pose": [[0, 0, 0], [0.0001, 0, 0]], "velocity": [[0, 0, 0], [0.01, 0, 0]],
             "wheel_speed": [[0, 0, 0, 0], [0.2, -0.2, -0.2, 0.2]],
             "wheel_torque": [[0.1, -0.1, -0.1, 0.1], [0.1, -0.1, -0.1, 0.1]],
             "solver": {"name": "ipopt", "iterations": 31, "solve_time": 0.084}}
    traj = Trajectory.from_json(reply)
    assert traj.solver.iterations == 31
    out = traj.to_json()
    for key in reply:
        assert key in out


def test_error_object_shape():
    err = PlanError("infeasible", "goal inside obstacle 0", "task.goal").to_json()
    assert err == {"error": {"code": "infeasible", "message": "goal inside obstacle 0",
                             "field": "task.goal"}}
    assert "field" not in PlanError("busy", "later").to_json()["error"]


def test_replies_and_statuses_keep_their_wire_form():
    """TrackReply and TrackStatus go out through their models (``wire_doc``), byte for byte
    as the services wrote them before: the model's order, empty optional fields left out,
    a required null kept."""
    import json

    from omniwheel.bridge.wire.messages import TrackReplyMessage, TrackStatusMessage, wire_doc

    def wire(msg):
        return json.dumps(wire_doc(msg))

    assert wire(TrackStatusMessage(run="a1", state="tracking", t=1.23, position_error=0.004,
                                   heading_error=0.001)) == (
        '{"version": 1, "run": "a1", "state": "tracking", "t": 1.23, '
        '"position_error": 0.004, "heading_error": 0.001}')
    assert wire(TrackStatusMessage(
        run="a1", state="degraded", t=4.0, position_error=0.01, heading_error=0.02,
        reason="max heading error", rms_position_error=0.003, max_heading_error=0.02,
        tolerances={"rms_position_error": 0.01, "max_heading_error": 0.0087})) == (
        '{"version": 1, "run": "a1", "state": "degraded", "t": 4.0, "position_error": 0.01, '
        '"heading_error": 0.02, "reason": "max heading error", "rms_position_error": 0.003, '
        '"max_heading_error": 0.02, "tolerances": {"rms_position_error": 0.01, '
        '"max_heading_error": 0.0087}}')
    assert wire(TrackReplyMessage(1, "r", True, duration=4.08, t0=12.5)) == (
        '{"version": 1, "run": "r", "accepted": true, "duration": 4.08, "t0": 12.5}')
    assert wire(TrackReplyMessage(1, None, True, cancelled=False)) == (
        '{"version": 1, "run": null, "accepted": true, "cancelled": false}')
