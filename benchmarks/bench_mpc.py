"""MPC speed: per-tick times, OSQP's time limit, and do-mpc on the circle with rotation.

1. Per-tick times (linearise, update, solve, total) over the paper's 15 scenarios, closed
   loop on the realistic plant, horizon 25 at 50 Hz.
2. Does the installed OSQP honour ``time_limit``? The same tick, repeatedly, with limits from
   20 us to 1 ms: OSQP's own run time against the limit.
3. Side by side in one run, on the paper's circle with rotation (seed 0): this MPC against a
   do-mpc nonlinear MPC (IPOPT) on the same prediction model (``mpc.prediction``: the same
   CasADi function), horizon, weights, terminal costs, setpoint bounds and rate limits.

    pip install do-mpc && python benchmarks/bench_mpc.py [--seeds 3]
"""

from __future__ import annotations

import argparse
import time
import warnings

import numpy as np

from _stats import summary, write


def per_tick(seeds) -> dict:
    from omniwheel.mpc.experiments import SCENARIOS, run_paper_experiments
    from omniwheel.plant.robot import load_robot

    results = run_paper_experiments(load_robot(), seeds=seeds, progress=False)
    parts = {k: [] for k in ("linearise", "update", "solve", "total")}
    worst = {"max_heading_error_deg": 0.0, "rms_position_error_m": 0.0}
    for r in results:
        for run in r.closed_loop:
            for tk in run.ticks:
                for k in parts:
                    parts[k].append(tk.timings.get(k, np.nan))
        s = r.summary()["closed_loop"]
        for k in worst:
            worst[k] = max(worst[k], s[k])
    out = {k: {**summary(v), "p99": float(np.nanpercentile(v, 99))} for k, v in parts.items()}
    return {"ticks": len(parts["total"]), "scenarios": len(SCENARIOS), "seeds": len(seeds),
            "times_s": out, "worst_closed_loop": worst}


def time_limit() -> dict:
    from omniwheel.mpc.controller import Mpc, MpcSettings
    from omniwheel.plant.robot import load_robot
    from omniwheel.planner import Planner

    robot = load_robot()
    traj = Planner(robot).plan({"task": {"type": "circle", "radius": 0.65, "speed": 1.0,
                                         "rotate": True}})
    out = {}
    for limit in (2e-5, 1e-4, 3e-4, 1e-3):
        mpc = Mpc(robot, MpcSettings(time_limit=limit, max_iter=100000, eps_abs=1e-7,
                                     eps_rel=1e-7))
        mpc.set_trajectory(traj, 0.0)
        runs, hit = [], 0
        for k in range(60):
            mpc.reset()
            mpc.tick(0.02 * k, traj.pose[0], traj.velocity[0])
            res = mpc.solver.solve(raise_error=False)
            runs.append(res.info.run_time)
            hit += "time limit" in res.info.status
        out[f"{limit:g}"] = {"run_time_s": summary(runs), "time_limit_status": hit,
                             "over_limit_by_2x": int(np.sum(np.array(runs) > 2 * limit))}
    return out


