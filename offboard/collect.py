"""``python -m offboard collect``: record expert runs in the twin as an imitation-learning dataset.

    python -m offboard collect --episodes 48 --densities low,medium,high,crowd --routes train \\
        --out data/expert

Episode ``i`` of the plan drives density ``densities[i % D]`` on route ``routes[(i // D) % R]`` with
seed ``seed + i``, so a plan is reproducible and densities are balanced. Each episode is written as
it finishes (offboard.dataset: ``episodes/ep_00000.npz`` + ``manifest.json``); re-running the same
command skips the episodes already on disk (resume), and a larger ``--episodes`` extends the
dataset. ``--workers`` runs episodes in parallel processes (one twin each).

``--steer-noise`` perturbs the *executed* steering with temporally correlated noise (DART-style)
while the dataset keeps the expert's clean label, so the policies also learn to recover from
off-route states they would otherwise never see.

``--driver DIR`` is DAgger (Ross et al., 2011): a learned policy of the bundle DIR
(``--driver-policy``, default ``cloud``) drives each tick with probability 1 - ``--beta`` while
the expert labels every frame, so the data covers the states the *learner* gets itself into (a
false halt that never ends, a late swerve) with the expert's answer for them. Train on it
together with the expert folder with ``train-policies --data EXPERT --extra-data DAGGER``.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import platform
import sys
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from offboard.dataset import (
    FORMAT,
    DatasetError,
    new_manifest,
    read_manifest,
    write_episode,
    write_manifest,
)
from sim.pool import map_jobs


@dataclass(frozen=True)
class CollectPlan:
    episodes: int
    densities: tuple[str, ...]
    routes: str
    seed: int = 0
    steer_noise_rad: float = 0.0
    noise_tau_s: float = 0.5
    every: int = 1  # record every k-th control tick
    driver: str | None = None  # DAgger: a bundle whose learned policy drives (None: the expert)
    driver_policy: str = "cloud"
    beta: float = 0.5  # DAgger: probability that the expert, not the learner, drives a tick

    def episode(self, i: int, route_names: list[str]) -> dict[str, Any]:
        d = len(self.densities)
        return {"index": i, "density": self.densities[i % d],
                "route": route_names[(i // d) % len(route_names)], "seed": self.seed + i}


class _NoisyExpert:
    """The expert, with its executed steering perturbed, or (DAgger) a learner driving some ticks;
    ``label`` keeps the expert's clean command and ``learner_drove`` who drove the last tick."""

    def __init__(self, expert: Any, std: float, tau_s: float, dt: float, seed: int,
                 learner: Any = None, beta: float = 1.0) -> None:
        self.expert, self.std = expert, std
        self.learner, self.beta = learner, beta
        self.name, self.payload_bytes = expert.name, expert.payload_bytes
        self.alpha = float(np.exp(-dt / tau_s)) if tau_s > 0 else 0.0
        self.rng = np.random.default_rng([seed, 11])
        self.noise = 0.0
        self.label = None
        self.learner_drove = False

    def reset(self, world: Any) -> None:
        self.expert.reset(world)
        if self.learner is not None:
            self.learner.reset(world)
        self.noise = 0.0

    def act(self, obs: Any) -> Any:
        decision = self.expert.act(obs)  # every tick: the expert's halt state must stay current
        self.label = decision.command
        self.learner_drove = False
        if self.learner is not None:
            learned = self.learner.act(obs)  # every tick too: its history stays current
            if self.rng.random() >= self.beta:
                self.learner_drove = True
                return learned
        if self.std <= 0:
            return decision
        self.noise = (self.alpha * self.noise
                      + np.sqrt(1 - self.alpha**2) * self.rng.normal(0.0, self.std))
        cmd = replace(decision.command, steering_rad=decision.command.steering_rad + self.noise)
        return replace(decision, command=cmd)


def expert_blocked(expert: Any) -> bool:
    """Whether the expert is halting for a pedestrian at this tick (``Expert.blocked``)."""
    return bool(expert.blocked)


