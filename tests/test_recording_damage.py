"""Recordings that cannot lie (issue 22, part 3): a damaged recording is read around what
failed its check and says so, never complete; no mutation makes the reader or ``replay``
crash. 1,000 mutations of one recording: bit flips, truncations, garbage over a chunk,
zeroed and repeated regions; each read is compared with the original message by message."""

from __future__ import annotations

import io
import json
import time
from contextlib import redirect_stdout

import numpy as np
import pytest

from omniwheel.bridge.recording import RecordingError, RecordingWriter, read_recording
from omniwheel.bridge.wire.codec import Setpoint, State, encode_setpoint, encode_state

pytestmark = pytest.mark.slow
MUTATIONS = 1000


def _write(path, batches: int = 6, per_batch: int = 40):
    """A recording of several chunks (the writer closes one every 10 ms here)."""
    w = RecordingWriter(path, "r1", flush_period=0.01)
    k = 0
    for _ in range(batches):
        for _ in range(per_batch):
            w.put("state", encode_state(State(
                np.array([0.01 * k, -0.02 * k, 0.1]), np.array([0.5, 0.0, 0.2]),
                np.array([1.0, -2.0, 3.0, -4.0]) + k, np.array([0.1, 0.2, 0.3, 0.4]),
                0.01 * k, k)), log_ns=1_000_000_000 + 10_000_000 * k)
            if k % 2 == 0:
                w.put("setpoint", encode_setpoint(Setpoint(np.full(4, 0.5 * k), 0.01 * k,
                                                           0.2, k)),
                      log_ns=1_000_000_000 + 10_000_000 * k)
            k += 1
        w.put("status", {"version": 1, "run": "a", "state": "tracking", "t": 0.01 * k,
                         "position_error": 0.001, "heading_error": 0.001},
              log_ns=1_000_000_000 + 10_000_000 * k)
        time.sleep(0.05)
    w.put("status", {"version": 1, "run": "a", "state": "done", "t": 0.01 * k,
                     "position_error": 0.001, "heading_error": 0.001,
                     "rms_position_error": 0.002, "max_heading_error": 0.003},
          log_ns=1_000_000_000 + 10_000_000 * k)
    w.close()


def _messages(rec) -> set:
    return {(channel, t, json.dumps(doc, sort_keys=True))
            for channel, rows in rec.messages.items() for t, doc in rows}


@pytest.fixture(scope="module")
def original(tmp_path_factory):
    path = tmp_path_factory.mktemp("rec") / "run.mcap"
    _write(path)
    rec = read_recording(path)
    assert rec.complete and not rec.damage and rec.count("state") == 240
    return path.read_bytes(), _messages(rec)


def _mutate(data: bytes, rng) -> bytes:
    b = bytearray(data)
    kind = rng.integers(5)
    if kind == 0:  # bit flips
        for _ in range(int(rng.choice([1, 3, 20, 200]))):
            i = int(rng.integers(len(b)))
            b[i] ^= 1 << int(rng.integers(8))
    elif kind == 1:  # truncation
        b = b[:int(rng.integers(len(b)))]
    elif kind == 2:  # garbage over a region
        i, n = int(rng.integers(len(b))), int(rng.choice([16, 512, 4096]))
        b[i:i + n] = rng.integers(0, 256, min(n, len(b) - i), dtype=np.uint8).tobytes()
    elif kind == 3:  # a zeroed region
        i, n = int(rng.integers(len(b))), int(rng.choice([1, 64, 1024]))
        b[i:i + n] = bytes(min(n, len(b) - i))
    else:  # a region repeated
        i, n = int(rng.integers(len(b))), int(rng.choice([8, 256, 2048]))
        b[i:i] = b[i:i + n]
    return bytes(b)


def test_a_flipped_bit_in_a_chunk_is_named_and_the_rest_is_read(original, tmp_path):
    data, messages = original
    path = tmp_path / "flipped.mcap"
    b = bytearray(data)
    i = data.index(b'"pose": [0.5')  # a state's value, inside a chunk
    b[i + 10] ^= 0x01
    path.write_bytes(bytes(b))
    rec = read_recording(path)
    assert not rec.complete and len(rec.damage) == 1
    d = rec.damage[0]
    assert "chunk" in d["what"] and d["lost"] > 0 and d["from"] <= d["to"]
    read = _messages(rec)
    assert read < messages and len(messages) - len(read) == d["lost"]
    out = io.StringIO()
    from omniwheel.bridge.cli import main

    with redirect_stdout(out):
        assert main(["replay", str(path)]) == 2
    assert "damage:" in out.getvalue() and "messages lost" in out.getvalue()


def test_a_thousand_mutations_never_crash_and_never_pass_as_whole(original, tmp_path):
    from omniwheel.bridge.cli import main

    data, messages = original
    rng = np.random.default_rng(22)
    path = tmp_path / "mutated.mcap"
    outcomes = {"refused": 0, "damaged": 0, "cut short": 0, "intact": 0}
    for k in range(MUTATIONS):
        mutated = _mutate(data, rng)
        path.write_bytes(mutated)
        try:
            rec = read_recording(path)
        except RecordingError as exc:
            assert "\n" not in str(exc)
            outcomes["refused"] += 1
            continue
        read = _messages(rec)
        altered, lost = read - messages, messages - read
        if altered:
            assert rec.damage, (k, sorted(altered)[:2])
        if altered or lost:
            assert not rec.complete, k
        outcomes["damaged" if rec.damage else "intact" if rec.complete else "cut short"] += 1
        if k % 10 == 0:  # and as a user meets it
            with redirect_stdout(io.StringIO()):
                code = main(["replay", str(path), "--json"])
            assert code == (2 if rec.damage else 0), k
    assert outcomes["damaged"] > 100 and outcomes["refused"] > 0, outcomes


def test_a_bounded_reading_keeps_a_bounded_even_sample_and_counts_everything(tmp_path):
    """Issue 22: reading held every message, 1.6 GB for a 1e6-state file. A reading with
    bounded ``Keep`` s holds at most that many messages per channel, spread evenly over the
    whole file in runs of consecutive ones, and still counts, spans and lists the runs as
    the full reading does; with nothing kept, the summary is the full reading's."""
    from omniwheel.bridge.recording import Keep

    path = tmp_path / "run.mcap"
    _write(path)
    full = read_recording(path)
    states = [doc["seq"] for _, doc in full.messages["state"]]
    bounded = read_recording(path, {"state": Keep(most=50, run=5), "plan": Keep(last=1)})
    kept = [doc["seq"] for _, doc in bounded.messages["state"]]
    assert len(kept) <= 50 and bounded.thinned == {"state": 8}
    assert kept == [s for s in states if (s // 5) % 8 == 0]  # runs of 5, every 8th run
    assert kept[0] == 0 and kept[-1] > 0.8 * states[-1]  # the whole file, not its start
    assert "setpoint" not in bounded.messages and bounded.count("setpoint") == 120
    nothing = read_recording(path, {})
    assert nothing.summary() == {**full.summary()} and not nothing.messages
    lasts = read_recording(path, {"status": Keep(last=2)})
    assert [d["state"] for _, d in lasts.messages["status"]] == ["tracking", "done"]
