"""Recorded runs: a robot's traffic on Zenoh written to MCAP, and read back.

    recorder = Recorder(session, Keys("r1"), "run.mcap", wheels=4)   # subscribes
    recorder.plan(trajectory.to_json())                              # the plan, if known
    ...
    recorder.close()
    rec = read_recording("run.mcap")       # also a file cut short by a crash
    t, pose = rec.states()["t"], rec.states()["pose"]

One MCAP channel per stream, JSON-encoded with a JSON schema each (Foxglove opens the file
and plots any field): ``/<id>/state``, ``/<id>/setpoint`` (the binary messages of the wire
contract, decoded), ``/<id>/status`` (TrackStatus as received), ``/<id>/plan`` (PlanReply)
and ``/<id>/track`` (the TrackReply of a run). A message's ``log_time`` is when the recorder
received it (its own clock, ns since the epoch), its ``publish_time`` the stamp the message
carries (the robot's clock for states, the sender's estimate of it for setpoints; 0 where a
message has none). Nothing a message claims is trusted to order the file: messages are
written in the order they arrived.

The recorder never holds up what it records: Zenoh's callbacks only put the raw bytes and
the arrival time on a queue; a thread of its own decodes and writes. Undecodable messages
are counted (the file's ``recorder`` metadata, written at close), never written. Every
second the writer closes its chunk and flushes the file, so a crash leaves everything up to
the last second readable (:func:`read_recording` reads a file without its summary, cut
anywhere); ``close`` writes the summary and index.
"""

from __future__ import annotations

import json
import math
import queue
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from omniwheel.bridge.wire.codec import CodecError, decode_setpoint, decode_state
from omniwheel.bridge.wire.keys import Keys

from omniwheel import __version__
from omniwheel.plant.errors import OmniwheelError

__all__ = ["FLUSH_PERIOD", "Keep", "MAX_QUEUED_BYTES", "PLOT_KEEP", "RECORDER_NICE",
           "Recorder", "Recording", "RecordingError", "RecordingWriter", "plot_recording",
           "read_recording", "yield_to_control"]

#: niceness a recording process adds to its own: a control loop on the same cores goes first
RECORDER_NICE = 5


def yield_to_control() -> None:
    """Lower this process's priority by :data:`RECORDER_NICE` (where the OS allows): the
    recorder gives the cores to the MPC and the plant when they want them."""
    import os

    try:
        os.nice(RECORDER_NICE)
    except (AttributeError, OSError):
        pass

#: s between chunk flushes: the most a crash can lose
FLUSH_PERIOD = 1.0
#: bytes of messages waiting for the writer, at most: beyond, a message is dropped and
#: counted (``queue_full``), so that a flood (a peer publishing huge statuses) cannot grow
#: the recorder's memory without bound
MAX_QUEUED_BYTES = 64 << 20
PROFILE = "omniwheel"
_MAGIC = b"\x89MCAP0\r\n"

_NUMBER = {"type": "number"}


def _vector(size: int | None = None, item=None) -> dict:
    out = {"type": "array", "items": item or _NUMBER}
    if size is not None:
        out.update(minItems=size, maxItems=size)
    return out


SCHEMAS: dict[str, dict] = {
    "state": {
        "title": "omniwheel.State", "type": "object",
        "description": "A State message of the wire contract (docs/protocol.md), decoded. "
                       "SI units: m, rad, s, m/s, rad/s, A.",
        "properties": {"seq": {"type": "integer"}, "stamp": _NUMBER,
                       "flags": {"type": "integer"}, "pose": _vector(3),
                       "velocity": _vector(3), "wheel_speed": _vector(),
                       "wheel_current": _vector(item={"type": ["number", "null"]})},
        "required": ["seq", "stamp", "flags", "pose", "velocity", "wheel_speed",
                     "wheel_current"]},
    "setpoint": {
        "title": "omniwheel.Setpoint", "type": "object",
        "description": "A Setpoint message (version 1 or 2), decoded: wheel speeds in rad/s, "
                       "stamp and ttl in s.",
        "properties": {"seq": {"type": "integer"}, "stamp": _NUMBER, "ttl": _NUMBER,
                       "flags": {"type": "integer"}, "wheel_speed": _vector(),
                       "sequence": _vector(item=_vector()), "step": _NUMBER},
        "required": ["seq", "stamp", "ttl", "flags", "wheel_speed"]},
    "status": {"title": "omniwheel.TrackStatus", "type": "object",
               "description": "A TrackStatus as received (docs/protocol.md)."},
    "plan": {"title": "omniwheel.PlanReply", "type": "object",
             "description": "The trajectory a run tracks: a PlanReply (docs/protocol.md)."},
    "track": {"title": "omniwheel.TrackReply", "type": "object",
              "description": "The MPC's TrackReply to a run's TrackRequest."},
}


