"""Shapes, parameter limits and the freezing of the shared extractor."""

from __future__ import annotations

import pytest
import torch

from offboard.models import (
    LOCAL_MAX_PARAMS,
    CloudPolicy,
    CloudRawPolicy,
    LocalPolicy,
    ModelConfig,
    check_param_limits,
    goal_features,
    param_counts,
)


@pytest.mark.parametrize("which", ["default", "tiny"])
@pytest.mark.parametrize("batch", [1, 3])
def test_shapes_and_action_ranges(which: str, batch: int, tiny_cfg: ModelConfig) -> None:
    cfg = ModelConfig() if which == "default" else tiny_cfg
    torch.manual_seed(0)
    image = torch.randn(batch, 3, 96, 96) * 3
    goal = torch.randn(batch, 2) * 3
    cloud = CloudPolicy(cfg).eval()
    local = LocalPolicy(cfg, cloud.extractor).eval()
    raw = CloudRawPolicy(cfg).eval()
    with torch.no_grad():
        emb, feats, a_local = local(image, goal)
        a_cloud = cloud(image, goal)
        a_head = cloud.head(emb, goal)
        a_raw = raw(image, goal)
    assert emb.shape == (batch, 1, 24, 24) == (batch, *cfg.embedding_shape)
    assert feats.shape == (batch, cfg.router_dim)
    assert 16 <= cfg.router_dim <= 48
    for a in (a_local, a_cloud, a_raw):
        assert a.shape == (batch, 2)
        assert (a[:, 0].abs() <= 1).all() and (a[:, 1] >= 0).all() and (a[:, 1] <= 1).all()
    torch.testing.assert_close(a_cloud, a_head)  # the cut changes nothing
    torch.testing.assert_close(feats[:, -2:], a_local)  # router features end with the action


def test_default_sizes_meet_the_issue_limits() -> None:
    cfg = ModelConfig()
    counts = param_counts(cfg)
    assert counts.local <= LOCAL_MAX_PARAMS
    assert counts.cloud >= 5 * counts.local
    assert counts.cloud_raw >= 5 * counts.local
    assert check_param_limits(counts) == []
    c, h, w = cfg.embedding_shape
    assert 2 * c * h * w <= 1200  # fp16 bytes on the wire


def test_limit_violations_are_reported() -> None:
    big_local = ModelConfig(local_pool=0, local_hidden=(2048, 512))
    problems = check_param_limits(param_counts(big_local))
    assert any("local policy" in p for p in problems)


def test_config_roundtrip_and_validation() -> None:
    cfg = ModelConfig(local_pool=6, head_pool="avg")
    assert ModelConfig.from_json(cfg.to_json()) == cfg
    with pytest.raises(ValueError):
        ModelConfig(shared_stages=4)
    with pytest.raises(ValueError):
        ModelConfig(stage_widths=(24, 50, 96, 192))
    with pytest.raises(ValueError):
        ModelConfig.from_json({"no_such_key": 1})


def test_goal_features_are_scaled_position_and_direction() -> None:
    f = goal_features(torch.tensor([[2.0, 0.0], [0.0, -4.0]]), 2.0)
    torch.testing.assert_close(f, torch.tensor([[1.0, 0.0, 1.0, 0.0], [0.0, -2.0, 0.0, -1.0]]),
                               atol=1e-3, rtol=0)


def test_local_training_leaves_the_shared_extractor_untouched(tiny_cfg: ModelConfig) -> None:
    torch.manual_seed(0)
    cloud = CloudPolicy(tiny_cfg)
    local = LocalPolicy(tiny_cfg, cloud.extractor)
    before = {k: v.clone() for k, v in local.extractor.state_dict().items()}
    head_before = {k: v.clone() for k, v in local.head.state_dict().items()}
    local.train()
    assert not local.extractor.training  # BN statistics must not move either
    assert all(not p.requires_grad for p in local.extractor.parameters())
    # a careless optimiser over *all* parameters must still not move the extractor
    opt = torch.optim.AdamW(local.parameters(), lr=1e-2)
    for _ in range(3):
        _, _, action = local(torch.randn(4, 3, 96, 96), torch.randn(4, 2))
        loss = (action - torch.rand(4, 2)).abs().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert all(p.grad is None for p in local.extractor.parameters())
    after = local.extractor.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before)  # weights and BN buffers
    assert any(not torch.equal(head_before[k], v) for k, v in local.head.state_dict().items())
    # and it is the very extractor of the cloud policy
    assert all(torch.equal(before[k], v) for k, v in cloud.extractor.state_dict().items())
