"""``python -m offboard teleop-roundtrip --minutes M --json``: a car owner's walk, no hardware.

    sim serve (ArduPilot Rover on MAVLink, lockstep, the training routes, High)
      + onboard drive --teleop scripted --minutes M      (the twin's expert drives over the bus)
    -> offboard dataset --from-mcap run.mcap             (the car's converter, lag auto)
    -> offboard train-policies --init models/default     (the heads fine-tuned on the drive)
    -> offboard export, offboard verify-models
    -> the new bundle's local and cloud heads and models/default's, on the same episodes of the
       evaluation routes at High (``evaluate_models``: episode i drives route i mod R with seed i)

Every step is the command a user runs (a child process, its progress on stderr); the figures
are one JSON object on stdout: ``minutes`` (simulated minutes of driving: the twin runs in
lockstep, so they are twin time, not wall time), ``frames`` (the dataset's), ``ns_local``,
``ns_cloud``, ``ns_local_default``, ``ns_cloud_default``, ``wall_s``.

Training starts from models/default (``--init``) rather than from scratch: a car owner
fine-tunes the shipped heads on their own drives (docs/real-car.md), and 20 minutes of driving
(24,000 frames) is a fraction of the twin data the shipped heads learned from.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

PY = sys.executable
DRIVE_SEEDS = 1000  # drive i plays episodes from seed + 1000 i: no two drives share one


def say(text: str) -> None:
    print(f"teleop-roundtrip: {text}", file=sys.stderr, flush=True)


def run_step(name: str, args: list[str]) -> dict[str, Any]:
    """One command of the walk (``python -m ...``); its last stdout line is its JSON."""
    t0 = time.monotonic()
    say(f"{name}: {' '.join(args)}")
    out = subprocess.run([PY, "-m", *args], stdout=subprocess.PIPE, text=True)
    if out.returncode != 0:
        raise RuntimeError(f"{name} failed (exit {out.returncode}): python -m {' '.join(args)}")
    say(f"{name} done in {time.monotonic() - t0:.0f} s")
    lines = out.stdout.strip().splitlines()
    return json.loads(lines[-1]) if lines else {}


def drive(out: Path, minutes: float, models: str, density: str, seed: int, drives: int
          ) -> tuple[Path, float, list[Path]]:
    """``sim serve`` + ``drives`` runs of ``onboard drive --teleop scripted`` on the training
    routes, ``minutes`` in all (several drives: the dataset draws validation by drive)."""
    from sim.demo import Processes, start_twin, write_twin_profile

    procs = Processes()
    driven_s, files = 0.0, []
    try:
        say(f"sim serve: ArduPilot Rover on MAVLink, lockstep, train routes, {density}")
        bus, link = start_twin(procs, "mavlink", "train", density)
        profile = write_twin_profile(out / "twin.toml", "mavlink", bus, link, models,
                                     "127.0.0.1:1")  # no cloud: a person drives
        for i in range(drives):
            run_dir = out / f"drive{i}"
            summary = run_step(f"drive {i + 1}/{drives}", [
                "onboard", "drive", "--profile", str(profile), "--teleop", "scripted",
                "--minutes", f"{minutes / drives:g}", "--seed", str(seed + DRIVE_SEEDS * i),
                "--out", str(run_dir), "--json"])
            driven_s += summary["teleop"]["driven_s"]
            files.append(run_dir / "run.mcap")
    finally:
        procs.stop_all()
    return profile, driven_s, files


def evaluate(bundle: str | Path, out: Path, episodes: int, workers: int) -> dict[str, float]:
    """NS of the bundle's local and cloud heads on the evaluation routes at High."""
    from offboard.evaluate import evaluate_models

    name = Path(bundle).name
    ev = evaluate_models(bundle, episodes=episodes, densities=("high",),
                         policies=("local", "cloud"), routes="eval", workers=workers,
                         record=False, chart="", report_path=out / f"evaluate_{name}.json",
                         cache=out / f"evaluate_{name}.episodes.jsonl")
    return {p: ev["summary"][f"{p}@high"]["NS"] for p in ("local", "cloud")}


def roundtrip(args: argparse.Namespace) -> dict[str, Any]:
    t0 = time.monotonic()
    out = Path(args.out or Path("runs") / f"teleop-roundtrip-{time.strftime('%Y%m%d-%H%M%S')}")
    out.mkdir(parents=True, exist_ok=True)
    profile, driven_s, files = drive(out, args.minutes, args.models, args.density, args.seed,
                                     args.drives)
    data, bundle = out / "data", out / "models"
    report = run_step("dataset", ["offboard", "dataset", "--from-mcap", *map(str, files),
                                  "--profile", str(profile), "--out", str(data), "--lag-ms",
                                  "auto", "--val-frac", f"{1 / args.drives if args.drives > 1 else 0:g}",
                                  "--json"])
    run_step("train-policies", [
        "offboard", "train-policies", "--data", str(data), "--init", args.models,
        "--out", str(bundle), "--epochs-cloud", str(args.epochs_cloud), "--epochs-local",
        str(args.epochs_local), "--epochs-cloud-raw", "0", "--augment", "flip=0.5",
        "--no-progress", "--json"])
    run_step("export", ["offboard", "export", "--checkpoints", str(bundle), "--out",
                        str(bundle), "--json"])
    run_step("verify-models", ["offboard", "verify-models", str(bundle), "--json"])
    say(f"evaluate: {bundle} and {args.models}, {args.episodes} episodes each, eval routes, "
        "High")
    new, default = (evaluate(b, out, args.episodes, args.workers) for b in (bundle,
                                                                             args.models))
    result = {"minutes": round(driven_s / 60.0, 2),
              "frames": report.get("frames"), "ns_local": round(new["local"], 2),
              "ns_cloud": round(new["cloud"], 2),
              "ns_local_default": round(default["local"], 2),
              "ns_cloud_default": round(default["cloud"], 2),
              "wall_s": round(time.monotonic() - t0, 1)}
    (out / "roundtrip.json").write_text(json.dumps(result, indent=1) + "\n")
    return result


def main(args: argparse.Namespace) -> int:
    result = roundtrip(args)
    if args.json:
        print(json.dumps(result))
    else:
        print("\n".join(f"{k}: {v}" for k, v in result.items()))
    return 0


def register(sub) -> None:
    p = sub.add_parser(
        "teleop-roundtrip", help="teleop drive in the twin -> dataset -> train -> export -> "
                                 "verify -> evaluate against models/default",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--minutes", type=float, default=20.0,
                   help="simulated minutes of scripted driving (default 20)")
    p.add_argument("--models", default="models/default",
                   help="the bundle the loop runs, training starts from and NS is compared with")
    p.add_argument("--density", default="high", help="pedestrians while driving (default high)")
    p.add_argument("--seed", type=int, default=0, help="seed of the first driven episode")
    p.add_argument("--drives", type=int, default=5,
                   help="recordings the minutes are split into; one is validation (default 5)")
    p.add_argument("--epochs-cloud", type=int, default=2, help="cloud-head epochs (default 2)")
    p.add_argument("--epochs-local", type=int, default=4, help="local-head epochs (default 4)")
    p.add_argument("--episodes", type=int, default=10,
                   help="evaluation episodes per head and bundle (default 10)")
    p.add_argument("--workers", type=int, default=1, help="evaluation processes")
    p.add_argument("--out", default=None, help="run folder (default runs/teleop-roundtrip-*)")
    p.add_argument("--json", action="store_true", help="print the figures as one JSON line")
    p.set_defaults(func=main)