class RecordingError(OmniwheelError, ValueError):
    """A file that is not a readable omniwheel recording (the message says why)."""


def _stamp_ns(stamp: float) -> int:
    return int(stamp * 1e9) if math.isfinite(stamp) and stamp > 0 else 0


def _floats(values) -> list:
    return [None if not math.isfinite(v) else float(v) for v in np.asarray(values, float)]


class RecordingWriter:
    """An MCAP file written from a thread of its own; :meth:`put` never blocks on the file.

    Parameters
    ----------
    path : the file (created, or replaced)
    robot_id : the robot whose traffic it holds (channel names ``/<id>/...``)
    metadata : str to str, written as the file's ``omniwheel`` metadata record
    """

    def __init__(self, path: str | Path, robot_id: str, metadata: dict | None = None,
                 flush_period: float = FLUSH_PERIOD):
        from mcap.writer import CompressionType, Writer

        self.path = Path(path)
        try:
            self._file = open(self.path, "wb")
        except OSError as exc:
            raise RecordingError(f"cannot write {self.path}: {exc.strerror}") from None
        self._writer = Writer(self._file, compression=CompressionType.NONE,
                              enable_crcs=True, enable_data_crcs=True)
        self._writer.start(profile=PROFILE, library=f"omniwheel {__version__}")
        self._writer.add_metadata("omniwheel", {"robot_id": robot_id, "version": __version__,
                                                **(metadata or {})})
        self._channels = {}
        for name, schema in SCHEMAS.items():
            sid = self._writer.register_schema(schema["title"], "jsonschema",
                                               json.dumps(schema).encode())
            self._channels[name] = self._writer.register_channel(f"/{robot_id}/{name}", "json",
                                                                 sid)
        self.counts = {name: 0 for name in SCHEMAS}
        self.dropped: dict[str, int] = {}
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._queued = 0  # bytes waiting
        self._size_lock = threading.Lock()
        self._flush_period = flush_period
        self._closed = False
        self._thread = threading.Thread(target=self._run, name="recorder", daemon=True)
        self._thread.start()

    def put(self, channel: str, payload, log_ns: int | None = None) -> None:
        """Queue one message: raw bytes for ``state``/``setpoint`` (decoded on the writer's
        thread), a dict (or JSON bytes) for the others."""
        if self._closed:
            return
        size = len(payload) if isinstance(payload, (bytes, bytearray, memoryview)) else 1024
        with self._size_lock:
            if self._queued + size > MAX_QUEUED_BYTES:
                self.dropped[f"{channel}:queue_full"] = \
                    self.dropped.get(f"{channel}:queue_full", 0) + 1
                return
            self._queued += size
        self._queue.put((channel, payload, time.time_ns() if log_ns is None else log_ns, size))

    def _decode(self, channel: str, payload) -> tuple[dict, int]:
        if channel == "state":
            st = decode_state(payload)
            return ({"seq": st.seq, "stamp": st.stamp, "flags": st.flags,
                     "pose": _floats(st.pose), "velocity": _floats(st.velocity),
                     "wheel_speed": _floats(st.wheel_speed),
                     "wheel_current": _floats(st.wheel_current)}, _stamp_ns(st.stamp))
        if channel == "setpoint":
            sp = decode_setpoint(payload)
            doc = {"seq": sp.seq, "stamp": sp.stamp, "ttl": sp.ttl, "flags": sp.flags,
                   "wheel_speed": _floats(sp.wheel_speed)}
            if sp.sequence is not None:
                doc.update(sequence=[_floats(r) for r in sp.sequence], step=sp.step)
            return doc, _stamp_ns(sp.stamp)
        doc = payload if isinstance(payload, dict) else json.loads(bytes(payload))
        if not isinstance(doc, dict):
            raise ValueError("not a JSON object")
        stamp = doc.get("t")
        return doc, _stamp_ns(stamp) if isinstance(stamp, (int, float)) else 0

    def _run(self) -> None:
        last_flush = time.monotonic()
        while True:
            try:
                item = self._queue.get(timeout=self._flush_period / 4)
            except queue.Empty:
                item = None
            if item is not None:
                if item[0] is None:  # close
                    break
                channel, payload, log_ns, size = item
                with self._size_lock:
                    self._queued -= size
                try:
                    doc, publish_ns = self._decode(channel, payload)
                    data = json.dumps(doc, allow_nan=False).encode()
                except (CodecError, ValueError, TypeError, UnicodeDecodeError,
                        RecursionError) as exc:
                    reason = f"{channel}:{getattr(exc, 'reason', 'malformed')}"
                    with self._size_lock:
                        self.dropped[reason] = self.dropped.get(reason, 0) + 1
                    continue
                self._writer.add_message(self._channels[channel], log_time=log_ns,
                                         data=data, publish_time=publish_ns,
                                         sequence=self.counts[channel])
                self.counts[channel] += 1
            if time.monotonic() - last_flush >= self._flush_period:
                self._writer.flush()
                last_flush = time.monotonic()

    def close(self) -> None:
        """Write what is queued, the counters, the summary; close the file. Idempotent."""
        if self._closed:
            return
        self._closed = True
        self._queue.put((None, None, 0, 0))
        self._thread.join()
        self._writer.add_metadata("recorder", {
            "messages": json.dumps(self.counts), "dropped": json.dumps(self.dropped)})
        self._writer.finish()
        self._file.close()


