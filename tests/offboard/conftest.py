"""Fixtures for the offboard tests: tiny models, synthetic datasets (bundles: tests/conftest.py)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from offboard.dataset import new_manifest, write_episode, write_manifest
from offboard.models import ModelConfig
from onboard.bundle import Preprocessing
from tests.bundle_factory import PRE, TINY, make_checkpoints  # noqa: F401 (tests import it)

torch.set_num_threads(1)


def synthetic_episode(rng: np.random.Generator, n: int, beams: int = 36) -> dict[str, np.ndarray]:
    """Frames whose 'speed' label is a function of the image centre (something to learn)."""
    images = rng.integers(0, 256, (n, 96, 96, 3), dtype=np.uint8)
    goals = np.stack([rng.uniform(0.5, 2.0, n), rng.uniform(-1, 1, n)], 1).astype(np.float32)
    speed = images[:, 40:56, 40:56, 0].mean(axis=(1, 2)) / 255.0
    actions = np.stack([np.tanh(goals[:, 1]), speed], 1).astype(np.float32)
    return {"images": images, "goals": goals, "actions": actions,
            "ranges": rng.uniform(0, 8, (n, beams)), "poses": rng.normal(size=(n, 3)),
            "speeds": speed * 1.5, "t": np.arange(n) * 0.05, "blocked": speed < 0.5}


def make_dataset(root: Path, densities=("low", "high", "low", "high", "crowd", "crowd"),
                 frames: int = 12, seed: int = 0) -> Path:
    rng = np.random.default_rng(seed)
    manifest = new_manifest(action={"steering_max_rad": 0.45, "speed_max_mps": 1.5})
    for i, d in enumerate(densities):
        f = write_episode(root, i, synthetic_episode(rng, frames))
        manifest["episodes"].append({"index": i, "file": f, "seed": i, "density": d,
                                     "route": "r", "steps": frames})
    write_manifest(root, manifest)
    return root


@pytest.fixture
def tiny_cfg() -> ModelConfig:
    return TINY


@pytest.fixture
def pre() -> Preprocessing:
    return PRE


@pytest.fixture
def episode_maker():
    return synthetic_episode


@pytest.fixture
def dataset_dir(tmp_path: Path) -> Path:
    return make_dataset(tmp_path / "data")
