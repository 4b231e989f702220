"""``python -m sim run``: drive episodes with a policy in simulated time, print the metrics.

The expert drives with privileged state; the bundle policies and ``--policy agent`` are the car's
own ``ControlLoop`` and ``Agent`` (sim/agent_policy.py) with the cloud head in-process and the
network emulated in simulated time, so the same seed prints the same JSON.
"""

from __future__ import annotations

import argparse
import json
import sys

from onboard.argtypes import non_negative_int
from onboard.loop.routers import ROUTERS
from sim.args import add_appearance_arg, add_world_args, pedestrians_of, world_config
from sim.conditions import SIM_RUN_DEADLINE_MS

POLICIES = ("expert", "local", "cloud", "cloud-raw", "agent")


def make_policy(args: argparse.Namespace):
    if args.policy == "expert":
        from sim.expert import Expert

        return Expert()
    if not args.models:
        raise ValueError(f"--policy {args.policy} needs --models DIR (e.g. models/default)")
    from sim.agent_policy import AgentPolicy, make_bundle_policy

    if args.policy == "agent":
        return AgentPolicy(args.models, router=args.router, latency=args.latency,
                           mode=args.cloud_mode, deadline_s=args.deadline_ms / 1000,
                           supervisor=not args.no_supervisor, seed=args.seed,
                           period=args.period, measure_time=args.measure_time)
    return make_bundle_policy(args.policy, args.models, latency=args.latency, seed=args.seed,
                              mode=args.cloud_mode, deadline_s=args.deadline_ms / 1000,
                              measure_time=args.measure_time)


def cmd_run(args: argparse.Namespace) -> int:
    from onboard.score.report import format_table
    from sim.routes import load_routes
    from sim.runner import report, run_many
    from sim.world import TwinWorld

    n_peds = pedestrians_of(args)
    routes = load_routes(args.routes)
    policy = make_policy(args)
    world = TwinWorld(world_config(args))  # ConfigError (a ValueError) names a bad --appearance
    try:
        records = run_many(world, policy, routes, args.episodes, args.seed, n_peds,
                           progress=not args.no_progress and sys.stderr.isatty(),
                           measure_time=args.measure_time)
    finally:
        world.close()
    out = report(records)
    timing = "wall clock" if args.measure_time else "modelled"
    out["summary"]["timing"] = timing
    out["config"] = {"policy": args.policy, "routes": str(args.routes), "pedestrians": n_peds,
                     "seed": args.seed, "episodes": args.episodes,
                     "appearance": args.appearance}
    if args.trajectories:
        from onboard.loop.episodes import write_trajectories

        write_trajectories(args.trajectories, records, args.routes, n_peds)
    if args.json:
        print(json.dumps(out))
    else:
        print(format_table({f"{args.policy} ({n_peds} peds)": out["summary"]}, timing))
        for e in out["episodes"]:
            print(f"  {e['route']:<20} seed {e['seed']:<4} {e['reason']:<9} RC {e['RC']:6.1f}"
                  f"  NS {e['NS']:6.1f}  {e['steps']} steps")
    return 0


def register(sub) -> None:
    run = sub.add_parser("run", help="drive episodes with a policy and print the paper's metrics")
    run.add_argument("--policy", choices=POLICIES, default="expert")
    run.add_argument("--models", default=None, help="model bundle folder for learned policies")
    run.add_argument("--latency", default="none",
                     help="emulated cloud latency in simulated time, e.g. gaussian:0.5,0.1 (the "
                          "paper's), pareto, trace:FILE; default none (the policies' own quality)")
    run.add_argument("--router", default="periodic",
                     choices=ROUTERS,
                     help="the router of --policy agent")
    run.add_argument("--period", type=int, default=5, help="period of the periodic router")
    run.add_argument("--cloud-mode", choices=["blocking", "deadline"], default="blocking",
                     help="blocking: the paper's (hold the previous command until the reply); "
                          "deadline: wait at most --deadline-ms, else act locally")
    run.add_argument("--deadline-ms", type=float, default=SIM_RUN_DEADLINE_MS)
    run.add_argument("--no-supervisor", action="store_true",
                     help="--policy agent without the LiDAR safety supervisor")
    run.add_argument("--episodes", type=non_negative_int, default=6)
    run.add_argument("--json", action="store_true", help="print one JSON document")
    run.add_argument("--trajectories", default=None, metavar="FILE",
                     help="also save trajectories (JSON) for `sim plot --run`")
    run.add_argument("--measure-time", action="store_true",
                     help="FPS from the wall clock instead of the modelled decision time "
                          "(not reproducible)")
    run.add_argument("--no-progress", action="store_true")
    add_world_args(run)
    add_appearance_arg(run)
    run.set_defaults(func=cmd_run)
