"""``python -m offboard evaluate-models DIR``: the bundle's policies in the twin, per density.

    python -m offboard evaluate-models models/default --episodes 20 \\
        --densities low,medium,high,crowd --workers 2 [--json]

Runs ``local``, ``cloud`` and ``cloud-raw`` (sim.agent_policy.make_bundle_policy: the onboard
agent's own decision code) on the evaluation routes for every density, with the same episode plan
for every policy (episode i: route i mod R, seed ``seed + i``, sim.runner.episode_plan), prints a
paper-style table, checks issue 4's trade-off, and records the figures in the bundle's manifest
(``evaluation`` section; the manifest is rewritten through onboard.bundle.write_manifest, so its
sha256 digests stay valid) plus a bar chart (``DIR/evaluation.png``: NS and infractions/m per
density and policy). The full per-episode report goes to ``runs/evaluate_<bundle>.json``.

Episodes run in parallel worker processes (``--workers``), each with its own TwinWorld; a job is
one episode, so the figures do not depend on the number of workers. Finished episodes are kept in
``runs/evaluate_<bundle>.episodes.jsonl`` keyed by the models' sha256s, the routes, the seed and
the twin config: an interrupted run resumes, and ``--episodes 20`` after ``--episodes 6`` only
runs episodes 6-19 (``--no-cache`` runs everything afresh).

``--extra POLICY@DENSITY@LATENCY`` adds a row, e.g. ``cloud@high@gaussian:0.5,0.1`` (cloud-only at
the paper's network latency, in the paper's blocking mode).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sim.pool import map_jobs

POLICIES = ("local", "cloud", "cloud-raw")
DEFAULT_DENSITIES = ("low", "medium", "high", "crowd")
COST = {"low": 1.0, "medium": 1.2, "high": 1.5, "crowd": 2.0}  # rough episode cost: longest first


@dataclass(frozen=True)
class Job:
    row: str  # table row key
    policy: str
    density: str
    latency: str
    index: int  # episode number in the plan


def _row(policy: str, density: str, latency: str) -> str:
    return f"{policy}@{density}" + ("" if latency == "none" else f"@{latency}")


def plan_jobs(policies: Sequence[str], densities: Sequence[str], episodes: int,
              extra: Sequence[tuple[str, str, str]] = (), latency: str = "none") -> list[Job]:
    """Every (policy, density) row gets episodes 0..N-1: the same routes and seeds for all."""
    rows = [(p, d, latency) for d in densities for p in policies] + list(extra)
    jobs = [Job(_row(p, d, lat), p, d, lat, i) for p, d, lat in rows for i in range(episodes)]
    return sorted(jobs, key=lambda j: (-COST.get(j.density, 1.0), j.index, j.row))


# -- workers ---------------------------------------------------------------------------------------

_W: dict[str, Any] = {}


def _init(bundle_dir: str, routes: str, seed: int, twin_config: Any = None) -> None:
    from sim.config import TwinConfig
    from sim.routes import load_routes
    from sim.world import TwinWorld

    _W.update(bundle=bundle_dir, routes=load_routes(routes), seed=seed,
              world=TwinWorld(twin_config or TwinConfig()))


def _run(job: Job) -> tuple[Job, dict[str, Any], Any]:
    from onboard.loop.episodes import episode_plan
    from sim.agent_policy import make_bundle_policy
    from sim.config import pedestrian_count
    from sim.runner import run_many

    routes, seed = _W["routes"], _W["seed"]
    route, ep_seed = list(episode_plan(routes, job.index + 1, seed))[job.index]
    policy = make_bundle_policy(job.policy, _W["bundle"], latency=job.latency, seed=seed)
    if hasattr(policy, "_episode"):
        # AgentPolicy seeds episode k's network delays with (seed, k): the same delays as
        # episode k of `python -m sim run --policy P --seed S`, whichever worker runs it
        policy._episode = job.index
    peds = pedestrian_count(job.density, None)
    (rec,) = run_many(_W["world"], policy, [route], 1, ep_seed, peds)
    return job, rec.to_json(), rec.stats


def _stats(ep: dict[str, Any]) -> Any:
    from dataclasses import fields

    from onboard.score.metrics import EpisodeStats

    return EpisodeStats(**{f.name: ep[f.name] for f in fields(EpisodeStats)})


def job_key(job: Job, fingerprint: str) -> str:
    return f"{fingerprint}|{job.policy}|{job.density}|{job.latency}|{job.index}"


def fingerprint(bundle_dir: str | Path, routes: str, seed: int, twin_config: Any) -> str:
    """What an episode's result depends on besides the job: the models, routes, seed, twin."""
    import hashlib

    from onboard.bundle import load_bundle

    m = load_bundle(bundle_dir).manifest
    text = json.dumps({"models": {k: v["sha256"] for k, v in sorted(m["models"].items())},
                       "routes": routes, "seed": seed, "twin": repr(twin_config)},
                      sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def run_jobs(bundle_dir: str | Path, jobs: Sequence[Job], routes: str = "eval", seed: int = 0,
             workers: int = 1, progress: bool = True, twin_config: Any = None,
             cache: str | Path | None = None
             ) -> dict[str, list[tuple[int, dict[str, Any], Any]]]:
    """Run the jobs; returns row -> [(episode index, episode JSON, EpisodeStats)] in plan order.

    With ``cache`` (a JSON-lines file), finished episodes are appended as they come and episodes
    already there for the same models, routes, seed and twin are not run again: an interrupted
    evaluation resumes, and a 20-episode run reuses a 6-episode one (same plan)."""
    from tqdm import tqdm

    out: dict[str, list] = {}
    fp = fingerprint(bundle_dir, routes, seed, twin_config)
    cached: dict[str, dict[str, Any]] = {}
    if cache is not None and Path(cache).is_file():
        for line in Path(cache).read_text().splitlines():
            try:
                rec = json.loads(line)
                cached[rec["key"]] = rec["episode"]
            except (json.JSONDecodeError, KeyError, TypeError):
                continue  # a line cut short by an interruption
    todo = []
    for job in jobs:
        ep = cached.get(job_key(job, fp))
        if ep is None:
            todo.append(job)
        else:
            out.setdefault(job.row, []).append((job.index, ep, _stats(ep)))
    jobs = todo
    sink = None
    if cache is not None:
        Path(cache).parent.mkdir(parents=True, exist_ok=True)
        sink = open(cache, "a")  # noqa: SIM115 (closed below)
    bar = tqdm(total=len(jobs), desc="evaluate", unit="ep", disable=not progress,
               file=sys.stderr)

    def done(res: tuple[Job, dict[str, Any], Any]) -> None:
        job, ep, stats = res
        out.setdefault(job.row, []).append((job.index, ep, stats))
        if sink is not None:
            sink.write(json.dumps({"key": job_key(job, fp), "episode": ep}) + "\n")
            sink.flush()
        bar.update(1)
        bar.set_postfix_str(f"{job.row} ep {job.index}: {ep['reason']} NS {ep['NS']:.0f}")

    if not jobs:
        bar.close()
        return {row: sorted(v, key=lambda x: x[0]) for row, v in out.items()}

    for res in map_jobs(_run, jobs, workers, init=_init,
                        initargs=(str(bundle_dir), routes, seed, twin_config), finish=_close,
                        ordered=False):
        done(res)
    bar.close()
    if sink is not None:
        sink.close()
    return {row: sorted(v, key=lambda x: x[0]) for row, v in out.items()}


def _close() -> None:
    _W["world"].close()
    _W.clear()


# -- figures ---------------------------------------------------------------------------------------


def summaries(results: dict[str, list]) -> dict[str, dict[str, Any]]:
    from onboard.score.metrics import summarize

    return {row: {k: round(v, 6) if isinstance(v, float) else v
                  for k, v in summarize([s for _, _, s in eps]).items()}
            for row, eps in results.items()}


def tradeoff_checks(s: dict[str, dict[str, Any]]) -> list[dict[str, Any]]:
    """Issue 4's Done-when on the summaries (rows that were not run are skipped)."""
    checks = []

    def add(name: str, ok: bool, detail: str) -> None:
        checks.append({"check": name, "ok": bool(ok), "detail": detail})

    for d in ("high", "crowd"):
        loc, cld = s.get(f"local@{d}"), s.get(f"cloud@{d}")
        if loc and cld:
            add(f"{d}: cloud NS >= local NS + 15", cld["NS"] >= loc["NS"] + 15,
                f"cloud {cld['NS']:.1f} vs local {loc['NS']:.1f}")
            add(f"{d}: cloud infractions/m <= local / 2",
                cld["infractions_per_m"] <= loc["infractions_per_m"] / 2,
                f"cloud {cld['infractions_per_m']:.4f} vs local {loc['infractions_per_m']:.4f}")
    if "local@low" in s:
        add("low: local RC >= 80", s["local@low"]["RC"] >= 80, f"{s['local@low']['RC']:.1f}")
    if "cloud@high" in s:
        add("high: cloud SR >= 85", s["cloud@high"]["SR"] >= 85, f"{s['cloud@high']['SR']:.1f}")
    return checks


def bar_chart(s: dict[str, dict[str, Any]], densities: Sequence[str], policies: Sequence[str],
              path: str | Path, title: str) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    x = np.arange(len(densities))
    width = 0.8 / max(1, len(policies))
    for ax, key, label in ((axes[0], "NS", "NS (%)"),
                           (axes[1], "infractions_per_m", "infractions / m")):
        for k, p in enumerate(policies):
            vals = [s.get(f"{p}@{d}", {}).get(key, np.nan) for d in densities]
            bars = ax.bar(x + (k - (len(policies) - 1) / 2) * width, vals, width, label=p)
            ax.bar_label(bars, fmt="%.0f" if key == "NS" else "%.3f", fontsize=7)
        ax.set_xticks(x, densities)
        ax.set_ylabel(label)
        ax.grid(axis="y", alpha=0.3)
    axes[0].set_ylim(0, 110)
    axes[0].legend(fontsize=8, loc="lower left")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def record_in_manifest(bundle_dir: str | Path, evaluation: dict[str, Any]) -> None:
    """Replace the manifest's ``evaluation`` section (digests recomputed, bundle validated)."""
    from onboard.bundle import rewrite_manifest

    rewrite_manifest(bundle_dir, sections={"evaluation": evaluation})


def parse_extra(text: str) -> tuple[str, str, str]:
    parts = text.split("@")
    if len(parts) != 3 or parts[0] not in POLICIES:
        raise argparse.ArgumentTypeError(
            f"--extra expects POLICY@DENSITY@LATENCY (e.g. cloud@high@gaussian:0.5,0.1), "
            f"got {text!r}")
    return parts[0], parts[1], parts[2]


def evaluate_models(bundle_dir: str | Path, episodes: int = 20,
                    densities: Sequence[str] = DEFAULT_DENSITIES,
                    policies: Sequence[str] = POLICIES, routes: str = "eval", seed: int = 0,
                    workers: int = 1, latency: str = "none",
                    extra: Sequence[tuple[str, str, str]] = (), progress: bool = True,
                    record: bool = True, chart: str | Path | None = None,
                    report_path: str | Path | None = None, twin_config: Any = None,
                    cache: str | Path | None | bool = True) -> dict[str, Any]:
    from onboard.bundle import load_bundle
    from sim.config import DENSITIES

    bundle = load_bundle(bundle_dir)  # fail early, with the loader's message
    for d in [*densities, *(e[1] for e in extra)]:
        if d not in DENSITIES:
            raise ValueError(f"unknown density {d!r}; choose from {', '.join(DENSITIES)}")
    for p in policies:
        if p not in POLICIES:
            raise ValueError(f"unknown policy {p!r}; choose from {', '.join(POLICIES)}")
    jobs = plan_jobs(policies, densities, episodes, extra, latency)
    t0 = time.monotonic()
    if cache is True:
        cache = Path("runs") / f"evaluate_{bundle.name}.episodes.jsonl"
    results = run_jobs(bundle_dir, jobs, routes, seed, workers, progress, twin_config,
                       cache or None)
    seconds = round(time.monotonic() - t0, 1)
    s = summaries(results)
    evaluation = {
        "format": "unilcd-evaluation/1",
        "date": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "routes": routes, "episodes": episodes, "seed": seed, "latency": latency,
        "cloud_mode": "blocking", "densities": {d: DENSITIES[d] for d in densities},
        "policies": list(policies),
        "plan": "episode i: route i mod len(routes), seed seed + i; the same for every policy",
        "summary": s,
        "extra": [{"row": _row(p, d, lat), "policy": p, "density": d, "latency": lat}
                  for p, d, lat in extra],
        "checks": tradeoff_checks(s),
        "seconds": seconds, "workers": workers,
        "command": "python -m offboard evaluate-models " + " ".join(sys.argv[2:])
        if sys.argv[1:2] == ["evaluate-models"] else None,
    }
    evaluation["ok"] = all(c["ok"] for c in evaluation["checks"])
    if chart is None:
        chart = Path(bundle_dir) / "evaluation.png"
    if chart:
        bar_chart(s, densities, policies, chart,
                  f"{bundle.name}: {routes} routes, {episodes} episodes per density, "
                  f"latency {latency}")
        evaluation["chart"] = Path(chart).name if Path(chart).parent == Path(bundle_dir) \
            else str(chart)
    if record:
        record_in_manifest(bundle_dir, evaluation)
    report_path = report_path or Path("runs") / f"evaluate_{bundle.name}.json"
    Path(report_path).parent.mkdir(parents=True, exist_ok=True)
    Path(report_path).write_text(json.dumps(
        {"evaluation": evaluation,
         "episodes": {row: [ep for _, ep, _ in eps] for row, eps in results.items()}},
        indent=1) + "\n")
    evaluation["report"] = str(report_path)
    return evaluation


def format_results(evaluation: dict[str, Any]) -> str:
    from onboard.score.report import format_table

    s = evaluation["summary"]
    rows = {}
    for d, peds in evaluation["densities"].items():
        for p in evaluation["policies"]:
            if f"{p}@{d}" in s:
                rows[f"{p} @ {d} ({peds} peds)"] = s[f"{p}@{d}"]
    for e in evaluation["extra"]:
        if e["row"] in s:
            rows[f"{e['policy']} @ {e['density']}, latency {e['latency']}"] = s[e["row"]]
    lines = [format_table(rows, "modelled"), ""]
    for c in evaluation["checks"]:
        lines.append(f"[{'PASS' if c['ok'] else 'FAIL'}] {c['check']}: {c['detail']}")
    return "\n".join(lines)


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("evaluate-models",
                              help="drive the twin with a bundle's policies, per density",
                              description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("dir", help="model bundle folder, e.g. models/default")
    p.add_argument("--episodes", type=int, default=20, help="episodes per density and policy")
    p.add_argument("--densities", default=",".join(DEFAULT_DENSITIES))
    p.add_argument("--policies", default=",".join(POLICIES))
    p.add_argument("--routes", default="eval", help="route set (default eval)")
    p.add_argument("--seed", type=int, default=0, help="seed of episode 0")
    p.add_argument("--latency", default="none", help="emulated cloud latency of every row")
    p.add_argument("--extra", type=parse_extra, action="append", default=[],
                   metavar="POLICY@DENSITY@LATENCY",
                   help="an extra row, e.g. cloud@high@gaussian:0.5,0.1 (repeatable)")
    p.add_argument("--workers", type=int, default=1, help="parallel twin processes")
    p.add_argument("--no-record", action="store_true",
                   help="do not write the figures into the manifest")
    p.add_argument("--chart", default=None, help="PNG path (default DIR/evaluation.png)")
    p.add_argument("--report", default=None,
                   help="per-episode JSON (default runs/evaluate_<bundle>.json)")
    p.add_argument("--cache", default=None,
                   help="finished episodes, JSON lines (default runs/evaluate_<bundle>."
                        "episodes.jsonl): episodes already there for the same models are reused")
    p.add_argument("--no-cache", action="store_true", help="run every episode afresh")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--json", action="store_true", help="print the evaluation section as JSON")
    p.set_defaults(func=_main)


def _main(args: argparse.Namespace) -> int:
    split = [s.strip() for s in args.densities.split(",") if s.strip()]
    evaluation = evaluate_models(
        args.dir, episodes=args.episodes, densities=split,
        policies=[s.strip() for s in args.policies.split(",") if s.strip()],
        routes=args.routes, seed=args.seed, workers=args.workers, latency=args.latency,
        extra=args.extra, progress=not args.no_progress, record=not args.no_record,
        chart=args.chart, report_path=args.report,
        cache=False if args.no_cache else (args.cache or True))
    if args.json:
        print(json.dumps(evaluation))
    else:
        print(format_results(evaluation))
        print(f"\n{evaluation['seconds']} s; figures in {args.dir}/manifest.json"
              f"{'' if args.no_record else ' (evaluation)'}, chart {evaluation.get('chart')}, "
              f"episodes in {evaluation['report']}")
    return 0
