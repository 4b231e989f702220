"""Router-training throughput: RouterEnv steps per second with E twins in parallel processes.

    .venv/bin/python benchmarks/bench_router_env.py [--envs 2] [--steps 2000] [--density high]

Each step is the car's full control tick (local head, router, the cloud head in process every
cloud step, the supervisor) plus a twin step with rendering. Actions are random (cloud 30 %).
Prints one JSON line: env steps/s summed over the envs (the issue's target: >= 200 with 2 envs on
this machine's 2 cores), and the single-process figure for comparison. Startup is not timed.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np


def rate(envs: int, steps: int, density: str, models: str) -> float:
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

    from sim.router_env import RouterEnv, RouterEnvConfig

    cfg = RouterEnvConfig(models=models, densities=(density,))

    def factory(rank: int):
        return lambda: RouterEnv(cfg, seed=rank)

    fns = [factory(i) for i in range(envs)]
    venv = SubprocVecEnv(fns, start_method="forkserver") if envs > 1 else DummyVecEnv(fns)
    rng = np.random.default_rng(0)
    venv.reset()
    for _ in range(20):  # warm up sessions and caches
        venv.step(rng.random(envs) < 0.3)
    n = max(steps // envs, 1)
    t0 = time.perf_counter()
    for _ in range(n):
        venv.step((rng.random(envs) < 0.3).astype(np.int64))
    dt = time.perf_counter() - t0
    venv.close()
    return n * envs / dt


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--envs", type=int, default=2)
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--density", default="high")
    ap.add_argument("--models", default="models/default")
    args = ap.parse_args()
    one = rate(1, args.steps // 2, args.density, args.models)
    many = rate(args.envs, args.steps, args.density, args.models)
    print(json.dumps({"density": args.density, "envs": args.envs,
                      "steps_per_s": round(many, 1), "single_env_steps_per_s": round(one, 1),
                      "target": 200}))


if __name__ == "__main__":
    main()
