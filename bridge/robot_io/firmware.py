"""The robot's firmware on the far end of the serial link (``omniwheel plant --serial DEV``).

The device runs the receiver's watchdog (:mod:`omniwheel.plant.watchdog`) on its own clock: a
setpoint is held from its arrival for its ttl clamped to the device timeout, a sequence is
played out by the device's clock, and the wheels ramp to rest at the stop policy's rate when
nothing valid arrived in time, whatever the host does. The frame seq is not a lock: a jumped
seq is counted and the frames after it are executed (an exact repeat of the held frame is
dropped). Frames: :mod:`omniwheel.bridge.robot_io.serial_frames`.
"""

from __future__ import annotations

import threading
import time
from collections import Counter

import numpy as np

from omniwheel.bridge.wire.keys import STATE_PERIOD
from omniwheel.bridge.robot_io.serial_frames import (DEVICE_TIMEOUT, TYPE_SEQUENCE, TYPE_SETPOINT,
                                            TYPE_TELEMETRY, FrameParser,
                                            decode_sequence_payload, decode_setpoint_payload,
                                            encode_frame, telemetry_payload)
from omniwheel.plant.simulator import Plant
from omniwheel.plant.watchdog import watchdog_for

__all__ = ["FirmwareEmulator"]


class FirmwareEmulator:
    """``omniwheel plant --serial DEV``: the robot's firmware on the far end of the link.

    Reads setpoint frames, applies only valid ones to the simulated wheels, stops them after
    :data:`DEVICE_TIMEOUT` without one, sends telemetry at 100 Hz. ``executed`` records every
    setpoint it acted on (seq, speeds) for tests."""

    def __init__(self, port, robot, preset: str = "realistic", seed: int = 0,
                 rate_factor: float = 1.0):
        self.port = port
        self.robot = robot
        self.n = robot.n_wheels
        self.plant = Plant(robot, preset, seed=seed)
        self.state = self.plant.initial_state()
        self.period = STATE_PERIOD
        self.rate_factor = rate_factor
        self.watchdog = watchdog_for(robot, ttl_max=DEVICE_TIMEOUT)
        self.parser = FrameParser(kinds=(TYPE_SETPOINT, TYPE_SEQUENCE))
        self.counts: Counter = Counter()
        self.executed: list[tuple[int, np.ndarray]] = []
        self._seq = 0

    def _read(self) -> None:
        waiting = self.port.in_waiting
        if not waiting:
            return
        for frame in self.parser.feed(self.port.read(waiting)):
            rows, step = None, 0.0
            try:
                if frame.kind == TYPE_SEQUENCE:
                    speeds, ttl, flags, rows, step = decode_sequence_payload(frame.payload,
                                                                             self.n)
                else:
                    speeds, ttl, flags = decode_setpoint_payload(frame.payload, self.n)
            except ValueError:
                self.counts["bad_setpoint"] += 1
                continue
            # the device judges age by its own clock at arrival: the frame carries no stamp
            reason = self.watchdog.offer(self.state.t, speeds, ttl, seq=frame.seq,
                                         stop=bool(flags & 1), sequence=rows, step=step)
            if reason is not None:
                self.counts[reason] += 1
                continue
            self.executed.append((frame.seq, speeds.copy()))
            self.counts["setpoints"] += 1

    def step(self) -> None:
        """One period: the frames read, the watchdog's command applied, one telemetry frame
        sent."""
        self._read()
        command, engaged = self.watchdog.command(self.state.t, self.period)
        before = self.state
        self.state = self.plant.step(self.state, command, self.period)
        flags = (1 if engaged else 0) | (2 if np.any(self.state.saturated) else 0)
        # the current averaged over the period, as firmware averaging its readings reports
        payload = telemetry_payload(self.state.measured_speed,
                                    self.plant.mean_current(before, self.state),
                                    self.state.t, flags)
        self.port.write(encode_frame(self._seq, TYPE_TELEMETRY, payload))
        self._seq += 1

    def run(self, stop: threading.Event) -> None:
        """Step at the telemetry period, paced by the wall clock, until ``stop`` is set."""
        next_wall = time.monotonic()
        while not stop.is_set():
            self.step()
            next_wall += self.period / self.rate_factor
            delay = next_wall - time.monotonic()
            if delay > 0:
                stop.wait(delay)
            elif delay < -0.5:
                next_wall = time.monotonic()
