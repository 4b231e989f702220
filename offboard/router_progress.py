"""``python -m offboard router-progress``: a PPO run's checkpoints against its warm start on the
validation split (the paper's training-progress figure, and where the checkpoint is chosen).

Each checkpoint (``<run>/checkpoints/router_<N>_steps.zip`` + its VecNormalize) is exported
through the project's one export path (offboard/router_export.py) into a copy of the bundle,
at the bundle router's decision margin (so the checkpoint differs from the warm start in its
weights only), and run by the evaluation suite as ``unilcd-history`` on the validation split's
episodes. The warm start is the bundle's own router on the same episodes. Every checkpoint is
compared with it pairwise (sim/stats.py ``paired_bootstrap``, 10,000 resamples of the
episodes): the ENS difference with its 95 % interval, and both SRs. Results are kept in
``--out`` as they come (a rerun evaluates only what is missing); ``--plot`` draws ENS and SR
against PPO steps. The evaluation split is never touched here.
"""

from __future__ import annotations

import argparse
import json
import re
import shutil
import sys
import tempfile
from pathlib import Path

from offboard.train_router import folded_margin

METHOD = "unilcd-history"  # the bundle's router, as the suite names it
SPLIT = "validation"


def checkpoints(run: Path) -> list[tuple[int, Path, Path]]:
    """(steps, model zip, VecNormalize pkl) of every checkpoint past step 0, by steps."""
    found = []
    for z in (run / "checkpoints").glob("router_*_steps.zip"):
        m = re.fullmatch(r"router_(\d+)_steps", z.stem)
        norm = z.parent / f"router_vecnormalize_{m.group(1)}_steps.pkl" if m else None
        if m and int(m.group(1)) > 0 and norm.is_file():
            found.append((int(m.group(1)), z, norm))
    return sorted(found)


def bundle_with(models: Path, model_zip: Path, norm_pkl: Path, folder: Path,
                folded: float = 0.0) -> Path:
    """A copy of ``models`` whose router is this checkpoint, at the bundle router's margin
    less what the run folded into its policy."""
    target = folder / "bundle"
    shutil.copytree(models, target, ignore=shutil.ignore_patterns("checkpoints"))
    put_router(target, model_zip, norm_pkl, folder / "run", {"checkpoint": str(model_zip)},
               folded)
    return target


def put_router(bundle: Path, model_zip: Path, norm_pkl: Path, work: Path,
               training: dict, folded: float = 0.0) -> None:
    """Install this checkpoint as ``bundle``'s router, with ``training`` as its record, at the
    margin the bundle's router had less ``folded`` (the margin the fine-tune subtracted from its
    cloud logit: ``train-router --fold-margin``), with the bundle router's input layout."""
    import pickle

    from offboard.ppo_finetune import finetune_ppo_class
    from offboard.router_export import ROUTER_MODEL, ROUTER_NORM, export_router, install_router
    from offboard.tune_router import write_margin
    from onboard.loop.routers import ObservationLayout, read_sidecar

    side = read_sidecar(bundle / "router.onnx")
    layout = ObservationLayout.from_json(side["observation"])
    model = finetune_ppo_class().load(str(model_zip), device="cpu")
    vecnorm = pickle.loads(norm_pkl.read_bytes())
    meta = {"training": training}
    work.mkdir(parents=True, exist_ok=True)
    onnx = export_router(model, vecnorm, layout, work / "router.onnx", meta)
    shutil.copyfile(model_zip, work / ROUTER_MODEL)  # what verify-models' parity check loads
    shutil.copyfile(norm_pkl, work / ROUTER_NORM)
    install_router(bundle, onnx, layout, meta)
    decision = dict(side.get("decision") or {"cloud_logit_margin": 0.0})
    if folded:
        decision = {"cloud_logit_margin": decision["cloud_logit_margin"] - folded,
                    "folded_into_policy": folded, "before_folding": decision}
    write_margin(bundle, METHOD, decision)


def ship(doc: dict, steps: int, models: Path, run: Path) -> dict:
    """Install the checkpoint at ``steps`` into ``models`` if, and only if, it beat the warm
    start on this report's validation episodes: the paired 95 % interval of the ENS difference
    above 0. Its training record: the run's recipe, the steps, and that comparison."""
    found = {c["steps"]: c for c in doc.get("checkpoints", [])}
    c = found.get(steps)
    if c is None or "vs_warm_start" not in c:
        raise ValueError(f"--install {steps}: no checkpoint at {steps} steps compared with the "
                         f"warm start in this report (compared: "
                         f"{sorted(k for k, v in found.items() if 'vs_warm_start' in v)})")
    vs = c["vs_warm_start"]
    if not vs["diff_ci95"][0] > 0:
        raise ValueError(f"--install {steps}: not shipped: its paired ENS difference with the "
                         f"warm start is {vs['diff']:+.2f}, 95 % interval [{vs['diff_ci95'][0]:+.2f}"
                         f", {vs['diff_ci95'][1]:+.2f}] (it must lie above 0)")
    recipe = json.loads((run / "train.json").read_text()) if (run / "train.json").is_file() \
        else {}
    before = json.loads((models / "router.json").read_text()).get("training")
    training = {**recipe, "algo": "ppo", "ppo_steps": steps, "timesteps": steps,
                "checkpoint": c["checkpoint"],
                "reward": (recipe.get("env") or {}).get("reward", "paper"),
                "warm_start": {"from": str(models / "checkpoints"), "training": before},
                "validation": {"split": doc["split"], "density": doc["density"], **vs}}
    zip_path = Path(c["checkpoint"])
    norm = zip_path.parent / f"router_vecnormalize_{steps}_steps.pkl"
    put_router(models, zip_path, norm, run / f"installed-{steps}", training, folded_margin(run))
    return training


