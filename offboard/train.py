"""``python -m offboard train-policies``: imitation learning of the cloud and local policies.

Phases, in order (PAPER.md, Policies):

1. ``cloud``: the shared extractor and the cloud head, trained end to end on (image, goal) -> action.
2. ``local``: the local head on the frozen extractor of the best cloud checkpoint (only the local
   head's weights are given to the optimiser; the extractor stays in eval mode).
3. ``cloud_raw``: the cloud CNN on the raw image (no bottleneck), trained on its own.

All phases: L1 loss on normalised actions, AdamW (lr 1e-4 by default), a validation split by episode
(stratified by density), TensorBoard logs, tqdm progress, and the best checkpoint (lowest validation
L1) kept as a state_dict in ``OUT/checkpoints``. ``--resume`` continues from the last finished
epoch of each phase (their states are kept in the log folder) and skips finished phases.
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import sys
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from firmware_bridge.geometry import DEFAULT_LIMITS
from offboard.checkpoints import FILES, load_checkpoint, preprocessing_from_json, save_checkpoint
from offboard.dataset import (
    AugmentConfig,
    DrivingDataset,
    channel_stats,
    read_manifest,
    split_episodes,
)
from offboard.models import (
    CloudPolicy,
    CloudRawPolicy,
    LocalPolicy,
    ModelConfig,
    check_param_limits,
    param_counts,
)
from onboard.bundle import Preprocessing

PHASES = ("cloud", "local", "cloud_raw")
TRAIN_FORMAT = "unilcd-training/1"


@dataclass
class TrainConfig:
    data: str
    out: str
    epochs: dict[str, int] = field(default_factory=lambda: dict.fromkeys(PHASES, 20))
    batch_size: int = 64
    lr: float = 1e-4
    weight_decay: float = 0.01
    lr_schedule: str = "cosine"  # or "constant"
    val_frac: float = 0.1
    seed: int = 0
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    phases: tuple[str, ...] = PHASES
    device: str = "auto"
    threads: int | None = None
    log_dir: str | None = None  # default runs/<name of out>
    resume: bool = False
    progress: bool = True
    extra_data: tuple[str, ...] = ()  # more folders for training only (DAgger aggregation)
    extra_weights: tuple[float, ...] = ()  # the loss weight of each extra folder (default 1)
    data_weight: float = 1.0  # the loss weight of --data's training frames
    init: str | None = None  # a trained bundle/checkpoint folder to start every phase from

    def to_json(self) -> dict[str, Any]:
        return {"data": self.data, "epochs": self.epochs, "batch_size": self.batch_size,
                "lr": self.lr, "weight_decay": self.weight_decay,
                "lr_schedule": self.lr_schedule, "val_frac": self.val_frac, "seed": self.seed,
                "augment": self.augment.to_json(), "model": self.model.to_json(),
                "phases": list(self.phases), "loss": "L1", "optimizer": "AdamW",
                "extra_data": list(self.extra_data), "init": self.init,
                "extra_weights": list(self.source_weights()[1]),
                "data_weight": self.data_weight}

    def source_weights(self) -> tuple[float, tuple[float, ...]]:
        """(--data's weight, each extra folder's), the missing ones 1."""
        if len(self.extra_weights) > len(self.extra_data):
            raise ValueError(f"{len(self.extra_weights)} extra weights for "
                             f"{len(self.extra_data)} extra data folders")
        pad = (1.0,) * (len(self.extra_data) - len(self.extra_weights))
        return self.data_weight, tuple(self.extra_weights) + pad


# -- the loop --------------------------------------------------------------------------------------


def _forward(kind: str, model: nn.Module, image: torch.Tensor, goal: torch.Tensor
             ) -> torch.Tensor:
    image = image.contiguous(memory_format=torch.channels_last)  # faster convolutions on CPU
    if kind == "local":
        return model(image, goal)[2]
    return model(image, goal)


def l1_loss(pred: torch.Tensor, target: torch.Tensor, weight: torch.Tensor | None = None
            ) -> torch.Tensor:
    """The training loss: mean absolute error; with per-frame weights (each frame's source's,
    ``--data-weight`` / ``--extra-data DIR:W``) the weighted mean over the batch's frames."""
    err = (pred - target).abs()
    if weight is None:
        return err.mean()
    return (err.mean(dim=1) * weight).sum() / weight.sum().clamp_min(1e-12)


