"""``python -m sim bench``: simulator speed per stage, with the expert driving."""

from __future__ import annotations

import argparse
import json
import time

import numpy as np


def bench(density: str | None, pedestrians: int | None, steps: int, seed: int,
          camera: tuple[int, int], routes: str = "eval") -> dict:
    from sim.config import TwinConfig, pedestrian_count
    from sim.expert import Expert
    from sim.routes import load_routes
    from sim.world import TwinWorld

    n = pedestrian_count(None if pedestrians is not None else density, pedestrians)
    world = TwinWorld(TwinConfig().with_resolution(*camera))
    expert = Expert()
    route_list = load_routes(routes)
    stages: dict[str, list[float]] = {"physics": [], "render": [], "lidar": [], "pedestrians": []}
    step_s: list[float] = []
    episode = 0
    obs = world.reset(seed, route_list[0], n)
    expert.reset(world)
    while len(step_s) < steps:
        t0 = time.perf_counter()
        result = world.step(expert.act(obs).command)
        step_s.append(time.perf_counter() - t0)
        for k in stages:
            stages[k].append(world.timings[k])
        obs = result.obs
        if result.done:
            episode += 1
            obs = world.reset(seed + episode, route_list[episode % len(route_list)], n)
            expert.reset(world)
    world.close()
    ms = {k: float(np.median(v) * 1e3) for k, v in stages.items()}
    return {"steps_per_s": round(len(step_s) / float(np.sum(step_s)), 2),
            "step_ms_p50": round(float(np.median(step_s)) * 1e3, 3),
            "render_ms_p50": round(ms["render"], 3), "lidar_ms_p50": round(ms["lidar"], 3),
            "physics_ms_p50": round(ms["physics"], 3),
            "pedestrians_ms_p50": round(ms["pedestrians"], 3), "pedestrians": n,
            "camera": f"{camera[0]}x{camera[1]}", "steps": len(step_s)}


def cmd_bench(args: argparse.Namespace) -> int:
    out = bench(args.density, args.pedestrians, args.steps, args.seed, args.camera, args.routes)
    if args.json:
        print(json.dumps(out))
    else:
        print(f"{out['pedestrians']} pedestrians, camera {out['camera']}: "
              f"{out['steps_per_s']:.1f} steps/s (world step p50 {out['step_ms_p50']:.2f} ms: "
              f"render {out['render_ms_p50']:.2f}, lidar {out['lidar_ms_p50']:.2f}, physics "
              f"{out['physics_ms_p50']:.2f}, pedestrians {out['pedestrians_ms_p50']:.2f} ms)")
    return 0


def register(sub) -> None:
    from onboard.argtypes import non_negative_int
    from sim.args import add_world_args

    p = sub.add_parser("bench", help="measure simulator steps/s and per-stage times")
    p.add_argument("--steps", type=non_negative_int, default=500)
    p.add_argument("--json", action="store_true")
    add_world_args(p)
    p.set_defaults(func=cmd_bench)
