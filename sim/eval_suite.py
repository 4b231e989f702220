"""``python -m sim eval --suite paper``: the paper's evaluation, every method on the same episodes.

One row per method with the paper's columns (ENS, NS, SR, RC, infractions/m, J/m, FPS, cloud
fraction), each with a 95 % confidence interval over episodes (Student t), all methods on the
same episodes (routes and seeds), episodes spread over worker processes. Everything runs in
simulated time through the car's own control loop (sim/agent_policy.py): FPS is modelled. The
car's LiDAR safety supervisor is off unless ``--supervisor``: as in the paper, the router's own
effect on safety (calling the cloud when it matters) is what is measured; on the car the
supervisor stays on beneath any router.

Methods (``--methods`` picks a subset):
- ``local``, ``cloud`` (the embedding), ``cloud-raw`` (the raw image): the fixed policies;
- ``periodic2``, ``periodic5``, ``periodic10``: the cloud every N-th tick;
- ``random``: the cloud with probability = ``unilcd-history``'s cloud fraction on the same
  episodes (it runs after that row; alone, ``--random-p`` sets it);
- ``lidar1.5m``, ``lidar3m``: the cloud while anything is that near in the front sector;
- ``selective-query``: the bundle's classifier of "the cloud's action differs from the local
  one by more than a margin" (``offboard train-selective-query``), the strongest learned non-RL
  baseline;
- ``oracle``: knows that difference (it runs the cloud head on every frame to decide): a
  ceiling, not a baseline;
- ``stall-probe``: a hand rule (probe the cloud while the local head says stop, keep asking
  while the cloud says go; ``onboard.loop.routers.StallProbeRouter``), the k = 0 ablation's teacher;
  ``patient-probe``: the same once a stall has outlasted those the local head clears by itself
  (60 ticks, none in a busy scene), the shipped router's teacher; references, not baselines;
- ``unilcd`` (k = 0, no history), ``unilcd-history`` (k = 4 + the stall clock: the shipped
  router),
  ``unilcd-additive`` (the additive reward), ``unilcd-network`` (sees RTT and misses): learned
  routers, the bundle's ``router.onnx`` and ``routers/<name>.onnx``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sim.args import non_negative_int

METHODS = ("local", "cloud", "cloud-raw", "periodic2", "periodic5", "periodic10", "random",
           "lidar1.5m", "lidar3m", "selective-query", "oracle", "stall-probe", "patient-probe",
           "unilcd",
           "unilcd-history",
           "unilcd-additive", "unilcd-network")
BASELINES = ("local", "cloud", "cloud-raw", "periodic2", "periodic5", "periodic10", "random",
             "lidar1.5m", "lidar3m", "selective-query")
LEARNED = {"unilcd": "routers/unilcd.onnx", "unilcd-history": "router.onnx",
           "unilcd-additive": "routers/unilcd-additive.onnx",
           "unilcd-network": "routers/unilcd-network.onnx"}
ORACLE_MARGIN = 0.15  # |a_cloud - a_local|_1 in normalised action units
COLUMNS = ("ENS", "NS", "SR", "RC", "infractions_per_m", "energy_J_per_m", "fps",
           "cloud_fraction")
T95 = {1: 12.71, 2: 4.30, 3: 3.18, 4: 2.78, 5: 2.57, 6: 2.45, 7: 2.36, 8: 2.31, 9: 2.26,
       10: 2.23, 12: 2.18, 15: 2.13, 20: 2.09, 25: 2.06, 30: 2.04}


@dataclass(frozen=True)
class Setting:
    """What every episode of a run shares."""

    models: str
    pedestrians: int
    routes: str
    latency: str
    mode: str
    deadline_s: float
    random_p: float = 0.0
    supervisor: bool = False  # the paper's routers carry their own safety (see the docstring)


class OracleRouter:
    """Cloud exactly when the cloud's action differs from the local one by more than
    ``margin`` (it asks the cloud head first: privileged, a ceiling for any router)."""

    def __init__(self, cloud, margin: float = ORACLE_MARGIN) -> None:
        self.cloud, self.margin = cloud, margin  # the agent's EmulatedCloud
        self.name = f"oracle{margin:g}"

    def reset(self) -> None:
        pass

    def decide(self, x) -> bool:
        a_cloud = self.cloud.answer(x.embedding, x.goal)  # as the cloud would get it
        return float(np.abs(a_cloud - x.local_action).sum()) > self.margin


def make_router(method: str, bundle, cloud, setting: Setting):
    from onboard.loop.routers import (
        CloudRouter,
        LidarProximityRouter,
        LocalRouter,
        OnnxRouter,
        PeriodicRouter,
        RandomRouter,
        SelectiveQueryRouter,
        StallProbeRouter,
        patient_probe,
    )

    if method in ("local",):
        return LocalRouter()
    if method in ("cloud", "cloud-raw"):
        return CloudRouter()
    if method.startswith("periodic"):
        return PeriodicRouter(int(method[len("periodic"):]))
    if method.startswith("lidar"):
        return LidarProximityRouter(float(method[len("lidar"):-1]))
    if method == "random":
        return RandomRouter(setting.random_p)
    if method == "selective-query":
        entry = bundle.manifest["models"]["selective_query"]
        return SelectiveQueryRouter(bundle.model("selective_query"), entry.get("threshold", 0.5))
    if method == "oracle":
        return OracleRouter(cloud)
    if method == "stall-probe":
        return StallProbeRouter()
    if method == "patient-probe":
        return patient_probe()
    if method in LEARNED:
        path = bundle.root / LEARNED[method]
        return OnnxRouter.from_file(path)
    raise ValueError(f"unknown method {method!r}; choose from {', '.join(METHODS)}")


def missing_models(method: str, bundle) -> str | None:
    """Why a method cannot run with this bundle (None: it can)."""
    if method == "selective-query" and "selective_query" not in bundle.models:
        return "the bundle has no selective_query model (`offboard train-selective-query`)"
    if method == "cloud-raw" and "cloud_raw" not in bundle.models:
        return "the bundle has no cloud_raw model"
    if method in LEARNED and not (bundle.root / LEARNED[method]).is_file():
        return f"the bundle has no {LEARNED[method]} (`offboard train-router`)"
    return None


# -- one episode, in a worker -----------------------------------------------------------------

_WORLDS: dict = {}  # per worker: a twin with and one without LiDAR ray casts
_POLICIES: dict = {}


def needs_lidar(method: str, setting: Setting) -> bool:
    """Only the supervisor and the LiDAR routers read the scan; without them the twin skips
    its ray casts (the driving is unchanged: tests/sim/test_router_env.py)."""
    return setting.supervisor or method.startswith("lidar")


def _policy(method: str, setting: Setting):
    from sim.agent_policy import AgentPolicy

    key = (method, setting)
    if key not in _POLICIES:
        history = 4
        if method in LEARNED:
            from onboard.bundle import load_bundle
            from onboard.loop.routers import read_sidecar

            side = read_sidecar(load_bundle(setting.models).root / LEARNED[method])
            history = side["observation"]["history"]
        payload = "image" if method == "cloud-raw" else "embedding"
        _POLICIES[key] = AgentPolicy(
            setting.models, router=lambda b, m: make_router(method, b, m, setting),
            payload=payload, supervisor=setting.supervisor, latency=setting.latency,
            mode=setting.mode,
            deadline_s=setting.deadline_s, history=history, name=method)
    return _POLICIES[key]


def run_one(job: tuple[str, Setting, str, int]) -> dict:
    """Run one (method, setting, route, seed) episode; returns its stats as a dict."""
    from dataclasses import asdict, replace

    from sim.config import TwinConfig
    from sim.routes import load_routes
    from sim.runner import run_episode
    from sim.world import TwinWorld

    method, setting, route_name, seed = job
    lidar = needs_lidar(method, setting)
    if lidar not in _WORLDS:
        _WORLDS[lidar] = TwinWorld(replace(TwinConfig(), lidar_scans=lidar))
    route = {r.name: r for r in load_routes(setting.routes)}[route_name]
    policy = _policy(method, setting)
    policy.seed_episodes(seed)
    rec = run_episode(_WORLDS[lidar], policy, route, seed, setting.pedestrians)
    return {"method": method, "route": route_name, "seed": seed, "reason": rec.reason,
            **asdict(rec.stats)}


# -- statistics -------------------------------------------------------------------------------

def ci95(values: list[float]) -> float:
    """Half-width of the 95 % confidence interval of the mean (Student t)."""
    n = len(values)
    if n < 2:
        return float("nan")
    df = n - 1
    t = T95[max(k for k in T95 if k <= df)] if df <= max(T95) else 1.96
    return float(t * np.std(values, ddof=1) / math.sqrt(n))


def row(method: str, episodes: list[dict]) -> dict:
    from onboard.score.metrics import EpisodeStats, episode_metrics, summarize

    stats = [EpisodeStats(**{k: e[k] for k in EpisodeStats.__dataclass_fields__})
             for e in episodes]
    s = summarize(stats)
    per = [vars(episode_metrics(x)) for x in stats]
    out = {"method": method, **{k: round(float(s[k]), 6) for k in COLUMNS},
           "episodes": len(stats)}
    out["ci95"] = {k: round(ci95([p[k] for p in per]), 6) for k in COLUMNS}
    out["ends"] = {r: sum(e["reason"] == r for e in episodes)
                   for r in sorted({e["reason"] for e in episodes})}
    return out


# -- the suite --------------------------------------------------------------------------------

def plan(routes: str, episodes: int, seeds: list[int]) -> list[tuple[str, int]]:
    """(route, seed) pairs: per seed s, ``episodes`` episodes with seeds 1000 s + i."""
    from onboard.loop.episodes import episode_plan
    from sim.routes import load_routes

    names = [r.name for r in load_routes(routes)]
    return [pair for s in seeds for pair in episode_plan(names, episodes, 1000 * s)]


def evaluate(methods: list[str], setting: Setting, pairs: list[tuple[str, int]], workers: int,
             progress: bool = True) -> list[dict]:
    """Rows for ``methods`` (``random`` after ``unilcd-history``, at its cloud fraction)."""
    from onboard.bundle import load_bundle

    bundle = load_bundle(setting.models)
    for m in methods:
        why = missing_models(m, bundle)
        if why:
            raise ValueError(f"method {m}: {why}")
    first = [m for m in methods if m != "random"]
    rows = _run(first, setting, pairs, workers, progress)
    if "random" in methods:
        by = {r["method"]: r for r in rows}
        p = by["unilcd-history"]["cloud_fraction"] if "unilcd-history" in by else \
            setting.random_p
        from dataclasses import replace

        rows += _run(["random"], replace(setting, random_p=round(p, 4)), pairs, workers,
                     progress)
    order = {m: i for i, m in enumerate(METHODS)}
    return sorted(rows, key=lambda r: order[r["method"]])


def _run(methods: list[str], setting: Setting, pairs, workers: int, progress: bool
         ) -> list[dict]:
    jobs = [(m, setting, r, s) for m in methods for r, s in pairs]
    results: list[dict] = []
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(jobs), desc="episodes", unit="ep", file=sys.stderr)
    if workers > 1:
        with ProcessPoolExecutor(workers) as pool:
            for r in pool.map(run_one, jobs, chunksize=1):
                results.append(r)
                if bar:
                    bar.update()
    else:
        for j in jobs:
            results.append(run_one(j))
            if bar:
                bar.update()
    if bar:
        bar.close()
    return [row(m, [r for r in results if r["method"] == m]) for m in methods]


def format_rows(rows: list[dict]) -> str:
    from onboard.score.report import format_table

    return format_table({r["method"]: r for r in rows}, "modelled")


def markdown(rows: list[dict], condition: dict) -> str:
    head = ("| method | ENS | NS | SR | RC | infr/m | J/m | FPS | cloud | episodes |\n"
            "|---|---|---|---|---|---|---|---|---|---|")
    lines = [head]
    for r in rows:
        c = r["ci95"]
        lines.append(
            f"| {r['method']} | {r['ENS']:.2f} ± {c['ENS']:.2f} | {r['NS']:.2f} ± "
            f"{c['NS']:.2f} | {r['SR']:.1f} | {r['RC']:.2f} | {r['infractions_per_m']:.4f} | "
            f"{r['energy_J_per_m']:.2f} | {r['fps']:.1f} | {r['cloud_fraction']:.1%} | "
            f"{r['episodes']} |")
    lines.append(f"\nCondition: {json.dumps(condition)}. FPS modelled in simulated time; "
                 "± is the 95 % confidence interval over episodes.")
    return "\n".join(lines)


def plot(rows: list[dict], path: str | Path, title: str) -> Path:
    """NS against cloud fraction and against J/m; every router a point, the fixed-rate
    routers' curve drawn (so learning can be compared with picking a rate)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fixed = ("local", "periodic10", "periodic5", "periodic2", "cloud")
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    for ax, key, label in ((axes[0], "cloud_fraction", "cloud fraction"),
                           (axes[1], "energy_J_per_m", "J/m")):
        curve = sorted((r[key], r["NS"]) for r in rows if r["method"] in fixed)
        if curve:
            ax.plot(*zip(*curve, strict=True), "-", color="0.6", lw=1.5,
                    label="fixed rate (local, periodic, cloud)")
        for r in rows:
            learned = r["method"].startswith("unilcd")
            ax.errorbar(r[key], r["NS"], yerr=r["ci95"]["NS"], fmt="*" if learned else "o",
                        ms=11 if learned else 6, capsize=2)
            ax.annotate(r["method"], (r[key], r["NS"]), fontsize=7, xytext=(3, 3),
                        textcoords="offset points")
        ax.set_xlabel(label)
        ax.set_ylabel("NS")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7, loc="lower right")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def setting_from(args: argparse.Namespace) -> tuple[Setting, dict]:
    from sim.args import pedestrians_of
    from sim.conditions import condition

    c = condition(args.condition)
    latency = args.latency if args.latency is not None else c.latency
    mode = args.cloud_mode if args.cloud_mode is not None else c.mode
    deadline = args.deadline_ms / 1000 if args.deadline_ms is not None else c.deadline_s
    s = Setting(str(Path(args.models).resolve()), pedestrians_of(args), args.routes, latency,
                mode, deadline, args.random_p, args.supervisor)
    return s, {"name": args.condition, "latency": latency, "mode": mode,
               "deadline_ms": round(deadline * 1000, 3), "density": args.density,
               "supervisor": args.supervisor,
               "pedestrians": s.pedestrians, "routes": args.routes}


