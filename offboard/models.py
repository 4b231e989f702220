"""The navigation policies, in plain PyTorch (no torchvision, no downloaded weights).

One RegNet-Y style CNN is cut in two (PAPER.md, Policies):

    image 3x96x96 --[shared extractor: stem + stage 1 + 1x1 bottleneck]--> embedding 1x24x24
    embedding --[cloud head: expander + stages 2..4 + pool]--(+ goal MLP)--> head MLP --> action
    embedding --[local head: pool + small FC]----------------(+ goal MLP)--> action, router features

- ``SharedExtractor``: the low-level part of the cloud CNN. Its receptive field is small (7x7 input
  pixels per embedding cell): it can say "something pedestrian-coloured is here", not "this blob is a
  person walking into my path". Trained end to end with the cloud head, then frozen.
- ``CloudHead``: everything after the embedding: deep, with a large receptive field. Runs offboard.
- ``CloudPolicy`` = extractor + cloud head (what is trained first, end to end).
- ``LocalPolicy`` = the frozen extractor + a goal MLP + a few small FC layers; it also emits the
  router features (``router_features``), so that the router stays a tiny MLP.
- ``CloudRawPolicy``: the same CNN on the raw image with no bottleneck (the paper's rows where the
  cloud gets the full image).

Inputs are the bundle's: ``image`` float32 [N,3,H,W] already preprocessed (onboard.bundle.preprocess),
``goal`` float32 [N,2], the next route target in the car frame in metres (x forward, y left). The goal
is featurised inside the model (scaled position and unit direction), so that the wire carries
metres. Actions are normalised: steering in [-1, 1] (tanh), speed in [0, 1] (sigmoid).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, fields, replace
from typing import Any

import torch
from torch import nn

# -- configuration ---------------------------------------------------------------------------------

LOCAL_FIELDS = ("local_pool", "local_goal_hidden", "local_hidden", "router_pool")


@dataclass(frozen=True)
class ModelConfig:
    """Every size of every model; stored in checkpoints and the bundle manifest."""

    image_size: tuple[int, int] = (96, 96)
    stem_width: int = 16
    stage_widths: tuple[int, ...] = (24, 48, 96, 192)
    stage_depths: tuple[int, ...] = (1, 2, 3, 2)
    group_width: int = 8
    se_ratio: float = 0.25  # 0 disables squeeze-excitation
    shared_stages: int = 1  # stages of the CNN inside the shared extractor
    embedding_channels: int = 1
    goal_scale_m: float = 2.0  # goal positions are divided by this before the goal MLPs
    # cloud (and cloud-raw) goal MLP and head
    goal_hidden: int = 64
    head_hidden: tuple[int, ...] = (256, 128)
    head_pool: str = "flatten"  # "flatten" (keeps where things are) or "avg"
    # local head
    local_pool: int = 12  # embedding average-pooled to PxP before the FC layers; 0 = no pooling
    local_goal_hidden: int = 16
    local_hidden: tuple[int, ...] = (64, 32)
    router_pool: int = 4  # router features: the embedding pooled to PxP, + stats, goal, action
    dropout: float = 0.0

    def __post_init__(self) -> None:
        if len(self.stage_widths) != len(self.stage_depths):
            raise ValueError("stage_widths and stage_depths must have the same length")
        if not 1 <= self.shared_stages < len(self.stage_widths):
            raise ValueError("shared_stages must leave at least one stage for the cloud head")
        if self.head_pool not in ("flatten", "avg"):
            raise ValueError(f"head_pool must be 'flatten' or 'avg', not {self.head_pool!r}")
        for w in self.stage_widths:
            if w % self.group_width:
                raise ValueError(f"stage width {w} is not a multiple of group_width")

    def shared_part(self) -> ModelConfig:
        """The config with the local head's own fields at their defaults: two configs with the
        same shared part have interchangeable extractors and cloud heads, so a local head can be
        retrained with another local config on an existing cloud checkpoint."""
        return replace(self, **{f: getattr(ModelConfig, f) for f in LOCAL_FIELDS})

    def with_local_of(self, other: ModelConfig) -> ModelConfig:
        return replace(self, **{f: getattr(other, f) for f in LOCAL_FIELDS})

    @property
    def embedding_shape(self) -> tuple[int, int, int]:
        """C, h, w of the embedding: the stem and every shared stage halve the resolution."""
        f = 2 ** (1 + self.shared_stages)
        h, w = self.image_size
        return (self.embedding_channels, h // f, w // f)

    @property
    def router_dim(self) -> int:
        c = self.embedding_channels
        return c * self.router_pool**2 + 4 * c + self.local_goal_hidden + 2

    def to_json(self) -> dict[str, Any]:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> ModelConfig:
        known = {f.name: f for f in fields(cls)}
        kw = {}
        for k, v in d.items():
            if k not in known:
                raise ValueError(f"unknown model config key {k!r}")
            kw[k] = tuple(v) if isinstance(v, list) else v
        return cls(**kw)


# -- building blocks -------------------------------------------------------------------------------


def conv_bn(c_in: int, c_out: int, k: int, stride: int = 1, groups: int = 1, act: bool = True
            ) -> nn.Sequential:
    layers: list[nn.Module] = [
        nn.Conv2d(c_in, c_out, k, stride=stride, padding=k // 2, groups=groups, bias=False),
        nn.BatchNorm2d(c_out),
    ]
    if act:
        layers.append(nn.ReLU(inplace=True))
    return nn.Sequential(*layers)


class SqueezeExcite(nn.Module):
    def __init__(self, channels: int, squeezed: int) -> None:
        super().__init__()
        self.pool = nn.AdaptiveAvgPool2d(1)
        self.fc1 = nn.Conv2d(channels, squeezed, 1)
        self.fc2 = nn.Conv2d(squeezed, channels, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        s = torch.relu(self.fc1(self.pool(x)))
        return x * torch.sigmoid(self.fc2(s))


class RegNetYBlock(nn.Module):
    """1x1 -> grouped 3x3 (stride) -> SE -> 1x1, plus a (projected) residual; bottleneck ratio 1."""

    def __init__(self, c_in: int, c_out: int, stride: int, group_width: int, se_ratio: float
                 ) -> None:
        super().__init__()
        self.a = conv_bn(c_in, c_out, 1)
        self.b = conv_bn(c_out, c_out, 3, stride=stride, groups=c_out // group_width)
        squeezed = max(1, round(se_ratio * c_in))
        self.se = SqueezeExcite(c_out, squeezed) if se_ratio > 0 else nn.Identity()
        self.c = conv_bn(c_out, c_out, 1, act=False)
        nn.init.zeros_(self.c[1].weight)  # each block starts as the identity (residual path)
        self.proj = (conv_bn(c_in, c_out, 1, stride=stride, act=False)
                     if (c_in != c_out or stride != 1) else nn.Identity())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.relu(self.proj(x) + self.c(self.se(self.b(self.a(x)))))


def make_stage(c_in: int, c_out: int, depth: int, cfg: ModelConfig) -> nn.Sequential:
    return nn.Sequential(*[
        RegNetYBlock(c_in if i == 0 else c_out, c_out, 2 if i == 0 else 1, cfg.group_width,
                     cfg.se_ratio)
        for i in range(depth)])


def goal_features(goal: torch.Tensor, scale_m: float) -> torch.Tensor:
    """[x/s, y/s, x/|g|, y/|g|]: where the target is, and which way it lies."""
    norm = torch.sqrt((goal * goal).sum(dim=1, keepdim=True) + 1e-6)
    return torch.cat([goal / scale_m, goal / norm], dim=1)


class GoalMLP(nn.Module):
    """The paper's 2-layer MLP on the waypoint (on its features, see goal_features)."""

    def __init__(self, hidden: int, scale_m: float) -> None:
        super().__init__()
        self.scale_m = scale_m
        self.net = nn.Sequential(nn.Linear(4, hidden), nn.ReLU(inplace=True),
                                 nn.Linear(hidden, hidden), nn.ReLU(inplace=True))

    def forward(self, goal: torch.Tensor) -> torch.Tensor:
        return self.net(goal_features(goal, self.scale_m))