class Recorder:
    """Records one robot's streams from a Zenoh session into an MCAP file until closed.

    Subscribes to the robot's state, setpoint and status keys; :meth:`plan` and
    :meth:`track_reply` add what a client learns by asking (a subscriber cannot see
    queries). A context manager."""

    def __init__(self, session, keys: Keys, path: str | Path, metadata: dict | None = None):
        self.keys = keys
        self.writer = RecordingWriter(path, keys.robot_id, metadata)
        put = self.writer.put

        def on(channel):
            def callback(sample):
                put(channel, sample.payload.to_bytes())
            return callback

        self._subs = [session.declare_subscriber(key, on(channel)) for channel, key in
                      (("state", keys.state), ("setpoint", keys.setpoint),
                       ("status", keys.status))]

    def plan(self, reply: dict) -> None:
        """Record the plan tracked (a PlanReply)."""
        self.writer.put("plan", reply)

    def track_reply(self, reply: dict) -> None:
        """Record the TrackReply."""
        self.writer.put("track", reply)

    def close(self) -> None:
        """Stop recording and finish the file (its summary and index)."""
        for sub in self._subs:
            try:
                sub.undeclare()
            except Exception:  # the session may be closed already
                pass
        self._subs = []
        self.writer.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


# ----------------------------------------------------------------------------- reading


@dataclass(frozen=True)
class Keep:
    """Which messages of a channel a reading keeps (:func:`read_recording`): every one up to
    ``most``, then evenly over the whole file, in runs of ``run`` consecutive messages (every
    second run, then every fourth, ...: the memory stays bounded whatever the file's length);
    or only the ``last`` ones. ``Keep()``: every message."""

    most: int | None = None
    run: int = 1
    last: int | None = None


#: what ``omniwheel replay --plot`` keeps of a recording: some 20,000 points per stream
PLOT_KEEP = {"state": Keep(20_000), "setpoint": Keep(20_000), "status": Keep(20_000),
             "plan": Keep(last=1), "track": Keep(last=1_000)}
MAX_RUNS = 1_000  # final statuses a summary lists (the count of the rest is given)