def evaluate_router(models: Path, density: str, pairs, workers: int, progress: bool) -> dict:
    from sim.conditions import condition
    from sim.config import DENSITIES
    from sim.eval_suite import Setting, evaluate
    from sim.routes import split_of

    c = condition("none")
    s = Setting(str(models.resolve()), DENSITIES[density], split_of(SPLIT).routes, c.latency,
                c.mode, c.deadline_s)
    return evaluate([METHOD], s, pairs, workers, progress)[0]


def restrict(row: dict, pairs) -> dict:
    """A row's episodes limited to ``pairs`` (a longer run of the same split, reused)."""
    keep = {(r, s) for r, s in pairs}
    per = [e for e in row["per_episode"] if (e["route"], e["seed"]) in keep]
    if len(per) != len(keep):
        raise ValueError(f"the reused row holds {len(per)} of the {len(keep)} episodes asked for")
    return {"method": row["method"], "per_episode": per}


def compare(after: dict, before: dict) -> dict:
    """ENS and SR of both, the paired ENS difference and its 95 % interval."""
    from sim.stats import paired_bootstrap, paired_values

    a, b = paired_values(after["per_episode"], before["per_episode"], "ENS")
    pc = paired_bootstrap(a, b)
    sr_a, sr_b = paired_values(after["per_episode"], before["per_episode"], "SR")

    def mean(v):
        return round(float(sum(v) / len(v)), 3)

    return {"episodes": pc.n, "before": {"ENS": mean(b), "SR": mean(sr_b)},
            "after": {"ENS": mean(a), "SR": mean(sr_a)}, "diff": round(pc.diff, 3),
            "diff_ci95": [round(v, 3) for v in pc.diff_ci95]}


def summary_row(row: dict) -> dict:
    per = row["per_episode"]
    return {"ENS": round(sum(e["ENS"] for e in per) / len(per), 3),
            "SR": round(sum(e["SR"] for e in per) / len(per), 3),
            "cloud_fraction": round(sum(e["cloud_fraction"] for e in per) / len(per), 4),
            "ends": {r: sum(e["reason"] == r for e in per) for r in sorted({e["reason"]
                                                                           for e in per})}}