def record_episode(world: Any, plan: CollectPlan, job: dict[str, Any], routes: dict[str, Any]
                   ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Drive one expert episode; returns the arrays and the episode's manifest entry."""
    from sim.config import pedestrian_count
    from sim.expert import Expert
    from sim.runner import run_policy_episode

    car = world.cfg.car
    expert = Expert()
    learner = None
    if plan.driver is not None:
        from sim.agent_policy import make_bundle_policy

        learner = make_bundle_policy(plan.driver_policy, plan.driver, seed=job["seed"])
    policy = _NoisyExpert(expert, plan.steer_noise_rad, plan.noise_tau_s, world.cfg.dt,
                          job["seed"], learner=learner, beta=plan.beta)
    rows: dict[str, list] = {k: [] for k in ("images", "goals", "actions", "ranges", "poses",
                                             "speeds", "t", "blocked")}
    learner_ticks = [0]
    tick = [0]

    def on_step(ep: Any) -> None:
        obs = ep.previous  # what the expert decided on
        k = tick[0]
        tick[0] += 1
        learner_ticks[0] += policy.learner_drove
        if k % plan.every:
            return
        label = policy.label
        rows["images"].append(obs.image.rgb)
        rows["goals"].append(obs.goal)
        rows["actions"].append((np.clip(label.steering_rad / car.max_steering_rad, -1, 1),
                                np.clip(label.speed_mps / car.max_speed_mps, 0, 1)))
        rows["ranges"].append(obs.scan.ranges)
        p = obs.truth
        rows["poses"].append((p.x, p.y, p.yaw))
        rows["speeds"].append(p.speed_mps)
        rows["t"].append(obs.t)
        rows["blocked"].append(expert_blocked(expert))

    peds = pedestrian_count(job["density"], None)
    rec = run_policy_episode(world, policy, routes[job["route"]], job["seed"], peds,
                             on_step=on_step)
    arrays = {k: np.asarray(v) for k, v in rows.items()}
    m = rec.to_json()
    entry = {**job, "pedestrians": peds, "steps": len(arrays["images"]), "ticks": rec.steps,
             "reason": rec.reason, "RC": m.get("RC"), "SR": m.get("SR"),
             "collisions": m.get("collisions"), "NS": m.get("NS"),
             "blocked_frac": round(float(arrays["blocked"].mean()), 4) if len(arrays["blocked"])
             else 0.0,
             "learner_frac": round(learner_ticks[0] / max(1, tick[0]), 4)}
    return arrays, entry


# -- parallel workers ------------------------------------------------------------------------------

_WORKER: dict[str, Any] = {}


def _worker_init(plan: CollectPlan, out: str, twin_config: Any) -> None:
    from sim.routes import load_routes
    from sim.world import TwinWorld

    _WORKER.update(plan=plan, out=out, world=TwinWorld(twin_config),
                   routes={r.name: r for r in load_routes(plan.routes)})


def _worker_run(job: dict[str, Any]) -> dict[str, Any]:
    arrays, entry = record_episode(_WORKER["world"], _WORKER["plan"], job, _WORKER["routes"])
    if entry["steps"] == 0:
        raise RuntimeError(f"episode {job['index']} recorded no frames")
    entry["file"] = write_episode(_WORKER["out"], job["index"], arrays)
    return entry


def collect(plan: CollectPlan, out: str | Path, workers: int = 1, progress: bool = True,
            twin_config: Any = None) -> dict[str, Any]:
    """Record the plan's missing episodes into ``out``; returns the manifest."""
    from sim.config import DENSITIES, TwinConfig
    from sim.expert import ExpertParams
    from sim.routes import load_routes

    out = Path(out)
    for d in plan.densities:
        if d not in DENSITIES:
            raise ValueError(f"unknown density {d!r}; choose from {', '.join(DENSITIES)}")
    if plan.driver is not None:
        _check_driver(plan)
    twin_config = twin_config or TwinConfig()
    if not twin_config.render:
        raise ValueError("collect needs camera frames: the twin config has render=False")
    route_names = [r.name for r in load_routes(plan.routes)]
    if (out / "manifest.json").is_file():
        manifest = read_manifest(out)
        old = manifest.get("plan", {})
        for key in ("densities", "routes", "seed", "steer_noise_rad", "every", "driver",
                    "driver_policy", "beta"):
            if key in old and old[key] != _jsonable(getattr(plan, key)):
                raise DatasetError(f"{out} was collected with {key}={old[key]!r}, not "
                                   f"{getattr(plan, key)!r}: use another --out, or the same "
                                   "settings to resume")
        _check_same_twin(out, manifest, twin_config)
    else:
        manifest = new_manifest()
    cam = twin_config.camera
    manifest.update({
        "format": FORMAT,
        "plan": _jsonable(asdict(plan)),
        "routes": plan.routes, "route_names": route_names,
        "densities": {d: DENSITIES[d] for d in plan.densities},
        "image_size": [cam.height, cam.width],
        "action": {"steering_max_rad": twin_config.car.max_steering_rad,
                   "speed_max_mps": twin_config.car.max_speed_mps},
        "control_hz": twin_config.control_hz,
        "lidar": {"beams": twin_config.lidar.beams, "range_min_m": twin_config.lidar.range_min_m,
                  "range_max_m": twin_config.lidar.range_max_m},
        "twin": {"camera": {"width": cam.width, "height": cam.height, "fov_deg": cam.fov_deg},
                 "randomize": twin_config.randomize,
                 "appearance": _jsonable(asdict(twin_config.appearance)),
                 "goal_lookahead_m": twin_config.goal_lookahead_m,
                 "max_steps": twin_config.max_steps},
        "expert": asdict(ExpertParams()),
        "versions": _versions(),
    })
    manifest.setdefault("created", time.strftime("%Y-%m-%dT%H:%M:%S%z"))
    done = {int(e["index"]) for e in manifest["episodes"] if (out / e["file"]).is_file()}
    manifest["episodes"] = [e for e in manifest["episodes"] if int(e["index"]) in done]
    jobs = [plan.episode(i, route_names) for i in range(plan.episodes) if i not in done]
    write_manifest(out, manifest)
    if not jobs:
        return manifest

    from tqdm import tqdm

    bar = tqdm(total=len(jobs), desc="collect", unit="ep", disable=not progress, file=sys.stderr)

    def finished(entry: dict[str, Any]) -> None:
        manifest["episodes"].append(entry)
        write_manifest(out, manifest)
        bar.update(1)
        bar.set_postfix(frames=manifest["frames"])

    for entry in map_jobs(_worker_run, jobs, workers, init=_worker_init,
                          initargs=(plan, str(out), twin_config), finish=_worker_close,
                          ordered=False):
        finished(entry)
    bar.close()
    return manifest


def _worker_close() -> None:
    _WORKER["world"].close()
    _WORKER.clear()


def _check_same_twin(out: Path, manifest: dict[str, Any], twin_config: Any) -> None:
    """A resumed set keeps its looks: episodes of two appearances would not be one set."""
    old = manifest.get("twin", {}).get("appearance")
    if old is not None and old != _jsonable(asdict(twin_config.appearance)):
        raise DatasetError(f"{out} was collected with other appearance ranges (--randomize or "
                           "not, --profile): use another --out, or the same settings to resume")


def collect_twin(randomize: bool, profile_path: str | None) -> Any:
    """The twin ``offboard collect`` records in: the weather (default) or, with ``randomize``,
    ``sim.config.RANDOMIZED``; with a profile, that car's camera fov and mounts."""
    from sim.config import RANDOMIZED, TwinConfig

    cfg = TwinConfig()
    if randomize:
        cfg = replace(cfg, appearance=RANDOMIZED)
    if profile_path is not None:
        from onboard.profile import load_profile
        from sim.appearance import twin_of_profile

        cfg = twin_of_profile(cfg, load_profile(profile_path))
    return cfg


def _check_driver(plan: CollectPlan) -> None:
    """Fail before any episode runs if the DAgger driver cannot drive."""
    from onboard.bundle import BundleError, load_bundle
    from sim.agent_policy import BUNDLE_POLICIES

    if plan.driver_policy not in BUNDLE_POLICIES:
        raise ValueError(f"unknown --driver-policy {plan.driver_policy!r}; choose from "
                         f"{', '.join(BUNDLE_POLICIES)}")
    if not 0.0 <= plan.beta <= 1.0:
        raise ValueError(f"--beta must be in [0, 1], got {plan.beta}")
    try:
        load_bundle(plan.driver)
    except BundleError as e:
        raise ValueError(f"--driver {plan.driver}: {e}") from None


def _jsonable(v: Any) -> Any:
    return json.loads(json.dumps(v, default=list))


def _versions() -> dict[str, str]:
    import importlib.metadata as md

    out = {"python": platform.python_version(), "numpy": np.__version__}
    for pkg in ("unilcd-rc", "pybullet"):
        with contextlib.suppress(md.PackageNotFoundError):
            out[pkg] = md.version(pkg)
    return out


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("collect", help="record expert runs in the twin (IL dataset)",
                              description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--episodes", type=int, required=True, help="episodes in the plan")
    p.add_argument("--densities", default="low,medium,high,crowd",
                   help="comma-separated: low, medium, high, crowd (cycled per episode)")
    p.add_argument("--routes", default="train", help="route set (train, eval) or a route file")
    p.add_argument("--out", required=True, help="dataset folder (created, or resumed)")
    p.add_argument("--seed", type=int, default=0, help="episode i uses seed + i")
    p.add_argument("--steer-noise", type=float, default=0.0,
                   help="std (rad) of the correlated noise on the executed steering (default 0)")
    p.add_argument("--every", type=int, default=1, help="record every k-th tick (default 1)")
    p.add_argument("--driver", default=None,
                   help="DAgger: a model bundle whose learned policy drives (labels stay the "
                        "expert's)")
    p.add_argument("--driver-policy", default="cloud",
                   help="which policy of --driver drives: local, cloud, cloud-raw (default cloud)")
    p.add_argument("--beta", type=float, default=0.5,
                   help="DAgger: probability that the expert drives a tick (default 0.5)")
    p.add_argument("--randomize", action="store_true",
                   help="draw the twin's looks from the wide ranges of sim.config.RANDOMIZED "
                        "(light, floor, people, walls, exposure, blur, noise, fov, mount); "
                        "default: the twin's usual weather")
    p.add_argument("--profile", default=None, metavar="CAR_TOML",
                   help="take the camera's fov (calibrated intrinsics) and mounts from this "
                        "car profile")
    p.add_argument("--workers", type=int, default=1, help="parallel twin processes")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--json", action="store_true", help="print a summary as JSON")
    p.set_defaults(func=_main)


def _main(args: argparse.Namespace) -> int:
    plan = CollectPlan(episodes=args.episodes,
                       densities=tuple(d.strip() for d in args.densities.split(",") if d.strip()),
                       routes=args.routes, seed=args.seed, steer_noise_rad=args.steer_noise,
                       every=max(1, args.every), driver=args.driver,
                       driver_policy=args.driver_policy, beta=args.beta)
    t0 = time.monotonic()
    try:
        manifest = collect(plan, args.out, workers=args.workers, progress=not args.no_progress,
                           twin_config=collect_twin(args.randomize, args.profile))
    except (ValueError, OSError) as e:
        print(f"collect failed: {e}", file=sys.stderr)
        return 1
    eps = manifest["episodes"]
    summary = {"out": args.out, "episodes": len(eps), "frames": manifest["frames"],
               "seconds": round(time.monotonic() - t0, 1),
               "reasons": {r: sum(e["reason"] == r for e in eps)
                           for r in sorted({e["reason"] for e in eps})}}
    print(json.dumps(summary) if args.json else
          f"{summary['episodes']} episodes, {summary['frames']} frames in {args.out} "
          f"({summary['reasons']}); next: python -m offboard train-policies --data {args.out} "
          "--out models/NAME")
    return 0
