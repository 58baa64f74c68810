"""The serial link: frames, resynchronisation, and the bridge to emulated firmware over ptys."""

from __future__ import annotations

import os
import random
import select
import struct
import threading
import time

import numpy as np
import pytest
import serial
from hypothesis import given, settings
from hypothesis import strategies as st

from omniwheel.bridge.robot_io.firmware import FirmwareEmulator
from omniwheel.bridge.robot_io.serial_frames import (DEVICE_TIMEOUT, TYPE_SETPOINT, TYPE_TELEMETRY,
                                            FrameParser, crc16, decode_telemetry_payload,
                                            encode_frame, setpoint_payload)


def test_crc_is_ccitt_false():
    assert crc16(b"123456789") == 0x29B1


def test_frame_layout():
    frame = encode_frame(0x1234, TYPE_SETPOINT, setpoint_payload([1, 2, 3, 4], 0.1, 1))
    assert frame[0] == 0xA5 and frame[1] == 1 + 5 + 16
    assert frame[2:4] == b"\x34\x12" and frame[4] == TYPE_SETPOINT
    assert frame[5:10] == struct.pack("<HHB", 1, 100, 4)
    assert struct.unpack("<H", frame[-2:])[0] == crc16(frame[1:-2])
    (parsed,) = FrameParser().feed(frame)
    assert parsed.seq == 0x1234 and parsed.kind == TYPE_SETPOINT


@settings(max_examples=300, deadline=None, derandomize=True)
@given(st.lists(st.lists(st.floats(-30, 30, width=32), min_size=4, max_size=4), min_size=1,
                max_size=30),
       st.integers(0, 2**32 - 1), st.floats(0.0, 0.3))
def test_corrupted_streams_yield_only_sent_frames(batches, seed, rate):
    rng = random.Random(seed)
    frames = [encode_frame(i, TYPE_SETPOINT, setpoint_payload(s, 0.1)) for i, s in
              enumerate(batches)]
    sent = {f for f in frames}
    stream = bytearray()
    clean = []
    for f in frames:
        noisy = bytearray(f)
        hit = rng.random() < rate
        if hit:
            for _ in range(rng.randint(1, 4)):
                noisy[rng.randrange(len(noisy))] ^= 1 << rng.randrange(8)
        if rng.random() < 0.2:
            stream += bytes(rng.randrange(256) for _ in range(rng.randint(1, 8)))  # line noise
        stream += noisy
        if bytes(noisy) == f:
            clean.append(f)
    parser = FrameParser()
    got = []
    pos = 0
    while pos < len(stream):  # arbitrary chunking, as a serial port delivers
        k = rng.randint(1, 40)
        got += parser.feed(bytes(stream[pos:pos + k]))
        pos += k
    rebuilt = [encode_frame(g.seq, g.kind, g.payload) for g in got]
    assert all(r in sent for r in rebuilt)  # nothing that was not sent
    for f in clean:  # and every clean frame is found again after corruption
        assert f in rebuilt


class CorruptingLink:
    """Two pty pairs and a forwarding thread: A's bytes reach B (and back), with bit flips
    at ``rate`` per byte while ``corrupt`` is set."""

    def __init__(self, rate: float, seed: int = 0):
        self.a_master, a_slave = os.openpty()
        self.b_master, b_slave = os.openpty()
        self.a_name, self.b_name = os.ttyname(a_slave), os.ttyname(b_slave)
        self._slaves = (a_slave, b_slave)
        self.rate = rate
        self.rng = random.Random(seed)
        self.corrupt = threading.Event()
        self.corrupt.set()
        self.flipped = 0
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._pump, daemon=True)
        for fd in (self.a_master, self.b_master, *self._slaves):
            import tty

            tty.setraw(fd)
        self.thread.start()

    def _pump(self):
        pairs = {self.a_master: self.b_master, self.b_master: self.a_master}
        while not self._stop.is_set():
            ready, _, _ = select.select(list(pairs), [], [], 0.05)
            for fd in ready:
                try:
                    data = bytearray(os.read(fd, 4096))
                except OSError:
                    return
                if fd == self.a_master and self.corrupt.is_set():
                    for i in range(len(data)):
                        if self.rng.random() < self.rate:
                            data[i] ^= 1 << self.rng.randrange(8)
                            self.flipped += 1
                os.write(pairs[fd], bytes(data))

    def close(self):
        self._stop.set()
        self.thread.join(1)
        for fd in (self.a_master, self.b_master, *self._slaves):
            os.close(fd)


