"""``python -m sim hil-bench``: the car's loop in real time against the real-time twin.

The hardware-in-the-loop setup, on loopback: ``sim serve --realtime --link`` (the twin paced on
the wall clock, an ArduPilot Rover on MAVLink), ``offboard serve`` (the cloud head), and the
car's own ``onboard drive --profile`` (a real-time twin profile written into the run folder) as
a process, at the control rate. Prints per-stage p50/p99 (read, preprocess, local, router, cloud
round trip, safety, bridge, whole tick) and the loop period's jitter, all on the wall clock.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

from onboard.loop.routers import ROUTERS
from sim.conditions import SIM_RUN_DEADLINE_MS
from sim.demo import Processes, start_cloud, start_twin, write_twin_profile


def run_bench(args: argparse.Namespace) -> dict:
    procs = Processes()
    out = Path(args.out or tempfile.mkdtemp(prefix="hil-bench-"))
    try:
        cloud = start_cloud(procs, args.models)
        bus, link = start_twin(procs, "mavlink", "eval", args.density, realtime=True)
        profile = write_twin_profile(out / "twin-realtime.toml", "mavlink", bus, link,
                                     args.models, cloud, lockstep=False)
        agent = procs.start([sys.executable, "-m", "onboard", "drive", "--profile", str(profile),
                             "--router", args.router, "--period", str(args.period),
                             "--deadline-ms", str(args.deadline_ms), "--seconds",
                             str(args.seconds), "--warmup", str(args.warmup), "--out",
                             str(out / time.strftime("%Y%m%d-%H%M%S")), "--json"],
                            capture=False)
        stdout, _ = agent.communicate()
        procs.forget(agent)
        if agent.returncode != 0:
            raise RuntimeError(f"the agent failed (exit {agent.returncode})")
    finally:
        procs.stop_all()
    result = json.loads(stdout.strip().splitlines()[-1])
    loop, stages = result["loop"], result["loop"]["stages"]
    local_router = [stages[s]["p50_ms"] for s in ("preprocess", "local", "router") if s in stages]
    return {"stages": stages, "local_plus_router_p50_ms": round(sum(local_router), 4),
            "jitter_ms": loop["jitter_ms"], "overruns": loop["overruns"],
            "ticks": loop["ticks"]["ticks"], "rate_hz": loop["rate_hz"], "router": args.router,
            "counts": loop["ticks"], "timing": "wall clock"}


def cmd_bench(args: argparse.Namespace) -> int:
    out = run_bench(args)
    if args.json:
        print(json.dumps(out))
        return 0
    print(f"{out['ticks']} ticks at {out['rate_hz']:g} Hz, router {args.router}: period jitter "
          f"p50 {out['jitter_ms']['p50']:.2f} ms, p99 {out['jitter_ms']['p99']:.2f} ms, "
          f"{out['overruns']} overruns (wall clock)")
    for stage, s in out["stages"].items():
        print(f"  {stage:<11} p50 {s['p50_ms']:8.3f} ms   p99 {s['p99_ms']:8.3f} ms")
    return 0


def register(sub) -> None:
    from sim.config import DENSITIES

    p = sub.add_parser("hil-bench", help="per-stage timings and loop jitter of the car's loop "
                                         "against the real-time twin and a local cloud server")
    p.add_argument("--models", default="models/default")
    p.add_argument("--router", default="periodic",
                   choices=ROUTERS)
    p.add_argument("--period", type=int, default=2, help="periodic router: cloud every N ticks")
    p.add_argument("--deadline-ms", type=float, default=SIM_RUN_DEADLINE_MS)
    p.add_argument("--seconds", type=float, default=20.0, help="measured seconds")
    p.add_argument("--warmup", type=float, default=1.0,
                   help="seconds run first and not measured (connections, caches)")
    p.add_argument("--density", default="high", choices=list(DENSITIES))
    p.add_argument("--out", default=None, help="run folder (default: a temporary one)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_bench)
