"""``python -m offboard train-router``: learn the local/cloud router with PPO in the twin.
The shipped router (`make router`) is an imitation, with DAgger, of the privileged patient-go
teacher and 0 PPO steps; PPO fine-tuning from it (`make router-ppo`) has not yet beaten it on
the validation split (docs/router.md).

The environment is ``sim.router_env.RouterEnv``: the car's own control loop and agent over the
twin, the paper's reward (or the additive ablation), the paper's history of k actions.

PPO (stable-baselines3), as the paper says where it says anything: policy MLP [16, 16], value
MLP [256, 256], gamma 0.99. The rest, documented here: n_steps 512 per env, batch 256, 10 epochs,
learning rate 3e-4, GAE lambda 0.95, clip 0.2, entropy coefficient 0.01 (the cloud is rarely the
immediately better choice, so early exploration needs the push); observations and rewards
normalised by VecNormalize (its observation statistics are baked into router.onnx), ``envs``
twins in ``SubprocVecEnv`` processes.

The run folder holds TensorBoard logs (``tb/``), checkpoints (``checkpoints/``: the model and
VecNormalize every ``--checkpoint-every`` steps, taken during rollouts; ``--resume`` continues
from the newest), the final ``router_model.zip`` + ``router_vecnormalize.pkl``, ``router.onnx`` +
``router.json`` (exported from the final model) and ``train.json`` (configuration, timings,
parity). With
``--install``, the router goes into the model bundle (``--models``) as its ``router`` entry.
"""

from __future__ import annotations

import argparse
import json
import re
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

PPO_PARAMS = {"n_steps": 512, "batch_size": 256, "n_epochs": 10, "learning_rate": 3e-4,
              "gamma": 0.99, "gae_lambda": 0.95, "clip_range": 0.2, "ent_coef": 0.01}
NET_ARCH = {"pi": [16, 16], "vf": [256, 256]}


def env_config(args: argparse.Namespace):
    """The RouterEnvConfig the flags describe (a named condition, then explicit overrides)."""
    from onboard.profile import load_profile
    from sim.router_env import RouterEnvConfig

    profile = load_profile(args.profile) if args.profile else None
    energy = profile.energy.model() if profile else None
    if profile and args.latency is None and profile.cloud.measured_latency != "none":
        args.latency = profile.cloud.measured_latency  # the car's measured network
    kw: dict[str, Any] = {"models": str(args.models), "densities": tuple(args.density),
                          "routes": args.routes, "condition": args.condition,
                          "history": args.history, "network": args.network,
                          "stall": args.stall_clock,
                          "privileged": getattr(args, "privileged_critic", False),
                          "reward": args.reward, "energy_cap": args.energy_cap}
    if args.latency is not None:
        kw["latency"] = args.latency
    if args.cloud_mode is not None:
        kw["cloud_mode"] = args.cloud_mode
    if args.deadline_ms is not None:
        kw["deadline_s"] = args.deadline_ms / 1000
    if energy is not None:
        kw["energy"] = energy
    return RouterEnvConfig(**kw)


def observation_layout(width: int, cfg):
    """The router input layout of an environment config whose observations are ``width`` wide
    (the envs run in other processes: the features count is what the width leaves)."""
    from onboard.loop.routers import ObservationLayout
    from sim.router_env import PRIVILEGED_WIDTH

    features = (width - PRIVILEGED_WIDTH * cfg.privileged - 2 - 3 * cfg.history - 2 * cfg.stall
                - 2 * cfg.network)
    return ObservationLayout(features, cfg.history, True, cfg.network, cfg.stall)


def make_vec_env(cfg, n: int, seed: int):
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecMonitor

    def factory(rank: int):
        def make():
            from sim.router_env import RouterEnv

            return RouterEnv(cfg, seed=seed + 1000 * rank)
        return make

    fns = [factory(i) for i in range(n)]
    venv = SubprocVecEnv(fns, start_method="forkserver") if n > 1 else DummyVecEnv(fns)
    return VecMonitor(venv, info_keywords=("episode_metrics",))