def test_bridge_to_firmware_over_a_corrupting_pty_link(robot):
    link = CorruptingLink(rate=0.01, seed=5)
    host = serial.Serial(link.a_name, timeout=0)
    device = serial.Serial(link.b_name, timeout=0)
    emu = FirmwareEmulator(device, robot, "ideal", rate_factor=1.0)
    stop = threading.Event()
    thread = threading.Thread(target=emu.run, args=(stop,), daemon=True)
    thread.start()
    sent = {}
    try:
        rng = np.random.default_rng(1)
        for seq in range(400):  # 2 s of setpoints at 200 Hz through a noisy line
            speeds = rng.uniform(-5, 5, 4).astype(np.float32).astype(float)
            frame = encode_frame(seq, TYPE_SETPOINT, setpoint_payload(speeds, 0.1))
            sent[seq] = speeds
            host.write(frame)
            time.sleep(0.005)
        assert link.flipped > 50
        corrupted_phase = len(emu.executed)
        parsed_before = emu.parser.counts["frames"]
        link.corrupt.clear()  # the line is clean again: the link must recover
        for seq in range(400, 500):
            speeds = rng.uniform(-5, 5, 4).astype(np.float32).astype(float)
            sent[seq] = speeds
            host.write(encode_frame(seq, TYPE_SETPOINT, setpoint_payload(speeds, 0.1)))
            time.sleep(0.005)
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline and \
                emu.parser.counts["frames"] - parsed_before < 100:
            time.sleep(0.01)
        # no command from a corrupted frame: every executed setpoint is one that was sent
        for seq, speeds in emu.executed:
            np.testing.assert_array_equal(speeds, sent[seq])
        assert emu.parser.counts["bad_crc"] + emu.parser.counts["bad_length"] > 0
        assert 0 < corrupted_phase < 400
        # recovered: the parser found every clean frame (the first may go to the resync on
        # the corrupted phase's tail) and the device acted on them. How many it executed
        # depends on the host's load, not the link: a frame its watchdog finds stale by the
        # device's own clock is refused by name, not lost (seen: 73 of the last 80 with
        # three test workers on two cores)
        assert emu.parser.counts["frames"] - parsed_before >= 99
        executed = {s for s, _ in emu.executed}
        assert any(s in executed for s in range(420, 500))
        # telemetry flows back, parseable
        host.reset_input_buffer()
        time.sleep(0.1)
        frames = FrameParser(kinds=(TYPE_TELEMETRY,)).feed(host.read(host.in_waiting))
        assert frames
        speeds, currents, stamp, flags = decode_telemetry_payload(frames[-1].payload, 4)
        assert stamp > 2.0
        # the device's own timeout: silence, and it ramps the wheels to rest
        t_silent = emu.state.t
        deadline = time.monotonic() + 3.0
        while time.monotonic() < deadline and emu.watchdog.expirations == 0:
            time.sleep(0.01)
        assert emu.watchdog.expirations >= 1
        assert emu.state.t - t_silent < DEVICE_TIMEOUT + 0.5
    finally:
        stop.set()
        thread.join(1)
        host.close()
        device.close()
        link.close()


def test_robot_bridge_end_to_end_on_zenoh(robot, tmp_path):
    import zenoh

    from omniwheel.bridge.wire.codec import Setpoint, decode_state, encode_setpoint
    from omniwheel.bridge.demo import free_endpoint
    from omniwheel.bridge.transport.net import Keys, payload_bytes, zenoh_config
    from omniwheel.bridge.robot_io.serial_link import RobotBridge

    endpoint = free_endpoint()
    router = zenoh.open(zenoh_config(listen=[endpoint], mode="router"))
    session = zenoh.open(zenoh_config([endpoint]))
    link = CorruptingLink(rate=0.0)
    host = serial.Serial(link.a_name, timeout=0)
    device = serial.Serial(link.b_name, timeout=0)
    emu = FirmwareEmulator(device, robot, "ideal")
    bridge = RobotBridge(session, host, robot, "r9")
    stop = threading.Event()
    threads = [threading.Thread(target=emu.run, args=(stop,), daemon=True),
               threading.Thread(target=bridge.run, args=(stop,), daemon=True)]
    for t in threads:
        t.start()
    got = threading.Event()
    states = []

    def on_state(sample):
        states.append(decode_state(payload_bytes(sample), 4))
        if len(states) > 5 and abs(states[-1].velocity[0] - 0.3) < 0.02:
            got.set()

    from omniwheel.bridge.recording import Recorder, read_recording

    client = zenoh.open(zenoh_config([endpoint], mode="client"))
    sub = client.declare_subscriber(Keys("r9").state, on_state)
    recorder = Recorder(client, Keys("r9"), tmp_path / "serial.mcap")  # a robot's recording
    try:
        K = robot.kinematic_matrix
        deadline = time.monotonic() + 10
        while not got.is_set() and time.monotonic() < deadline:
            stamp = states[-1].stamp if states else 0.0
            client.put(Keys("r9").setpoint, encode_setpoint(Setpoint(K @ [0.3, 0, 0], stamp, 0.2)))
            got.wait(0.02)
        assert got.is_set()  # setpoints reached the device, telemetry came back as State
        assert states[-1].pose[0] > 0.0  # odometry integrates the motion
        time.sleep(0.2)
        recorder.close()
        rec = read_recording(tmp_path / "serial.mcap")
        recorded = rec.states()
        # the run through the serial bridge is in the file: its states with the device's
        # (mean) motor currents, and the setpoints sent to it
        # nothing lost: every state the test saw while the recorder listened is in the file
        # (the recorder subscribed after the test did: its first states may be missing)
        seen = {round(st.stamp, 6) for st in states
                if recorded["t"][0] <= st.stamp <= recorded["t"][-1]}
        assert seen and seen <= {round(t, 6) for t in recorded["t"]}
        assert rec.count("setpoint") >= 1
        assert np.all(np.isfinite(recorded["wheel_current"]))
        assert np.max(np.abs(recorded["wheel_current"])) > 0.01
        np.testing.assert_allclose(rec.setpoints()["wheel_speed"][0],
                                   robot.kinematic_matrix @ [0.3, 0, 0], rtol=1e-6)
    finally:
        stop.set()
        recorder.close()
        for t in threads:
            t.join(1)
        sub.undeclare()
        bridge.close()
        for s in (client, session, router):
            s.close()
        host.close()
        device.close()
        link.close()


