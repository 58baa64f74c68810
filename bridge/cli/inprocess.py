"""The commands that run in this process and never touch Zenoh: ``robot show``, ``tune pid``,
``plan`` and ``experiments paper``."""

from __future__ import annotations

import json
import logging
import sys
from pathlib import Path

from omniwheel.bridge.cli.common import (
    PlanFailure,
    UsageError,
    add_json,
    add_progress,
    add_robot,
    emit,
    load_robot,
    plot_path,
    positive_int,
    read_request_argument,
    seed,
    show_progress,
    wrote,
)

__all__ = ["register"]

log = logging.getLogger("omniwheel.cli")


def cmd_robot_show(args) -> int:
    """``omniwheel robot show``: a robot file's geometry, motors, limits and the limits a
    plan keeps."""
    from omniwheel.planner.options import PlannerOptions
    from omniwheel.planner.limits import limits_for
    from omniwheel.plant.report import robot_summary, robot_summary_text

    robot = load_robot(args.robot)
    options = PlannerOptions()
    planned = limits_for(robot, None, options.supply_fraction, options.speed_fraction)
    summary = robot_summary(robot, {"wheel_speed": planned.wheel_speed,
                                    "speed_fraction": options.speed_fraction,
                                    "supply_fraction": options.supply_fraction})
    emit(summary, args.json, robot_summary_text(summary))
    return 0


def cmd_tune_pid(args) -> int:
    """``omniwheel tune-pid``: the paper's PID tuning on the simulated wheels."""
    from omniwheel.plant.tuning import tuning_report, tuning_report_text

    robot = load_robot(args.robot)
    report = tuning_report(robot, args.preset, args.seed, progress=show_progress(args))
    if args.plot:
        from omniwheel.plant.plots import plot_step_responses

        plot_step_responses(robot, args.preset, args.plot, seed=args.seed)
        wrote(args.plot, "the Figure 7 step responses")
    emit(report, args.json, tuning_report_text(report))
    return 0


def cmd_plan(args) -> int:
    """``omniwheel plan``: plan a request in this process, print or save it."""
    from omniwheel.planner import PlanError, Planner, PlannerOptions, parse_request
    from omniwheel.planner.report import plan_summary_text

    robot = load_robot(args.robot)
    try:
        request = parse_request(read_request_argument(args.request))
        log.info("planning a %s task (objective %s, %d obstacles) with --solver %s",
                 request.task.type, request.objective, len(request.obstacles), args.solver)
        planner = Planner(robot, PlannerOptions(solver=args.solver))
        traj = planner.plan(request)
    except PlanError as err:
        raise PlanFailure(err) from None
    s = traj.solver
    log.info("planned: %s, %.3f s%s", traj.status, traj.duration,
             f" ({s.name}, {s.iterations} iterations, {s.wall_time:.2f} s)" if s else "")
    limits = planner.limits(request)
    if args.plot:
        from omniwheel.planner.plots import plot_trajectory

        plot_trajectory(robot, traj, args.plot, request, limits)
        wrote(args.plot, "path, wheel speeds and torques")
    if args.json:
        json.dump(traj.to_json(), sys.stdout, allow_nan=False)
        sys.stdout.write("\n")
    else:
        print(plan_summary_text(traj, request, robot, limits))
    return 0


