"""``python -m sim paper-tables``: regenerate docs/results.md and its plots from the bundle.

Runs the paper's evaluation suite (sim/eval_suite.py) on the evaluation split (sim/routes.py;
every choice was made on the validation split) for each condition and density, writes one
table per (condition, density) with 95 % intervals and every episode's row (the JSON beside the
plots), the NS-vs-cloud-fraction and NS-vs-J/m plots, the paper's Table 2 rows beside ours for
comparison, and the issue's checks as paired comparisons over the same episodes (difference and
ratio of the means with 95 % bootstrap intervals, sim/stats.py; PASS/FAIL). Every figure in the file comes from this run,
or, with ``--reuse``, from an earlier run of it that read exactly the same bundle files: each row
records its run (date, commit, machine) and the sha256 of every file its episodes read, and a
row is kept only when the current bundle's files, the condition, the episode plan and the kind
of machine match. So after
retraining the router only its rows (and ``random``, which runs at its cloud fraction) are run
again. ``--reuse`` trusts that the code a kept row ran is unchanged: run without it after
changing the twin, the loop or the metrics.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import subprocess
import time
from pathlib import Path

from onboard.argtypes import non_negative_int

PAPER_TABLE2_HIGH = (  # PAPER.md: ENS, NS, SR, RC, infractions/m, J/m, FPS
    ("Cloud-only (raw image)", 0.00, 96.47, 93.33, 98.50, 0.03, 36.49, 7.11),
    ("Local-only", 63.43, 67.33, 0.00, 75.23, 0.16, 4.33, 65.40),
    ("Deep Sequential RL (best baseline)", 58.84, 61.83, 0.00, 79.36, 0.36, 3.77, 77.94),
    ("UniLCD, standard reward", 48.35, 54.99, 0.00, 75.23, 0.13, 3.57, 50.20),
    ("UniLCD, paper reward, no history", 57.20, 87.39, 60.00, 91.10, 0.06, 6.60, 12.49),
    ("UniLCD, paper reward + history", 85.97, 94.58, 93.33, 95.90, 0.02, 2.90, 26.49),
)
PAPER_SUBSET = ["local", "cloud", "periodic5", "unilcd", "unilcd-history"]
PAPER_CONDITIONS = ("paper-sync", "paper-blocking")
ROUTER = "unilcd-history"
HAND_RULES = ("stall-probe", "patient-probe")  # the project's own rules: baselines, but the
# 1.2x target is against the best baseline outside them
RATIO_TARGET, RATIO_LOWER = 1.2, 1.1
SR_TARGET = 30.0
NS_OVER_RANDOM = 10.0


def compare(a: dict, b: dict, metric: str = "ENS"):
    """Row a against row b on ``metric``, paired over their episodes (sim/stats.py)."""
    from sim.stats import paired_bootstrap, paired_values

    if "per_episode" not in a or "per_episode" not in b:
        raise ValueError(f"{a['method']} or {b['method']}: a row without its episodes (from "
                         "before per-episode rows were kept): run it again")
    return paired_bootstrap(*paired_values(a["per_episode"], b["per_episode"], metric))


def _interval(lo: float | None, hi: float | None, f: str) -> str:
    return "[" + ", ".join("inf" if v is None else format(v, f) for v in (lo, hi)) + "]"


def describe(c, metric: str = "ENS") -> str:
    """A paired comparison as the checks print it."""
    text = (f"{metric} {c.mean_a:.2f} vs {c.mean_b:.2f}, difference {c.diff:+.2f} "
            f"{_interval(*c.diff_ci95, '+.2f')}")
    if c.ratio is not None:
        text += f", ratio {c.ratio:.3f} {_interval(*c.ratio_ci95, '.3f')}"
    return text + f" (95 %, n = {c.n})"


def _check(name: str, ok: bool, detail: str, c=None) -> dict:
    return {"check": name, "ok": bool(ok), "detail": detail,
            "comparison": None if c is None else c.to_json()}


def checks(results: dict[tuple[str, str], list[dict]]) -> list[dict]:
    """The issue's targets, each a paired comparison over the table's episodes."""
    from sim.eval_suite import BASELINES

    out = []
    for (cond, dens), rows in results.items():
        if cond not in ("none", "wifi"):
            continue
        by = {r["method"]: r for r in rows}
        if ROUTER not in by:
            continue
        u, where = by[ROUTER], f"{cond}/{dens}"
        vs = {m: compare(u, by[m]) for m in BASELINES if m in by}
        if not vs:
            continue
        closest = min(vs, key=lambda m: vs[m].diff)
        behind = [m for m in vs if vs[m].diff <= 0]
        out.append(_check(f"{where}: UniLCD + history ENS above every baseline", not behind,
                          f"closest {closest}: {describe(vs[closest])}"
                          + (f"; not above: {', '.join(behind)}" if behind else ""),
                          vs[closest]))
        if dens == "crowd":
            weakest = min(vs, key=lambda m: vs[m].diff_ci95[0])
            out.append(_check(f"{where}: every paired ENS difference to a baseline has its 95 % "
                              "interval above 0", vs[weakest].diff_ci95[0] > 0,
                              f"lowest bound: {weakest}: {describe(vs[weakest])}", vs[weakest]))
            outside = {m: c for m, c in vs.items() if m not in HAND_RULES}
            if outside:
                best = max(outside, key=lambda m: outside[m].mean_b)
                c = outside[best]
                lo = c.ratio_ci95[0] if c.ratio_ci95 else None
                out.append(_check(
                    f"{where}: ENS >= {RATIO_TARGET}x the best baseline outside the hand rules, "
                    f"ratio interval's lower bound >= {RATIO_LOWER}",
                    c.ratio is not None and c.ratio >= RATIO_TARGET and lo is not None
                    and lo >= RATIO_LOWER, f"best {best}: {describe(c)}", c))
            out.append(_check(f"{where}: SR >= {SR_TARGET:g} %", u["SR"] >= SR_TARGET,
                              f"SR {u['SR']:.1f} % ({u.get('endings') or u.get('ends', {})})"))
            if "random" in by:
                c = compare(u, by["random"], "NS")
                out.append(_check(f"{where}: NS >= random's NS + {NS_OVER_RANDOM:g} at its cloud "
                                  "fraction", c.diff >= NS_OVER_RANDOM,
                                  f"{describe(c, 'NS')} (random at "
                                  f"{by['random']['cloud_fraction']:.1%})", c))
        if "unilcd" in by:
            c = compare(u, by["unilcd"])
            crowd = dens == "crowd"
            out.append(_check(f"{where}: k = 4 beats k = 0 (ENS"
                              + (", interval above 0)" if crowd else ")"),
                              c.diff_ci95[0] > 0 if crowd else c.diff > 0, describe(c), c))
    return out


def paired_table(rows: list[dict]) -> str:
    """Every method against the router on the table's episodes: ENS difference and ratio."""
    by = {r["method"]: r for r in rows}
    if ROUTER not in by or "per_episode" not in by[ROUTER]:
        return ""
    from sim.stats import RESAMPLES

    lines = [f"Paired against {ROUTER} on the same episodes (ENS; 95 % intervals, "
             f"{RESAMPLES} bootstrap resamples of the episodes):", "",
             f"| method | {ROUTER} - method | {ROUTER} / method |", "|---|---|---|"]
    for m, r in by.items():
        if m == ROUTER or "per_episode" not in r:
            continue
        c = compare(by[ROUTER], r)
        ratio = "n/a (ENS 0)" if c.ratio is None else \
            f"{c.ratio:.3f} {_interval(*c.ratio_ci95, '.3f')}"
        lines.append(f"| {m} | {c.diff:+.2f} {_interval(*c.diff_ci95, '+.2f')} | {ratio} |")
    return "\n".join(lines)


