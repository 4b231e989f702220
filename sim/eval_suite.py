"""``python -m sim eval --suite paper``: the paper's evaluation, every method on the same episodes.

One row per method with the paper's columns (ENS, NS, SR, RC, infractions/m, J/m, FPS, cloud
fraction), each with a 95 % confidence interval over episodes (Student t, sim/stats.py), and its
episodes one by one (``per_episode``: what paired comparisons are computed from), all methods on
the same episodes (routes and seeds of one ``--split``, sim/routes.py: ``validation`` for every
choice, ``evaluation`` for the final tables only), episodes spread over worker processes.
Everything runs in simulated time through the car's own control loop (sim/agent_policy.py): FPS
is modelled. The car's LiDAR safety supervisor is off unless ``--supervisor``: as in the paper,
the router's own effect on safety (calling the cloud when it matters) is what is measured; on
the car the supervisor stays on beneath any router.

Methods (``--methods`` picks a subset):
- ``local``, ``cloud`` (the embedding), ``cloud-raw`` (the raw image): the fixed policies;
- ``periodic2``, ``periodic5``, ``periodic10``: the cloud every N-th tick (any ``periodicN``);
  ``periodic-tuned``: at the period ``offboard tune-baselines`` picked on the validation split;
- ``random``: the cloud with probability = ``unilcd-history``'s cloud fraction on the same
  episodes (it runs after that row; alone, ``--random-p`` sets it);
- ``lidar1.5m``, ``lidar3m``: the cloud while anything is that near in the front sector (any
  ``lidarXm``); ``lidar-tuned``: at the threshold ``offboard tune-baselines`` picked;
- ``selective-query``: the bundle's classifier of "the cloud's action differs from the local
  one by more than a margin" (``offboard train-selective-query``), the strongest learned non-RL
  baseline, at the manifest's threshold (``offboard tune-baselines`` picks it; a candidate
  threshold T runs as ``selective-query@T``);
- ``oracle``: knows that difference (it runs the cloud head on every frame to decide): a
  ceiling, not a baseline;
- ``stall-probe``: a hand rule (probe the cloud while the local head says stop, keep asking
  while the cloud says go; ``onboard.loop.routers.StallProbeRouter``), the k = 0 ablation's teacher;
  ``patient-probe``: the same once a stall has outlasted those the local head clears by itself
  (60 ticks, none in a busy scene), the shipped router's teacher; baselines like the others
  (the router must beat the project's own unprivileged hand rules too);
- ``unilcd`` (k = 0, no history), ``unilcd-history`` (k = 4 + the stall clock: the shipped
  router),
  ``unilcd-additive`` (the additive reward), ``unilcd-network`` (sees RTT and misses): learned
  routers, the bundle's ``router.onnx`` and ``routers/<name>.onnx``.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from onboard.argtypes import non_negative_int
from onboard.loop.routers import LEARNED, TUNED, make_router
from sim.pool import map_jobs

METHODS = ("local", "cloud", "cloud-raw", "periodic2", "periodic5", "periodic10",
           "periodic-tuned", "random", "lidar1.5m", "lidar3m", "lidar-tuned", "selective-query",
           "oracle", "stall-probe", "patient-probe",
           "unilcd",
           "unilcd-history",
           "unilcd-additive", "unilcd-network")
BASELINES = ("local", "cloud", "cloud-raw", "periodic2", "periodic5", "periodic10",
             "periodic-tuned", "random", "lidar1.5m", "lidar3m", "lidar-tuned",
             "selective-query", "stall-probe", "patient-probe")  # not oracle: a ceiling
CANDIDATE = re.compile(r"^(periodic)(\d+)$|^(lidar)(\d+(?:\.\d+)?)m$|^(selective-query)@"
                       r"(0?\.\d+|1(?:\.0*)?|0)$")  # what tuning runs: a family and a value
COLUMNS = ("ENS", "NS", "SR", "RC", "infractions_per_m", "energy_J_per_m", "fps",
           "cloud_fraction")


def family(method: str) -> str:
    """The suite's method a name belongs to, for its place in a table (``periodic7`` ->
    ``periodic10``, ``selective-query@0.3`` -> ``selective-query``); raises on a name the suite
    does not know."""
    if method in METHODS:
        return method
    m = CANDIDATE.match(method)
    if m is None:
        raise ValueError(f"unknown method {method!r}; choose from {', '.join(METHODS)}, "
                         "periodicN, lidarXm or selective-query@T (a threshold in [0, 1])")
    return {"periodic": "periodic10", "lidar": "lidar3m",
            "selective-query": "selective-query"}[next(g for g in m.groups()[::2] if g)]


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


def missing_models(method: str, bundle) -> str | None:
    """Why a method cannot run with this bundle (None: it can)."""
    family(method)  # an unknown name is an error, not a missing model
    if method in TUNED and TUNED[method] not in bundle.manifest.get("baselines", {}):
        return (f"the bundle has no tuned {TUNED[method]} baseline "
                "(`python -m offboard tune-baselines`)")
    if method.startswith("selective-query") and "selective_query" not in bundle.models:
        return "the bundle has no selective_query model (`offboard train-selective-query`)"
    if method == "cloud-raw" and "cloud_raw" not in bundle.models:
        return "the bundle has no cloud_raw model"
    if method in LEARNED and not (bundle.root / LEARNED[method]).is_file():
        return f"the bundle has no {LEARNED[method]} (`offboard train-router`)"
    return None


# -- one episode, in a worker -----------------------------------------------------------------

_WORLDS: dict = {}  # per worker: a twin with and one without LiDAR ray casts
_POLICIES: dict = {}


def reads_ranges(method: str) -> bool:
    """Whether the method's router decides on the LiDAR's ranges (the LiDAR family)."""
    return family(method).startswith("lidar")


def needs_lidar(method: str, setting: Setting) -> bool:
    """Only the supervisor and the LiDAR routers read the scan; without them the twin skips
    its ray casts (the driving is unchanged: tests/sim/test_router_env.py)."""
    return setting.supervisor or reads_ranges(method)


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
            setting.models, router=lambda b, m: make_router(
                method, bundle=b, cloud=m, random_p=setting.random_p),
            payload=payload, supervisor=setting.supervisor, latency=setting.latency,
            mode=setting.mode,
            deadline_s=setting.deadline_s, history=history, name=method)
    return _POLICIES[key]


def run_one(job: tuple[str, Setting, str, int]) -> dict:
    """Run one (method, setting, route, seed) episode; returns its stats as a dict."""
    from dataclasses import asdict, replace

    from sim.config import TwinConfig
    from sim.routes import load_routes
    from sim.runner import run_policy_episode
    from sim.world import TwinWorld

    method, setting, route_name, seed = job
    lidar = needs_lidar(method, setting)
    if lidar not in _WORLDS:
        _WORLDS[lidar] = TwinWorld(replace(TwinConfig(), lidar_scans=lidar))
    route = {r.name: r for r in load_routes(setting.routes)}[route_name]
    policy = _policy(method, setting)
    policy.seed_episodes(seed)
    rec = run_policy_episode(_WORLDS[lidar], policy, route, seed, setting.pedestrians)
    return {"method": method, "route": route_name, "seed": seed, "reason": rec.reason,
            "steps": rec.steps, "sim_time_s": rec.sim_time_s,
            "moved_last_m": moved_last_m(rec.trajectory, STUCK_WINDOW_S), **asdict(rec.stats)}


# why an episode that missed the goal missed it: a time-out whose car moved less than STUCK_M in
# its last STUCK_WINDOW_S was stuck (a deadlock); any other time-out was too slow
STUCK_WINDOW_S = 10.0
STUCK_M = 0.5
ENDINGS = {"goal": "goal", "collision": "collision", "deviation": "off route"}


def moved_last_m(trajectory, window_s: float) -> float:
    """How far the car got (straight line) over the episode's last ``window_s`` of its
    (t, x, y, cloud) trajectory."""
    import numpy as np

    tr = np.asarray(trajectory, dtype=float)
    if len(tr) < 2:
        return 0.0
    start = tr[np.searchsorted(tr[:, 0], tr[-1, 0] - window_s)]
    return float(np.hypot(*(tr[-1, 1:3] - start[1:3])))


def ending(e: dict) -> str:
    """How an episode ended, for the tables: goal, collision, off route, stuck or slow (a
    time-out; "time-out" for an episode recorded before the last stretch was kept)."""
    if e["reason"] in ENDINGS:
        return ENDINGS[e["reason"]]
    if e["reason"] != "timeout":
        return e["reason"]
    moved = e.get("moved_last_m")
    if moved is None:
        return "time-out"
    return "stuck" if moved < STUCK_M else "slow"


# -- rows -------------------------------------------------------------------------------------

def episode_row(e: dict) -> dict:
    """One episode as the tables keep it (``per_episode``): who, how it ended, its scores."""
    from onboard.score.metrics import MIN_DISTANCE_M, EpisodeStats, episode_metrics

    s = EpisodeStats(**{k: e[k] for k in EpisodeStats.__dataclass_fields__})
    m = episode_metrics(s)
    goal = e["reason"] == "goal"
    out = {"route": e["route"], "seed": e["seed"], "reason": e["reason"], "ending": ending(e),
           "moved_last_m": e.get("moved_last_m"), "steps": e["steps"],
           "ENS": m.ENS, "NS": m.NS, "SR": m.SR, "RC": m.RC,
           "time_to_goal_s": e["sim_time_s"] if goal else None,
           "infractions": s.collisions, "infractions_per_m": m.infractions_per_m,
           "J": s.energy_J, "J_per_m": s.energy_J / max(s.distance_m, MIN_DISTANCE_M),
           "cloud_fraction": m.cloud_fraction}
    return {k: round(v, 6) if isinstance(v, float) else v for k, v in out.items()}


def split_name(routes: str) -> str:
    """The protocol's split a route set belongs to (``custom`` for a route file of one's own)."""
    from sim.routes import SPLITS

    return next((s.name for s in SPLITS.values() if s.routes == routes), "custom")


def row(method: str, episodes: list[dict], routes: str) -> dict:
    """A method's row: the paper's columns with intervals, how episodes ended, every episode."""
    from onboard.score.metrics import EpisodeStats, episode_metrics, summarize
    from sim.stats import mean_ci95

    stats = [EpisodeStats(**{k: e[k] for k in EpisodeStats.__dataclass_fields__})
             for e in episodes]
    s = summarize(stats)
    per = [vars(episode_metrics(x)) for x in stats]
    out = {"method": method, "split": split_name(routes),
           **{k: round(float(s[k]), 6) for k in COLUMNS}, "episodes": len(stats)}
    out["ci95"] = {k: round(mean_ci95([p[k] for p in per]), 6) for k in COLUMNS}
    out["ends"] = {r: sum(e["reason"] == r for e in episodes)
                   for r in sorted({e["reason"] for e in episodes})}
    endings = [ending(e) for e in episodes]
    out["endings"] = {r: endings.count(r) for r in sorted(set(endings))}
    out["per_episode"] = [episode_row(e) for e in sorted(episodes,
                                                         key=lambda e: (e["seed"], e["route"]))]
    return out


# -- the suite --------------------------------------------------------------------------------

def plan(routes: str, episodes: int, seeds: list[int]) -> list[tuple[str, int]]:
    """(route, seed) pairs: per seed base s, ``episodes`` episodes with seeds 1000 s + i."""
    from onboard.loop.episodes import episode_plan
    from sim.routes import SEED_STRIDE, load_routes

    if episodes > SEED_STRIDE:
        raise ValueError(f"at most {SEED_STRIDE} episodes per seed base (the next base's "
                         f"episodes start {SEED_STRIDE} seeds on), got {episodes}")
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"seed bases {seeds} repeat one: its episodes would count twice")
    names = [r.name for r in load_routes(routes)]
    return [pair for s in seeds for pair in episode_plan(names, episodes, SEED_STRIDE * s)]


def split_plan(split: str, episodes: int, seeds: list[int] | None = None
               ) -> list[tuple[str, int]]:
    """The episodes of a split: its routes, its seed bases unless ``seeds`` are given."""
    from sim.routes import split_of

    sp = split_of(split)
    return plan(sp.routes, episodes, list(seeds) if seeds is not None else list(sp.seeds))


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
    return sorted(rows, key=lambda r: method_rank(r["method"]))


def method_rank(method: str) -> tuple[int, str]:
    """Where a method's row goes in a table: the suite's order, candidates beside their kind."""
    return METHODS.index(family(method)), method


def _run(methods: list[str], setting: Setting, pairs, workers: int, progress: bool
         ) -> list[dict]:
    jobs = [(m, setting, r, s) for m in methods for r, s in pairs]
    results: list[dict] = []
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(jobs), desc="episodes", unit="ep", file=sys.stderr)
    for r in map_jobs(run_one, jobs, workers):
        results.append(r)
        if bar:
            bar.update()
    if bar:
        bar.close()
    return [row(m, [r for r in results if r["method"] == m], setting.routes) for m in methods]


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


EPISODE_KEY = {"cloud_fraction": "cloud_fraction", "energy_J_per_m": "J_per_m"}


def plot(rows: list[dict], path: str | Path, title: str) -> Path:
    """NS against cloud fraction and against J/m; every router a point with its 95 % interval
    and its episodes faint around it, the fixed-rate routers' curve drawn (so learning can be
    compared with picking a rate)."""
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
            bar = ax.errorbar(r[key], r["NS"], yerr=r["ci95"]["NS"], fmt="*" if learned else "o",
                              ms=11 if learned else 6, capsize=2)
            per = r.get("per_episode", [])
            if per:  # every episode, faint, in the method's colour
                ax.scatter([e[EPISODE_KEY[key]] for e in per], [e["NS"] for e in per], s=7,
                           alpha=0.25, color=bar[0].get_color(), linewidths=0)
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
    from sim.routes import split_of

    c = condition(args.condition)
    latency = args.latency if args.latency is not None else c.latency
    mode = args.cloud_mode if args.cloud_mode is not None else c.mode
    deadline = args.deadline_ms / 1000 if args.deadline_ms is not None else c.deadline_s
    routes = split_of(args.split).routes
    s = Setting(str(Path(args.models).resolve()), pedestrians_of(args), routes, latency,
                mode, deadline, args.random_p, args.supervisor)
    return s, {"name": args.condition, "latency": latency, "mode": mode,
               "deadline_ms": round(deadline * 1000, 3), "density": args.density,
               "supervisor": args.supervisor,
               "pedestrians": s.pedestrians, "split": args.split, "routes": routes}


def runnable(models: str) -> list[str]:
    """Every method the bundle can run; the others are named on stderr (asked for by name,
    a method the bundle cannot run is an error instead)."""
    from onboard.bundle import load_bundle

    bundle = load_bundle(models)
    out = []
    for m in METHODS:
        why = missing_models(m, bundle)
        if why:
            print(f"sim eval: leaving out {m}: {why}", file=sys.stderr)
        else:
            out.append(m)
    return out


def cmd_eval(args: argparse.Namespace) -> int:
    from sim.routes import split_of

    if args.suite != "paper":
        raise ValueError(f"unknown suite {args.suite!r}; there is 'paper'")
    setting, cond = setting_from(args)
    pairs = split_plan(args.split, args.episodes, args.seeds)
    seeds = args.seeds if args.seeds is not None else list(split_of(args.split).seeds)
    t0 = time.monotonic()
    rows = evaluate(args.methods or runnable(setting.models), setting, pairs, args.workers,
                    not args.no_progress)
    doc = {"condition": {**cond, "episodes": len(pairs), "seeds": seeds,
                         "seconds": round(time.monotonic() - t0, 1), "timing": "modelled"},
           "rows": rows}
    if args.table:
        Path(args.table).parent.mkdir(parents=True, exist_ok=True)
        Path(args.table).write_text(markdown(rows, doc["condition"]) + "\n")
    if args.plot:
        plot(rows, args.plot, f"{cond['name']}, {cond['density']} ({cond['pedestrians']} "
                              f"pedestrians), {args.split} split, {len(pairs)} episodes")
    if args.json:
        print(json.dumps(doc))
    else:
        print(format_rows(rows))
    return 0


class Refused(argparse.Action):
    """A flag other commands take that this suite would not apply: an error saying why, never
    silently ignored (so nobody believes a run used a camera or speed it did not)."""

    def __init__(self, option_strings, dest, why: str, **kw) -> None:
        super().__init__(option_strings, dest, nargs="?", help=argparse.SUPPRESS, **kw)
        self.why = why

    def __call__(self, parser, namespace, values, option_string=None) -> None:
        parser.error(f"{option_string} is not applied by the suite: {self.why}")


REFUSED_FLAGS = {
    "--seed": "its episodes are the split's (route, seed) pairs; pick seed bases with --seeds",
    "--routes": "the routes are the split's (--split train, validation or evaluation)",
    "--camera": "every episode uses the twin's default camera (sim/config.py TwinConfig)",
    "--max-speed": "every episode uses the twin's default car (sim/config.py TwinConfig)",
}


def register(sub) -> None:
    from sim.args import add_density_args
    from sim.conditions import CONDITIONS
    from sim.routes import SPLITS

    p = sub.add_parser("eval", help="the paper's evaluation suite: every method, same episodes",
                       description=__doc__.split("\n\n")[0], allow_abbrev=False)
    p.add_argument("--suite", default="paper", help="the suite (paper)")
    p.add_argument("--split", default="evaluation", choices=list(SPLITS),
                   help="whose routes and seeds: validation for every choice, evaluation for "
                        "the final tables only (default %(default)s; sim/routes.py)")
    p.add_argument("--models", default="models/default", help="model bundle")
    p.add_argument("--episodes", type=non_negative_int, default=10,
                   help="episodes per seed base")
    p.add_argument("--seeds", default=None, type=lambda s: [int(v) for v in s.split(",")],
                   help="comma-separated seed bases (episode seeds 1000 s + i; default the "
                        + "split's: " + "; ".join(f"{k} {','.join(map(str, v.seeds))}"
                                                  for k, v in SPLITS.items()) + ")")
    add_density_args(p)
    p.add_argument("--condition", default="none", choices=list(CONDITIONS),
                   help="named network condition (sim/conditions.py)")
    p.add_argument("--latency", default=None, help="override the condition's latency")
    p.add_argument("--cloud-mode", default=None, choices=["deadline", "blocking", "sync"])
    p.add_argument("--deadline-ms", type=float, default=None)
    p.add_argument("--methods", default=None,
                   type=lambda s: [m for m in s.split(",") if m],
                   help=f"comma-separated subset of {', '.join(METHODS)}; or a candidate "
                        "periodicN, lidarXm, selective-query@T (default: every method the "
                        "bundle can run)")
    p.add_argument("--random-p", type=float, default=0.3,
                   help="random's cloud probability when unilcd-history is not run with it")
    p.add_argument("--supervisor", action="store_true",
                   help="run every method with the car's LiDAR safety supervisor (default off)")
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    p.add_argument("--table", default=None, metavar="FILE.md", help="write a markdown table")
    p.add_argument("--plot", default=None, metavar="FILE.png", help="NS vs cloud fraction, J/m")
    p.add_argument("--json", action="store_true")
    p.add_argument("--no-progress", action="store_true")
    for flag, why in REFUSED_FLAGS.items():
        p.add_argument(flag, action=Refused, why=why)
    p.set_defaults(func=cmd_eval)