def cmd_experiments_paper(args) -> int:
    """``omniwheel experiments paper``: the paper's experiments, open and closed loop, table
    and figures."""
    from omniwheel.mpc.experiments import (
        markdown_table,
        plot_figures,
        run_paper_experiments,
    )

    out = Path(args.out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UsageError(f"--out {args.out}: cannot create it ({exc.strerror})") from None
    robot = load_robot(args.robot)
    seeds = tuple(range(args.seeds))
    results = run_paper_experiments(robot, seeds=seeds, progress=show_progress(args),
                                    preset=args.preset)
    summaries = [r.summary() for r in results]
    table = markdown_table(summaries)
    files = plot_figures(results, robot, out)
    (out / "paper_experiments.md").write_text(
        f"# The paper's experiments, {len(seeds)} seeds of the {args.preset} plant\n\n"
        "Errors against the planned trajectory; worst over the seeds.\n\n" + table + "\n")
    (out / "paper_experiments.json").write_text(json.dumps(summaries, indent=2))
    if args.json:
        json.dump(summaries, sys.stdout, indent=2, allow_nan=False)
        sys.stdout.write("\n")
    else:
        print(table)
        print(f"\nwrote {', '.join(str(f) for f in files)}, {out / 'paper_experiments.md'}")
    return 0


def register(sub, parser_class) -> None:
    """The commands that run in this process (robot, tune-pid, plan, experiments)."""
    robot = sub.add_parser("robot", help="inspect a robot description",
                           description="Inspect a robot description.")
    robot_sub = robot.add_subparsers(dest="robot_command", required=True, metavar="COMMAND",
                                     parser_class=parser_class)
    show = robot_sub.add_parser("show", help="description, kinematic matrix and limits",
                                description="The robot's description and what follows from "
                                            "it: eq. 6's kinematic matrix, eq. 5's mass "
                                            "matrix, limits, motor and PID.")
    add_robot(show)
    add_json(show)
    show.set_defaults(func=cmd_robot_show)

    tune = sub.add_parser("tune", help="controller tuning",
                          description="Controller tuning.")
    tune_sub = tune.add_subparsers(dest="tune_command", required=True, metavar="COMMAND",
                                   parser_class=parser_class)
    pid = tune_sub.add_parser("pid", help="Ziegler-Nichols and the paper's 52,111-run grid",
                              description="The paper's PID tuning redone: Ziegler-Nichols on "
                                          "the ideal wheel in the air, then the 52,111-run "
                                          "grid search.")
    add_robot(pid)
    pid.add_argument("--preset", choices=("ideal", "realistic"), default="realistic",
                     help="wheel rig of the grid (default: realistic, like the paper's bench)")
    pid.add_argument("--seed", type=seed, default=0, help="measurement-noise seed (default 0)")
    pid.add_argument("--plot", metavar="FILE.png", type=plot_path,
                     help="plot the Figure 7 step responses")
    add_progress(pid)
    add_json(pid)
    pid.set_defaults(func=cmd_tune_pid)

    plan = sub.add_parser("plan", help="plan a trajectory in-process (a PlanRequest)",
                          description="Plan a trajectory in this process. REQUEST is a "
                                      "PlanRequest (docs/protocol.md).")
    plan.add_argument("request", metavar="REQUEST",
                      help="a PlanRequest: a JSON file, - for stdin, or inline JSON")
    add_robot(plan)
    plan.add_argument("--solver", choices=["auto", "fatrop", "ipopt"], default="auto",
                      help="the NLP solver: auto (Fatrop where it is faster, IPOPT otherwise "
                           "and as its fallback; default), fatrop, ipopt (docs/planner.md)")
    plan.add_argument("--plot", metavar="FILE.png", type=plot_path,
                      help="plot the path, wheel speeds and torques")
    add_json(plan, "print the PlanReply JSON (an error: the protocol's error object)")
    plan.set_defaults(func=cmd_plan)

    exp = sub.add_parser("experiments", help="the paper's experiments in simulation",
                         description="The paper's experiments in simulation.")
    exp_sub = exp.add_subparsers(dest="experiments_command", required=True, metavar="COMMAND",
                                 parser_class=parser_class)
    paper = exp_sub.add_parser("paper", help="13 lines and two circles, open and closed loop",
                               description="The paper's 13 lines and two circles, open loop "
                                           "(as the paper ran them) and closed loop (the "
                                           "MPC), on seeds of the realistic plant.")
    add_robot(paper)
    paper.add_argument("--out", metavar="DIR", default="experiments",
                       help="directory for the figures and the table (default ./experiments, "
                            "created)")
    paper.add_argument("--seeds", type=positive_int, default=3,
                       help="plant seeds per scenario (default 3)")
    paper.add_argument("--preset", choices=("realistic", "paper", "ideal"), default="realistic",
                       help="the plants: realistic (default), paper (with the manufacturing "
                            "tolerances of a robot like the paper's: its open-loop drift), "
                            "ideal")
    add_progress(paper)
    add_json(paper)
    paper.set_defaults(func=cmd_experiments_paper)
