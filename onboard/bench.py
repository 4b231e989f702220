"""``python -m onboard bench``: the agent's loop in real time against the real-time twin.

The hardware-in-the-loop setup, on loopback: ``sim serve --realtime --link`` (the twin paced on
the wall clock, an ArduPilot Rover on MAVLink), ``offboard serve`` (the cloud head), and this
process running the car's ``ControlLoop`` at the control rate. Prints per-stage p50/p99 (read,
preprocess, local, router, cloud round trip, safety, bridge, whole tick) and the loop period's
jitter.
"""

from __future__ import annotations

import argparse
import json
import signal
import subprocess
import sys


def run_bench(args: argparse.Namespace) -> dict:
    from firmware_bridge.config import BridgeConfig
    from firmware_bridge.connect import open_vehicle
    from onboard.car import ControlLoop, Staleness, TwinRealtimePorts, run_loop
    from onboard.demo import free_port, wait_for_line
    from onboard.drive import build_agent
    from onboard.twin_link import TwinLinkClient

    py = sys.executable
    port = free_port()
    procs = []
    try:
        server = subprocess.Popen([py, "-m", "offboard", "serve", "--models", args.models,
                                   "--host", "127.0.0.1", "--port", str(port)],
                                  stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        procs.append(server)
        wait_for_line(server, '"serving"')
        twin = subprocess.Popen([py, "-m", "sim", "serve", "--realtime", "--vehicle", "mavlink",
                                 "--address", "127.0.0.1:0", "--link", "127.0.0.1:0",
                                 "--density", args.density],
                                stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        procs.append(twin)
        bus = wait_for_line(twin, "connect with ").rsplit("connect with ", 1)[1].strip()
        link = wait_for_line(twin, "twin-link: ").split()[1]
        agent = build_agent(args.models, args.router, f"127.0.0.1:{port}", supervisor=True,
                            deadline_s=args.deadline_ms / 1000, period=args.period)
        vehicle = open_vehicle(config=BridgeConfig().with_url("mavlink", bus))
        vehicle.connect()
        vehicle.arm()
        ports = TwinRealtimePorts(TwinLinkClient(link))
        loop = ControlLoop(agent, ports, vehicle, Staleness(0.25, 0.5, 0.25))
        run_loop(loop, args.rate, seconds=1.0)  # warm up: connections, caches
        loop.profiler = type(loop.profiler)()
        sched = run_loop(loop, args.rate, seconds=args.seconds)
        vehicle.close()
        ports.close()
    finally:
        for p in procs:
            p.send_signal(signal.SIGTERM)
        for p in procs:
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
    stages = loop.profiler.summary()
    local_router = [stages[s]["p50_ms"] for s in ("preprocess", "local", "router") if s in stages]
    return {"stages": stages, "local_plus_router_p50_ms": round(sum(local_router), 4),
            "jitter_ms": {k: round(v, 3) for k, v in sched.jitter_ms().items()},
            "overruns": sched.stats.overruns, "ticks": sched.stats.ticks,
            "rate_hz": args.rate, "router": args.router, "counts": loop.counts}


def cmd_bench(args: argparse.Namespace) -> int:
    out = run_bench(args)
    if args.json:
        print(json.dumps(out))
        return 0
    print(f"{out['ticks']} ticks at {args.rate:g} Hz, router {args.router}: period jitter p50 "
          f"{out['jitter_ms']['p50']:.2f} ms, p99 {out['jitter_ms']['p99']:.2f} ms, "
          f"{out['overruns']} overruns")
    for stage, s in out["stages"].items():
        print(f"  {stage:<11} p50 {s['p50_ms']:8.3f} ms   p99 {s['p99_ms']:8.3f} ms")
    return 0


def register(sub) -> None:
    p = sub.add_parser("bench", help="per-stage timings and loop jitter against the real-time "
                                     "twin and a local cloud server")
    p.add_argument("--models", default="models/default")
    p.add_argument("--router", default="periodic",
                   choices=["local", "cloud", "periodic", "lidar"])
    p.add_argument("--period", type=int, default=2, help="periodic router: cloud every N ticks")
    p.add_argument("--deadline-ms", type=float, default=30.0)
    p.add_argument("--rate", type=float, default=20.0)
    p.add_argument("--seconds", type=float, default=20.0)
    p.add_argument("--density", default="high", choices=["low", "medium", "high", "crowd"])
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_bench)
