"""Co-training on several sources (a car's drives and the twin's): each source's frames weigh
in the loss as its weight says (--data-weight, --extra-data DIR:WEIGHT)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from offboard.dataset import DatasetError, DrivingDataset
from offboard.models import CloudPolicy
from offboard.train import TrainConfig, extra_sources, l1_loss, train_policies
from tests.offboard.conftest import make_dataset


def test_the_weighted_loss_is_the_loss_of_the_weighted_frames(tiny_cfg):
    torch.manual_seed(0)
    model = CloudPolicy(tiny_cfg)
    image, goal = torch.randn(6, 3, 96, 96), torch.randn(6, 2)
    target = torch.rand(6, 2)
    weight = torch.tensor([1.0, 0.0, 2.0, 0.0, 1.0, 0.0])

    def grads(loss: torch.Tensor) -> list[torch.Tensor]:
        model.zero_grad()
        loss.backward()
        return [p.grad.clone() for p in model.parameters() if p.grad is not None]

    model.eval()  # no batch statistics: the frames do not see each other
    weighted = grads(l1_loss(model(image, goal), target, weight))
    keep = torch.tensor([0, 2, 2, 4])  # weight 2 = the frame twice
    alone = grads(l1_loss(model(image[keep], goal[keep]), target[keep]))
    assert all(torch.allclose(a, b, atol=1e-6) for a, b in zip(weighted, alone, strict=True))
    pred = model(image, goal).detach()
    assert torch.allclose(l1_loss(pred, target, torch.ones(6)), l1_loss(pred, target))


def test_each_sources_frames_carry_its_weight(tmp_path):
    car = DrivingDataset(make_dataset(tmp_path / "car", frames=5))
    twin = DrivingDataset(make_dataset(tmp_path / "twin", frames=4, seed=1))
    n_car = len(car)
    assert not car.weighted
    car.scale_weights(2.0)
    car.extend(twin, 0.25)
    assert car.weighted and len(car) == n_car + len(twin)
    w = car.batch(torch.arange(len(car)).numpy(), augment_=False)["weight"]
    assert torch.equal(w[:n_car], torch.full((n_car,), 2.0))
    assert torch.equal(w[n_car:], torch.full((len(twin),), 0.25))
    with pytest.raises(DatasetError, match="must be >= 0"):
        car.extend(twin, -1.0)


def test_extra_data_weights_are_parsed_and_a_folder_keeps_its_colons():
    assert extra_sources("data/twin:0.5, data/dagger") == {
        "extra_data": ("data/twin", "data/dagger"), "extra_weights": (0.5, 1.0)}
    assert extra_sources("runs/a:b") == {"extra_data": ("runs/a:b",), "extra_weights": (1.0,)}
    with pytest.raises(ValueError, match="weight must be a number >= 0"):
        extra_sources("data/twin:-2")


def test_training_uses_the_weights(tmp_path, tiny_cfg):
    """Every source at weight 0: nothing to learn, the training loss is exactly 0; the weights
    are in train.json."""
    car, twin = make_dataset(tmp_path / "car"), make_dataset(tmp_path / "twin", seed=1)
    summary = train_policies(TrainConfig(
        data=str(car), out=str(tmp_path / "m"), epochs={"cloud": 1, "local": 0, "cloud_raw": 0},
        phases=("cloud",), batch_size=8, val_frac=0.3, model=tiny_cfg, progress=False,
        threads=1, log_dir=str(tmp_path / "runs"), extra_data=(str(twin),),
        extra_weights=(0.0,), data_weight=0.0))
    assert summary["phases"]["cloud"]["history"][0]["train_l1"] == 0.0
    saved = json.loads((Path(tmp_path / "m") / "train.json").read_text())
    assert saved["dataset"]["extra"][0]["weight"] == 0.0 and saved["dataset"]["weight"] == 0.0
    assert saved["config"]["extra_weights"] == [0.0]