def endings_line(rows: list[dict]) -> str:
    """How each method's episodes ended (sim/eval_suite.py ``ending``): why the ones that missed
    the goal missed it."""
    from sim.eval_suite import STUCK_M, STUCK_WINDOW_S

    parts = [f"`{r['method']}` " + ", ".join(f"{k} {v}" for k, v in
                                              (r.get("endings") or r.get("ends", {})).items())
             for r in rows]
    return (f"How episodes ended (stuck: a time-out whose car moved under {STUCK_M:g} m in its "
            f"last {STUCK_WINDOW_S:g} s; slow: any other time-out): " + "; ".join(parts) + ".")


def write_results(path: Path, plots: Path, results: dict, conds: dict, meta: dict) -> None:
    from sim.eval_suite import markdown

    lines = ["# Results: the paper's evaluation in the twin",
             "",
             "Generated by `make paper-tables` (`python -m sim paper-tables`) from the shipped "
             f"bundle `{meta['models']}`; do not edit by hand. {meta['episodes']} episodes per "
             f"density and condition ({meta['per_seed']} per seed, seeds {meta['seeds']}), the "
             f"same episodes for every method, on the {meta.get('split', 'evaluation')} split "
             "(sim/routes.py: routes never trained on; every choice, margins, thresholds and "
             "periods included, was made on the validation split); "
             f"{meta['seconds'] / 60:.0f} min on {meta['workers']} workers"
             + (f" ({meta['kept']} rows kept from earlier runs by `--reuse`, each table says "
                "which)" if meta.get("kept") else "") + ". Everything runs in "
             "simulated time through the car's own control loop, so FPS is modelled (10 ms per "
             "local decision plus the emulated network delay). Methods and conditions: "
             "sim/eval_suite.py, sim/conditions.py.", ""]
    if meta.get("pending"):
        lines += ["**Partial: " + f"{len(results)} of {len(results) + len(meta['pending'])} "
                  "tables; still to run (or interrupted): " + ", ".join(meta["pending"]) +
                  ".**", ""]
    if meta["not_run"]:
        lines += ["Not run (the bundle lacks their models): " + "; ".join(
            f"`{m}`: {why}" for m, why in meta["not_run"].items()) + ".", ""]
    lines += ["## Checks", "", "Each a paired comparison over the table's episodes: the "
              "difference and the ratio of the means, with 95 % bootstrap intervals.", ""]
    for c in checks(results):
        lines.append(f"- [{'PASS' if c['ok'] else 'FAIL'}] {c['check']}: {c['detail']}")
    for (cond, dens), rows in results.items():
        lines += ["", f"## {cond}, {dens}", "",
                  markdown(rows, conds[(cond, dens)]), "", provenance(rows), ""]
        paired = paired_table(rows)
        if paired:
            lines += [paired, ""]
        lines += [endings_line(rows), ""]
        lines += [f"Every episode's row: [{plots.name}/{cond}-{dens}.json]"
                  f"({plots.name}/{cond}-{dens}.json) (`rows[].per_episode`).", "",
                  f"![NS against cloud fraction and J/m]({plots.name}/{cond}-{dens}.png)"]
    lines += ["", "## The paper's Table 2 (High, CARLA), for comparison", "",
              "| method | ENS | NS | SR | RC | infr/m | J/m | FPS |", "|---|---|---|---|---|---|---|---|"]
    for name, *v in PAPER_TABLE2_HIGH:
        lines.append(f"| {name} | " + " | ".join(f"{x:.2f}" for x in v) + " |")
    lines += ["", "The paper's CARLA ran synchronously: its latency costs frames, not position "
                  "(our `paper-sync`). Its FPS is wall-clock on its hardware; ours is modelled."]
    path.write_text("\n".join(lines) + "\n")


