"""Training checkpoints: state_dicts with the config needed to rebuild the model (never a pickled
model). Training writes them, export turns them into ONNX, verify re-runs them for parity.

A checkpoint folder (``models/NAME/checkpoints``) holds::

    cloud.pt       CloudPolicy (shared extractor + cloud head), trained first, end to end
    local.pt       LocalHead, plus a copy of the frozen extractor it was trained on
    cloud_raw.pt   CloudRawPolicy (the CNN on the raw image)

Each file is ``torch.save`` of a dict: ``{"format": "unilcd-checkpoint/1", "kind", "model_config",
"preprocessing", "state_dict", "extractor_state_dict" (local only), "epoch", "val_loss"}`` and loads
with ``torch.load(weights_only=True)``.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from offboard.models import (
    CloudPolicy,
    CloudRawPolicy,
    LocalPolicy,
    ModelConfig,
)
from onboard.bundle import Preprocessing

FORMAT = "unilcd-checkpoint/1"
FILES = {"cloud": "cloud.pt", "local": "local.pt", "cloud_raw": "cloud_raw.pt"}


class CheckpointError(ValueError):
    """A checkpoint that cannot be used; the message names the file and the fix."""


def preprocessing_from_json(d: dict[str, Any]) -> Preprocessing:
    return Preprocessing(image_size=tuple(d["image_size"]), scale=float(d["scale"]),
                         mean=tuple(d["mean"]), std=tuple(d["std"]),
                         layout=d.get("layout", "NCHW"), channels=d.get("channels", "RGB"))


def save_checkpoint(path: str | Path, kind: str, model: torch.nn.Module, cfg: ModelConfig,
                    pre: Preprocessing, **meta: Any) -> None:
    """Write atomically. For ``local`` only the head is stored, plus the extractor it runs on."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    blob: dict[str, Any] = {"format": FORMAT, "kind": kind, "model_config": cfg.to_json(),
                            "preprocessing": pre.to_json(), **meta}
    if kind == "local":
        assert isinstance(model, LocalPolicy)
        blob["state_dict"] = _cpu(model.head.state_dict())
        blob["extractor_state_dict"] = _cpu(model.extractor.state_dict())
    else:
        blob["state_dict"] = _cpu(model.state_dict())
    tmp = path.with_suffix(".tmp")
    torch.save(blob, tmp)
    os.replace(tmp, path)


def _cpu(sd: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    return {k: v.detach().cpu().contiguous() for k, v in sd.items()}


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} is missing (train with "
                              "`python -m offboard train-policies`)")
    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:
        raise CheckpointError(f"checkpoint {path} is unreadable: {e}") from None
    if not isinstance(blob, dict) or blob.get("format") != FORMAT:
        raise CheckpointError(f"{path} is not a {FORMAT} checkpoint (a pickled model? save "
                              "state_dicts with offboard.checkpoints.save_checkpoint)")
    return blob


@dataclass
class TrainedModels:
    cfg: ModelConfig
    preprocessing: Preprocessing
    cloud: CloudPolicy | None
    local: LocalPolicy | None
    cloud_raw: CloudRawPolicy | None
    meta: dict[str, dict[str, Any]]


def load_models(folder: str | Path, kinds: tuple[str, ...] = ("cloud", "local", "cloud_raw")
                ) -> TrainedModels:
    """Rebuild the trained models (eval mode, CPU) from a checkpoint folder."""
    folder = Path(folder)
    if (folder / "checkpoints").is_dir():
        folder = folder / "checkpoints"
    blobs = {k: load_checkpoint(folder / FILES[k]) for k in kinds}
    cfg = pre = None
    for kind, blob in blobs.items():
        c = ModelConfig.from_json(blob["model_config"])
        p = preprocessing_from_json(blob["preprocessing"])
        if cfg is None:
            cfg, pre = c, p
        elif c.shared_part() != cfg.shared_part() or p != pre:
            raise CheckpointError(f"{folder / FILES[kind]} was trained with another model "
                                  "config or preprocessing than the other checkpoints")
    assert cfg is not None and pre is not None
    if "local" in blobs:  # the local head's own sizes come from its checkpoint
        cfg = cfg.with_local_of(ModelConfig.from_json(blobs["local"]["model_config"]))
    cloud = local = raw = None
    try:
        if "cloud" in blobs:
            cloud = CloudPolicy(cfg)
            cloud.load_state_dict(blobs["cloud"]["state_dict"])
            cloud.eval()
        if "local" in blobs:
            local = LocalPolicy(cfg)
            local.head.load_state_dict(blobs["local"]["state_dict"])
            local.extractor.load_state_dict(blobs["local"]["extractor_state_dict"])
            local.eval()
            if cloud is not None:
                _same_extractor(cloud, local, folder)
        if "cloud_raw" in blobs:
            raw = CloudRawPolicy(cfg)
            raw.load_state_dict(blobs["cloud_raw"]["state_dict"])
            raw.eval()
    except RuntimeError as e:  # shape / key mismatch in load_state_dict
        raise CheckpointError(f"checkpoints in {folder} do not fit their model config: {e}"
                              ) from None
    meta = {k: {m: v for m, v in b.items() if not m.endswith("state_dict")}
            for k, b in blobs.items()}
    return TrainedModels(cfg, pre, cloud, local, raw, meta)


def _same_extractor(cloud: CloudPolicy, local: LocalPolicy, folder: Path) -> None:
    a, b = cloud.extractor.state_dict(), local.extractor.state_dict()
    if any(not torch.equal(a[k], b[k]) for k in a):
        raise CheckpointError(f"{folder}: local.pt was trained on another extractor than the one "
                              "in cloud.pt; retrain the local head (train-policies --phases local)")