def evaluate(kind: str, model: nn.Module, ds: DrivingDataset, batch_size: int,
             device: torch.device) -> dict[str, float]:
    """Validation figures: L1 overall, per action component, and speed L1 on blocked frames."""
    model.eval()
    sums = np.zeros(2)
    blocked_speed, n_blocked = 0.0, 0
    with torch.no_grad():
        for b in ds.batches(batch_size, shuffle=False, augment_=False):
            pred = _forward(kind, model, b["image"].to(device), b["goal"].to(device)).cpu()
            err = (pred - b["action"]).abs()
            sums += err.sum(dim=0).double().numpy()
            mask = b["blocked"].bool()
            blocked_speed += float(err[mask, 1].sum())
            n_blocked += int(mask.sum())
    steer, speed = sums / len(ds)
    return {"loss": float((steer + speed) / 2), "steer_l1": float(steer),
            "speed_l1": float(speed),
            "blocked_speed_l1": blocked_speed / n_blocked if n_blocked else float("nan")}


def train_phase(kind: str, model: nn.Module, train_ds: DrivingDataset,
                val_ds: DrivingDataset | None, cfg: TrainConfig, pre: Preprocessing,
                device: torch.device, log_dir: Path) -> dict[str, Any]:
    from torch.utils.tensorboard import SummaryWriter
    from tqdm import tqdm

    epochs = cfg.epochs[kind]
    ckpt_path = Path(cfg.out) / "checkpoints" / FILES[kind]
    last_path = log_dir / f"{kind}_last.pt"
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
    steps_per_epoch = train_ds.num_batches(cfg.batch_size, drop_last=len(train_ds) > cfg.batch_size)
    total = max(1, epochs * steps_per_epoch)
    if cfg.lr_schedule == "cosine":
        sched = torch.optim.lr_scheduler.LambdaLR(
            opt, lambda s: 0.5 * (1 + math.cos(math.pi * min(s, total) / total)))
    elif cfg.lr_schedule == "constant":
        sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: 1.0)
    else:
        raise ValueError(f"lr_schedule must be 'cosine' or 'constant', not {cfg.lr_schedule!r}")
    gen = torch.Generator().manual_seed(cfg.seed + PHASES.index(kind))
    start, best, best_epoch, history = 0, math.inf, -1, []
    if cfg.resume and last_path.is_file():
        state = torch.load(last_path, map_location="cpu", weights_only=True)
        model.load_state_dict(state["model"])
        opt.load_state_dict(state["optimizer"])
        sched.load_state_dict(state["scheduler"])
        gen.set_state(state["generator"])
        start, best, best_epoch = state["epoch"], state["best"], state["best_epoch"]
        history = json.loads(state["history"])
    writer = SummaryWriter(str(log_dir / kind))
    t0 = time.monotonic()
    step = start * steps_per_epoch
    for epoch in range(start, epochs):
        model.train()
        bar = tqdm(train_ds.batches(cfg.batch_size, gen=gen,
                                    drop_last=len(train_ds) > cfg.batch_size),
                   total=steps_per_epoch, desc=f"{kind} {epoch + 1}/{epochs}", unit="batch",
                   disable=not cfg.progress, leave=False, file=sys.stderr)
        running = 0.0
        for i, b in enumerate(bar, 1):
            pred = _forward(kind, model, b["image"].to(device), b["goal"].to(device))
            loss = l1_loss(pred, b["action"].to(device),
                           b["weight"].to(device) if train_ds.weighted else None)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
            step += 1
            running += loss.item()
            if i % 10 == 0 or i == steps_per_epoch:
                bar.set_postfix(l1=f"{running / i:.4f}")
                writer.add_scalar("train/l1", loss.item(), step)
                writer.add_scalar("train/lr", sched.get_last_lr()[0], step)
        train_l1 = running / max(1, steps_per_epoch)
        val = evaluate(kind, model, val_ds, cfg.batch_size, device) if val_ds else {
            "loss": train_l1}
        for k, v in val.items():
            if not math.isnan(v):
                writer.add_scalar(f"val/{k}", v, epoch + 1)
        history.append({"epoch": epoch + 1, "train_l1": train_l1, **val})
        if val["loss"] < best:
            best, best_epoch = val["loss"], epoch + 1
            save_checkpoint(ckpt_path, kind, model, cfg.model, pre, epoch=epoch + 1,
                            val_loss=best, val=val)
        if cfg.progress:
            print(f"{kind} epoch {epoch + 1}/{epochs}: train L1 {train_l1:.4f}, val L1 "
                  f"{val['loss']:.4f}{' (best)' if best_epoch == epoch + 1 else ''}",
                  file=sys.stderr)
        torch.save({"model": model.state_dict(), "optimizer": opt.state_dict(),
                    "scheduler": sched.state_dict(), "generator": gen.get_state(),
                    "epoch": epoch + 1, "best": best, "best_epoch": best_epoch,
                    "history": json.dumps(history)}, last_path)
    writer.close()
    if epochs == 0 or not ckpt_path.is_file():  # nothing trained: keep the initial weights
        save_checkpoint(ckpt_path, kind, model, cfg.model, pre, epoch=0, val_loss=None)
    best_val = next((h for h in history if h["epoch"] == best_epoch), {})
    return {"epochs": epochs, "best_epoch": best_epoch, "seconds": round(time.monotonic() - t0, 1),
            "val": {k: v for k, v in best_val.items() if k != "epoch"}, "history": history}


