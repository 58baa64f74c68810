"""Closed-loop scenarios in-process: planner, MPC and plant, no transport.

    result = run_closed_loop(robot, request, seed=1)      # plan, then track it with the MPC
    result = run_open_loop(robot, request, seed=1)        # the paper's way: eq. 6 setpoints

Both run the same plant (``plant.simulator.Plant``, realistic preset by default) for the
task's duration and measure against the same reference, the planned trajectory (the feasible
version of the paper's theoretical one: it starts from rest).

The open loop sends what the authors sent: wheel speeds precomputed by eq. 6 from the task's
nominal body velocity (for a circle without rotation, the body velocity turns with the
tangent), stepped from rest at t = 0, updated at the MPC's rate.
"""

from __future__ import annotations

import enum
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from omniwheel.plant.receiver import Receiver, run_ticks
from omniwheel.plant.robot import Robot
from omniwheel.plant.simulator import Plant
from omniwheel.plant.watchdog import Setpoint, watchdog_for
from omniwheel.mpc.controller import SINGLE_TTL, START_PREVIEW, Mpc, MpcSettings, TickMode
from omniwheel.planner.planner import Planner
from omniwheel.planner.nominal import nominal_twist
from omniwheel.planner.request import PlanRequest, parse_request
from omniwheel.planner.trajectory import Trajectory
from omniwheel.plant.angles import wrap_angle

__all__ = ["Fault", "RunMode", "RunResult", "run_closed_loop", "run_open_loop"]


@dataclass(frozen=True)
class Fault:
    """Scale wheel ``wheel``'s motor torque by ``scale`` on ``[start, start + duration)`` s."""

    wheel: int
    scale: float
    start: float
    duration: float


class RunMode(str, enum.Enum):
    """How a run was driven: the MPC (closed loop) or the nominal eq. 6 speeds (open loop)."""

    CLOSED_LOOP = "closed_loop"
    OPEN_LOOP = "open_loop"

    def __str__(self) -> str:
        return self.value


@dataclass
class RunResult:
    """One run. Arrays over the control ticks: t (m,), pose (m, 3) measured after each tick,
    reference pose (m, 3), setpoints (m, n)."""

    name: str
    mode: RunMode
    seed: int
    t: np.ndarray
    pose: np.ndarray
    velocity: np.ndarray
    reference: np.ndarray
    setpoints: np.ndarray
    ticks: list = field(default_factory=list)  # MpcTick per tick (closed loop)
    trajectory: Trajectory | None = None
    samples: dict = field(default_factory=dict)  # State fields at sample_period, if asked

    @property
    def position_error(self) -> np.ndarray:
        """m, the distance to the reference at each tick."""
        return np.hypot(self.pose[:, 0] - self.reference[:, 0],
                        self.pose[:, 1] - self.reference[:, 1])

    @property
    def heading_error(self) -> np.ndarray:
        """rad, the heading minus the reference's at each tick, wrapped."""
        return wrap_angle(self.pose[:, 2] - self.reference[:, 2])

    def metrics(self) -> dict:
        """The run's max heading error [deg], RMS and final position error [m]."""
        e = self.position_error
        return {"max_heading_error_deg": float(np.degrees(np.max(np.abs(self.heading_error)))),
                "rms_position_error_m": float(np.sqrt(np.mean(e**2))),
                "final_position_error_m": float(e[-1])}

    def summary(self) -> str:
        """One line for a reader: the run, its tracking errors against the plan and, closed
        loop, the MPC's ticks."""
        m = self.metrics()
        text = (f"{self.name} ({self.mode}, seed {self.seed}, {self.t[-1]:.2f} s): RMS "
                f"position error {1e3 * m['rms_position_error_m']:.2f} mm, max heading "
                f"error {m['max_heading_error_deg']:.3f} deg, final position error "
                f"{1e3 * m['final_position_error_m']:.2f} mm")
        if self.ticks:
            s = self.mpc_stats()
            text += (f"; MPC: {s['ticks']} ticks, {s['failures']} without an accepted "
                     f"solution, tick median {1e3 * s['solve_time_median_s']:.2f} ms")
        return text

    def mpc_stats(self) -> dict:
        """The MPC's tick times (median, 99th percentile), tick count and the ticks without
        an accepted solution."""
        total = np.array([tk.timings.get("total", np.nan) for tk in self.ticks])
        return {"solve_time_median_s": float(np.nanmedian(total)) if total.size else None,
                "solve_time_p99_s": float(np.nanpercentile(total, 99)) if total.size else None,
                "ticks": len(self.ticks),
                "failures": sum(1 for tk in self.ticks if tk.mode is not TickMode.MPC)}