class EpisodeFigures:
    """A callback logging the paper's metrics of finished episodes to TensorBoard."""

    def __new__(cls, *a, **kw):
        from stable_baselines3.common.callbacks import BaseCallback

        class _Figures(BaseCallback):
            def _on_step(self) -> bool:
                for info in self.locals.get("infos", []):
                    m = info.get("episode_metrics")
                    if m:
                        for key in ("ENS", "NS", "cloud_fraction", "RC"):
                            self.logger.record_mean(f"episode/{key}", m[key])
                return True

        return _Figures(*a, **kw)


def newest_checkpoint(folder: Path) -> tuple[Path, Path] | None:
    """The newest (model zip, vecnormalize pkl) pair in ``folder``."""
    found = []
    for z in folder.glob("router_*_steps.zip"):
        m = re.match(r"router_(\d+)_steps", z.stem)
        norm = folder / f"router_vecnormalize_{m.group(1)}_steps.pkl"
        if m and norm.is_file():
            found.append((int(m.group(1)), z, norm))
    return max(found)[1:] if found else None


def train_crossq(args: argparse.Namespace) -> dict:
    """CrossQ in the same environment with Box actions through the car's hysteresis: the warm
    start of on-car fine-tuning (``onboard finetune``), sized for the car (onboard.learn.learner)."""
    from dataclasses import replace

    import torch

    from offboard.router_export import install_crossq
    from onboard.learn.actor import export_actor
    from onboard.learn.learner import LearnerConfig, make_crossq

    torch.set_num_threads(1)
    cfg = replace(env_config(args), continuous=True)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    venv = make_vec_env(cfg, args.envs, args.seed)
    width = venv.observation_space.shape[0]
    t0 = time.monotonic()
    model = make_crossq(width, args.seed, LearnerConfig(), env=venv,
                        tensorboard_log=str(out / "tb"))
    model.learn(args.timesteps, callback=EpisodeFigures(), progress_bar=not args.no_progress,
                tb_log_name="crossq")
    train_s = time.monotonic() - t0
    batch = model.replay_buffer.sample(256).observations.cpu().numpy()
    venv.close()
    data, worst = export_actor(model, width, batch)
    if worst > 1e-5:
        raise RuntimeError(f"the exported CrossQ actor differs by {worst:.2e} (> 1e-5)")
    layout = observation_layout(width, cfg)
    summary = {"algo": "crossq", "timesteps": int(model.num_timesteps), "envs": args.envs,
               "seed": args.seed, "env": {**asdict(cfg), "energy": asdict(cfg.energy)},
               "net_arch": model.policy_kwargs.get("net_arch"), "train_s": round(train_s, 1),
               "steps_per_s": round(model.num_timesteps / train_s, 1), "parity_max_abs": worst}
    onnx_path = out / "router_crossq.onnx"
    onnx_path.write_bytes(data)
    side = {"observation": layout.to_json(), "kind": "crossq", "band": cfg.band,
            "training": summary}
    onnx_path.with_suffix(".json").write_text(json.dumps(side, indent=1))
    model.save(str(out / "router_crossq.zip"))
    (out / "train.json").write_text(json.dumps(summary, indent=1))
    if args.install:
        install_crossq(args.models, out, layout, {"training": summary, "band": cfg.band})
    return summary


def warm_start(model, vecnorm, cfg, args: argparse.Namespace) -> dict:
    """Imitate ``--warm-start``'s rule for ``--warm-start-steps`` transitions (offboard/
    warm_start.py); its figures."""
    from offboard.warm_start import collect, imitate, merge, teacher

    layout = observation_layout(model.observation_space.shape[0], cfg)
    rule, show = teacher(args.warm_start), not args.no_progress
    t0 = time.monotonic()
    demos = collect(vecnorm, rule, layout, args.warm_start_steps, PPO_PARAMS["gamma"], show)
    collect_s = time.monotonic() - t0
    figures = imitate(model, demos, seed=args.seed, progress=show)
    rounds = []
    for _ in range(args.dagger_rounds):  # the router drives, the teacher labels what it meets
        more = collect(vecnorm, rule, layout, args.warm_start_steps, PPO_PARAMS["gamma"], show,
                       driver=model)
        rounds.append(more.agreement())
        demos = merge(demos, more, vecnorm)
        figures = imitate(model, demos, seed=args.seed, progress=show)
        print(f"warm start: DAgger round {len(rounds)}: the router drove "
              f"{rounds[-1]['driver_cloud_fraction']:.1%} cloud (teacher "
              f"{rounds[-1]['teacher_cloud_fraction']:.1%}), agreed {rounds[-1]['agreement']:.1%}",
              flush=True)
    return {"teacher": args.warm_start, "collect_s": round(collect_s, 1),
            "dagger": rounds, **figures}


