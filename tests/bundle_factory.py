"""Tiny, real model bundles for tests anywhere: random weights, exported by the real exporter."""

from __future__ import annotations

from pathlib import Path

import torch

from offboard.checkpoints import save_checkpoint
from offboard.export import export_bundle
from offboard.models import CloudPolicy, CloudRawPolicy, LocalPolicy, ModelConfig
from onboard.bundle import Preprocessing

# small and quick, but the same structure (and still within the parameter limits)
TINY = ModelConfig(stem_width=8, stage_widths=(8, 16, 16, 32), stage_depths=(1, 1, 1, 1),
                   goal_hidden=16, head_hidden=(32,), local_pool=6, local_goal_hidden=8,
                   local_hidden=(16,))
PRE = Preprocessing(mean=(0.5, 0.45, 0.4), std=(0.25, 0.24, 0.26))


def make_checkpoints(folder: Path, cfg: ModelConfig = TINY, seed: int = 0) -> Path:
    """Freshly initialised models saved as a checkpoint folder (BN stats made non-trivial)."""
    torch.manual_seed(seed)
    cloud, raw = CloudPolicy(cfg), CloudRawPolicy(cfg)
    for m in (cloud, raw):  # one pass in train mode moves the BN statistics off their init
        m.train()
        with torch.no_grad():
            m(torch.randn(8, 3, *cfg.image_size), torch.randn(8, 2))
        m.eval()
    local = LocalPolicy(cfg, cloud.extractor)
    save_checkpoint(folder / "cloud.pt", "cloud", cloud, cfg, PRE, epoch=1, val_loss=0.1)
    save_checkpoint(folder / "local.pt", "local", local, cfg, PRE, epoch=1, val_loss=0.2)
    save_checkpoint(folder / "cloud_raw.pt", "cloud_raw", raw, cfg, PRE, epoch=1, val_loss=0.1)
    return folder


def make_tiny_bundle(root: Path, name: str = "tiny") -> Path:
    make_checkpoints(root / "checkpoints")
    export_bundle(root, root, name=name)
    return root