def _device(name: str) -> torch.device:
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    return torch.device(name)


def train_policies(cfg: TrainConfig) -> dict[str, Any]:
    """Run the configured phases; writes OUT/checkpoints/*.pt and OUT/train.json."""
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    device = _device(cfg.device)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    log_dir = Path(cfg.log_dir or Path("runs") / out.name)
    log_dir.mkdir(parents=True, exist_ok=True)
    problems = check_param_limits(param_counts(cfg.model))
    if problems:
        raise ValueError("model config breaks the parameter limits: " + "; ".join(problems))

    manifest = read_manifest(cfg.data)
    train_eps, val_eps = split_episodes(manifest["episodes"], cfg.val_frac, cfg.seed)
    train_ds = DrivingDataset(cfg.data, train_eps, augmentation=cfg.augment)
    data_weight, extra_weights = cfg.source_weights()
    train_ds.scale_weights(data_weight)
    extra = []
    for folder, weight in zip(cfg.extra_data, extra_weights, strict=True):
        more = DrivingDataset(folder)
        train_ds.extend(more, weight)
        extra.append({"path": str(folder), "episodes": len(more.episodes), "frames": len(more),
                      "weight": weight})
    # --init: every phase's checkpoint, read (and checked) once, before any training
    init = {k: _init_checkpoint(cfg, k) for k in cfg.phases if k in PHASES} if cfg.init else {}
    summary_path = out / "train.json"
    previous = json.loads(summary_path.read_text()) if summary_path.is_file() else {}
    if cfg.resume and "preprocessing" in previous:
        pre = preprocessing_from_json(previous["preprocessing"])
    elif cfg.init is not None:  # the weights were trained on this normalisation: keep it
        blob = init["cloud"] if "cloud" in init else _init_checkpoint(cfg, "cloud")
        pre = preprocessing_from_json(blob["preprocessing"])
    else:
        mean, std = channel_stats(train_ds.images, seed=cfg.seed)
        pre = Preprocessing(image_size=tuple(train_ds.images.shape[1:3]), mean=mean, std=std)
    if tuple(pre.image_size) != tuple(cfg.model.image_size):
        cfg = replace(cfg, model=replace(cfg.model, image_size=tuple(pre.image_size)))
    train_ds.preprocessing = pre
    val_ds = DrivingDataset(cfg.data, val_eps, preprocessing=pre) if val_eps else None

    counts = param_counts(cfg.model)
    summary: dict[str, Any] = {
        "format": TRAIN_FORMAT, "config": cfg.to_json(), "preprocessing": pre.to_json(),
        "params": vars(counts),
        "dataset": {"path": str(cfg.data), "episodes": len(manifest["episodes"]),
                    "frames": len(train_ds) + (len(val_ds) if val_ds else 0),
                    "train_episodes": train_eps, "val_episodes": val_eps,
                    "densities": sorted({str(e.get("density")) for e in manifest["episodes"]}),
                    "routes": manifest.get("routes"), "extra": extra,
                    "weight": data_weight},
        "versions": {"torch": torch.__version__, "numpy": np.__version__,
                     "python": platform.python_version()},
        "action": manifest.get("action", DEFAULT_LIMITS.action_scale()),
        "device": str(device),
        "phases": previous.get("phases", {}) if cfg.resume else {},
    }
    for kind in cfg.phases:
        if kind not in PHASES:
            raise ValueError(f"unknown phase {kind!r}; phases are {', '.join(PHASES)}")
    for kind in PHASES:  # always in this order: local needs the cloud's extractor
        if kind not in cfg.phases:
            continue
        if cfg.resume and summary["phases"].get(kind, {}).get("done"):
            continue
        torch.manual_seed(cfg.seed + PHASES.index(kind))
        if kind == "cloud":
            model: nn.Module = CloudPolicy(cfg.model)
        elif kind == "local":
            cloud = load_checkpoint(out / "checkpoints" / FILES["cloud"])
            if ModelConfig.from_json(cloud["model_config"]).shared_part() != \
                    cfg.model.shared_part():
                raise ValueError(f"{out}/checkpoints/cloud.pt has another model config; "
                                 "retrain the cloud phase first")
            ref = CloudPolicy(cfg.model)
            ref.load_state_dict(cloud["state_dict"])
            model = LocalPolicy(cfg.model, ref.extractor)
        else:
            model = CloudRawPolicy(cfg.model)
        if kind in init:
            _warm_start(init[kind], kind, model)
        model.to(device, memory_format=torch.channels_last)
        result = train_phase(kind, model, train_ds, val_ds, cfg, pre, device, log_dir)
        summary["phases"][kind] = {**result, "done": True}
        tmp = summary_path.with_suffix(".tmp")
        tmp.write_text(json.dumps(summary, indent=2) + "\n")
        tmp.replace(summary_path)
    summary_path.write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def _init_checkpoint(cfg: TrainConfig, kind: str) -> dict[str, Any]:
    assert cfg.init is not None
    blob = load_checkpoint(Path(cfg.init) / "checkpoints" / FILES[kind])
    if ModelConfig.from_json(blob["model_config"]) != cfg.model:
        raise ValueError(f"--init {cfg.init}: its {kind} checkpoint has another model config "
                         "than this training (see its train.json)")
    return blob


