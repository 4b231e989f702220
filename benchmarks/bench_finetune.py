"""On-car fine-tuning under a shifted condition, against the lockstep twin, wall clock.

    .venv/bin/python benchmarks/bench_finetune.py [--minutes 5] [--density high]
        [--latency const:0.08] [--deadline-ms 30] [--rewards onboard,privileged]

Starts `offboard serve` and `sim serve` (lockstep), writes a twin profile whose cloud is slower
than its deadline (every reply arrives after the car gave up on it: a router trained with a fast
cloud keeps paying for requests that cannot help), and runs `onboard finetune` once per reward
kind on the same held-out episodes. Prints one JSON line per run (ens_before, ens_after, the
relative gain, updates/s, loop jitter, lateness against the schedule and overruns by cause at
20 Hz while learning) and a summary line.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def main() -> None:
    from sim.conditions import SIM_RUN_DEADLINE_MS
    from sim.demo import Processes, start_cloud, start_twin, write_twin_profile

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--models", default="models/default")
    ap.add_argument("--minutes", type=float, default=5.0)
    ap.add_argument("--density", default="high")
    ap.add_argument("--latency", default="const:0.08")
    ap.add_argument("--deadline-ms", type=float, default=SIM_RUN_DEADLINE_MS)
    ap.add_argument("--eval-episodes", type=int, default=4)
    ap.add_argument("--rewards", default="onboard,privileged")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    out = Path(args.out or tempfile.mkdtemp(prefix="bench-finetune-"))
    procs = Processes()
    results = {}
    try:
        cloud = start_cloud(procs, args.models)
        bus, link = start_twin(procs, "mavlink", "eval", args.density)
        profile = write_twin_profile(out / "twin.toml", "mavlink", bus, link, args.models, cloud,
                                     deadline_ms=args.deadline_ms, latency=args.latency)
        for reward in args.rewards.split(","):
            r = subprocess.run(
                [sys.executable, "-m", "onboard", "finetune", "--profile", str(profile),
                 "--minutes", str(args.minutes), "--reward", reward,
                 "--eval-episodes", str(args.eval_episodes), "--out", str(out / reward),
                 "--json"], capture_output=True, text=True, cwd=ROOT)
            if r.returncode != 0:
                raise SystemExit(f"finetune ({reward}) failed:\n{r.stderr[-3000:]}")
            doc = json.loads(r.stdout.strip().splitlines()[-1])
            doc["gain_relative"] = round(doc["ens_after"] / doc["ens_before"] - 1.0, 4) \
                if doc["ens_before"] else None
            results[reward] = doc
            print(json.dumps({"reward": reward, **doc}), flush=True)
    finally:
        procs.stop_all()
    print(json.dumps({"latency": args.latency, "deadline_ms": args.deadline_ms,
                      "density": args.density, "minutes": args.minutes,
                      "gain_relative": {k: v["gain_relative"] for k, v in results.items()},
                      "jitter_p99_ms": {k: (v["jitter_ms"] or {}).get("p99")
                                        for k, v in results.items()},
                      "lateness_ms": {k: v.get("lateness_ms") for k, v in results.items()},
                      "overruns_by_cause": {k: v.get("overruns_by_cause")
                                            for k, v in results.items()}}))


if __name__ == "__main__":
    main()