def _previous_warm_start(out: Path) -> dict | None:
    """A resumed run's warm start, as its first leg recorded it."""
    f = out / "warm_start.json"
    return json.loads(f.read_text()) if f.is_file() else None


def ppo_params(args: argparse.Namespace) -> dict:
    """PPO_PARAMS with the fine-tune's overrides (the flags left at None keep the default)."""
    over = {"learning_rate": args.learning_rate, "clip_range": args.clip_range,
            "ent_coef": args.ent_coef, "n_steps": args.n_steps, "n_epochs": args.n_epochs}
    return {**PPO_PARAMS, **{k: v for k, v in over.items() if v is not None},
            "target_kl": args.target_kl}


def finetune_schedule(args: argparse.Namespace):
    from offboard.ppo_finetune import FinetuneSchedule

    return FinetuneSchedule(args.critic_steps, args.lr_warmup_steps, args.anchor_coef,
                            args.anchor_decay_steps)


FOLD_FILE = "fold.json"  # a run's folded decision margin (router-progress reads it)


def fold_margin(args: argparse.Namespace) -> float:
    """``--fold-margin``: a number, or ``bundle`` for the decision margin of --models' router."""
    if args.fold_margin == "bundle":
        from onboard.loop.routers import decision_margin, read_sidecar

        return decision_margin(read_sidecar(Path(args.models) / "router.onnx"))
    try:
        value = float(args.fold_margin)
    except ValueError:
        raise ValueError(f"--fold-margin must be a number or 'bundle', got "
                         f"{args.fold_margin!r}") from None
    if not np.isfinite(value):
        raise ValueError(f"--fold-margin must be finite, got {value}")
    return value


def fold_into_policy(policy, margin: float) -> None:
    """Subtract ``margin`` from the cloud logit's bias, so that the policy PPO samples is
    centred on what the car runs (cloud when logit_cloud - logit_local > margin) and its argmax
    is that decision: without it PPO improves a stochastic policy far from the deployed one
    (a warm start at margin 1.5 samples the cloud with p 0.5-0.82 where the car stays local)."""
    import torch

    with torch.no_grad():
        policy.action_net.bias[1] -= margin


def policy_spec(privileged: int, width: int) -> tuple[Any, dict]:
    """(policy, policy_kwargs) for observations ``width`` wide whose last ``privileged``
    values only the critic reads (offboard/asymmetric_policy.py; 0: SB3's MlpPolicy)."""
    if not privileged:
        return "MlpPolicy", {"net_arch": NET_ARCH}
    from offboard.asymmetric_policy import AsymmetricPolicy

    return AsymmetricPolicy, {"net_arch": NET_ARCH, "actor_width": width - privileged}


def widen_vecnormalize(vecnorm, extra: int) -> None:
    """Append ``extra`` inputs normalised by mean 0, variance 1 (the privileged values are of
    order 1 by construction, and a fine-tune keeps the warm start's statistics still)."""
    import gymnasium as gym

    rms = vecnorm.obs_rms
    rms.mean = np.r_[rms.mean, np.zeros(extra)]
    rms.var = np.r_[rms.var, np.ones(extra)]
    width = rms.mean.shape[0]
    vecnorm.observation_space = gym.spaces.Box(-np.inf, np.inf, (width,), np.float32)


