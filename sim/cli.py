"""``python -m sim`` / ``unilcd-twin``: run, bench, plot, routes (and serve, from sim.serve)."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence

from sim.config import DENSITIES, ConfigError, TwinConfig, pedestrian_count
from sim.routes import ROUTE_SETS, RouteError

POLICIES = ("expert", "local", "cloud", "cloud-raw", "agent")


class UsageError(Exception):
    """A user mistake the CLI reports in one line."""


def parse_resolution(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"resolution must look like 96x96, got {text!r}") from None
    return w, h


def non_negative_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if v < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {v}")
    return v


def add_world_args(p: argparse.ArgumentParser) -> None:
    """The scenario flags shared by run, bench, plot and serve."""
    p.add_argument("--density", choices=list(DENSITIES), default="high",
                   help="pedestrians along the route: low 5, medium 15, high 30, crowd 70")
    p.add_argument("--pedestrians", type=non_negative_int, default=None,
                   help="an explicit pedestrian count (overrides --density)")
    p.add_argument("--routes", default="eval",
                   help=f"route set ({', '.join(ROUTE_SETS)}) or a route JSON file")
    p.add_argument("--seed", type=int, default=0, help="seed of the first episode")
    p.add_argument("--camera", type=parse_resolution, default=(96, 96), metavar="WxH",
                   help="camera resolution, up to 480x480 (default 96x96)")
    p.add_argument("--max-speed", type=float, default=1.5, help="car max speed, m/s")


def world_config(args: argparse.Namespace) -> TwinConfig:
    from dataclasses import replace

    cfg = TwinConfig().with_resolution(*args.camera)
    return replace(cfg, car=replace(cfg.car, max_speed_mps=args.max_speed))


def make_policy(args: argparse.Namespace):
    if args.policy == "expert":
        from sim.expert import Expert

        return Expert()
    if not args.models:
        raise UsageError(f"--policy {args.policy} needs --models DIR (e.g. models/default)")
    from sim.agent_policy import AgentPolicy, make_bundle_policy

    if args.policy == "agent":
        return AgentPolicy(args.models, router=args.router, latency=args.latency,
                           mode=args.cloud_mode, deadline_s=args.deadline_ms / 1000,
                           supervisor=not args.no_supervisor, seed=args.seed,
                           period=args.period)
    return make_bundle_policy(args.policy, args.models, latency=args.latency, seed=args.seed,
                              mode=args.cloud_mode, deadline_s=args.deadline_ms / 1000)


def cmd_run(args: argparse.Namespace) -> int:
    from sim.routes import load_routes
    from sim.runner import report, run_many
    from sim.world import TwinWorld

    n_peds = pedestrian_count(None if args.pedestrians is not None else args.density,
                              args.pedestrians)
    routes = load_routes(args.routes)
    policy = make_policy(args)
    world = TwinWorld(world_config(args))
    try:
        records = run_many(world, policy, routes, args.episodes, args.seed, n_peds,
                           progress=not args.no_progress and sys.stderr.isatty(),
                           measure_time=args.measure_time)
    finally:
        world.close()
    out = report(records)
    out["config"] = {"policy": args.policy, "routes": str(args.routes), "pedestrians": n_peds,
                     "seed": args.seed, "episodes": args.episodes}
    if args.trajectories:
        from sim.plot import save_trajectories

        save_trajectories(args.trajectories, records, args.routes, n_peds)
    if args.json:
        print(json.dumps(out))
    else:
        print(format_table({f"{args.policy} ({n_peds} peds)": out["summary"]}))
        for e in out["episodes"]:
            print(f"  {e['route']:<20} seed {e['seed']:<4} {e['reason']:<9} RC {e['RC']:6.1f}"
                  f"  NS {e['NS']:6.1f}  {e['steps']} steps")
    return 0


COLUMNS = (("ENS", "{:7.2f}"), ("NS", "{:7.2f}"), ("SR", "{:7.2f}"), ("RC", "{:7.2f}"),
           ("infractions_per_m", "{:8.3f}"), ("energy_J_per_m", "{:7.2f}"), ("fps", "{:7.1f}"),
           ("cloud_fraction", "{:7.1%}"))
HEADERS = ("ENS", "NS", "SR", "RC", "infr/m", "J/m", "FPS", "cloud")


def format_table(rows: dict[str, dict]) -> str:
    """A paper-style table (PAPER.md, Table 2 columns), one row per method."""
    width = max(len(k) for k in rows) + 2
    head = "method".ljust(width) + " ".join(h.rjust(8 if h == "infr/m" else 7) for h in HEADERS)
    lines = [head, "-" * len(head)]
    for name, s in rows.items():
        lines.append(name.ljust(width) + " ".join(f.format(s[k]) for k, f in COLUMNS))
    return "\n".join(lines)


def cmd_routes(args: argparse.Namespace) -> int:
    from sim.routes import load_routes, regenerate

    if args.regenerate:
        for path in regenerate():
            print(f"wrote {path}")
    for which in ROUTE_SETS:
        for r in load_routes(which):
            print(f"{which:<6} {r.name:<22} {r.length:5.1f} m  {len(r.obstacles)} obstacles")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m sim", description=(
        "The PyBullet twin of the UniLCD RC car: run policies on routes with pedestrians, "
        "benchmark the simulator, plot episodes, serve the twin as a MAVLink/VESC vehicle."))
    sub = parser.add_subparsers(dest="command", required=True)

    run = sub.add_parser("run", help="drive episodes with a policy and print the paper's metrics")
    run.add_argument("--policy", choices=POLICIES, default="expert")
    run.add_argument("--models", default=None, help="model bundle folder for learned policies")
    run.add_argument("--latency", default="none",
                     help="emulated cloud latency in simulated time, e.g. gaussian:0.5,0.1 (the "
                          "paper's), pareto, trace:FILE; default none (the policies' own quality)")
    run.add_argument("--router", default="periodic",
                     choices=["local", "cloud", "periodic", "lidar", "onnx"],
                     help="the router of --policy agent")
    run.add_argument("--period", type=int, default=5, help="period of the periodic router")
    run.add_argument("--cloud-mode", choices=["blocking", "deadline"], default="blocking",
                     help="blocking: the paper's (hold the previous command until the reply); "
                          "deadline: wait at most --deadline-ms, else act locally")
    run.add_argument("--deadline-ms", type=float, default=30.0)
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
    run.set_defaults(func=cmd_run)

    from sim import bench, plot

    bench.register(sub)
    plot.register(sub)
    try:
        from sim import serve
    except ImportError:
        serve = None
    if serve is not None and hasattr(serve, "register"):
        serve.register(sub)

    routes = sub.add_parser("routes", help="list the route sets (or regenerate them)")
    routes.add_argument("--regenerate", action="store_true")
    routes.set_defaults(func=cmd_routes)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except (ConfigError, RouteError, UsageError, ValueError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
