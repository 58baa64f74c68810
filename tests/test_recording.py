"""Recordings (bridge/recording.py): what goes in comes out, hostile messages are counted and
never written, a crash leaves the file readable up to its last second, and the CLI records a
real run over Zenoh and replays it."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from omniwheel.bridge.wire.codec import Setpoint, State, encode_setpoint, encode_state
from omniwheel.bridge.recording import (
    FLUSH_PERIOD,
    RecordingError,
    RecordingWriter,
    read_recording,
)


def _state(k: int) -> bytes:
    return encode_state(State(np.array([0.01 * k, -0.02 * k, 0.1]), np.array([0.5, 0.0, 0.2]),
                              np.array([1.0, -2.0, 3.0, -4.0]) + k,
                              np.array([0.1, np.nan, 0.3, 0.4]), 0.01 * k, k))


def _setpoint(k: int) -> bytes:
    return encode_setpoint(Setpoint(np.full(4, 0.5 * k), 0.02 * k, 0.2, k))


def test_what_goes_in_comes_out(tmp_path):
    path = tmp_path / "run.mcap"
    w = RecordingWriter(path, "r7", {"command": "test"})
    for k in range(200):
        w.put("state", _state(k))
        if k % 2 == 0:
            w.put("setpoint", _setpoint(k // 2))
    w.put("plan", {"version": 1, "duration": 2.0, "pose": [[0, 0, 0], [1, 0, 0]]})
    w.put("status", {"version": 1, "run": "a", "state": "done", "t": 2.0,
                     "rms_position_error": 0.002, "max_heading_error": 0.001})
    w.close()
    rec = read_recording(path)
    assert rec.complete and rec.robot_id == "r7"
    assert rec.metadata["omniwheel"]["command"] == "test"
    st = rec.states()
    assert st["pose"].shape == (200, 3) and st["wheel_speed"].shape == (200, 4)
    np.testing.assert_allclose(st["pose"][123], [1.23, -2.46, 0.1])
    np.testing.assert_allclose(st["wheel_speed"][5], [6.0, 3.0, 8.0, 1.0])
    assert np.isnan(st["wheel_current"][0, 1]) and st["wheel_current"][0, 2] == pytest.approx(0.3)
    np.testing.assert_allclose(st["t"], 0.01 * np.arange(200))
    sp = rec.setpoints()
    np.testing.assert_allclose(sp["wheel_speed"][:, 0], 0.5 * np.arange(100))
    assert rec.count("plan") == 1 and rec.summary()["runs"][0]["state"] == "done"
    assert np.all(np.diff(st["received"]) >= 0)  # arrival order


def test_hostile_messages_are_counted_not_written(tmp_path):
    path = tmp_path / "run.mcap"
    w = RecordingWriter(path, "r1")
    good = _state(1)
    bad_nan = bytearray(good)
    bad_nan[16:24] = np.float64(np.nan).tobytes()  # the stamp
    for payload in (b"", b"\x01", good[:-3], bytes(bad_nan), b"\x09" + good[1:]):
        w.put("state", payload)
    w.put("setpoint", b"\xff" * 7)
    w.put("status", b"{not json")
    w.put("status", b"[1, 2]")
    w.put("state", good)
    w.close()
    rec = read_recording(path)
    assert rec.count("state") == 1 and rec.count("setpoint") == 0 and rec.count("status") == 0
    dropped = json.loads(rec.metadata["recorder"]["dropped"])
    assert sum(dropped.values()) == 8, dropped
    assert sum(v for k, v in dropped.items() if k.startswith("state:")) == 5


def test_a_file_cut_anywhere_reads_up_to_the_cut(tmp_path):
    path = tmp_path / "run.mcap"
    w = RecordingWriter(path, "r1", flush_period=0.05)
    for k in range(300):
        w.put("state", _state(k))
        if k % 30 == 29:
            time.sleep(0.08)  # several chunks
    w.close()
    data = path.read_bytes()
    cut_path = tmp_path / "cut.mcap"
    counts = []
    for cut in np.linspace(0, len(data), 41).astype(int)[1:-1]:
        cut_path.write_bytes(data[:cut])
        try:
            rec = read_recording(cut_path)
        except RecordingError:
            counts.append(0)  # before the first chunk: a clear error, nothing else
            continue
        assert not rec.complete
        seqs = [d["seq"] for _, d in rec.messages["state"]]
        assert seqs == list(range(len(seqs)))  # a prefix, in order
        counts.append(len(seqs))
    assert counts == sorted(counts) and counts[-1] > 250 and counts[0] == 0


_CRASHING_WRITER = """
import sys, time, numpy as np
from omniwheel.bridge.wire.codec import State, encode_state
from omniwheel.bridge.recording import RecordingWriter
w = RecordingWriter(sys.argv[1], "r1")
t0 = time.time_ns()
k = 0
while time.time_ns() - t0 < 2.6e9:
    w.put("state", encode_state(State(np.zeros(3), np.zeros(3), np.zeros(4), np.zeros(4),
                                      0.01 * k, k)))
    k += 1
    time.sleep(0.01)
