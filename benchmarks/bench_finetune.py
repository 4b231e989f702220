"""On-car fine-tuning under a shift in which the router's choice changes the driving.

    .venv/bin/python benchmarks/bench_finetune.py [--shift dense] [--seeds 3] [--minutes 5]
        [--eval-episodes 10] [--split evaluation|validation] [--rewards onboard]
        [--energy-cap step|period] [--guard-margin 0] [--json]

Starts `offboard serve` and `sim serve` (lockstep) and writes a twin profile for the shift:

- ``dense`` (default): 100 pedestrians per episode, more than the warm start saw (it was trained
  at High and Crowd, 30 and 70), with the cloud answering well inside its deadline (10 ms of
  emulated latency against the car's 30 ms), so a cloud decision changes what the car does;
- ``slow-cloud``: 929bccb's condition, High with the cloud at 80 ms against 30 ms: every reply
  misses and the car drives its local action whatever the router decides (the only gain there
  is fewer requests), kept for comparison;
- ``overexposed``, ``dusk``: High under a fixed look no model was trained on (``sim serve
  --appearance``), the cloud as in ``dense``: the heads, and the router's reading of the
  embedding, are what shifts.

On the held-out episodes finetune evaluates (``onboard.learn.finetune.HELD_OUT_SEEDS[split]``
+ i, the same routes and crowd), it drives local-only and cloud-only once (`onboard drive --router
local|cloud`: the same plan, so the four ENS figures are paired), then per seed runs `onboard
finetune --seed S` (ens_before: the warm start; ens_after: the fine-tuned router). Each run's
lateness and overrun causes are read from finetune's JSON where it reports them (else null).
With ``--json`` prints ``{"shift", "mean_gain", "runs": [{"seed", "ens_before", "ens_after",
"ens_local_only", "ens_cloud_only", "gain", "lateness_ms": {"p99", "max"},
"overruns_by_cause"}]}`` plus the baselines' NS and SR and the gains' spread; each run also
carries its held-out episodes paired (``held_out``: before and after per episode) and the
paired ENS difference with its 95 % bootstrap interval (``ens_diff_ci95``); progress goes to
stderr.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


@dataclass(frozen=True)
class Shift:
    density: str  # the twin's density (its default crowd)
    pedestrians: int | None  # an explicit count for every episode, or the density's
    latency: str  # the cloud's emulated latency
    deadline_ms: float
    about: str
    appearance: str | None = None  # a fixed look the warm start never saw (sim.config)


SHIFTS = {
    "dense": Shift("crowd", 100, "const:0.01", 30.0,
                   "100 pedestrians (the warm start saw 30 and 70); cloud 10 ms of a 30 ms deadline"),
    "slow-cloud": Shift("high", None, "const:0.08", 30.0,
                        "High; cloud 80 ms against a 30 ms deadline (every reply misses)"),
    "overexposed": Shift("high", None, "const:0.01", 30.0,
                         "High under the overexposed look (camera gain 1.6), which no model saw; "
                         "cloud 10 ms of a 30 ms deadline", "overexposed"),
    "dusk": Shift("high", None, "const:0.01", 30.0,
                  "High at dusk (low orange light), which no model saw; cloud 10 ms of a 30 ms "
                  "deadline", "dusk"),
}


def log(msg: str) -> None:
    print(f"[bench_finetune] {msg}", file=sys.stderr, flush=True)


def run_json(cmd: list[str], what: str) -> dict:
    """The last stdout line of a command that prints JSON; its stderr tail if it fails."""
    r = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
    if r.returncode != 0:
        raise SystemExit(f"{what} failed:\n{r.stderr[-3000:]}")
    return json.loads(r.stdout.strip().splitlines()[-1])


def crowd_args(shift: Shift) -> list[str]:
    return [] if shift.pedestrians is None else ["--pedestrians", str(shift.pedestrians)]


def baseline(profile: Path, router: str, shift: Shift, args, out: Path) -> dict:
    """ENS, NS and SR of a fixed router on the held-out plan, each the mean over episodes (as
    finetune's ``evaluate`` averages per-episode ENS)."""
    from onboard.learn.finetune import HELD_OUT_SEEDS

    doc = run_json([sys.executable, "-m", "onboard", "drive", "--profile", str(profile),
                    "--router", router, "--episodes", str(args.eval_episodes), "--seed",
                    str(HELD_OUT_SEEDS[args.split]), *crowd_args(shift), "--out", str(out), "--json"],
                   f"drive --router {router}")
    eps = doc["episodes"]
    return {k: round(statistics.fmean(e[k] for e in eps), 4) for k in ("ENS", "NS", "SR")} | {
        "episodes": len(eps)}


def earlier_baselines(path: Path, args) -> dict:
    """local-only and cloud-only from an earlier run's JSON, if it drove the same plan."""
    from onboard.learn.finetune import SPLIT

    try:
        doc = json.loads(path.read_text().strip().splitlines()[-1])
        plan = (doc["shift"], doc["eval_episodes"], doc.get("split", SPLIT))  # older: no split
        base = {"local": doc["local_only"], "cloud": doc["cloud_only"]}
    except (OSError, ValueError, KeyError, IndexError) as e:
        raise SystemExit(f"--baselines {path}: not a bench_finetune --json result ({e})") \
            from None
    if plan != (args.shift, args.eval_episodes, args.split):
        raise SystemExit(f"--baselines {path}: shift {plan[0]} with {plan[1]} {plan[2]} "
                         f"episodes, not {args.shift} with {args.eval_episodes} {args.split}")
    log(f"local-only and cloud-only from {path}")
    return base


def paired_gain(rows: list[dict]) -> dict:
    """The fine-tune against its warm start on the held-out episodes, paired by episode: the
    ENS difference and ratio with 95 % bootstrap intervals (sim/stats.py), and every episode."""
    from sim.stats import paired_bootstrap

    if len(rows) < 2:
        return {"held_out": rows}
    c = paired_bootstrap([r["after"]["ENS"] for r in rows], [r["before"]["ENS"] for r in rows])
    return {"ens_diff": round(c.diff, 4), "ens_diff_ci95": [round(v, 4) for v in c.diff_ci95],
            "ens_ratio_ci95": ([None if v is None else round(v, 4) for v in c.ratio_ci95]
                               if c.ratio_ci95 else None),
            "held_out": rows}


def finetune_run(profile: Path, seed: int, reward: str, args, shift: Shift, out: Path) -> dict:
    doc = run_json([sys.executable, "-m", "onboard", "finetune", "--profile", str(profile),
                    "--minutes", str(args.minutes), "--reward", reward, "--seed", str(seed),
                    "--eval-episodes", str(args.eval_episodes), "--split", args.split,
                    *crowd_args(shift), "--energy-cap", args.energy_cap,
                    "--guard-margin", str(args.guard_margin),
                    "--out", str(out), "--json"], f"finetune (seed {seed}, {reward})")
    before, after = doc["ens_before"], doc["ens_after"]
    lateness = doc.get("lateness_ms")
    return {"ens_before": before, "ens_after": after,
            "gain": round(after / before - 1.0, 4) if before else None,
            **paired_gain(doc.get("held_out") or []),
            **{k: doc.get(k) for k in ("ns_before", "ns_after", "sr_before", "sr_after")},
            "lateness_ms": ({"p99": lateness.get("p99"), "max": lateness.get("max")}
                            if isinstance(lateness, dict) else None),
            "overruns_by_cause": doc.get("overruns_by_cause"),
            "updates": doc.get("updates"), "swaps": doc.get("swaps"),
            "reverts": doc.get("reverts"), "steps": doc.get("steps")}


def main() -> None:
    from onboard.learn.finetune import ENERGY_CAP, HELD_OUT_SEEDS, SPLIT
    from onboard.learn.reward import ENERGY_CAPS
    from onboard.learn.swap_guard import MARGIN
    from sim.demo import Processes, start_cloud, start_twin, write_twin_profile

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--models", default="models/default")
    ap.add_argument("--shift", choices=list(SHIFTS), default="dense")
    ap.add_argument("--seeds", type=int, default=3, help="finetune runs, seeds 0..N-1")
    ap.add_argument("--minutes", type=float, default=5.0, help="fine-tuning per run")
    ap.add_argument("--eval-episodes", type=int, default=10, help="paired held-out episodes")
    ap.add_argument("--split", choices=list(HELD_OUT_SEEDS), default=SPLIT,
                    help="finetune's held-out plan: validation to choose settings, evaluation "
                         "for the final figures")
    ap.add_argument("--rewards", default="onboard",
                    help="comma-separated: onboard, privileged (each a run per seed)")
    ap.add_argument("--energy-cap", choices=list(ENERGY_CAPS), default=ENERGY_CAP,
                    help="finetune's --energy-cap: the reward's m_e (onboard/learn/reward.py)")
    ap.add_argument("--guard-margin", type=float, default=MARGIN,
                    help="finetune's --guard-margin: how much worse than the best kept router "
                         "a snapshot may be and still be kept (mean per-tick reward)")
    ap.add_argument("--baselines", default=None, metavar="JSON",
                    help="reuse local-only and cloud-only from an earlier run's --json output "
                         "(same shift and episodes; lockstep evaluation is deterministic)")
    ap.add_argument("--out", default=None)
    ap.add_argument("--json", action="store_true", help="print the result as one JSON line")
    args = ap.parse_args()
    shift = SHIFTS[args.shift]
    out = Path(args.out or tempfile.mkdtemp(prefix="bench-finetune-"))
    earlier = earlier_baselines(Path(args.baselines), args) if args.baselines else None
    procs = Processes()
    runs = []
    try:
        cloud = start_cloud(procs, args.models)
        bus, link = start_twin(procs, "mavlink", "eval", shift.density,
                               appearance=shift.appearance)
        profile = write_twin_profile(out / "twin.toml", "mavlink", bus, link, args.models, cloud,
                                     deadline_ms=shift.deadline_ms, latency=shift.latency)
        log(f"shift {args.shift}: {shift.about}; {args.eval_episodes} held-out episodes")
        base = earlier or {r: baseline(profile, r, shift, args, out / f"only-{r}")
                           for r in ("local", "cloud")}
        log(f"local-only {base['local']}, cloud-only {base['cloud']}")
        for seed in range(args.seeds):
            for reward in args.rewards.split(","):
                run = finetune_run(profile, seed, reward, args, shift, out / f"{reward}-{seed}")
                runs.append({"seed": seed, "reward": reward, **run,
                             "ens_local_only": base["local"]["ENS"],
                             "ens_cloud_only": base["cloud"]["ENS"]})
                log(json.dumps(runs[-1]))
    finally:
        procs.stop_all()
    main_runs = [r for r in runs if r["reward"] == "onboard"] or runs
    gains = [r["gain"] for r in main_runs if r["gain"] is not None]
    result = {"shift": args.shift, "about": shift.about, "energy_cap": args.energy_cap,
              "guard_margin": args.guard_margin,
              "mean_gain": round(statistics.fmean(gains), 4) if gains else None,
              "gain_sd": round(statistics.stdev(gains), 4) if len(gains) > 1 else None,
              "min_gain": min(gains) if gains else None, "runs": runs,
              "local_only": base["local"], "cloud_only": base["cloud"],
              "minutes": args.minutes, "eval_episodes": args.eval_episodes, "split": args.split,
              "out": str(out)}
    if args.json:
        print(json.dumps(result))
    else:
        print(f"shift {args.shift}: local-only ENS {base['local']['ENS']} (NS "
              f"{base['local']['NS']}), cloud-only {base['cloud']['ENS']} (NS "
              f"{base['cloud']['NS']}); mean gain {result['mean_gain']} over {len(gains)} runs")


if __name__ == "__main__":
    main()
