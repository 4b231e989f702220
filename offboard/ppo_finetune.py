"""PPO fine-tuning of an imitation warm start without undoing it (``train-router --init-from``,
or ``--warm-start`` with ``--timesteps`` > 0).

PPO from the imitation warm start lowered ENS at every length tried (docs/router.md). The
known causes when PPO fine-tunes an imitation policy, and what this module does about each
(PIRLNav, CVPR 2023; Jump-Start RL, 2022):

- an untrained critic: its first advantages are noise, and the first policy steps follow the
  noise. ``critic_steps``: the first PPO updates train the value head only (the actor's
  learning rate is 0, its parameters receive no gradient), then the actor's learning rate rises
  linearly from 0 over ``lr_warmup_steps`` (``scaled_step``: the actor's steps scaled, so the
  optimizer keeps SB3's one parameter group and a fine-tuned router loads as a plain PPO);
- steps too large: the clip range and ``target_kl`` (SB3's early stop of an update's epochs)
  are flags of ``train-router``;
- drift: ``anchor_coef`` adds KL(pi_warm || pi) over the rollout's states, the warm start's
  action distribution as a soft behaviour-cloning target, with a weight decaying linearly to 0
  at ``anchor_decay_steps``;
- noise: ``--envs`` parallel twins (the batch per update is n_steps x envs).

``FinetunePPO.train`` is SB3's PPO update (clipped surrogate, value loss, entropy bonus, the
target_kl stop) with these three terms; the schedule is a pure function of the step count, so
tests pin it without running PPO.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np


@dataclass(frozen=True)
class FinetuneSchedule:
    """When the actor learns and how hard it is pulled back to the warm start, by PPO steps
    (environment transitions since the fine-tune began)."""

    critic_steps: int = 0  # value head only before this
    lr_warmup_steps: int = 0  # then the actor's learning rate rises linearly over these
    anchor_coef: float = 0.0  # KL(warm || policy) weight at the start
    anchor_decay_steps: int = 0  # ... falling linearly to 0 here (0: constant)

    def __post_init__(self) -> None:
        for name in ("critic_steps", "lr_warmup_steps", "anchor_decay_steps"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if self.anchor_coef < 0:
            raise ValueError(f"anchor_coef must be >= 0, got {self.anchor_coef}")

    def critic_only(self, step: int) -> bool:
        return step < self.critic_steps

    def actor_lr_scale(self, step: int) -> float:
        """0 in the critic-only phase, then a linear ramp to 1 over ``lr_warmup_steps``."""
        if self.critic_only(step):
            return 0.0
        if self.lr_warmup_steps == 0:
            return 1.0
        return min((step - self.critic_steps + 1) / self.lr_warmup_steps, 1.0)

    def anchor_weight(self, step: int) -> float:
        """``anchor_coef`` decaying linearly to 0 at ``anchor_decay_steps`` (0: never)."""
        if self.anchor_decay_steps == 0:
            return self.anchor_coef
        return self.anchor_coef * max(1.0 - step / self.anchor_decay_steps, 0.0)

    def to_json(self) -> dict:
        return asdict(self)


def categorical_kl(p_logits, q_logits):
    """KL(p || q) per row of two batches of categorical logits (torch tensors)."""
    import torch

    log_p = torch.log_softmax(p_logits, dim=-1)
    log_q = torch.log_softmax(q_logits, dim=-1)
    return (log_p.exp() * (log_p - log_q)).sum(-1)


def action_logits(policy, obs):
    """The actor's action logits of an SB3 ActorCriticPolicy with a Discrete action space."""
    return policy.get_distribution(obs).distribution.logits


def actor_parameters(policy) -> list:
    """The parameters only the actor uses (its MLP branch and action head)."""
    return list(policy.mlp_extractor.policy_net.parameters()) + \
        list(policy.action_net.parameters())


def critic_parameters(policy) -> list:
    """Everything else: the value branch and head (and any shared extractor)."""
    actor = {id(p) for p in actor_parameters(policy)}
    return [p for p in policy.parameters() if id(p) not in actor]


def scaled_step(optimizer, params: list, scale: float) -> None:
    """``optimizer.step()`` with the step of ``params`` scaled by ``scale``: the same as their
    learning rate times ``scale`` (an Adam step is linear in its learning rate), while the
    optimizer keeps the one parameter group a plain SB3 PPO saves and loads."""
    import torch

    if scale >= 1.0:
        optimizer.step()
        return
    before = [p.detach().clone() for p in params]
    optimizer.step()
    with torch.no_grad():
        for p, b in zip(params, before, strict=True):
            p.copy_(b + scale * (p - b))