def _warm_start(blob: dict[str, Any], kind: str, model: nn.Module) -> None:
    """Start from --init's weights. For the local phase only its head: the extractor under it
    is always the new cloud's."""
    if kind == "local":
        assert isinstance(model, LocalPolicy)
        model.head.load_state_dict(blob["state_dict"])
    else:
        model.load_state_dict(blob["state_dict"])


# -- CLI -------------------------------------------------------------------------------------------


def _overrides(text: str, base: Any, what: str) -> Any:
    """'key=value,key=value' applied to a frozen dataclass; values parsed as JSON when they can."""
    if not text:
        return base
    changes: dict[str, Any] = {}
    for item in text.split(";" if ";" in text else ","):
        if "=" not in item:
            raise argparse.ArgumentTypeError(f"--{what}: expected key=value, got {item!r}")
        k, v = item.split("=", 1)
        try:
            value = json.loads(v)
        except json.JSONDecodeError:
            value = v
        changes[k.strip()] = tuple(value) if isinstance(value, list) else value
    try:
        return replace(base, **changes)
    except TypeError as e:
        raise argparse.ArgumentTypeError(f"--{what}: {e}") from None


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "train-policies", help="imitation-learn the cloud, local and cloud-raw policies",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", required=True, help="dataset folder written by `collect`")
    p.add_argument("--out", required=True, help="output folder, e.g. models/NAME")
    p.add_argument("--extra-data", default="",
                   help="comma-separated dataset folders added to the training split (DAgger "
                        "data from `collect --driver`, twin data next to a car's), each "
                        "optionally DIR:WEIGHT, the loss weight of its frames (default 1); "
                        "validation stays on --data")
    p.add_argument("--data-weight", type=float, default=1.0,
                   help="loss weight of --data's training frames (default 1)")
    p.add_argument("--init", default=None,
                   help="start every phase from this folder's checkpoints (a warm start, e.g. "
                        "after adding DAgger data); needs the same model config")
    p.add_argument("--epochs", type=int, default=20, help="epochs of every phase (default 20)")
    for kind in PHASES:
        p.add_argument(f"--epochs-{kind.replace('_', '-')}", type=int, default=None,
                       help=f"epochs of the {kind} phase (default --epochs)")
    p.add_argument("--phases", default=",".join(PHASES),
                   help=f"comma-separated subset of {','.join(PHASES)}")
    p.add_argument("--batch-size", type=int, default=64)
    p.add_argument("--lr", type=float, default=1e-4)
    p.add_argument("--weight-decay", type=float, default=0.01)
    p.add_argument("--lr-schedule", choices=("cosine", "constant"), default="cosine")
    p.add_argument("--val-frac", type=float, default=0.1,
                   help="fraction of episodes held out for validation (default 0.1)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--augment", default="",
                   help="'none', or key=value overrides of the default augmentation, e.g. "
                        "'shift_px=2,flip=0.5' (keys: brightness, contrast, saturation, "
                        "channel_gain, noise_std, shift_px, flip)")
    p.add_argument("--model", default="",
                   help="key=value overrides of the model config, e.g. 'local_pool=6;"
                        "local_hidden=[32,16]' (see offboard.models.ModelConfig)")
    p.add_argument("--device", default="auto", help="auto, cpu or cuda")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    p.add_argument("--log-dir", default=None, help="TensorBoard folder (default runs/NAME)")
    p.add_argument("--resume", action="store_true", help="continue an interrupted training")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(func=_main)


