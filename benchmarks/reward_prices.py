"""What the paper's reward and ENS pay for a router's cloud ticks, moving and standing.

    .venv/bin/python benchmarks/reward_prices.py [--models models/default] [--density crowd]
        [--episodes 4] [--json]

Drives the bundle's router (at its decision margin) through ``RouterEnv`` on the first
``--episodes`` validation episodes (the router's own observation, simulated time) with the
"ens" reward, and recomputes the paper's product from the same tick's logged terms. It prints
the mean reward of cloud and local ticks while the car moves and while it stands (under
``STANDING_MPS``), under both rewards: docs/router.md reads how much of a local tick's reward a
cloud tick keeps under each. Progress goes to stderr.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

STANDING_MPS = 0.03


def drive(models: str, density: str, episodes: int) -> np.ndarray:
    """(cloud, standing, paper reward, ens reward) per tick."""
    import onnxruntime as ort

    from onboard.learn.reward import M_V, paper_product
    from onboard.loop.routers import decision_margin, read_sidecar
    from sim.eval_suite import split_plan
    from sim.router_env import RouterEnv, RouterEnvConfig
    from sim.routes import split_of

    side = read_sidecar(Path(models) / "router.onnx")
    margin, layout = decision_margin(side), side["observation"]
    env = RouterEnv(RouterEnvConfig(models=models, densities=(density,),
                                    routes=split_of("validation").routes,
                                    history=int(layout["history"]), stall=bool(layout["stall"]),
                                    network=bool(layout["network"]), reward="ens"), seed=0)
    sess = ort.InferenceSession(str(Path(models) / "router.onnx"))
    names = [r.name for r in env.routes]
    rows = []
    try:
        for i, (route, seed) in enumerate(split_plan("validation", episodes, [2])):
            obs, _ = env.reset(options={"route": names.index(route), "seed": seed})
            done, info = False, {}
            while not done:
                logits = sess.run(["logits"], {"features": obs[None]})[0][0]
                cloud = bool(logits[1] - logits[0] > margin)
                obs, r, term, trunc, info = env.step(int(cloud))
                t = info["reward_terms"]
                paper = paper_product(t["r_geo"], t["r_speed"], t["r_energy"], t["r_action"])
                rows.append((cloud, t["r_speed"] * M_V < STANDING_MPS,
                             paper - t["r_collision"], r))
                done = term or trunc
            print(f"[reward_prices] {i + 1}/{episodes} {route} {seed}: {info['reason']}, ENS "
                  f"{info['episode_metrics']['ENS']:.1f}", file=sys.stderr, flush=True)
    finally:
        env.close()
    return np.array(rows, dtype=float)


def prices(a: np.ndarray) -> dict:
    cloud, still = a[:, 0] > 0.5, a[:, 1] > 0.5
    out = {"ticks": len(a), "cloud_ticks": int(cloud.sum()),
           "cloud_ticks_standing": int((cloud & still).sum())}
    for name, col in (("paper", 2), ("ens", 3)):
        for state, m in (("moving", ~still), ("standing", still)):
            c, l_ = a[cloud & m, col], a[~cloud & m, col]
            out[f"{name}_{state}"] = {"cloud": round(float(c.mean()), 4) if len(c) else None,
                                      "local": round(float(l_.mean()), 4) if len(l_) else None}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--models", default="models/default")
    ap.add_argument("--density", default="crowd")
    ap.add_argument("--episodes", type=int, default=4, help="validation episodes (seed base 2)")
    ap.add_argument("--json", action="store_true", help="print the result as one JSON line")
    args = ap.parse_args()
    if args.episodes < 1:
        ap.error("--episodes must be >= 1")
    out = {"density": args.density, "episodes": args.episodes, "standing_mps": STANDING_MPS,
           **prices(drive(args.models, args.density, args.episodes))}
    print(json.dumps(out) if args.json else json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