def _ppo_class():
    import torch as th
    from stable_baselines3 import PPO
    from stable_baselines3.common.utils import explained_variance
    from torch.nn import functional as F

    class FinetunePPO(PPO):
        """SB3 PPO whose update adds the fine-tune's critic-only phase, actor learning-rate
        warm-up and decaying KL anchor to the warm start (module docstring). Without
        ``configure_finetune`` it is PPO."""

        schedule = FinetuneSchedule()
        anchor = None  # the warm start's policy (frozen), for the KL term

        def configure_finetune(self, schedule: FinetuneSchedule, anchor_policy=None) -> None:
            """The schedule, and the warm start's policy to anchor to (taken over: frozen and
            in eval mode; pass a policy nothing else trains, e.g. one loaded for this)."""
            self.schedule = schedule
            self.anchor = anchor_policy
            if anchor_policy is not None:
                anchor_policy.set_training_mode(False)
                for p in anchor_policy.parameters():
                    p.requires_grad_(False)

        def _set_rates(self, step: int) -> float:
            """SB3's learning rate for the optimizer (one group, as plain PPO saves and loads
            it); the actor's share of it, applied to its steps by ``scaled_step``."""
            self._update_learning_rate(self.policy.optimizer)
            scale = self.schedule.actor_lr_scale(step)
            self.logger.record("finetune/actor_lr_scale", scale)
            return scale

        def minibatch_loss(self, data, clip_range: float, step: int) -> tuple:
            """(loss, logs) of one minibatch: PPO's, the anchor term, the critic-only cut."""
            actions = data.actions.long().flatten()
            values, log_prob, entropy = self.policy.evaluate_actions(data.observations, actions)
            value_loss = F.mse_loss(data.returns, values.flatten())
            log_ratio = log_prob - data.old_log_prob
            with th.no_grad():
                approx_kl = th.mean(th.exp(log_ratio) - 1 - log_ratio).item()
            if self.schedule.critic_only(step):
                return self.vf_coef * value_loss, {"value": value_loss.item(),
                                                   "approx_kl": approx_kl}
            adv = data.advantages
            if self.normalize_advantage and len(adv) > 1:
                adv = (adv - adv.mean()) / (adv.std() + 1e-8)
            ratio = th.exp(log_ratio)
            policy_loss = -th.min(adv * ratio,
                                  adv * th.clamp(ratio, 1 - clip_range, 1 + clip_range)).mean()
            loss = policy_loss - self.ent_coef * th.mean(entropy) + self.vf_coef * value_loss
            logs = {"value": value_loss.item(), "policy": policy_loss.item(),
                    "entropy": th.mean(entropy).item(), "approx_kl": approx_kl,
                    "clip_fraction": th.mean((th.abs(ratio - 1) > clip_range).float()).item()}
            weight = self.schedule.anchor_weight(step)
            if self.anchor is not None and weight > 0:
                with th.no_grad():
                    warm = action_logits(self.anchor, data.observations)
                kl = categorical_kl(warm, action_logits(self.policy, data.observations)).mean()
                loss = loss + weight * kl
                logs["anchor_kl"] = kl.item()
            return loss, logs

        def train(self) -> None:
            step = self.num_timesteps
            self.policy.set_training_mode(True)
            scale = self._set_rates(step)
            clip_range = self.clip_range(self._current_progress_remaining)
            logs: dict[str, list[float]] = {}
            stop = False
            for _ in range(self.n_epochs):
                for data in self.rollout_buffer.get(self.batch_size):
                    loss, one = self.minibatch_loss(data, clip_range, step)
                    for k, v in one.items():
                        logs.setdefault(k, []).append(v)
                    if (self.target_kl is not None and not self.schedule.critic_only(step)
                            and one["approx_kl"] > 1.5 * self.target_kl):
                        stop = True  # SB3's rule: this update has moved the policy enough
                        break
                    self.policy.optimizer.zero_grad()
                    loss.backward()
                    th.nn.utils.clip_grad_norm_(self.policy.parameters(), self.max_grad_norm)
                    scaled_step(self.policy.optimizer, actor_parameters(self.policy), scale)
                self._n_updates += 1
                if stop:
                    break
            for k, v in logs.items():
                self.logger.record(f"train/{k}", float(np.mean(v)))
            self.logger.record("finetune/anchor_weight", self.schedule.anchor_weight(step))
            self.logger.record("finetune/critic_only", float(self.schedule.critic_only(step)))
            self.logger.record("train/explained_variance", explained_variance(
                self.rollout_buffer.values.flatten(), self.rollout_buffer.returns.flatten()))
            self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")

    return FinetunePPO


_CLASS = None


def finetune_ppo_class():
    """``FinetunePPO`` (built on first use: stable-baselines3 is imported only then)."""
    global _CLASS
    if _CLASS is None:
        _CLASS = _ppo_class()
    return _CLASS