def extra_sources(text: str) -> dict[str, tuple]:
    """``DIR[:WEIGHT],...`` -> TrainConfig's extra_data and extra_weights."""
    folders, weights = [], []
    for item in (s.strip() for s in text.split(",")):
        if not item:
            continue
        folder, _, tail = item.rpartition(":")
        try:
            weight = float(tail) if folder else 1.0
        except ValueError:  # a ':' that is part of the path
            folder, weight = item, 1.0
        if not folder:
            folder = item
        if not (math.isfinite(weight) and weight >= 0):
            raise ValueError(f"--extra-data {item}: the weight must be a number >= 0")
        folders.append(folder)
        weights.append(weight)
    return {"extra_data": tuple(folders), "extra_weights": tuple(weights)}


def _main(args: argparse.Namespace) -> int:
    augment = (AugmentConfig.none() if args.augment == "none"
               else _overrides(args.augment, AugmentConfig(), "augment"))
    epochs = {k: (getattr(args, f"epochs_{k}") if getattr(args, f"epochs_{k}") is not None
                  else args.epochs) for k in PHASES}
    cfg = TrainConfig(
        data=args.data, out=args.out, epochs=epochs, batch_size=args.batch_size, lr=args.lr,
        weight_decay=args.weight_decay, lr_schedule=args.lr_schedule, val_frac=args.val_frac,
        seed=args.seed, augment=augment, model=_overrides(args.model, ModelConfig(), "model"),
        phases=tuple(s.strip() for s in args.phases.split(",") if s.strip()),
        device=args.device, threads=args.threads, log_dir=args.log_dir, resume=args.resume,
        progress=not args.no_progress,
        **extra_sources(args.extra_data), data_weight=args.data_weight, init=args.init)
    summary = train_policies(cfg)
    brief = {k: {"best_epoch": v["best_epoch"], "val": v["val"], "seconds": v["seconds"]}
             for k, v in summary["phases"].items()}
    if args.json:
        print(json.dumps({"out": args.out, "params": summary["params"], "phases": brief}))
    else:
        for k, v in brief.items():
            print(f"{k}: best epoch {v['best_epoch']}, val {v['val']}, {v['seconds']} s")
        print(f"checkpoints in {Path(args.out) / 'checkpoints'}; next: "
              f"python -m offboard export --checkpoints {args.out} --out {args.out}")
    return 0
