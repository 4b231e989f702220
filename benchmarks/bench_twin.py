"""Twin speed at each density, measured in one process, interleaved, so that the Crowd/Low
ratio is not skewed by other load on the machine.

    .venv/bin/python benchmarks/bench_twin.py [--steps 500] [--rounds 3]

Prints one JSON line per density (the best round, i.e. the least disturbed) and the ratio of a
Crowd step to a Low step. Targets (issue 2): >= 60 steps/s at High; Crowd <= 1.5x Low.
"""

from __future__ import annotations

import argparse
import json

from sim.bench import bench


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=500)
    ap.add_argument("--rounds", type=int, default=3)
    args = ap.parse_args()
    best: dict[str, dict] = {}
    for _ in range(args.rounds):
        for density in ("low", "high", "crowd"):
            r = bench(density, None, args.steps, 0, (96, 96))
            if density not in best or r["step_ms_p50"] < best[density]["step_ms_p50"]:
                best[density] = r
    for density, r in best.items():
        print(json.dumps({"density": density, **r}))
    ratio = best["crowd"]["step_ms_p50"] / best["low"]["step_ms_p50"]
    print(json.dumps({"crowd_over_low_step": round(ratio, 3),
                      "high_steps_per_s": best["high"]["steps_per_s"]}))


if __name__ == "__main__":
    main()