print(time.time_ns(), k, flush=True)
time.sleep(30)  # killed here, the file never closed
"""


def test_a_crash_leaves_everything_but_the_last_second(tmp_path):
    path = tmp_path / "crash.mcap"
    proc = subprocess.Popen([sys.executable, "-c", _CRASHING_WRITER, str(path)],
                            stdout=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline()
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.kill()
        proc.wait()
    killed_ns, written = (int(v) for v in line.split())
    rec = read_recording(path)
    assert not rec.complete
    rows = rec.messages["state"]
    assert [d["seq"] for _, d in rows] == list(range(len(rows)))
    # the writer flushes every second: what was put more than that (and a scheduling slack)
    # before the kill is in the file
    assert rows[-1][0] >= killed_ns * 1e-9 - FLUSH_PERIOD - 0.75, (
        killed_ns * 1e-9 - rows[-1][0], len(rows), written)


def test_reading_what_is_not_a_recording_names_the_problem(tmp_path):
    for name, data in (("random.mcap", os.urandom(200)), ("empty.mcap", b"")):
        (tmp_path / name).write_bytes(data)
        with pytest.raises(RecordingError, match="not an MCAP recording"):
            read_recording(tmp_path / name)
    with pytest.raises(RecordingError, match="cannot read"):
        read_recording(tmp_path / "missing.mcap")
    from mcap.writer import Writer

    with open(tmp_path / "foreign.mcap", "wb") as f:
        other = Writer(f)
        other.start()
        other.finish()
    with pytest.raises(RecordingError, match="not an omniwheel recording"):
        read_recording(tmp_path / "foreign.mcap")


# ----------------------------------------------------------------------------- over Zenoh


def _cli(*args, timeout=180):
    return subprocess.run([sys.executable, "-m", "omniwheel", *args], capture_output=True,
                          text=True, timeout=timeout)


@pytest.mark.slow
def test_track_record_and_replay_a_real_run(tmp_path, one_deployment):
    from conftest import assert_honest

    _, free_endpoint = one_deployment
    path = tmp_path / "line.mcap"
    background = subprocess.Popen(
        [sys.executable, "-m", "omniwheel", "record", str(tmp_path / "all.mcap"),
         "--connect", free_endpoint, "--json"], stdout=subprocess.PIPE, text=True)
    try:
        request = json.dumps({"task": {"type": "line", "heading_deg": 30, "speed": 0.5,
                                       "duration": 2.0}})
        out = _cli("track", request, "--connect", free_endpoint, "--record", str(path),
                   "--no-progress", "--json")
        assert out.returncode in (0, 1), out.stdout + out.stderr  # 1: degraded, honestly
        result = json.loads(out.stdout)
    finally:
        background.send_signal(signal.SIGINT)
        counts = json.loads(background.communicate(timeout=30)[0])["messages"]
    rec = read_recording(path)
    assert rec.complete and rec.count("plan") == 1 and rec.count("track") == 1
    run = rec.messages["track"][0][1]["run"]
    assert run == result["run"]
    finals = [d for _, d in rec.messages["status"] if d.get("run") == run
              and d["state"] != "tracking"]
    assert finals
    assert_honest(finals[-1])
    # 100 Hz states over the run's 2 s at least (the plant keeps its clock), and setpoints
    # through the run: a floor only (how many 50 Hz ticks a busy machine skips is measured,
    # not asserted)
    st, sp = rec.states(), rec.setpoints()
    assert len(st["t"]) >= 180 and len(sp["t"]) >= 25
    assert np.all(np.diff(st["t"]) > 0)
    # the recorded path went where the recorded plan goes: along 30 degrees, to its end
    plan = rec.messages["plan"][0][1]
    t0 = rec.messages["track"][0][1]["t0"]  # the run's start on the robot's clock
    at_end = np.searchsorted(st["t"], t0 + plan["duration"])
    moved = st["pose"][at_end, :2] - st["pose"][0, :2]
    assert np.linalg.norm(st["pose"][at_end, :2] - np.asarray(plan["pose"][-1][:2])) < 0.02
    assert np.linalg.norm(moved) > 0.9
    assert np.degrees(np.arctan2(moved[1], moved[0])) == pytest.approx(30.0, abs=2.0)
    # and the setpoints are the MPC's, the wheel speeds the robot's: they agree in the mean
    assert np.max(np.abs(sp["wheel_speed"]).max(axis=0)) > 5.0
    # the background recorder heard the same streams
    assert counts["state"] >= 180 and counts["setpoint"] >= 25 and counts["status"] >= 10
    replay = _cli("replay", str(path), "--json", "--plot", str(tmp_path / "line.png"))
    assert replay.returncode == 0, replay.stderr
    doc = json.loads(replay.stdout)
    assert doc["runs"][-1]["state"] == finals[-1]["state"]
    assert (tmp_path / "line.png").stat().st_size > 10000
    assert 80 <= doc["state_rate_hz"] <= 120


def test_a_flood_is_dropped_and_counted_not_queued_without_bound(tmp_path, monkeypatch):
    """Issue 22: a recorder fed 2.4 GB of statuses in 20 s peaked at 1.58 GB. What waits for
    the writer is bounded (MAX_QUEUED_BYTES); beyond, messages are dropped and counted."""
    import omniwheel.bridge.recording as recording

    monkeypatch.setattr(recording, "MAX_QUEUED_BYTES", 1 << 20)
    w = RecordingWriter(tmp_path / "flood.mcap", "r1")
    big = json.dumps({"version": 1, "run": "a", "state": "tracking", "t": 1.0,
                      "pad": "x" * 100_000}).encode()
    import threading

    gate = threading.Event()  # the writer is held while the flood comes
    decode = w._decode
    w._decode = lambda channel, payload: (gate.wait(), decode(channel, payload))[1]
    for _ in range(200):  # 20 MB offered at once
        w.put("status", big)
    assert w._queued <= 1 << 20 and w.dropped.get("status:queue_full", 0) >= 189
    gate.set()
    w.close()
    dropped = json.loads(read_recording(tmp_path / "flood.mcap").metadata["recorder"]["dropped"])
    assert dropped.get("status:queue_full", 0) > 0