def load_init(folder: Path, vecnorm_env, params: dict, seed: int, tb: str, fold: float = 0.0,
              privileged: int = 0):
    """A FinetunePPO with the weights of a saved router (``--init-from``: a bundle's
    checkpoints/ or a run folder) and its VecNormalize over ``vecnorm_env``; ``fold`` a
    decision margin folded into the policy (``fold_into_policy``); ``privileged`` values the
    environment appends for the critic alone (its first layer widened with zero weights)."""
    import pickle

    from stable_baselines3 import PPO

    from offboard.asymmetric_policy import widen_critic
    from offboard.ppo_finetune import finetune_ppo_class
    from offboard.router_export import ROUTER_MODEL, ROUTER_NORM

    zips, norm = folder / ROUTER_MODEL, folder / ROUTER_NORM
    if not zips.is_file() or not norm.is_file():
        raise ValueError(f"--init-from {folder}: needs {ROUTER_MODEL} and {ROUTER_NORM} "
                         "(a bundle's checkpoints/ or a train-router run folder)")
    old = PPO.load(str(zips), device="cpu")
    width = vecnorm_env.observation_space.shape[0]
    if old.observation_space.shape != (width - privileged,):
        raise ValueError(f"--init-from {folder}: its router reads {old.observation_space.shape}"
                         f" inputs, this environment gives ({width - privileged},): match "
                         "--history, --stall-clock and --network to the saved router's layout")
    if getattr(old.policy, "actor_width", None) is not None:
        raise ValueError(f"--init-from {folder}: an asymmetric router; fine-tune from the "
                         "plain router it started from")
    vecnorm = pickle.loads(norm.read_bytes())
    if privileged:
        widen_vecnormalize(vecnorm, privileged)
    vecnorm.set_venv(vecnorm_env)
    policy, kwargs = policy_spec(privileged, width)
    model = finetune_ppo_class()(policy, vecnorm, seed=seed, verbose=0, tensorboard_log=tb,
                                 policy_kwargs=kwargs, **params)
    state = old.policy.state_dict()
    model.policy.load_state_dict(widen_critic(state, privileged) if privileged else state)
    fold_into_policy(model.policy, fold)
    return model, vecnorm


def folded_margin(run: Path) -> float:
    """The decision margin a run folded into its policy (0 for a run that folded none)."""
    f = run / FOLD_FILE
    return float(json.loads(f.read_text())["folded_margin"]) if f.is_file() else 0.0


class Progress:
    """A callback printing one line per ``every`` steps: steps, rate, finished episodes' ENS,
    SR (a long job shows progress also where no progress bar renders, e.g. in a log file)."""

    def __new__(cls, every: int, total: int):
        from stable_baselines3.common.callbacks import BaseCallback

        class _Progress(BaseCallback):
            def _on_training_start(self) -> None:
                self.t0, self.next, self.ens, self.sr = time.monotonic(), every, [], []

            def _on_step(self) -> bool:
                for info in self.locals.get("infos", []):
                    m = info.get("episode_metrics")
                    if m:
                        self.ens.append(m["ENS"])
                        self.sr.append(m["SR"])
                if self.num_timesteps >= self.next:
                    self.next += every
                    rate = self.num_timesteps / max(time.monotonic() - self.t0, 1e-9)
                    ens = f"{np.mean(self.ens):.1f}" if self.ens else "-"
                    sr = f"{np.mean(self.sr):.0f}" if self.sr else "-"
                    print(f"train-router: {self.num_timesteps}/{total} PPO steps, "
                          f"{rate:.0f} steps/s; {len(self.ens)} episodes since the last line: "
                          f"ENS {ens}, SR {sr} %", flush=True)
                    self.ens, self.sr = [], []
                return True

        return _Progress()