class MemoryPort:
    """A serial port in memory: what the test writes, the device reads."""

    def __init__(self):
        self.rx = bytearray()
        self.tx = bytearray()

    @property
    def in_waiting(self):
        return len(self.rx)

    def read(self, size):
        data = bytes(self.rx[:size])
        del self.rx[:size]
        return data

    def write(self, data):
        self.tx += data


def _device(robot):
    port = MemoryPort()
    return port, FirmwareEmulator(port, robot, "ideal")


def test_a_jumped_frame_seq_locks_out_no_valid_frame(robot):
    """Attack replayed: one CRC-valid frame with seq + 30000 used to make the next 100 valid
    frames be ignored."""
    port, emu = _device(robot)
    port.rx += encode_frame(1, TYPE_SETPOINT, setpoint_payload(np.ones(4), 0.1))
    emu.step()
    port.rx += encode_frame(30001, TYPE_SETPOINT, setpoint_payload(np.full(4, 2.0), 0.1))
    emu.step()
    for seq in range(2, 102):
        port.rx += encode_frame(seq, TYPE_SETPOINT, setpoint_payload(np.full(4, 3.0), 0.1))
        emu.step()
    assert len(emu.executed) == 102
    assert emu.watchdog.counts["seq_jump"] >= 1
    # an exact repeat of the held frame is not executed twice
    port.rx += encode_frame(101, TYPE_SETPOINT, setpoint_payload(np.full(4, 3.0), 0.1))
    emu.step()
    assert len(emu.executed) == 102 and emu.counts["duplicate"] == 1


def test_the_device_clamps_the_ttl_to_its_timeout(robot):
    port, emu = _device(robot)
    port.rx += encode_frame(1, TYPE_SETPOINT, setpoint_payload(np.full(4, 5.0), 65.0))
    t0 = emu.state.t
    while emu.watchdog.expirations == 0 and emu.state.t - t0 < 2.0:
        emu.step()
    assert emu.state.t - t0 <= DEVICE_TIMEOUT + 0.011


def test_a_sequence_frame_plays_out_by_the_device_clock(robot):
    from omniwheel.bridge.robot_io.serial_frames import (TYPE_SEQUENCE, decode_sequence_payload,
                                                sequence_payload)

    rows = np.array([[2.0] * 4, [3.0] * 4, [4.0] * 4])
    payload = sequence_payload(np.ones(4), rows, 0.02, 1.0)
    speeds, ttl, flags, back, step = decode_sequence_payload(payload, 4)
    np.testing.assert_array_equal(back, rows)
    assert step == pytest.approx(0.02) and ttl == pytest.approx(1.0)
    # more rows than a frame holds are cut to what fits
    long = sequence_payload(np.ones(4), np.ones((40, 4)), 0.02, 1.0)
    assert len(long) + 1 <= 200 and decode_sequence_payload(long, 4)[3].shape == (10, 4)
    port, emu = _device(robot)
    port.rx += encode_frame(1, TYPE_SEQUENCE, payload)
    commanded = []
    for _ in range(9):
        emu._read()
        commanded.append(emu.watchdog.command(emu.state.t, 0.01))
        emu.state = emu.plant.step(emu.state, commanded[-1][0], 0.01)
    got = [float(c[0][0]) for c in commanded]
    assert got[:8] == [1.0, 1.0, 2.0, 2.0, 3.0, 3.0, 4.0, 4.0]
    assert commanded[8][1]  # after the last row: ramping to rest