class _Kept(list):
    """A channel's kept messages (a list of (log time, message)) under a :class:`Keep`."""

    def __init__(self, keep: Keep):
        super().__init__()
        self.keep = keep
        self.stride = 1  # runs: every ``stride``-th is kept
        self._index: list[int] = []  # of each kept message, when thinning
        self.seen = 0

    def add(self, item) -> None:
        """Offer the next message of the channel."""
        k, keep = self.seen, self.keep
        self.seen += 1
        if keep.last is not None:
            self.append(item)
            if len(self) > keep.last:
                del self[0]
            return
        if keep.most is None:
            self.append(item)
            return
        if (k // keep.run) % self.stride:
            return
        self.append(item)
        self._index.append(k)
        if len(self) > keep.most:  # keep every second run of those kept, from now on too
            self.stride *= 2
            kept = [(i, m) for i, m in zip(self._index, self)
                    if (i // keep.run) % self.stride == 0]
            self[:] = [m for _, m in kept]
            self._index = [i for i, _ in kept]


@dataclass
class Recording:
    """What a recording holds: per channel, the messages in arrival order.

    messages : channel (``state``, ``setpoint``, ``status``, ``plan``, ``track``) -> list of
        (log_time [s since the epoch], message dict): every one, or those a :class:`Keep`
        kept; counts : every well-formed message read, by channel; spans : channel ->
        [first, last] log time [s]; finals : the runs' final statuses (at most
        :data:`MAX_RUNS`; ``more_runs``: how many more); thinned : channel -> the stride of
        runs kept (every stride-th), where a :class:`Keep` thinned it
    robot_id : from the file's metadata; metadata : the ``omniwheel`` and ``recorder``
        metadata records; complete : whole and undamaged (False when it was cut short, a
        crash, or any part failed its check); damage : what failed (each a dict: ``what``,
        and where known the time range ``from``/``to`` [s] and the messages ``lost``)
    """

    path: Path
    robot_id: str
    messages: dict[str, list] = field(default_factory=dict)
    metadata: dict[str, dict] = field(default_factory=dict)
    complete: bool = False
    damage: list[dict] = field(default_factory=list)
    counts: dict[str, int] = field(default_factory=dict)
    spans: dict[str, list] = field(default_factory=dict)
    finals: list[dict] = field(default_factory=list)
    more_runs: int = 0

    @property
    def thinned(self) -> dict[str, int]:
        """Channel -> stride, for the channels a :class:`Keep` thinned."""
        return {c: m.stride for c, m in self.messages.items()
                if isinstance(m, _Kept) and m.stride > 1}

    def count(self, channel: str) -> int:
        """The number of well-formed messages on ``channel`` (kept or not)."""
        return self.counts.get(channel, 0)

    def _rows(self, channel: str) -> tuple[np.ndarray, list[dict]]:
        """Arrival times [s] and messages of ``channel``; RecordingError if it has none."""
        rows = self.messages.get(channel, [])
        if not rows:
            raise RecordingError(f"{self.path}: no {channel}s recorded")
        return np.array([t for t, _ in rows]), [d for _, d in rows]

    def states(self) -> dict[str, np.ndarray]:
        """The states kept as arrays: t (robot clock) [s], received [s], pose (k, 3),
        velocity (k, 3), wheel_speed (k, n), wheel_current (k, n; NaN where not measured),
        flags (k,)."""
        received, docs = self._rows("state")
        return {"t": np.array([d["stamp"] for d in docs]), "received": received,
                "pose": np.array([d["pose"] for d in docs], float),
                "velocity": np.array([d["velocity"] for d in docs], float),
                "wheel_speed": np.array([d["wheel_speed"] for d in docs], float),
                "wheel_current": np.array([[np.nan if c is None else c
                                            for c in d["wheel_current"]] for d in docs]),
                "flags": np.array([d["flags"] for d in docs], int)}

    def setpoints(self) -> dict[str, np.ndarray]:
        """The setpoints kept as arrays: t (stamp) [s], received [s], wheel_speed (k, n),
        ttl (k,), flags (k,)."""
        received, docs = self._rows("setpoint")
        return {"t": np.array([d["stamp"] for d in docs]), "received": received,
                "wheel_speed": np.array([d["wheel_speed"] for d in docs], float),
                "ttl": np.array([d["ttl"] for d in docs]),
                "flags": np.array([d["flags"] for d in docs], int)}

    def summary(self) -> dict:
        """The file, robot, whether it is complete, message counts and time span, as JSON."""
        out = {"file": str(self.path), "robot_id": self.robot_id, "complete": self.complete,
               "damage": list(self.damage), "messages": dict(self.counts)}
        for channel in ("state", "setpoint"):
            count, span = self.counts.get(channel, 0), self.spans.get(channel)
            if count > 1 and span is not None:
                out[f"{channel}_span_s"] = span[1] - span[0]
                out[f"{channel}_rate_hz"] = ((count - 1) / (span[1] - span[0])
                                             if span[1] > span[0] else None)
        out["runs"] = [{k: d.get(k) for k in ("run", "state", "reason", "rms_position_error",
                                              "max_heading_error")} for d in self.finals]
        if self.more_runs:
            out["more_runs"] = self.more_runs
        if self.thinned:
            out["thinned"] = self.thinned
        return out


def read_recording(path: str | Path, keep: dict[str, Keep] | None = None) -> Recording:
    """Read an omniwheel MCAP recording, also one cut short (a crash, a full disk) or
    damaged: every whole message up to the cut, every chunk that passes its CRC. What was
    lost or failed a check is in ``damage`` (a chunk whose CRC fails: its time range and
    message count; a message that is not what its channel holds; the data section's CRC),
    and such a recording is not ``complete``. RecordingError names what is wrong with a
    file that is not one.

    The file is read as a stream, one chunk at a time. ``keep``: which messages to keep, by
    channel (a channel not named is counted, its runs' ends listed, nothing kept): with
    bounded :class:`Keep` s the memory is bounded whatever the file's length. None (the
    default): every message of every channel."""
    from mcap.stream_reader import StreamReader

    path = Path(path)
    try:
        stream = open(path, "rb")
    except OSError as exc:
        raise RecordingError(f"cannot read {path}: {exc.strerror}") from None
    keep = {name: Keep() for name in SCHEMAS} if keep is None else keep
    kept: dict[str, list] = {name: _Kept(keep[name]) for name in SCHEMAS if name in keep}
    rec = Recording(path, robot_id="", messages=kept)
    reading = _Reading(rec)
    with stream:
        reader = StreamReader(stream, record_size_limit=1 << 28, emit_chunks=True,
                              validate_crcs=True)
        records = reader.records
        while True:
            try:
                record = next(records)
            except StopIteration:
                break
            except Exception as exc:  # noqa: BLE001 (a hostile file raises anything)
                reading.stopped(stream, exc)
                break
            reading.take(record)
    meta = rec.metadata.get("omniwheel")
    if meta is None:
        raise RecordingError(f"{path} is an MCAP file but not an omniwheel recording "
                             "(no omniwheel metadata)")
    rec.robot_id = str(meta.get("robot_id", ""))
    rec.complete = reading.footer and not rec.damage
    return rec


class _Reading:
    """The state of one pass over a recording's records (:func:`read_recording`)."""

    def __init__(self, rec: Recording):
        self.rec = rec
        self.channels: dict[int, str] = {}
        self.footer = False
        self.wheels = 0  # the first state's
        self.bad_chunk: dict | None = None  # the damaged chunk whose message index follows

    def take(self, record) -> None:
        """One top-level record: a chunk (checked, then its records), an index, metadata."""
        from mcap.records import Chunk, MessageIndex

        if isinstance(record, Chunk):
            self._chunk(record)
        elif isinstance(record, MessageIndex):
            if self.bad_chunk is not None:
                self.bad_chunk["lost"] += len(record.records)
        else:
            self.bad_chunk = None
            self._record(record)

    def _chunk(self, chunk) -> None:
        from mcap.stream_reader import breakup_chunk

        self.bad_chunk = None
        try:
            inner = breakup_chunk(chunk, validate_crc=True)
        except Exception as exc:  # noqa: BLE001 (CRC, decompression, garbage inside)
            self.bad_chunk = {"what": f"a chunk failed its check ({_why(exc)})",
                              "from": chunk.message_start_time * 1e-9,
                              "to": chunk.message_end_time * 1e-9, "lost": 0}
            self.rec.damage.append(self.bad_chunk)
            return
        for record in inner:
            self._record(record)

    def _record(self, record) -> None:
        from mcap.records import Channel, Footer, Message, Metadata

        rec = self.rec
        if isinstance(record, Channel):
            name = record.topic.rsplit("/", 1)[-1]
            if name in SCHEMAS:
                self.channels[record.id] = name
        elif isinstance(record, Metadata):
            rec.metadata[record.name] = dict(record.metadata)
        elif isinstance(record, Message) and record.channel_id in self.channels:
            channel = self.channels[record.channel_id]
            problem, doc = _message_problem(channel, record.data)
            if problem is None and channel == "state" and doc is not None:
                self.wheels = self.wheels or len(doc["wheel_speed"])
                if len(doc["wheel_speed"]) != self.wheels:
                    problem = f"not the {self.wheels} wheels of the first state"
            if problem is not None or doc is None:
                self._malformed(channel, problem or "empty", record.log_time * 1e-9)
            else:
                self._message(channel, record.log_time * 1e-9, doc)
        elif isinstance(record, Footer):
            self.footer = True

    def _message(self, channel: str, t: float, doc: dict) -> None:
        """A well-formed message: counted, its time in the channel's span, a run's end
        listed, kept if its channel keeps it."""
        rec = self.rec
        rec.counts[channel] = rec.counts.get(channel, 0) + 1
        span = rec.spans.setdefault(channel, [t, t])
        span[1] = t
        if channel == "status" and doc.get("state") in ("done", "aborted", "degraded"):
            if len(rec.finals) < MAX_RUNS:
                rec.finals.append(doc)
            else:
                rec.more_runs += 1
        kept = rec.messages.get(channel)
        if isinstance(kept, _Kept):
            kept.add((t, doc))

    def _malformed(self, channel: str, problem: str, t: float) -> None:
        for d in self.rec.damage:
            if d.get("channel") == channel and d.get("problem") == problem:
                d["lost"] += 1
                d["to"] = t
                return
        self.rec.damage.append({"what": f"{channel} messages that are not {channel}s "
                                        f"({problem})", "channel": channel,
                                "problem": problem, "from": t, "to": t, "lost": 1})

    def stopped(self, stream, exc: Exception) -> None:
        """The records could not be read on: cut short (the file ends within a record), or
        damaged (the file goes on: its closing magic is there, or a check failed)."""
        from mcap.stream_reader import CRCValidationError

        rec = self.rec
        if isinstance(exc, CRCValidationError):
            if not any("chunk" in d["what"] for d in rec.damage):  # else: that chunk's
                rec.damage.append({"what": "the data section failed its CRC: a part outside "
                                           "the chunks (a schema, channel or index) was "
                                           "altered"})
            return
        if not self.channels and not rec.metadata:
            stream.seek(0)
            if stream.read(8) == _MAGIC:
                if not _ends_with_magic(stream):
                    raise RecordingError(
                        f"{rec.path} was cut short before its first flush: no messages "
                        f"(a recording flushes every {FLUSH_PERIOD:g} s)") from None
            else:
                raise RecordingError(f"{rec.path} is not an MCAP recording "
                                     f"({_why(exc)})") from None
        if _ends_with_magic(stream):
            last = max((span[1] for span in rec.spans.values()), default=None)
            rec.damage.append({"what": f"the file is damaged past its last readable record "
                                       f"({_why(exc)}): what follows is lost",
                               "from": last, "to": None, "lost": None})


def _why(exc: Exception) -> str:
    text = str(exc).splitlines()[0] if str(exc) else ""
    return f"{type(exc).__name__}: {text}"[:120] if text else type(exc).__name__


def _ends_with_magic(stream) -> bool:
    """Whether the file ends as a finished MCAP file does (with the magic)."""
    stream.seek(0, 2)
    if stream.tell() < 16:
        return False
    stream.seek(-8, 2)
    return stream.read(8) == _MAGIC


def _message_problem(channel: str, data: bytes) -> tuple[str | None, dict | None]:
    """(None, the message) when ``data`` is what ``channel`` holds, else (why not, None)."""
    try:
        doc = json.loads(data)
    except (ValueError, UnicodeDecodeError, RecursionError):
        return "not JSON", None
    if not isinstance(doc, dict):
        return "not a JSON object", None
    required = SCHEMAS[channel].get("required", [])
    missing = [k for k in required if k not in doc]
    if missing:
        return f"no {missing[0]}", None
    if channel in ("state", "setpoint"):
        problem = _numbers_problem(channel, doc)
        if problem is not None:
            return problem, None
    if channel == "status":
        from omniwheel.bridge.wire.messages import status_problem

        problem = status_problem(doc)
        if problem is not None:
            return problem, None
    return None, doc


def _numbers_problem(channel: str, doc: dict) -> str | None:
    """A state's or setpoint's fields: finite numbers, vectors of the right lengths."""
    def finite(v) -> bool:
        return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)

    if not finite(doc["stamp"]) or not isinstance(doc["seq"], int) \
            or not isinstance(doc["flags"], int):
        return "stamp, seq or flags not numbers"
    vectors = ["wheel_speed"] + (["pose", "velocity"] if channel == "state" else [])
    for name in vectors:
        v = doc[name]
        if not (isinstance(v, list) and v and all(finite(x) for x in v)):
            return f"{name} not a vector of finite numbers"
    if channel == "state":
        if len(doc["pose"]) != 3 or len(doc["velocity"]) != 3:
            return "pose or velocity not of 3"
        currents = doc["wheel_current"]
        if not (isinstance(currents, list) and len(currents) == len(doc["wheel_speed"])
                and all(c is None or finite(c) for c in currents)):
            return "wheel_current not one number (or null) per wheel"
    elif not finite(doc["ttl"]):
        return "ttl not a number"
    return None


# ----------------------------------------------------------------------------- plotting


def plot_recording(rec: Recording, out: str | Path) -> None:
    """The recording at a glance, on the robot's clock: the path with the plan dashed on top,
    start, goal or waypoints and obstacles (from the recorded request, else the plan's end);
    each wheel's speed (setpoints dashed) and motor current; the run's position [mm] and
    heading [deg] errors from its statuses; the run's span marked."""
    from matplotlib.figure import Figure

    from omniwheel.planner.plots import draw_plan, draw_scene, wheel_style

    fig = Figure(figsize=(13, 8), layout="constrained")
    grid = fig.add_gridspec(3, 2, width_ratios=(1, 1.4))
    ax = fig.add_subplot(grid[:, 0])
    st = rec.states() if rec.messages.get("state") else None
    plan = _recorded_plan(rec)
    if st is not None:
        ax.plot(st["pose"][:, 0], st["pose"][:, 1], lw=1.8, color="C0",
                label="robot (recorded states)", zorder=3)
    request = _recorded_request(rec, plan)
    start = st["pose"][0] if st is not None else (plan[0] if plan is not None else None)
    draw_scene(ax, None, request, start=start)
    if plan is not None:
        draw_plan(ax, plan)
        if request is None:
            ax.plot(plan[-1, 0], plan[-1, 1], "x", color="C3", ms=9, mew=2,
                    label="end of the plan", zorder=5)
    ax.set_aspect("equal", "datalim")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.08), ncol=2,
              frameon=False)
    ax.set_title(f"{rec.path.name}: robot {rec.robot_id}"
                 + ("" if rec.complete else " (cut short)"), fontsize=9)
    origin = st["t"][0] if st is not None else 0.0
    speeds = fig.add_subplot(grid[0, 1])
    currents = fig.add_subplot(grid[1, 1], sharex=speeds)
    errors = fig.add_subplot(grid[2, 1], sharex=speeds)
    if st is not None:
        for i, column in enumerate(st["wheel_speed"].T):
            speeds.plot(st["t"] - origin, column, lw=1, color=wheel_style(i)["color"],
                        label=f"wheel {i + 1}")
        for i, column in enumerate(st["wheel_current"].T):
            color = wheel_style(i)["color"]
            currents.plot(st["t"] - origin, column, lw=0.5, alpha=0.35, color=color)
            mean = np.convolve(np.nan_to_num(column), np.ones(10) / 10, mode="same")
            currents.plot(st["t"] - origin, mean, lw=1.2, color=color)
    if rec.messages.get("setpoint"):
        sp = rec.setpoints()
        for i, column in enumerate(sp["wheel_speed"].T):
            speeds.plot(sp["t"] - origin, column, "--", lw=0.8, color=wheel_style(i)["color"])
    speeds.plot([], [], "k--", lw=0.8, label="setpoints")
    speeds.set_ylabel("wheel speed [rad/s]")
    speeds.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), frameon=False)
    currents.set_ylabel("motor current [A]\n(bold: 0.1 s mean)")
    _draw_status_errors(errors, rec, origin)
    for panel in (speeds, currents, errors):
        _mark_runs(panel, rec, origin)
    errors.set_xlabel("t [s] on the robot's clock, from the first recorded state")
    fig.savefig(out, dpi=110)