def method_inputs(method: str, bundle) -> dict[str, str]:
    """What a method's episodes read beyond the code: bundle files by sha256, and the rule
    parameters a file does not hold. A row made from other inputs is not kept by --reuse."""
    from onboard.loop.routers import LEARNED, ORACLE_MARGIN, PATIENT_PROBE, TUNED
    from sim.eval_suite import reads_ranges

    if method == "random":  # it runs at the learned router's cloud fraction
        return {"random_p_from": "unilcd-history", **method_inputs("unilcd-history", bundle)}
    files = ["local_head.onnx", "cloud_head.onnx"]
    extra: dict[str, str] = {}
    if method == "cloud-raw":
        files.append("cloud_raw.onnx")
    elif method == "selective-query":
        files.append("selective_query.onnx")
        entry = bundle.manifest["models"].get("selective_query", {})
        extra["selective_query_threshold"] = str(entry.get("threshold", 0.5))
    elif method in TUNED:  # the pick tune-baselines wrote
        extra["tuned"] = json.dumps(bundle.manifest.get("baselines", {}).get(TUNED[method]),
                                    sort_keys=True)
    elif method == "oracle":
        extra["oracle_margin"] = str(ORACLE_MARGIN)
    elif method == "patient-probe":
        extra["patient_probe"] = json.dumps(PATIENT_PROBE, sort_keys=True)
    elif method in LEARNED:
        files += [LEARNED[method], str(Path(LEARNED[method]).with_suffix(".json"))]
    if reads_ranges(method):
        from sim.config import LidarConfig

        extra["lidar_caster"] = LidarConfig().caster
    out = {}
    for f in files:
        path = bundle.root / f
        out[f] = hashlib.sha256(path.read_bytes()).hexdigest() if path.is_file() else "missing"
    return {**out, **extra}