def do_mpc_comparison(seed: int = 0) -> dict:
    import casadi as ca
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        import do_mpc
    from omniwheel.mpc.controller import Mpc
    from omniwheel.mpc.prediction import NX
    from omniwheel.mpc.scenario import run_closed_loop
    from omniwheel.plant.robot import load_robot
    from omniwheel.plant.simulator import Plant
    from omniwheel.planner import Planner, parse_request

    robot = load_robot()
    request = parse_request({"task": {"type": "circle", "radius": 0.65, "speed": 1.0,
                                      "rotate": True}})
    planner = Planner(robot)
    traj = planner.plan(request)
    ours = Mpc(robot)
    run = run_closed_loop(robot, request, seed=seed, planner=planner, mpc=ours, trajectory=traj)
    ours_times = [tk.timings["total"] for tk in run.ticks]

    # do-mpc on the same model
    n, N, dt = robot.n_wheels, ours.N, ours.settings.dt
    model = do_mpc.model.Model("discrete")
    x = model.set_variable("_x", "x", (NX, 1))
    r_prev = model.set_variable("_x", "r_prev", (n, 1))
    r = model.set_variable("_u", "r", (n, 1))
    ref = model.set_variable("_tvp", "ref", (6, 1))
    r_ref = model.set_variable("_tvp", "r_ref", (n, 1))
    P = model.set_variable("_tvp", "P", (NX, NX))
    ref_prev = model.set_variable("_tvp", "ref_prev", (3, 1))
    d = model.set_variable("_tvp", "d", (3, 1))  # the same disturbance observer as ours
    model.set_rhs("x", ours.model.step_fn(x, r, d))
    model.set_rhs("r_prev", r)
    model.setup()
    nmpc = do_mpc.controller.MPC(model)
    nmpc.settings.n_horizon = N
    nmpc.settings.t_step = dt
    nmpc.settings.store_full_solution = False
    nmpc.settings.nlpsol_opts = {"ipopt.print_level": 0, "print_time": 0, "ipopt.sb": "yes"}
    Q6 = ca.DM(ours.Q[:6, :6])
    R = ca.DM(ours.R)
    e = x[:6] - ref
    lterm = ca.mtimes([e.T, Q6, e]) + ca.mtimes([(r - r_ref).T, R, (r - r_ref)])
    eN = ca.vertcat(x[:6] - ref, x[6:9] - ref_prev)
    nmpc.set_objective(lterm=lterm, mterm=ca.mtimes([eN.T, P, eN]))
    lim, rate = robot.limits.wheel_speed, ours.rate_limit
    nmpc.bounds["lower", "_u", "r"] = -lim
    nmpc.bounds["upper", "_u", "r"] = lim
    nmpc.set_nl_cons("rate_up", r - r_prev, ub=rate)
    nmpc.set_nl_cons("rate_down", r_prev - r, ub=rate)
    template = nmpc.get_tvp_template()
    clock = {"t": 0.0}
    observer = {"d": np.zeros(3), "predicted": None}
    ours.reset()  # its reference and observer state now serve do-mpc

    def tvp_fun(t_now):
        t = clock["t"]
        times = t + np.arange(N + 1) * dt
        x_ref, rr = ours._reference_inputs(times)
        k = int(round(t / dt))
        P_N = ours._terminal[min(k, len(ours._terminal) - 1)]
        for j in range(N + 1):
            template["_tvp", j, "d"] = observer["d"]
            template["_tvp", j, "ref"] = x_ref[j, :6]
            template["_tvp", j, "ref_prev"] = x_ref[j, 6:9]
            template["_tvp", j, "r_ref"] = rr[min(j, N - 1)]
            template["_tvp", j, "P"] = P_N
        return template

    nmpc.set_tvp_fun(tvp_fun)
    nmpc.setup()
    plant = Plant(robot, "realistic", seed=seed)
    state = plant.initial_state()
    from omniwheel.mpc.reference import Reference

    reference = Reference(traj)
    xi_prev, last = state.velocity.copy(), np.zeros(n)
    times, errors, heading = [], [], []
    steps = int(round(traj.duration / dt))
    for k in range(steps):
        clock["t"] = k * dt
        x0 = np.r_[state.pose, state.velocity, xi_prev, last]
        if observer["predicted"] is not None:  # the observer of mpc.controller, same gain
            err = np.linalg.solve(ours.response.B, state.velocity - observer["predicted"])
            observer["d"] = np.clip(observer["d"] + ours.settings.observer_gain * err,
                                    -np.array(ours.settings.max_disturbance),
                                    np.array(ours.settings.max_disturbance))
        ours.disturbance = observer["d"]  # feedforward of the reference, as in ours
        if k == 0:
            nmpc.x0 = x0
            nmpc.set_initial_guess()
        t0 = time.perf_counter()
        u = np.asarray(nmpc.make_step(x0)).ravel()
        times.append(time.perf_counter() - t0)
        observer["predicted"] = ours.model.step_numeric(x0[:NX], u, observer["d"])[3:6]
        xi_prev = state.velocity.copy()
        state = plant.step(state, u, dt)
        last = u
        p_ref = reference.states([(k + 1) * dt])[0][0]
        errors.append(np.hypot(*(state.pose[:2] - p_ref[:2])))
        heading.append(abs(np.degrees(np.remainder(state.pose[2] - p_ref[2] + np.pi,
                                                   2 * np.pi) - np.pi)))
    e = np.array(errors)
    theirs = {"step_time_s": summary(times), "rms_position_error_m": float(np.sqrt(np.mean(e**2))),
              "max_heading_error_deg": float(max(heading)), "final_position_error_m": float(e[-1])}
    mine = {"step_time_s": summary(ours_times), **run.metrics()}
    return {"ours": mine, "do_mpc": theirs,
            "ratio": theirs["step_time_s"]["median"] / mine["step_time_s"]["median"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--skip-do-mpc", action="store_true")
    args = ap.parse_args()
    result = {"per_tick": per_tick(tuple(range(args.seeds))), "time_limit": time_limit()}
    if not args.skip_do_mpc:
        result["do_mpc"] = do_mpc_comparison()
    path = write("mpc", result)
    t = result["per_tick"]["times_s"]
    print(f"per tick over {result['per_tick']['ticks']} ticks:")
    for k, v in t.items():
        print(f"  {k:9s} median {v['median'] * 1e3:.3f} ms  IQR {v['q1'] * 1e3:.3f}.."
              f"{v['q3'] * 1e3:.3f}  p99 {v['p99'] * 1e3:.3f}  max {v['max'] * 1e3:.3f}")
    print("  worst closed loop:", result["per_tick"]["worst_closed_loop"])
    for limit, v in result["time_limit"].items():
        s = v["run_time_s"]
        print(f"time_limit {limit}: OSQP run time median {s['median'] * 1e6:.0f} us, max "
              f"{s['max'] * 1e6:.0f} us, status 'time limit' {v['time_limit_status']}/60, "
              f"over 2x the limit {v['over_limit_by_2x']}/60")
    if "do_mpc" in result:
        d = result["do_mpc"]
        for who in ("ours", "do_mpc"):
            s = d[who]
            print(f"{who:7s}: step median {s['step_time_s']['median'] * 1e3:.2f} ms (IQR "
                  f"{s['step_time_s']['q1'] * 1e3:.2f}..{s['step_time_s']['q3'] * 1e3:.2f}), "
                  f"RMS {s['rms_position_error_m'] * 1e3:.2f} mm, max heading "
                  f"{s['max_heading_error_deg']:.3f} deg, final {s['final_position_error_m'] * 1e3:.2f} mm")
        print(f"do-mpc / ours per-step time: {d['ratio']:.1f}x")
    print(path)


if __name__ == "__main__":
    main()