def _recorded_plan(rec: Recording) -> np.ndarray | None:
    """The last recorded plan's poses (k, 3), or None."""
    plans = rec.messages.get("plan", [])
    if not plans:
        return None
    pose = np.asarray(plans[-1][1].get("pose", []), float).reshape(-1, 3)
    return pose if len(pose) else None


def _recorded_request(rec: Recording, plan: np.ndarray | None):
    """The PlanRequest the recording was made for (its metadata, from the plan's start), or
    None when it has none or it does not read."""
    from omniwheel.planner.request import PlanError, parse_request

    text = rec.metadata.get("omniwheel", {}).get("request")
    if not text or plan is None:
        return None
    try:
        doc = json.loads(text)
        doc["start"] = {"pose": [float(v) for v in plan[0]]}
        return parse_request(doc)
    except (ValueError, TypeError, PlanError):
        return None


def _run_spans(rec: Recording) -> list[tuple[float, float]]:
    """(t0, t0 + duration) of each recorded run on the robot's clock (its TrackReply)."""
    out = []
    for _, doc in rec.messages.get("track", []):
        t0, duration = doc.get("t0"), doc.get("duration")
        if isinstance(t0, (int, float)) and isinstance(duration, (int, float)):
            out.append((float(t0), float(t0) + float(duration)))
    return out


