"""One loop semantics (issue 21, part 5): the in-process loop and the plant process apply
setpoints through the same receiver (``plant.receiver``): the watchdog, the sequence
play-out, taken at the start of a PID tick. A networked run is replayed in-process from the
ticks its setpoints were taken at, and must give the plant's published states exactly."""

from __future__ import annotations

import threading
from collections import deque

import numpy as np
import pytest

from omniwheel.plant.receiver import Receiver, run_ticks
from omniwheel.plant.simulator import Plant
from omniwheel.plant.watchdog import Setpoint, watchdog_for


def _replay(robot, seed, arrivals, ticks):
    """The plant of ``seed`` driven by ``arrivals`` ((robot time, setpoint) as the plant
    process took them): its state after every tick, by time."""
    plant = Plant(robot, "realistic", seed=seed)
    state = plant.initial_state()
    receiver = Receiver(watchdog_for(robot), robot.pid.period)
    queue = deque(arrivals)
    states = {}

    def deliver(st):
        while queue and queue[0][0] <= st.t + 1e-12:
            receiver.post(queue.popleft()[1])

    for _ in range(ticks):
        state = run_ticks(plant, state, receiver, 1, deliver)
        states[round(state.t, 9)] = state.pose.copy()
    assert not queue
    return states


def test_receiver_takes_setpoints_at_the_next_tick_and_plays_their_sequence(robot):
    taken = []
    rx = Receiver(watchdog_for(robot), robot.pid.period, lambda sp, why: taken.append(why),
                  log=True)
    rows = np.arange(1.0, 13.0).reshape(3, 4)
    rx.post(Setpoint(rows[0], 1.0, 0.3, 1, 0, rows[1:], 0.02))
    rx.post(Setpoint(np.ones(4), 5.0, 0.3, 2))  # stamp 4 s ahead: dropped
    assert taken == []  # nothing before the tick
    command, engaged = rx.command(1.0)
    assert taken == [None, "future"] and not engaged
    np.testing.assert_array_equal(command, rows[0])
    np.testing.assert_array_equal(rx.command(1.02)[0], rows[1])  # the sequence plays on
    np.testing.assert_array_equal(rx.command(1.045)[0], rows[2])
    assert rx.command(1.06)[1]  # past the last row: ramping to rest
    assert [t for t, _ in rx.arrivals] == [1.0, 1.0]


def test_in_process_loop_plays_the_previous_sequence_while_a_setpoint_is_late(robot):
    """With a delay, the plant follows the previous setpoint's next row (as the plant
    process does), not its first row held."""
    from omniwheel.mpc.scenario import _record

    plant = Plant(robot, "ideal", seed=0)
    rows = {k: np.full((3, 4), float(k)) + np.arange(3)[:, None] for k in range(4)}
    commanded = []
    original = plant.step

    def step(state, command, dt):
        commanded.append(np.array(command, float))
        return original(state, command, dt)

    plant.step = step  # type: ignore[method-assign]
    _record(plant, plant.initial_state(), 0.02, lambda t: np.zeros(3),
            lambda t, st: Setpoint(rows[round(t / 0.02)][0], st.t, 0.06, round(t / 0.02), 0,
                                   rows[round(t / 0.02)][1:], 0.02),
            0.08, None, delay=0.01)
    c = np.array(commanded)[:, 0]
    # period k's setpoint (row j = k + j) arrives 2 ticks into period k; before that, the
    # previous one's row 1 (k - 1 + 1 = k) plays: the same speed, not k - 1
    np.testing.assert_array_equal(c[4:8], [1.0, 1.0, 1.0, 1.0])
    np.testing.assert_array_equal(c[0:2], [0.0, 0.0])  # nothing yet: at rest


@pytest.mark.slow
def test_a_networked_run_replays_exactly_in_process(robot, planner, free_endpoint):
    import zenoh

    from omniwheel.bridge.client import track
    from omniwheel.bridge.wire.codec import decode_state
    from omniwheel.bridge.wire.keys import Keys
    from omniwheel.bridge.services.mpc_node import MpcNode
    from omniwheel.bridge.transport.net import payload_bytes, zenoh_config
    from omniwheel.bridge.services.plant_node import PlantNode

    seed = 3
    hub = zenoh.open(zenoh_config(listen=[free_endpoint], mode="router"))
    client = zenoh.open(zenoh_config([free_endpoint], mode="client"))
    plant = PlantNode(hub, robot, "r1", "realistic", seed, log_arrivals=True)
    stop = threading.Event()
    runner = threading.Thread(target=plant.run, args=(stop,), daemon=True)
    mpc = None
    published = []
    sub = client.declare_subscriber(Keys("r1").state, lambda s: published.append(
        decode_state(payload_bytes(s), robot.n_wheels)))
    try:
        runner.start()
        mpc = MpcNode(hub, robot, "r1")
        request = {"task": {"type": "line", "heading_deg": 45, "speed": 0.4, "duration": 1.5}}
        report = track(client, Keys("r1"), request, robot.n_wheels, robot=robot,
                       trajectory=planner.plan(request))
        assert report.final["state"] in ("done", "degraded", "aborted")
    finally:
        stop.set()
        runner.join(5)
        sub.undeclare()
        if mpc is not None:
            mpc.close()
        plant.close()
        client.close()
        hub.close()
    assert not runner.is_alive()
    arrivals = plant.receiver.arrivals
    assert arrivals and sum(sp.sequence is not None for _, sp in arrivals) > 20
    ticks = int(round(plant.state.t / robot.pid.period))
    replayed = _replay(robot, seed, arrivals, ticks)
    compared = 0
    for st in published:
        pose = replayed.get(round(st.stamp, 9))
        if pose is not None:
            np.testing.assert_array_equal(st.pose, pose, err_msg=f"at t = {st.stamp}")
            compared += 1
    assert compared > 0.9 * len(published)