def _record(plant, state, dt, reference_at, setpoint_of, duration, fault, delay: float = 0.0,
            samples: dict | None = None, sample_period: float | None = None,
            preview: int = 0):
    """Run the plant one control period at a time, the setpoints reaching its wheels as
    over the network to the plant process: ``setpoint_of(t, state)`` (a
    :class:`plant.watchdog.Setpoint`) at each period's start arrives ``delay`` s later (a
    multiple of the PID period), and the robot's receiver takes it at that PID tick through
    its watchdog (``plant.receiver``: ttl, stamp check, sequence play-out; until then the
    previous setpoint plays on). With ``samples``, the plant's State fields every
    ``sample_period`` s go into it. With ``preview``, the controller ticks that many periods
    before time 0 (the plan's start), with the plant at rest; what is recorded starts at
    time 0 either way."""
    tick = plant.period
    per_period = plant.ticks_for(dt)
    parts = max(1, int(round(dt / sample_period))) if samples is not None and sample_period \
        else 1
    if per_period % parts:
        raise ValueError(f"sample period {sample_period} s does not divide the control "
                         f"period {dt} s into whole PID ticks")
    late = int(round(delay / tick))
    receiver = Receiver(watchdog_for(plant.robot), tick)
    pending: deque = deque()  # (PID tick the setpoint arrives at, setpoint)
    ticks_run = [0]

    def deliver(_state):
        while pending and pending[0][0] <= ticks_run[0]:
            receiver.post(pending.popleft()[1])
        ticks_run[0] += 1

    n = plant.n
    out_t, out_pose, out_vel, out_ref, out_sp = [], [], [], [], []
    for k in range(-preview, int(round(duration / dt))):
        t = k * dt
        if fault is not None:
            scale = np.ones(n)
            if fault.start <= t < fault.start + fault.duration:
                scale[fault.wheel] = fault.scale
            plant.set_torque_scale(scale)
        sp = setpoint_of(t, state)
        pending.append(((k + preview) * per_period + late, sp))
        for _ in range(parts):
            before = state
            state = run_ticks(plant, state, receiver, per_period // parts, deliver)
            if samples is not None and k >= 0:  # on the plan's clock
                samples["t"].append(state.t - preview * dt)
                samples["velocity"].append(state.velocity.copy())
                samples["wheel_speed"].append(state.measured_speed.copy())
                samples["wheel_current"].append(plant.mean_current(before, state))
        t1 = (k + 1) * dt
        if t1 <= 1e-12:  # a preview tick: before the plan
            continue
        out_t.append(t1)
        out_pose.append(state.pose.copy())
        out_vel.append(state.velocity.copy())
        out_ref.append(reference_at(t1))
        out_sp.append(np.asarray(sp.wheel_speed, float).copy())
    if fault is not None:
        plant.set_torque_scale(np.ones(n))
    pose = np.array(out_pose)
    pose[:, 2] = np.unwrap(pose[:, 2])
    return (np.array(out_t), pose, np.array(out_vel), np.array(out_ref), np.array(out_sp))


def run_closed_loop(robot: Robot, request, *, seed: int = 0, preset: str = "realistic",
                    planner: Planner | None = None, mpc: Mpc | None = None,
                    settings: MpcSettings | None = None, fault: Fault | None = None,
                    name: str = "", trajectory: Trajectory | None = None,
                    extra_time: float = 0.0, delay: float = 0.0,
                    plant_robot: Robot | None = None,
                    sample_period: float | None = None) -> RunResult:
    """Plan ``request`` and track it with the MPC on a plant of ``seed``.

    The setpoints reach the plant as they reach the plant process (``_record``): the same
    setpoint (``Mpc.setpoint``: a sequence while the MPC has a plan), the same watchdog and
    play-out. ``extra_time`` runs on past the trajectory's end (the MPC holds its final
    motion). ``delay``: each setpoint arrives that long after the sample it answers (a
    multiple of the PID period), the previous one's sequence playing on until then.
    ``plant_robot``: the robot the plant simulates, when it is not the one planned and
    controlled for (a real robot is never quite its file). ``sample_period``: also keep the
    plant's State fields at this period (``RunResult.samples``: t, velocity, wheel_speed
    measured, wheel_current: the mean over the period), as a recording of the run would.
    A plan that ends moving is tracked on over its tail to rest (``Mpc.rest_tail``), as the
    MPC service runs it."""
    if not isinstance(request, PlanRequest):
        request = parse_request(request)
    planner = planner or Planner(robot)
    traj = trajectory or planner.plan(request)
    mpc = mpc or Mpc(robot, settings)
    mpc.reset()
    mpc.set_trajectory(traj, 0.0)
    plant = Plant(plant_robot or robot, preset, seed=seed)
    state = plant.initial_state(request.start_pose, request.start_velocity)
    dt = mpc.settings.dt
    ticks = []
    samples: dict[str, list] | None = {
        k: [] for k in ("t", "velocity", "wheel_speed", "wheel_current")} \
        if sample_period else None

    def setpoint_of(t, st):
        tick = mpc.tick(t, st.pose, st.velocity, delay)  # the MPC knows the link's delay
        ticks.append(tick)
        return mpc.setpoint(tick, st.t, len(ticks))

    reference = mpc.reference
    assert reference is not None  # set_trajectory above

    def reference_at(t):
        return reference.states([t])[0][0]

    t, pose, vel, ref, sp = _record(plant, state, dt, reference_at, setpoint_of,
                                    reference.end + extra_time, fault, delay, samples,
                                    sample_period, START_PREVIEW)
    return RunResult(name or request.task.type, RunMode.CLOSED_LOOP, seed, t, pose, vel, ref, sp,
                     ticks, traj, {k: np.array(v) for k, v in samples.items()} if samples
                     else {})


def run_open_loop(robot: Robot, request, *, seed: int = 0, preset: str = "realistic",
                  trajectory: Trajectory | None = None, planner: Planner | None = None,
                  dt: float = 0.02, name: str = "", fault: Fault | None = None) -> RunResult:
    """Send the eq. 6 wheel speeds of the nominal motion, measured against the plan (the
    paper's line and circle tasks: the others have no nominal body velocity to send)."""
    if not isinstance(request, PlanRequest):
        request = parse_request(request)
    if request.task.type not in ("line", "circle"):
        raise ValueError(f"an open-loop run sends the nominal motion of a line or circle task "
                         f"(eq. 6), and a {request.task.type} task has none: track it closed "
                         "loop (run_closed_loop)")
    traj = trajectory or (planner or Planner(robot)).plan(request)
    from omniwheel.mpc.reference import Reference

    reference = Reference(traj)
    K = robot.kinematic_matrix
    phi0 = request.start_pose[2]
    plant = Plant(robot, preset, seed=seed)
    state = plant.initial_state(request.start_pose, request.start_velocity)

    def setpoint_of(t, st):
        return Setpoint(K @ nominal_twist(request.task, phi0, t)[0], st.t, SINGLE_TTL + dt)

    def reference_at(t):
        return reference.states([t])[0][0]

    t, pose, vel, ref, sp = _record(plant, state, dt, reference_at, setpoint_of, traj.duration,
                                    fault)
    return RunResult(name or request.task.type, RunMode.OPEN_LOOP, seed, t, pose, vel, ref, sp, [],
                     traj)