def _mark_runs(ax, rec: Recording, origin: float) -> None:
    for k, (a, b) in enumerate(_run_spans(rec)):
        ax.axvspan(a - origin, b - origin, color="0.92", zorder=0,
                   label="the run" if k == 0 else None)


def _draw_status_errors(ax, rec: Recording, origin: float) -> None:
    """Position [mm] (left) and heading [deg] (right) errors of the statuses, placed on the
    robot's clock by their run's start (``t`` is the run's time)."""
    from matplotlib.lines import Line2D

    starts = {doc.get("run"): doc.get("t0") for _, doc in rec.messages.get("track", [])}
    rows = [(starts.get(d.get("run")), d) for _, d in rec.messages.get("status", [])
            if isinstance(d, dict) and "position_error" in d]
    rows = [(t0 + d["t"], d) for t0, d in rows if isinstance(t0, (int, float))
            and isinstance(d.get("t"), (int, float))]
    ax.set_ylabel("position error [mm]", color="C0")
    right = ax.twinx()
    right.set_ylabel("heading error [deg]", color="C1")
    if not rows:
        ax.text(0.5, 0.5, "no run statuses recorded", transform=ax.transAxes, ha="center",
                color="0.4")
        return
    t = np.array([t for t, _ in rows]) - origin
    ax.plot(t, [1e3 * float(d["position_error"]) for _, d in rows], color="C0", lw=1.2)
    right.plot(t, [math.degrees(float(d.get("heading_error") or 0.0)) for _, d in rows],
               color="C1", lw=1.0, ls="--")
    ax.legend(handles=[Line2D([], [], color="C0", label="position"),
                       Line2D([], [], color="C1", ls="--", label="heading")],
              fontsize=7, loc="upper left")