def cmd_eval(args: argparse.Namespace) -> int:
    if args.suite != "paper":
        raise ValueError(f"unknown suite {args.suite!r}; there is 'paper'")
    setting, cond = setting_from(args)
    pairs = plan(args.routes, args.episodes, args.seeds)
    t0 = time.monotonic()
    rows = evaluate(args.methods, setting, pairs, args.workers, not args.no_progress)
    doc = {"condition": {**cond, "episodes": len(pairs), "seeds": args.seeds,
                         "seconds": round(time.monotonic() - t0, 1), "timing": "modelled"},
           "rows": rows}
    if args.table:
        Path(args.table).parent.mkdir(parents=True, exist_ok=True)
        Path(args.table).write_text(markdown(rows, doc["condition"]) + "\n")
    if args.plot:
        plot(rows, args.plot, f"{cond['name']}, {cond['density']} ({cond['pedestrians']} "
                              f"pedestrians), {len(pairs)} episodes")
    if args.json:
        print(json.dumps(doc))
    else:
        print(format_rows(rows))
    return 0


def register(sub) -> None:
    from sim.args import add_world_args
    from sim.conditions import CONDITIONS

    p = sub.add_parser("eval", help="the paper's evaluation suite: every method, same episodes",
                       description=__doc__.split("\n\n")[0])
    p.add_argument("--suite", default="paper", help="the suite (paper)")
    p.add_argument("--models", default="models/default", help="model bundle")
    p.add_argument("--episodes", type=non_negative_int, default=10, help="episodes per seed")
    p.add_argument("--seeds", default=[0, 1], type=lambda s: [int(v) for v in s.split(",")],
                   help="comma-separated seed bases (episode seeds 1000 s + i)")
    p.add_argument("--condition", default="none", choices=list(CONDITIONS),
                   help="named network condition (sim/conditions.py)")
    p.add_argument("--latency", default=None, help="override the condition's latency")
    p.add_argument("--cloud-mode", default=None, choices=["deadline", "blocking", "sync"])
    p.add_argument("--deadline-ms", type=float, default=None)
    p.add_argument("--methods", default=list(METHODS),
                   type=lambda s: [m for m in s.split(",") if m],
                   help=f"comma-separated subset of {', '.join(METHODS)}")
    p.add_argument("--random-p", type=float, default=0.3,
                   help="random's cloud probability when unilcd-history is not run with it")
    p.add_argument("--supervisor", action="store_true",
                   help="run every method with the car's LiDAR safety supervisor (default off)")
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    p.add_argument("--table", default=None, metavar="FILE.md", help="write a markdown table")
    p.add_argument("--plot", default=None, metavar="FILE.png", help="NS vs cloud fraction, J/m")
    p.add_argument("--json", action="store_true")
    p.add_argument("--no-progress", action="store_true")
    add_world_args(p)
    p.set_defaults(func=cmd_eval)
    p.set_defaults(routes="eval")