def machine_kind() -> str:
    """The CPU a run's episodes ran on: the same wheels give other floating-point results (twin
    images, poses) on another processor (tests/sim/test_twin_speed_equivalence.py), so --reuse
    keeps only rows from this kind of machine."""
    import platform

    model, flags = "", ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            if key.strip() == "model name" and not model:
                model = value.strip()
            elif key.strip() == "flags" and not flags:
                flags = hashlib.sha256(" ".join(sorted(value.split())).encode()).hexdigest()[:8]
    except OSError:
        pass
    return f"{model or platform.machine()} (cpu flags {flags or 'unknown'})"


def code_version(root: Path) -> str:
    """The checkout's commit (+ "-dirty" when its code differs from it), or "unknown"."""
    def git(*a: str) -> str:
        return subprocess.run(["git", "-C", str(root), *a], capture_output=True, text=True,
                              timeout=30, check=True).stdout.strip()

    try:
        head = git("rev-parse", "--short", "HEAD")
        dirty = git("status", "--porcelain", "--untracked-files=no", "--", "onboard", "sim",
                    "offboard", "firmware_bridge", "calib")
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return head + ("-dirty" if dirty else "")


def kept_rows(path: Path, condition: dict, plan: dict, inputs: dict[str, dict], machine: str
              ) -> dict[str, dict]:
    """The rows of an earlier table at ``path`` that --reuse may keep (same condition, same
    episode plan, same ``inputs`` of their method, same kind of ``machine``), by method."""
    try:
        doc = json.loads(path.read_text())
    except (OSError, ValueError):
        return {}
    if doc.get("condition") != condition or doc.get("plan") != plan:
        return {}
    out = {}
    for r in doc.get("rows", []):
        m = r.get("method")
        run = r.get("run", {})
        if m in inputs and run.get("machine") == machine and run.get("inputs") == inputs[m]:
            out[m] = r
    return out


def provenance(rows: list[dict]) -> str:
    """Which run each row of a table comes from."""
    groups: dict[str, list[str]] = {}
    for r in rows:
        run = r.get("run", {})
        where = f" on {run['machine']}" if run.get("machine") else ""
        groups.setdefault(f"{run.get('date', '?')} at commit {run.get('commit', '?')}{where}",
                          []).append(r["method"])
    if len(groups) == 1:
        return f"All rows from the run of {next(iter(groups))}."
    return "Rows from the run of " + "; of ".join(
        f"{when}: {', '.join(ms)}" for when, ms in groups.items()) + \
        " (kept rows read the same bundle files: sha256 in the JSON)."


def shown_latency(profile: str) -> str:
    """A latency profile as the tables print it: a trace of this checkout by its repo path."""
    root = str(Path(__file__).resolve().parent.parent) + "/"
    return profile.replace(root, "")


