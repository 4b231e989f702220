"""The agent's own cost per tick at 96x96 (issue 6: local head + router p50 <= 1 ms).

    .venv/bin/python benchmarks/bench_agent_tick.py [--models models/default] [--ticks 2000]

Runs ``onboard.loop.agent.Agent.tick`` on twin frames (one episode's observations, recorded first) with
the LiDAR-proximity router and the supervisor; the cloud head runs in-process (its time is the
separate ``cloud`` stage), and prints p50/p99 per stage in ms as JSON.
"""

from __future__ import annotations

import argparse
import json

import numpy as np


def record_frames(n: int = 200) -> list:
    """One episode's first ``n`` observations at High, gently weaving at 1 m/s."""
    from onboard.types import Command
    from sim.routes import load_routes
    from sim.world import TwinWorld

    world = TwinWorld()
    obs = world.reset(0, load_routes("eval")[0], 30)
    frames = []
    for k in range(n):
        frames.append(obs)
        obs = world.step(Command(0.05 * np.sin(k / 10), 1.0)).obs
    world.close()
    return frames


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--models", default="models/default")
    ap.add_argument("--ticks", type=int, default=2000)
    args = ap.parse_args()

    from onboard.bundle import load_bundle
    from onboard.cloud.link import EmulatedCloud
    from onboard.inference import OnnxModel
    from onboard.loop.agent import Agent
    from onboard.loop.routers import make_router
    from onboard.loop.safety import SafetySupervisor
    from onboard.loop.schedule import Profiler

    frames = record_frames()
    bundle = load_bundle(args.models)
    cloud = EmulatedCloud(OnnxModel.load(bundle.model("cloud_head")))
    agent = Agent(bundle, make_router("lidar", lidar_threshold_m=2.0), cloud, SafetySupervisor())
    prof = Profiler()
    for k in range(args.ticks):
        o = frames[k % len(frames)]
        out = agent.tick(o.t, o.image.rgb, o.goal, o.scan, o.odom.speed_mps)
        prof.add_all(out.timings)
        prof.add("local_plus_router", out.timings["local"] + out.timings["router"])
        prof.add("preprocess_local_router", out.timings["preprocess"] + out.timings["local"]
                 + out.timings["router"])
    print(json.dumps(prof.summary()))


if __name__ == "__main__":
    main()