def mlp(dims: Sequence[int], dropout: float = 0.0) -> nn.Sequential:
    """Linear layers with ReLU between them (none after the last)."""
    layers: list[nn.Module] = []
    for i in range(len(dims) - 1):
        layers.append(nn.Linear(dims[i], dims[i + 1]))
        if i < len(dims) - 2:
            layers.append(nn.ReLU(inplace=True))
            if dropout > 0:
                layers.append(nn.Dropout(dropout))
    return nn.Sequential(*layers)


def action_activation(z: torch.Tensor) -> torch.Tensor:
    """Steering in [-1, 1], speed in [0, 1]."""
    return torch.cat([torch.tanh(z[:, :1]), torch.sigmoid(z[:, 1:2])], dim=1)


class Trunk(nn.Module):
    """Stages after the cut + pooling: a feature vector for the head."""

    def __init__(self, cfg: ModelConfig, c_in: int, in_hw: tuple[int, int]) -> None:
        super().__init__()
        stages = []
        c = c_in
        h, w = in_hw
        for width, depth in zip(cfg.stage_widths[cfg.shared_stages:],
                                cfg.stage_depths[cfg.shared_stages:], strict=True):
            stages.append(make_stage(c, width, depth, cfg))
            c, h, w = width, h // 2, w // 2
        self.stages = nn.Sequential(*stages)
        self.flatten = cfg.head_pool == "flatten"
        self.pool = nn.Identity() if self.flatten else nn.AdaptiveAvgPool2d(1)
        self.out_dim = c * h * w if self.flatten else c

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.flatten(self.pool(self.stages(x)), 1)