def plot(doc: dict, path: Path) -> Path:
    """ENS (with the paired difference's interval, placed on the warm start's mean) and SR
    against PPO steps; step 0 is the warm start."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steps = [0] + [c["steps"] for c in doc["checkpoints"]]
    base = doc["warm_start"]
    ens = [base["ENS"]] + [c["vs_warm_start"]["after"]["ENS"] for c in doc["checkpoints"]]
    sr = [base["SR"]] + [c["vs_warm_start"]["after"]["SR"] for c in doc["checkpoints"]]
    lo = [0.0] + [c["vs_warm_start"]["diff"] - c["vs_warm_start"]["diff_ci95"][0]
                  for c in doc["checkpoints"]]
    hi = [0.0] + [c["vs_warm_start"]["diff_ci95"][1] - c["vs_warm_start"]["diff"]
                  for c in doc["checkpoints"]]
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 3.8))
    a1.errorbar(steps, ens, yerr=[lo, hi], fmt="o-", capsize=3)
    a1.axhline(base["ENS"], color="0.6", ls="--", label="warm start (imitation)")
    a1.set_xlabel("PPO steps")
    a1.set_ylabel("ENS (bars: 95 % paired interval vs warm start)")
    a1.legend(fontsize=8)
    a2.plot(steps, sr, "o-")
    a2.set_xlabel("PPO steps")
    a2.set_ylabel("SR (%)")
    for a in (a1, a2):
        a.grid(alpha=0.3)
    n = doc["checkpoints"][0]["vs_warm_start"]["episodes"] if doc["checkpoints"] else 0
    fig.suptitle(f"{doc['run']}: {doc['density']}, {SPLIT} split, {n} paired episodes",
                 fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def progress_report(args: argparse.Namespace) -> dict:
    from sim.eval_suite import split_plan

    run, models, out = Path(args.run), Path(args.models), Path(args.out)
    pairs = split_plan(SPLIT, args.episodes)
    doc = json.loads(out.read_text()) if out.is_file() else {}
    if doc and (doc.get("density") != args.density or doc.get("episodes") != len(pairs)):
        raise ValueError(f"{out} holds another plan ({doc.get('density')}, "
                         f"{doc.get('episodes')} episodes): pick another --out")
    doc.update({"run": str(run), "models": str(models), "split": SPLIT,
                "density": args.density, "episodes": len(pairs), "condition": "none"})
    if "warm_start" not in doc and args.before:
        rows = json.loads(Path(args.before).read_text())["rows"]
        doc["warm_start"] = restrict(next(r for r in rows if r["method"] == METHOD), pairs)
    done = {c["steps"] for c in doc.get("checkpoints", [])}
    doc.setdefault("checkpoints", [])
    for steps, zip_path, norm in checkpoints(run):
        if steps in done or (args.steps and steps not in args.steps):
            continue
        with tempfile.TemporaryDirectory(prefix="router-progress-") as tmp:
            bundle = bundle_with(models, zip_path, norm, Path(tmp), folded_margin(run))
            row = restrict(evaluate_router(bundle, args.density, pairs, args.workers,
                                           args.progress), pairs)
        c = {"steps": steps, "checkpoint": str(zip_path), **summary_row(row),
             "per_episode": row["per_episode"]}
        doc["checkpoints"] = sorted(doc["checkpoints"] + [c], key=lambda x: x["steps"])
        print(f"router-progress: {steps} steps: ENS {c['ENS']:.2f}, SR {c['SR']:.1f}, cloud "
              f"{c['cloud_fraction']:.1%}", file=sys.stderr, flush=True)
        _save(out, doc)  # after each: a long job loses nothing
    if "warm_start" not in doc and args.later:
        _save(out, doc)  # compared on a later run (with --before, or evaluating it then)
        return doc
    if "warm_start" not in doc:  # the bundle's own router on the same episodes
        doc["warm_start"] = restrict(evaluate_router(models, args.density, pairs,
                                                     args.workers, args.progress), pairs)
    doc["warm_start"].update(summary_row(doc["warm_start"]))
    for c in doc["checkpoints"]:
        c["vs_warm_start"] = compare(c, doc["warm_start"])
    _save(out, doc)
    if args.plot:
        plot(doc, Path(args.plot))
    return doc


def _save(out: Path, doc: dict) -> None:
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(doc, indent=1))
    tmp.replace(out)


def register(sub) -> None:
    from sim.config import DENSITIES

    p = sub.add_parser("router-progress", help="a PPO run's checkpoints vs its warm start on "
                                               "the validation split (paired), and the plot",
                       description=__doc__.split("\n\n")[0])
    p.add_argument("--run", required=True, help="train-router run folder (its checkpoints/)")
    p.add_argument("--models", default="models/default",
                   help="bundle whose router is the warm start (and whose heads run)")
    p.add_argument("--density", default="crowd", choices=list(DENSITIES))
    p.add_argument("--episodes", type=int, default=6,
                   help="validation episodes per seed base (the split's bases 2 and 3)")
    p.add_argument("--steps", default=None, type=lambda s: [int(v) for v in s.split(",")],
                   help="only these checkpoints (comma-separated PPO steps; default all)")
    p.add_argument("--before", default=None, metavar="EVAL.json",
                   help="reuse the warm start's row from a `sim eval --split validation --json` "
                        "of the same bundle and density (its episodes must cover the plan)")
    p.add_argument("--later", action="store_true",
                   help="evaluate the checkpoints only; compare with the warm start on a later "
                        "run (when --before's evaluation has finished)")
    p.add_argument("--out", required=True, help="JSON kept as results come (rerun: resumes)")
    p.add_argument("--plot", default=None, metavar="FILE.png")
    p.add_argument("--install", type=int, default=None, metavar="STEPS",
                   help="install that checkpoint into --models, only if its paired ENS interval "
                        "against the warm start lies above 0")
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--no-progress", dest="progress", action="store_false")
    p.set_defaults(func=cmd_progress)


def cmd_progress(args: argparse.Namespace) -> int:
    if args.episodes < 2:
        raise ValueError("--episodes must be >= 2 (a paired comparison needs episodes)")
    if not (Path(args.run) / "checkpoints").is_dir():
        raise ValueError(f"--run {args.run}: no checkpoints/ folder (a train-router run)")
    doc = progress_report(args)
    if args.install is not None:
        ship(doc, args.install, Path(args.models), Path(args.run))
        print(f"router-progress: installed the {args.install}-step checkpoint into "
              f"{args.models} (router.onnx, router.json's training record)", file=sys.stderr)
    for c in doc["checkpoints"]:
        if "vs_warm_start" not in c:  # --later: compared on the next run
            print(f"{c['steps']:>7} steps  ENS {c['ENS']:6.2f}  SR {c['SR']:5.1f}  cloud "
                  f"{c['cloud_fraction']:.1%}  (not yet compared)")
            continue
        v = c["vs_warm_start"]
        print(f"{c['steps']:>7} steps  ENS {v['after']['ENS']:6.2f} (warm {v['before']['ENS']:6.2f})"
              f"  diff {v['diff']:+6.2f} [{v['diff_ci95'][0]:+6.2f}, {v['diff_ci95'][1]:+6.2f}]"
              f"  SR {v['after']['SR']:5.1f} (warm {v['before']['SR']:5.1f})  cloud "
              f"{c['cloud_fraction']:.1%}")
    return 0
