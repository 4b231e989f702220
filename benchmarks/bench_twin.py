"""Twin speed per stage at each density, measured in one process and interleaved (round 1: Low,
High, Crowd; round 2: ...), so that load from other work on the machine hits every density alike.

    .venv/bin/python benchmarks/bench_twin.py [--steps 400] [--rounds 5] [--table]

The expert drives (seed 0, the evaluation routes, a new episode whenever one ends); only
``TwinWorld.step`` is timed, split into the world's own stages (``world.timings``): physics
(actuators + substeps + reading the car back), pedestrians (crowd motion + syncing the bodies),
render (TinyRenderer), lidar (ray casts + noise) and the rest (odometry, progress, collisions,
observation). Per density it prints one JSON line with the best round's p50s (the least disturbed
round, by whole-step p50) and the spread of the whole-step p50 over all rounds, then a summary line
(Crowd/Low ratio, steps/s at High). ``--table`` also prints a Markdown table for BENCHMARKS.md.
``--lidar-caster analytic`` measures the opt-in numpy LiDAR caster (sim/sensors.py), which does not
reproduce the ray casts' ranges exactly; the default is the twin's own.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

STAGES = ("physics", "pedestrians", "render", "lidar")
DENSITY_PEOPLE = {"low": 5, "medium": 15, "high": 30, "crowd": 70}


def run_round(density: str, steps: int, seed: int = 0, caster: str = "bullet"
              ) -> dict[str, np.ndarray]:
    """Seconds per world step and per stage for ``steps`` expert-driven steps at ``density``."""
    from sim.expert import Expert
    from sim.routes import load_routes
    from sim.world import TwinWorld

    n = DENSITY_PEOPLE[density]
    world = TwinWorld()
    if caster != "bullet":
        world.lidar.caster = caster
    expert = Expert()
    routes = load_routes("eval")
    out: dict[str, list[float]] = {k: [] for k in ("step", *STAGES)}
    episode = 0
    obs = world.reset(seed, routes[0], n)
    expert.reset(world)
    while len(out["step"]) < steps:
        command = expert.act(obs).command
        t0 = time.perf_counter()
        result = world.step(command)
        out["step"].append(time.perf_counter() - t0)
        for k in STAGES:
            out[k].append(world.timings[k])
        obs = result.obs
        if result.done:
            episode += 1
            obs = world.reset(seed + episode, routes[episode % len(routes)], n)
            expert.reset(world)
    world.close()
    arrays = {k: np.asarray(v) for k, v in out.items()}
    arrays["rest"] = arrays["step"] - sum(arrays[k] for k in STAGES)
    return arrays


def summarize(rounds: list[dict[str, np.ndarray]]) -> dict:
    """Best round's p50 per stage (ms) and the spread of the step p50 over the rounds."""
    p50 = [float(np.median(r["step"])) * 1e3 for r in rounds]
    best = rounds[int(np.argmin(p50))]
    row = {f"{k}_ms_p50": round(float(np.median(best[k])) * 1e3, 3)
           for k in ("step", *STAGES, "rest")}
    row["step_ms_p90"] = round(float(np.percentile(best["step"], 90)) * 1e3, 3)
    row["steps_per_s"] = round(len(best["step"]) / float(np.sum(best["step"])), 1)
    row["step_ms_p50_rounds"] = [round(v, 3) for v in p50]
    row["step_ms_p50_spread"] = round(max(p50) - min(p50), 3)
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=400)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--densities", default="low,high,crowd")
    ap.add_argument("--table", action="store_true", help="also print a Markdown table")
    ap.add_argument("--lidar-caster", choices=("bullet", "analytic"), default="bullet")
    args = ap.parse_args()
    densities = [d.strip() for d in args.densities.split(",") if d.strip()]
    rounds: dict[str, list[dict[str, np.ndarray]]] = {d: [] for d in densities}
    for _ in range(args.rounds):
        for d in densities:
            rounds[d].append(run_round(d, args.steps, caster=args.lidar_caster))
    rows = {d: summarize(rounds[d]) for d in densities}
    for d, row in rows.items():
        print(json.dumps({"density": d, "pedestrians": DENSITY_PEOPLE[d], **row}))
    summary = {}
    if "low" in rows and "crowd" in rows:
        summary["crowd_over_low_step"] = round(rows["crowd"]["step_ms_p50"]
                                               / rows["low"]["step_ms_p50"], 3)
    if "high" in rows:
        summary["high_steps_per_s"] = rows["high"]["steps_per_s"]
    print(json.dumps(summary))
    if args.table:
        print("| density | world step p50 (rounds' spread) | render | LiDAR | physics "
              "| pedestrians | rest |")
        print("|---|---|---|---|---|---|---|")
        for d, r in rows.items():
            lo, hi = min(r["step_ms_p50_rounds"]), max(r["step_ms_p50_rounds"])
            print(f"| {d} | {r['step_ms_p50']:.2f} ms ({lo:.2f}-{hi:.2f}) | "
                  f"{r['render_ms_p50']:.2f} | {r['lidar_ms_p50']:.2f} | "
                  f"{r['physics_ms_p50']:.2f} | {r['pedestrians_ms_p50']:.2f} | "
                  f"{r['rest_ms_p50']:.2f} |")


if __name__ == "__main__":
    main()
