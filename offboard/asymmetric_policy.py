"""An SB3 actor-critic whose critic sees more than its actor (``train-router
--privileged-critic``).

The router's value under the "ens" reward depends on the ENS the episode has already earned,
its time left and the crowd around the car: none of that is in the car's observation, so a
critic that reads only what the actor reads explains little of the return (explained variance
about 0.2 in the fine-tunes of docs/router.md), and its advantages are mostly noise. Here the
observation is the car's layout followed by the twin's privileged values
(``sim.router_env.privileged_vector``): the actor reads the first ``actor_width`` values, the
critic all of them. Only the actor is exported (``offboard.router_export``), so the car runs a
router of its own layout; the privileged values exist only in training (asymmetric
actor-critic, Pinto et al. 2018).
"""

from __future__ import annotations

import torch
from stable_baselines3.common.policies import ActorCriticPolicy
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from torch import nn


class LeadingValues(BaseFeaturesExtractor):
    """The first ``width`` values of a flat observation."""

    def __init__(self, observation_space, width: int) -> None:
        super().__init__(observation_space, width)
        self.width = width

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return obs.flatten(1)[:, :self.width]


def _mlp(width: int, sizes: list[int], activation) -> tuple[nn.Sequential, int]:
    layers: list[nn.Module] = []
    for size in sizes:
        layers += [nn.Linear(width, size), activation()]
        width = size
    return nn.Sequential(*layers), width


class SplitMlpExtractor(nn.Module):
    """SB3's MlpExtractor (same parameter names) with inputs of different widths for its
    policy and value branches."""

    def __init__(self, pi_width: int, vf_width: int, net_arch: dict, activation_fn) -> None:
        super().__init__()
        self.policy_net, self.latent_dim_pi = _mlp(pi_width, list(net_arch["pi"]), activation_fn)
        self.value_net, self.latent_dim_vf = _mlp(vf_width, list(net_arch["vf"]), activation_fn)

    def forward(self, features):
        pi, vf = features
        return self.forward_actor(pi), self.forward_critic(vf)

    def forward_actor(self, features: torch.Tensor) -> torch.Tensor:
        return self.policy_net(features)

    def forward_critic(self, features: torch.Tensor) -> torch.Tensor:
        return self.value_net(features)


class AsymmetricPolicy(ActorCriticPolicy):
    """ActorCriticPolicy whose actor reads the observation's first ``actor_width`` values."""

    def __init__(self, observation_space, action_space, lr_schedule, actor_width: int,
                 **kwargs) -> None:
        width = observation_space.shape[0]
        if not 0 < actor_width <= width:
            raise ValueError(f"actor_width must be in 1..{width}, got {actor_width}")
        self.actor_width = actor_width
        kwargs["share_features_extractor"] = False
        super().__init__(observation_space, action_space, lr_schedule, **kwargs)

    def _build(self, lr_schedule) -> None:
        self.pi_features_extractor = LeadingValues(self.observation_space, self.actor_width)
        super()._build(lr_schedule)

    def _build_mlp_extractor(self) -> None:
        arch = self.net_arch if isinstance(self.net_arch, dict) else \
            {"pi": list(self.net_arch), "vf": list(self.net_arch)}
        self.mlp_extractor = SplitMlpExtractor(self.actor_width, self.features_dim, arch,
                                               self.activation_fn)

    def _get_constructor_parameters(self) -> dict:
        return {**super()._get_constructor_parameters(), "actor_width": self.actor_width}


def widen_critic(state: dict, extra: int) -> dict:
    """A plain policy's state dict for an AsymmetricPolicy with ``extra`` privileged inputs: the
    value branch's first layer gets zero weights for them, so the widened critic starts as
    exactly the saved one (and the actor is the saved actor)."""
    key = "mlp_extractor.value_net.0.weight"
    out = dict(state)
    w = state[key]
    out[key] = torch.cat([w, torch.zeros(w.shape[0], extra, dtype=w.dtype)], dim=1)
    return out