def train(args: argparse.Namespace) -> dict:
    import torch
    from stable_baselines3.common.callbacks import CallbackList, CheckpointCallback
    from stable_baselines3.common.vec_env import VecNormalize

    from offboard.ppo_finetune import finetune_ppo_class
    from offboard.router_export import (
        PARITY_TOL,
        ROUTER_MODEL,
        ROUTER_NORM,
        export_router,
        install_router,
        parity,
    )
    from sim.router_env import PRIVILEGED_WIDTH

    torch.set_num_threads(1)  # a 2-thread pool costs 11x per rollout forward while the twins run
    cfg = env_config(args)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    ckpt = out / "checkpoints"
    venv = make_vec_env(cfg, args.envs, args.seed)
    resumed = newest_checkpoint(ckpt) if args.resume else None
    if args.resume and resumed is None:
        raise ValueError(f"--resume: no checkpoint in {ckpt}")
    t0 = time.monotonic()
    warm = None
    params, schedule = ppo_params(args), finetune_schedule(args)
    ppo_class, tb = finetune_ppo_class(), str(out / "tb")
    privileged = PRIVILEGED_WIDTH * cfg.privileged
    if resumed:
        vecnorm = VecNormalize.load(str(resumed[1]), venv)
        model = ppo_class.load(str(resumed[0]), env=vecnorm, tensorboard_log=tb)
    elif args.init_from:
        fold = fold_margin(args)
        model, vecnorm = load_init(Path(args.init_from), venv, params, args.seed, tb, fold,
                                   privileged)
        (out / FOLD_FILE).write_text(json.dumps({"folded_margin": fold}))
    else:
        vecnorm = VecNormalize(venv, norm_obs=True, norm_reward=True, clip_obs=10.0,
                               gamma=PPO_PARAMS["gamma"])
        policy, kwargs = policy_spec(privileged, venv.observation_space.shape[0])
        model = ppo_class(policy, vecnorm, seed=args.seed, verbose=0, tensorboard_log=tb,
                          policy_kwargs=kwargs, **params)
        if args.warm_start:
            warm = warm_start(model, vecnorm, cfg, args)
            (out / "warm_start.json").write_text(json.dumps(warm, indent=1))
    if not resumed and (args.warm_start or args.init_from):
        ckpt.mkdir(parents=True, exist_ok=True)  # --resume goes on from here; the KL anchor
        model.save(str(ckpt / "router_0_steps.zip"))
        vecnorm.save(str(ckpt / "router_vecnormalize_0_steps.pkl"))
    finetuning = bool(args.warm_start or args.init_from)
    if finetuning:
        # the warm start's policy and critic were fit in these units: keep them still
        vecnorm.training = False
        anchor = ppo_class.load(str(ckpt / "router_0_steps.zip"), device="cpu").policy
        model.configure_finetune(schedule, anchor)
    callbacks = CallbackList([
        CheckpointCallback(max(args.checkpoint_every // args.envs, 1), str(ckpt), "router",
                           save_vecnormalize=True),
        EpisodeFigures(), Progress(args.checkpoint_every // 4 or 1, args.timesteps)])
    left = args.timesteps - (model.num_timesteps if resumed else 0)
    if left > 0:
        model.learn(left, callback=callbacks, progress_bar=not args.no_progress,
                    reset_num_timesteps=not resumed, tb_log_name="ppo")
    train_s = time.monotonic() - t0
    model.save(str(out / ROUTER_MODEL))
    vecnorm.save(str(out / ROUTER_NORM))
    obs = np.concatenate([vecnorm.get_original_obs()] + [venv.reset()
                                                         for _ in range(2)]).astype(np.float32)
    venv.close()
    layout = observation_layout(model.observation_space.shape[0], cfg)
    onnx_path = export_router(model, vecnorm, layout, out / "router.onnx")
    worst = parity(model, vecnorm, onnx_path, obs)
    if worst > PARITY_TOL:
        raise RuntimeError(f"router.onnx disagrees with the trained policy by {worst:.2e} "
                           f"(> {PARITY_TOL:g})")
    algo = "ppo" if model.num_timesteps else "imitation"  # --warm-start, --timesteps 0
    summary = {"algo": algo, "timesteps": int(model.num_timesteps), "envs": args.envs,
               "seed": args.seed, "env": {**asdict(cfg), "energy": asdict(cfg.energy)},
               "ppo": params, "net_arch": NET_ARCH, "train_s": round(train_s, 1),
               "finetune": {**schedule.to_json(), "frozen_normalization": finetuning,
                            "init_from": args.init_from, "folded_margin": folded_margin(out)}
               if finetuning else None,
               "steps_per_s": round(max(left, 0) / train_s, 1) if train_s > 0 else None,
               "parity_max_abs": worst, "resumed_from": str(resumed[0]) if resumed else None,
               "warm_start": warm or _previous_warm_start(out)}
    export_router(model, vecnorm, layout, onnx_path, {"training": summary})
    (out / "train.json").write_text(json.dumps(summary, indent=1))
    if args.install:
        install_router(args.models, onnx_path, layout, {"training": summary}, args.install_as)
        if not args.no_tune:
            from offboard.tune_router import DEFAULT_EPISODES, DEFAULT_MARGINS, DEFAULT_SEED, tune
            from onboard.loop.routers import LEARNED

            method = "unilcd-history" if args.install_as == "router" else args.install_as
            if method in LEARNED:
                summary["decision"] = tune(args.models, method, list(DEFAULT_MARGINS),
                                           list(args.density), DEFAULT_EPISODES, DEFAULT_SEED,
                                           args.envs, not args.no_progress)
    return summary


def register(sub) -> None:
    from offboard.warm_start import TEACHERS
    from onboard.learn.reward import ENERGY_CAPS, REWARDS
    from sim.conditions import CONDITIONS
    from sim.config import DENSITIES

    p = sub.add_parser("train-router", help="learn the local/cloud router with PPO in the twin",
                       description=__doc__.split("\n\n")[0])
    p.add_argument("--models", default="models/default", help="model bundle (local and cloud "
                                                              "heads; --install puts the router "
                                                              "here)")
    p.add_argument("--timesteps", type=int, default=200_000,
                   help="PPO environment steps in all (0 with --warm-start: imitation only)")
    p.add_argument("--envs", type=int, default=2, help="twins in parallel processes")
    p.add_argument("--density", default=["high", "crowd"],
                   type=lambda s: [d for d in s.split(",") if d],
                   help=f"comma-separated densities drawn per episode ({', '.join(DENSITIES)})")
    p.add_argument("--routes", default="train", help="route set or file to train on")
    p.add_argument("--condition", default="none", choices=list(CONDITIONS),
                   help="named network condition (sim/conditions.py)")
    p.add_argument("--latency", default=None, help="override the condition's latency profile")
    p.add_argument("--cloud-mode", default=None, choices=["deadline", "blocking", "sync"],
                   help="override the condition's cloud mode")
    p.add_argument("--deadline-ms", type=float, default=None, help="override the deadline")
    p.add_argument("--history", type=int, default=4, help="k past actions (0: no history)")
    p.add_argument("--network", action="store_true",
                   help="the network-aware variant: also observe RTT and deadline misses")
    p.add_argument("--stall-clock", action="store_true",
                   help="also observe how long and how often the local head has said stop "
                        "(onboard.loop.routers.StallClock; the patient-probe teacher needs it)")
    p.add_argument("--privileged-critic", action="store_true",
                   help="PPO's value head also reads the twin's truth (the episode's ENS so far, "
                        "time used, the crowd, the cloud's answer: sim.router_env."
                        "privileged_vector); the actor, and the exported router, read the car's "
                        "layout only (offboard/asymmetric_policy.py)")
    p.add_argument("--reward", default="paper", choices=REWARDS)
    p.add_argument("--energy-cap", default="period", choices=ENERGY_CAPS,
                   help="the reward's m_e: a cloud step + one period of idle power (period), "
                        "or the cloud step alone (step; docs/router.md)")
    p.add_argument("--profile", default=None,
                   help="car profile whose [energy] figures the reward and books use, and "
                        "whose cloud.measured_latency (calib network) the twin emulates")
    p.add_argument("--algo", choices=["ppo", "crossq"], default="ppo",
                   help="ppo: the paper's router; crossq: the warm start of on-car fine-tuning")
    p.add_argument("--warm-start", default=None, choices=TEACHERS,
                   help="before PPO, imitate this rule router (offboard/warm_start.py)")
    p.add_argument("--warm-start-steps", type=int, default=20_000, metavar="STEPS",
                   help="transitions the teacher drives for the warm start")
    p.add_argument("--dagger-rounds", type=int, default=0, metavar="N",
                   help="after the warm start, N rounds in which the router drives "
                        "--warm-start-steps transitions and the teacher labels them (DAgger)")
    p.add_argument("--init-from", default=None, metavar="DIR",
                   help="fine-tune a saved router (DIR holds router_model.zip and "
                        "router_vecnormalize.pkl: e.g. models/default/checkpoints, the shipped "
                        "imitation) instead of a new one; its normalisation stays frozen")
    ft = p.add_argument_group("fine-tuning a warm start (offboard/ppo_finetune.py)")
    ft.add_argument("--fold-margin", default="0", metavar="M",
                    help="with --init-from: subtract M (a number, or 'bundle': the decision "
                         "margin of --models' router) from the cloud logit, so PPO samples "
                         "around the decision the car runs; checkpoints then run at the "
                         "bundle's margin minus M")
    ft.add_argument("--critic-steps", type=int, default=0, metavar="STEPS",
                    help="the first STEPS PPO steps train the value head only (policy frozen)")
    ft.add_argument("--lr-warmup-steps", type=int, default=0, metavar="STEPS",
                    help="then the policy's learning rate rises linearly from 0 over STEPS")
    ft.add_argument("--anchor-coef", type=float, default=0.0, metavar="BETA",
                    help="weight of KL(warm start || policy) on the rollout's states (a "
                         "behaviour-cloning pull to the warm start)")
    ft.add_argument("--anchor-decay-steps", type=int, default=0, metavar="STEPS",
                    help="the anchor weight falls linearly to 0 at STEPS (0: constant)")
    ft.add_argument("--learning-rate", type=float, default=None,
                    help=f"PPO learning rate (default {PPO_PARAMS['learning_rate']})")
    ft.add_argument("--clip-range", type=float, default=None,
                    help=f"PPO clip range (default {PPO_PARAMS['clip_range']})")
    ft.add_argument("--target-kl", type=float, default=None,
                    help="stop an update's epochs once the approximate KL to the rollout's "
                         "policy passes 1.5x this (default: no limit)")
    ft.add_argument("--ent-coef", type=float, default=None,
                    help=f"entropy bonus (default {PPO_PARAMS['ent_coef']})")
    ft.add_argument("--n-steps", type=int, default=None,
                    help=f"rollout steps per env and update (default {PPO_PARAMS['n_steps']})")
    ft.add_argument("--n-epochs", type=int, default=None,
                    help=f"epochs per update (default {PPO_PARAMS['n_epochs']})")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--checkpoint-every", type=int, default=20_000, metavar="STEPS")
    p.add_argument("--resume", action="store_true", help="continue from the newest checkpoint")
    p.add_argument("--install", action="store_true", help="put router.onnx into --models")
    p.add_argument("--install-as", default="router", metavar="NAME",
                   help="with --install: 'router' (the bundle's router, default) or a name "
                        "for routers/NAME.onnx (ablations the evaluation suite runs)")
    p.add_argument("--no-tune", action="store_true",
                   help="with --install: keep the policy's argmax instead of picking a decision "
                        "margin by ENS on the validation split (`offboard tune-router`)")
    p.add_argument("--out", default="runs/router", help="run folder")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_train)


def cmd_train(args: argparse.Namespace) -> int:
    from offboard.warm_start import STALL_CLOCK_TEACHERS

    if args.envs < 1 or args.timesteps < (0 if args.warm_start else 1):
        raise ValueError("--envs must be >= 1 and --timesteps >= 1 (>= 0 with --warm-start: "
                         "the imitation alone)")
    if args.warm_start and (args.algo != "ppo" or args.warm_start_steps < 1):
        raise ValueError("--warm-start needs --algo ppo and --warm-start-steps >= 1")
    if args.dagger_rounds < 0 or (args.dagger_rounds and not args.warm_start):
        raise ValueError("--dagger-rounds must be >= 0, and needs a --warm-start teacher")
    if args.init_from and (args.warm_start or args.algo != "ppo" or args.timesteps < 1):
        raise ValueError("--init-from fine-tunes a saved PPO router: it needs --algo ppo, "
                         "--timesteps >= 1 and no --warm-start teacher")
    if args.init_from and args.resume:
        raise ValueError("--init-from starts a run; --resume continues one: pick one")
    if args.privileged_critic and (args.algo != "ppo" or args.warm_start):
        raise ValueError("--privileged-critic is PPO's (--algo ppo) and has no imitation phase: "
                         "fine-tune a saved router with --init-from, not --warm-start")
    if args.warm_start in STALL_CLOCK_TEACHERS and not args.stall_clock:
        raise ValueError(f"--warm-start {args.warm_start} decides on the stall clock: add "
                         "--stall-clock")
    summary = train_crossq(args) if args.algo == "crossq" else train(args)
    if args.json:
        print(json.dumps(summary))
    else:
        print(f"trained {summary['algo']} {summary['timesteps']} steps in "
              f"{summary['train_s']} s ({summary['steps_per_s']} steps/s); ONNX parity "
              f"{summary['parity_max_abs']:.1e}; wrote {args.out}/")
    return 0
