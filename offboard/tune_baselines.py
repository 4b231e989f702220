"""``python -m offboard tune-baselines``: tune every baseline on the validation split, with the
budget the learned router's margin gets (``offboard tune-router``).

A baseline left at a guessed setting is a weak baseline: the router must beat each at its best.
Each family's candidates run through the evaluation suite on the validation split (never the
evaluation split the tables report), on the same episodes (seed base, episodes per density,
densities and condition: tune-router's defaults) as the router's margins, and the candidate with
the best mean ENS over the densities is kept:

- ``periodic``: the period N in 2..30 (``periodicN``), run by the tables as ``periodic-tuned``;
- ``lidar``: the distance threshold on a grid (``lidarXm``), run as ``lidar-tuned``;
- ``selective-query``: the classifier's probability threshold (``selective-query@T``) at both
  densities; the tables' ``selective-query`` runs at it (the manifest entry's ``threshold``).

Where the best candidate sits on an edge of its grid, the grid grows past that edge (a
threshold's next value halfway to its bound, a distance's one step on) and the new candidates
run, until the peak is inside the grid or ``--max-extensions`` rounds are spent; the record
says which (``peak_inside``). The picks and every candidate's figures go into the bundle's
manifest (``baselines``). ``random`` needs no tuning: the suite runs it at the router's own cloud
fraction on the same episodes; ``stall-probe`` and ``patient-probe`` are fixed rules.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass
from pathlib import Path

from offboard.tune_router import SPLIT, add_plan_args, check_plan

PERIODS = tuple(range(2, 31))
LIDAR_GRID_M = (0.5, 1.0, 1.5, 2.0, 2.5, 3.0, 4.0)
LIDAR_STEP_M = 0.5
LIDAR_BOUNDS_M = (0.25, 8.0)
SQ_GRID = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9)
SQ_BOUNDS = (0.0, 1.0)
MAX_EXTENSIONS = 6
FAMILIES = ("periodic", "lidar", "selective-query")


@dataclass(frozen=True)
class Family:
    """A tunable baseline: its grid, how its candidates are named, how its grid grows."""

    name: str
    grid: tuple[float, ...]
    extensible: bool  # periodic's range is the 2..30: reported, not grown

    def method(self, value: float) -> str:
        if self.name == "periodic":
            return f"periodic{int(value)}"
        if self.name == "lidar":
            return f"lidar{value:g}m"
        return f"selective-query@{value:g}"

    def beyond(self, grid: list[float], best: float) -> list[float]:
        """The values past the edge ``best`` sits on (empty: inside, or no room left)."""
        if not self.extensible or min(grid) < best < max(grid):
            return []
        out = []
        if self.name == "lidar":
            lo_b, hi_b = LIDAR_BOUNDS_M
            nxt = best - LIDAR_STEP_M if best == min(grid) else best + LIDAR_STEP_M
            if lo_b <= nxt <= hi_b:
                out.append(round(nxt, 4))
        else:
            lo_b, hi_b = SQ_BOUNDS
            bound = lo_b if best == min(grid) else hi_b
            nxt = round((best + bound) / 2, 4)
            if abs(nxt - best) >= 1e-3:
                out.append(nxt)
        return [v for v in out if v not in grid]


def family(name: str, grid: list[float] | None = None) -> Family:
    if name == "periodic":
        return Family(name, tuple(grid or PERIODS), extensible=False)
    if name == "lidar":
        return Family(name, tuple(grid or LIDAR_GRID_M), extensible=True)
    if name == "selective-query":
        return Family(name, tuple(grid or SQ_GRID), extensible=True)
    raise ValueError(f"unknown baseline {name!r}; choose from {', '.join(FAMILIES)}")


def score(models: Path, methods: list[str], densities: list[str], episodes: int, seed: int,
          workers: int, progress: bool) -> dict[str, dict[str, dict]]:
    """ENS, NS and cloud fraction of each candidate at each density on the validation split
    (condition none, tune-router's setting), the same episodes for all."""
    from sim import eval_suite
    from sim.conditions import condition
    from sim.config import DENSITIES
    from sim.routes import split_of

    c = condition("none")
    pairs = eval_suite.split_plan(SPLIT, episodes, [seed])
    out: dict[str, dict[str, dict]] = {m: {} for m in methods}
    for d in densities:
        s = eval_suite.Setting(str(models), DENSITIES[d], split_of(SPLIT).routes, c.latency,
                               c.mode, c.deadline_s)
        for r in eval_suite.evaluate(methods, s, pairs, workers, progress):
            out[r["method"]][d] = {k: round(r[k], 3) for k in ("ENS", "NS", "cloud_fraction")}
            print(f"tune-baselines: {r['method']}, {d}: ENS {r['ENS']:.2f}, NS {r['NS']:.2f}, "
                  f"cloud {r['cloud_fraction']:.1%}", flush=True)
    return out


def tune_family(models: Path, fam: Family, densities: list[str], episodes: int, seed: int,
                workers: int, max_extensions: int, progress: bool = True) -> dict:
    """Run the grid (grown past an edge peak), return the pick and every candidate's figures."""
    grid = list(fam.grid)
    scores: dict[float, dict[str, dict]] = {}
    todo, rounds = list(grid), 0
    while True:
        by_method = score(models, [fam.method(v) for v in todo], densities, episodes, seed,
                          workers, progress)
        scores.update({v: by_method[fam.method(v)] for v in todo})
        best = max(sorted(scores), key=lambda v: sum(scores[v][d]["ENS"] for d in densities))
        todo = fam.beyond(sorted(scores), best)
        if not todo or rounds >= max_extensions:
            break
        rounds += 1
    values = sorted(scores)
    return {"method": fam.method(best), "value": int(best) if fam.name == "periodic" else best,
            "picked_by": f"mean ENS over {', '.join(densities)} on the {SPLIT} split",
            "peak_inside": min(values) < best < max(values), "extensions": rounds,
            "plan": {"split": SPLIT, "seed": seed, "episodes_per_density": episodes,
                     "densities": densities, "condition": "none"},
            "candidates": {fam.method(v): scores[v] for v in values}}


def tune(models: str | Path, names: list[str], densities: list[str], episodes: int, seed: int,
         workers: int, grids: dict[str, list[float]] | None = None,
         max_extensions: int = MAX_EXTENSIONS, progress: bool = True) -> dict[str, dict]:
    """Tune each named family; write the picks into the bundle's manifest (``baselines``, and
    the selective-query entry's threshold); return them."""
    from onboard.bundle import load_bundle, rewrite_manifest

    models = Path(models).resolve()
    bundle = load_bundle(models)
    if "selective-query" in names and "selective_query" not in bundle.models:
        raise ValueError("the bundle has no selective_query model to tune "
                         "(`python -m offboard train-selective-query`, or leave it out with "
                         "--baselines periodic,lidar)")
    picks = {}
    for name in names:
        picks[name] = tune_family(models, family(name, (grids or {}).get(name)), densities,
                                  episodes, seed, workers, max_extensions, progress)
    key = {"periodic": "periodic", "lidar": "lidar", "selective-query": "selective_query"}
    section = {**load_bundle(models).manifest.get("baselines", {}),
               **{key[n]: p for n, p in picks.items()}}
    threshold = {"selective_query": {"threshold": picks["selective-query"]["value"]}} \
        if "selective-query" in picks else None  # where the suite's selective-query reads it
    rewrite_manifest(models, sections={"baselines": section}, model_meta=threshold)
    return picks


def _floats(text: str) -> list[float]:
    """Comma-separated values, or a range ``A-B`` of integers."""
    if "-" in text.strip("-") and "," not in text:
        a, b = (int(v) for v in text.split("-"))
        return [float(v) for v in range(a, b + 1)]
    return [float(v) for v in text.split(",") if v]


def register(sub) -> None:

    p = sub.add_parser("tune-baselines", help="tune every baseline on the validation split",
                       description=__doc__.split("\n\n")[0])
    p.add_argument("--models", default="models/default", help="bundle to tune and write into")
    p.add_argument("--baselines", default=list(FAMILIES),
                   type=lambda s: [b for b in s.split(",") if b],
                   help=f"comma-separated subset of {', '.join(FAMILIES)} (default all)")
    p.add_argument("--periods", type=_floats, default=None,
                   help="periods to try, e.g. 2-30 (default) or 2,5,10")
    p.add_argument("--lidar-grid", type=_floats, default=None,
                   help=f"LiDAR thresholds in m (default {','.join(map(str, LIDAR_GRID_M))})")
    p.add_argument("--sq-grid", type=_floats, default=None,
                   help=f"selective-query thresholds (default {','.join(map(str, SQ_GRID))})")
    p.add_argument("--max-extensions", type=int, default=MAX_EXTENSIONS,
                   help="rounds of growing a grid whose peak is on its edge (default "
                        "%(default)s)")
    add_plan_args(p, "validation episodes per density and candidate (default %(default)s, "
                     "tune-router's)")
    p.set_defaults(func=cmd_tune)


def cmd_tune(args: argparse.Namespace) -> int:
    check_plan(args)
    for b in args.baselines:
        family(b)
    if args.periods and (min(args.periods) < 1 or any(v != int(v) for v in args.periods)):
        raise ValueError("--periods: whole numbers >= 1")
    if args.sq_grid and not all(0 <= v <= 1 for v in args.sq_grid):
        raise ValueError("--sq-grid: thresholds are probabilities in [0, 1]")
    if args.lidar_grid and min(args.lidar_grid) <= 0:
        raise ValueError("--lidar-grid: distances > 0 m")
    grids = {"periodic": args.periods, "lidar": args.lidar_grid, "selective-query": args.sq_grid}
    picks = tune(args.models, args.baselines, args.density, args.episodes, args.seed,
                 args.workers, {k: v for k, v in grids.items() if v}, args.max_extensions,
                 not args.no_progress)
    if args.json:
        print(json.dumps(picks))
    else:
        for name, p in picks.items():
            edge = "" if p["peak_inside"] else " (on the grid's edge)"
            print(f"tune-baselines: {name}: {p['method']}{edge}, written to {args.models}")
    return 0