# -- the models ------------------------------------------------------------------------------------


def early_layers(cfg: ModelConfig) -> tuple[nn.Module, nn.Sequential, int]:
    """Stem + the first ``shared_stages`` stages, and their output width: the part the shared
    extractor and the raw-image cloud CNN have in common (same parameter names in both)."""
    stem = conv_bn(3, cfg.stem_width, 3, stride=2)
    stages = []
    c = cfg.stem_width
    for width, depth in zip(cfg.stage_widths[:cfg.shared_stages],
                            cfg.stage_depths[:cfg.shared_stages], strict=True):
        stages.append(make_stage(c, width, depth, cfg))
        c = width
    return stem, nn.Sequential(*stages), c


class SharedExtractor(nn.Module):
    """Stem + the first stage(s) + a 1x1 bottleneck: image -> embedding [N, C, h, w]."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.stem, self.stages, c = early_layers(cfg)
        # BN keeps the embedding about unit scale: comfortable in fp16 on the wire
        self.bottleneck = conv_bn(c, cfg.embedding_channels, 1, act=False)

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        return self.bottleneck(self.stages(self.stem(image)))


class CloudHead(nn.Module):
    """embedding, goal -> action: expander + the remaining stages + goal MLP + head MLP."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        c_emb, h, w = cfg.embedding_shape
        c_exp = cfg.stage_widths[cfg.shared_stages - 1]
        self.expander = nn.Sequential(conv_bn(c_emb, c_exp, 3), conv_bn(c_exp, c_exp, 3))
        self.trunk = Trunk(cfg, c_exp, (h, w))
        self.goal = GoalMLP(cfg.goal_hidden, cfg.goal_scale_m)
        self.head = mlp([self.trunk.out_dim + cfg.goal_hidden, *cfg.head_hidden, 2], cfg.dropout)

    def forward(self, embedding: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        f = self.trunk(self.expander(embedding))
        return action_activation(self.head(torch.cat([f, self.goal(goal)], dim=1)))


class CloudPolicy(nn.Module):
    """Extractor + cloud head, trained end to end first."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.extractor = SharedExtractor(cfg)
        self.head = CloudHead(cfg)

    def forward(self, image: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        return self.head(self.extractor(image), goal)


class LocalHead(nn.Module):
    """embedding, goal -> (router_features, action): pool + goal MLP + a few small FC layers."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        c, h, w = cfg.embedding_shape
        p = cfg.local_pool
        self.pool = nn.AdaptiveAvgPool2d(p) if p else nn.Identity()
        feat = c * (p * p if p else h * w)
        self.goal = GoalMLP(cfg.local_goal_hidden, cfg.goal_scale_m)
        self.fc = mlp([feat + cfg.local_goal_hidden, *cfg.local_hidden, 2], cfg.dropout)
        self.router_pool = nn.AdaptiveAvgPool2d(cfg.router_pool)

    def forward(self, embedding: torch.Tensor, goal: torch.Tensor
                ) -> tuple[torch.Tensor, torch.Tensor]:
        g = self.goal(goal)
        z = self.fc(torch.cat([torch.flatten(self.pool(embedding), 1), g], dim=1))
        action = action_activation(z)
        return router_features(embedding, g, action, self.router_pool), action


def router_features(embedding: torch.Tensor, goal_feat: torch.Tensor, action: torch.Tensor,
                    pool: nn.Module) -> torch.Tensor:
    """[pooled embedding (C*P*P), per-channel mean/std/min/max (4C), goal features, action (2)]."""
    flat = torch.flatten(embedding, 2)  # N, C, h*w
    mean = flat.mean(dim=2)
    std = torch.sqrt(((flat - mean.unsqueeze(2)) ** 2).mean(dim=2) + 1e-6)
    stats = torch.cat([mean, std, flat.amin(dim=2), flat.amax(dim=2)], dim=1)
    return torch.cat([torch.flatten(pool(embedding), 1), stats, goal_feat, action], dim=1)


class LocalPolicy(nn.Module):
    """Frozen shared extractor + local head: image, goal -> embedding, router_features, action.

    Only ``head`` is trainable; ``freeze_extractor`` and ``train`` keep the extractor frozen in
    eval mode (its BatchNorm statistics do not move either).
    """

    def __init__(self, cfg: ModelConfig, extractor: SharedExtractor | None = None) -> None:
        super().__init__()
        self.cfg = cfg
        self.extractor = extractor if extractor is not None else SharedExtractor(cfg)
        self.head = LocalHead(cfg)
        self.freeze_extractor()

    def freeze_extractor(self) -> None:
        for p in self.extractor.parameters():
            p.requires_grad_(False)
        self.extractor.eval()

    def train(self, mode: bool = True) -> LocalPolicy:
        super().train(mode)
        self.extractor.eval()
        return self

    def forward(self, image: torch.Tensor, goal: torch.Tensor
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        with torch.no_grad():
            embedding = self.extractor(image)
        feats, action = self.head(embedding, goal)
        return embedding, feats, action


class CloudRawPolicy(nn.Module):
    """The cloud CNN on the raw image, with no bottleneck: image, goal -> action."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.stem, self.stages, c = early_layers(cfg)
        _, h, w = cfg.embedding_shape
        self.trunk = Trunk(cfg, c, (h, w))
        self.goal = GoalMLP(cfg.goal_hidden, cfg.goal_scale_m)
        self.head = mlp([self.trunk.out_dim + cfg.goal_hidden, *cfg.head_hidden, 2], cfg.dropout)

    def forward(self, image: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        f = self.trunk(self.stages(self.stem(image)))
        return action_activation(self.head(torch.cat([f, self.goal(goal)], dim=1)))


# -- bookkeeping -----------------------------------------------------------------------------------


def count_params(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


@dataclass
class ParamCounts:
    extractor: int
    local_head: int
    cloud_head: int
    cloud_raw: int
    local: int = field(init=False)  # what runs on the car: extractor + local head
    cloud: int = field(init=False)  # the cloud policy: extractor + cloud head

    def __post_init__(self) -> None:
        self.local = self.extractor + self.local_head
        self.cloud = self.extractor + self.cloud_head


LOCAL_MAX_PARAMS = 1_000_000
CLOUD_MIN_RATIO = 5.0


def param_counts(cfg: ModelConfig) -> ParamCounts:
    return ParamCounts(extractor=count_params(SharedExtractor(cfg)),
                       local_head=count_params(LocalHead(cfg)),
                       cloud_head=count_params(CloudHead(cfg)),
                       cloud_raw=count_params(CloudRawPolicy(cfg)))


def check_param_limits(counts: ParamCounts) -> list[str]:
    """The issue's limits: local <= 1 M parameters, cloud >= 5x local. Returns the violations."""
    problems = []
    if counts.local > LOCAL_MAX_PARAMS:
        problems.append(f"local policy has {counts.local} parameters (> {LOCAL_MAX_PARAMS})")
    if counts.cloud < CLOUD_MIN_RATIO * counts.local:
        problems.append(f"cloud policy has {counts.cloud} parameters, less than "
                        f"{CLOUD_MIN_RATIO:g}x the local policy's {counts.local}")
    return problems
