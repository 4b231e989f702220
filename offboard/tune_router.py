"""``python -m offboard tune-router``: pick a learned router's decision margin by ENS on the
validation split.

PPO's router is trained on the paper's per-step reward, while the paper judges it by ENS, an
episode-level product (ENS = P_E NS with P_E falling linearly in the cloud fraction): no per-step
reward matches it exactly, and the trained policy's argmax sends more frames than ENS pays for
(docs/router.md has the measurements). As the selective-query baseline picks its probability
threshold by ENS on training episodes, the learned router picks a margin m: cloud when
logit_cloud - logit_local > m (m = 0 is the policy's argmax). Candidates are evaluated with the
evaluation suite on the *validation* split (sim/routes.py: neither the routes trained on nor the
evaluation routes the tables report), the same episodes for every candidate, and the one with the
best mean ENS over the densities is written into the router's sidecar JSON and manifest entry as
``decision``. ``offboard tune-baselines`` tunes the baselines with the same plan (episodes, seed
base, densities: these defaults), so router and baselines get the same budget.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from onboard.loop.routers import read_sidecar

DEFAULT_MARGINS = (0.0, 1.0, 1.5, 2.0, 2.5, 3.0)
DEFAULT_EPISODES = 6  # validation episodes per density and candidate
DEFAULT_SEED = 2  # the validation split's first seed base
SPLIT = "validation"  # where every choice is made


def _sidecar(models: Path, method: str) -> Path:
    from onboard.loop.routers import LEARNED

    if method not in LEARNED:
        raise ValueError(f"unknown learned router {method!r}; choose from {', '.join(LEARNED)}")
    return (models / LEARNED[method]).with_suffix(".json")


def write_margin(models: Path, method: str, decision: dict) -> None:
    """``decision`` into the router's sidecar and, for the bundle's router, its manifest entry."""
    from onboard.bundle import rewrite_manifest

    side = _sidecar(models, method)
    meta = read_sidecar(side)
    meta["decision"] = decision
    tmp = side.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(meta, indent=1))
    tmp.replace(side)
    if method == "unilcd-history":  # the bundle's own router: the agent reads the manifest
        rewrite_manifest(models, model_meta={"router": {"decision": decision}})


def tune(models: str | Path, method: str, margins: list[float], densities: list[str],
         episodes: int, seed: int, workers: int, progress: bool = True) -> dict:
    """Evaluate each margin on the validation split; write and return the best."""
    from sim.conditions import condition
    from sim.config import DENSITIES
    from sim.eval_suite import Setting, evaluate, split_plan
    from sim.routes import split_of

    models = Path(models).resolve()
    if not margins:
        raise ValueError("--margins: give at least one margin")
    pairs = split_plan(SPLIT, episodes, [seed])
    routes = split_of(SPLIT).routes
    c = condition("none")
    # each candidate is written where the suite's workers read it; an interrupted search puts
    # back what the router had, so the bundle never keeps a half-searched margin
    before = read_sidecar(_sidecar(models, method)).get("decision") or \
        {"cloud_logit_margin": 0.0}
    scores: dict[float, dict[str, dict]] = {}
    try:
        for m in margins:
            write_margin(models, method, {"cloud_logit_margin": m})
            scores[m] = {}
            for d in densities:
                s = Setting(str(models), DENSITIES[d], routes, c.latency, c.mode, c.deadline_s)
                row = evaluate([method], s, pairs, workers, progress)[0]
                scores[m][d] = {k: round(row[k], 3) for k in ("ENS", "NS", "cloud_fraction")}
                print(f"tune-router: margin {m:g}, {d}: ENS {row['ENS']:.2f}, NS "
                      f"{row['NS']:.2f}, cloud {row['cloud_fraction']:.1%}", flush=True)
    except BaseException:
        write_margin(models, method, before)
        raise
    best = max(margins, key=lambda m: sum(scores[m][d]["ENS"] for d in densities))
    decision = {"cloud_logit_margin": best, "picked_by": f"mean ENS on the {SPLIT} split",
                "episodes_per_density": len(pairs), "seed": seed, "condition": "none",
                "candidates": {f"{m:g}": scores[m] for m in margins}}
    write_margin(models, method, decision)
    return decision


def register(sub) -> None:

    p = sub.add_parser("tune-router", help="pick a learned router's decision margin by ENS",
                       description=__doc__.split("\n\n")[0])
    p.add_argument("--models", default="models/default", help="bundle holding the router")
    p.add_argument("--method", default="unilcd-history",
                   help="which learned router (the eval suite's name; default the bundle's)")
    p.add_argument("--margins", default=list(DEFAULT_MARGINS),
                   type=lambda s: [float(v) for v in s.split(",") if v],
                   help="comma-separated cloud-logit margins to try (default %(default)s)")
    add_plan_args(p, "validation episodes per density (default %(default)s)")
    p.set_defaults(func=cmd_tune)


def add_plan_args(p: argparse.ArgumentParser, episodes_help: str) -> None:
    """The validation plan every tuning command shares: densities, episodes, seed base."""
    from sim.config import DENSITIES

    p.add_argument("--density", default=["high", "crowd"],
                   type=lambda s: [d for d in s.split(",") if d],
                   help=f"comma-separated densities ({', '.join(DENSITIES)})")
    p.add_argument("--episodes", type=int, default=DEFAULT_EPISODES, help=episodes_help)
    p.add_argument("--seed", type=int, default=DEFAULT_SEED,
                   help="the validation seed base (episode seeds 1000 s + i; default %(default)s)")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--json", action="store_true")


def check_plan(args: argparse.Namespace) -> None:
    from sim.config import DENSITIES

    bad = [d for d in args.density if d not in DENSITIES]
    if bad:
        raise ValueError(f"unknown density {', '.join(bad)}; choose from {', '.join(DENSITIES)}")
    if args.episodes < 1:
        raise ValueError("--episodes must be >= 1")


def cmd_tune(args: argparse.Namespace) -> int:
    check_plan(args)
    decision = tune(args.models, args.method, args.margins, args.density, args.episodes,
                    args.seed, args.workers, not args.no_progress)
    print(json.dumps(decision) if args.json else
          f"tune-router: margin {decision['cloud_logit_margin']:g} written to {args.models}")
    return 0