def cmd_tables(args: argparse.Namespace) -> int:
    from onboard.bundle import load_bundle
    from sim.conditions import condition
    from sim.config import DENSITIES
    from sim.eval_suite import (
        METHODS,
        Setting,
        evaluate,
        method_rank,
        missing_models,
        plot,
        split_plan,
    )
    from sim.routes import split_of

    t0 = time.monotonic()
    plots = Path(args.plots)
    plots.mkdir(parents=True, exist_ok=True)
    split = split_of(args.split)
    seeds = args.seeds if args.seeds is not None else list(split.seeds)
    pairs = split_plan(split.name, args.episodes, seeds)
    results, conds = {}, {}
    chosen = args.methods or list(METHODS)
    unknown = [m for m in chosen if m not in METHODS]
    if unknown:
        raise ValueError(f"unknown method(s) {', '.join(unknown)}; choose from "
                         f"{', '.join(METHODS)}")
    bundle = load_bundle(args.models)
    not_run = {m: why for m in chosen if (why := missing_models(m, bundle))}
    for m, why in not_run.items():
        print(f"paper-tables: leaving out {m}: {why}", flush=True)
    methods = [m for m in chosen if m not in not_run]
    jobs = [(c, d, methods) for c in args.conditions for d in args.densities]
    jobs += [(c, "high", [m for m in PAPER_SUBSET if m in methods])
             for c in args.paper_conditions]
    run = {"date": time.strftime("%Y-%m-%d"), "commit": code_version(Path(__file__).parent),
           "machine": machine_kind()}
    plan_doc = {"episodes_per_seed": args.episodes, "seeds": seeds, "split": split.name,
                "routes": split.routes}
    inputs = {m: method_inputs(m, bundle) for m in methods}  # hashed once for every table
    kept_count = 0
    for cond, dens, methods in jobs:
        c = condition(cond)
        conds[(cond, dens)] = {"name": cond, "latency": shown_latency(c.latency), "mode": c.mode,
                               "deadline_ms": c.deadline_s * 1000, "density": dens,
                               "pedestrians": DENSITIES[dens], "episodes": len(pairs)}
        table = plots / f"{cond}-{dens}.json"
        kept = kept_rows(table, conds[(cond, dens)], plan_doc,
                         {m: inputs[m] for m in methods}, run["machine"]) if args.reuse else {}
        todo = [m for m in methods if m not in kept]
        random_p = kept["unilcd-history"]["cloud_fraction"] if "unilcd-history" in kept else 0.0
        setting = Setting(str(Path(args.models).resolve()), DENSITIES[dens], split.routes,
                          c.latency, c.mode, c.deadline_s, random_p=round(random_p, 4))
        print(f"paper-tables: {cond} / {dens}: {len(todo)} methods x {len(pairs)} episodes"
              + (f" ({len(kept)} rows kept: {', '.join(kept)})" if kept else ""), flush=True)
        fresh = evaluate(todo, setting, pairs, args.workers, not args.no_progress) if todo else []
        for r in fresh:
            r["run"] = {**run, "inputs": inputs[r["method"]]}
        kept_count += len(kept)
        rows = sorted(fresh + list(kept.values()), key=lambda r: method_rank(r["method"]))
        results[(cond, dens)] = rows
        plot(rows, plots / f"{cond}-{dens}.png",
             f"{cond}, {dens} ({DENSITIES[dens]} pedestrians), {len(pairs)} episodes")
        table.write_text(json.dumps(
            {"condition": conds[(cond, dens)], "plan": plan_doc, "rows": rows}, indent=1))
        # after every table, so an interrupted run keeps (and says) what it finished
        done = len(results)
        meta = {"models": args.models, "episodes": len(pairs), "per_seed": args.episodes,
                "seeds": seeds, "split": split.name, "workers": args.workers,
                "not_run": not_run,
                "seconds": time.monotonic() - t0, "kept": kept_count,
                "pending": [f"{c} / {d}" for c, d, _ in jobs[done:]]}
        write_results(Path(args.out), plots, results, conds, meta)
    print(f"wrote {args.out} and {plots}/ in {(time.monotonic() - t0) / 60:.1f} min")
    return 0


EPISODES_PER_SEED = 30


def register(sub) -> None:
    import os

    from sim.routes import SPLITS

    p = sub.add_parser("paper-tables", help="regenerate docs/results.md and its plots",
                       description=__doc__.split("\n\n")[0])
    p.add_argument("--models", default="models/default")
    p.add_argument("--out", default="docs/results.md")
    p.add_argument("--plots", default="docs/results", help="folder for the PNG and JSON files")
    p.add_argument("--split", default="evaluation", choices=list(SPLITS),
                   help="whose routes and seeds (default %(default)s: the final tables; "
                        "validation for tables to choose by)")
    p.add_argument("--episodes", type=non_negative_int, default=EPISODES_PER_SEED,
                   help="episodes per seed base (default %(default)s: 60 per table with the "
                        "split's two seed bases)")
    p.add_argument("--seeds", default=None, type=lambda s: [int(v) for v in s.split(",")],
                   help="seed bases (default the split's)")
    p.add_argument("--densities", default=["high", "crowd"],
                   type=lambda s: [d for d in s.split(",") if d])
    p.add_argument("--conditions", default=["none", "wifi"],
                   type=lambda s: [c for c in s.split(",") if c])
    p.add_argument("--paper-conditions", default=list(PAPER_CONDITIONS),
                   type=lambda s: [c for c in s.split(",") if c],
                   help="conditions run at High with the methods "
                        f"{', '.join(PAPER_SUBSET)} only (empty: none)")
    p.add_argument("--methods", default=None, type=lambda s: [m for m in s.split(",") if m],
                   help="comma-separated subset of the suite's methods (default: all; those "
                        "whose models the bundle lacks are left out and listed)")
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    p.add_argument("--reuse", action="store_true",
                   help="keep the rows of the existing tables whose bundle files, condition and "
                        "episodes are unchanged (each row records them); run the rest")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=cmd_tables)
