"""The fine-tune's maths (offboard/ppo_finetune.py): its schedule, the KL anchor to the warm
start, the critic-only phase and the actor's learning-rate warm-up, on a toy environment."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch

from offboard.ppo_finetune import (
    FinetuneSchedule,
    actor_parameters,
    categorical_kl,
    critic_parameters,
    finetune_ppo_class,
)


class Toy(gym.Env):
    """Obs in R^3; action 1 pays when obs[0] > 0; 16-step episodes."""

    observation_space = gym.spaces.Box(-1.0, 1.0, (3,), np.float32)
    action_space = gym.spaces.Discrete(2)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        self.obs = self.np_random.uniform(-1, 1, 3).astype(np.float32)
        return self.obs, {}

    def step(self, action):
        r = float(int(action) == int(self.obs[0] > 0))
        self.t += 1
        self.obs = self.np_random.uniform(-1, 1, 3).astype(np.float32)
        return self.obs, r, False, self.t >= 16, {}


def _model(**kw):
    from stable_baselines3.common.vec_env import DummyVecEnv

    torch.manual_seed(0)
    venv = DummyVecEnv([Toy, Toy])
    params = {"n_steps": 64, "batch_size": 32, "n_epochs": 4, **kw}
    return finetune_ppo_class()("MlpPolicy", venv, seed=0,
                                policy_kwargs={"net_arch": {"pi": [8], "vf": [8]}}, **params)


def _flat(params) -> torch.Tensor:
    return torch.cat([p.detach().flatten().clone() for p in params])


def test_the_schedule_holds_the_actor_then_warms_it_and_the_anchor_decays():
    s = FinetuneSchedule(critic_steps=100, lr_warmup_steps=50, anchor_coef=2.0,
                         anchor_decay_steps=400)
    steps = list(range(0, 600, 7))
    scales = [s.actor_lr_scale(t) for t in steps]
    weights = [s.anchor_weight(t) for t in steps]
    assert all(s.critic_only(t) == (t < 100) for t in steps)
    assert all(v == 0.0 for t, v in zip(steps, scales, strict=True) if t < 100)
    assert all(0 < v <= 1 for t, v in zip(steps, scales, strict=True) if t >= 100)
    assert scales == sorted(scales) and scales[-1] == 1.0  # a ramp up, then the full rate
    assert s.actor_lr_scale(100) == pytest.approx(1 / 50) and s.actor_lr_scale(124) == 0.5
    assert s.actor_lr_scale(149) == 1.0
    assert weights == sorted(weights, reverse=True)  # the pull only weakens
    assert s.anchor_weight(0) == 2.0 and s.anchor_weight(200) == pytest.approx(1.0)
    assert s.anchor_weight(400) == 0.0 and s.anchor_weight(10_000) == 0.0
    assert FinetuneSchedule(anchor_coef=0.5).anchor_weight(10**9) == 0.5  # no decay: constant
    assert FinetuneSchedule().actor_lr_scale(0) == 1.0  # defaults: plain PPO
    with pytest.raises(ValueError, match="critic_steps"):
        FinetuneSchedule(critic_steps=-1)
    with pytest.raises(ValueError, match="anchor_coef"):
        FinetuneSchedule(anchor_coef=-0.1)


def test_categorical_kl_is_the_kl_of_the_softmaxes():
    rng = np.random.default_rng(1)
    p, q = rng.normal(size=(5, 2)), rng.normal(size=(5, 2))
    pp = np.exp(p) / np.exp(p).sum(1, keepdims=True)
    qq = np.exp(q) / np.exp(q).sum(1, keepdims=True)
    want = (pp * np.log(pp / qq)).sum(1)
    got = categorical_kl(torch.as_tensor(p), torch.as_tensor(q)).numpy()
    np.testing.assert_allclose(got, want, rtol=1e-10)
    assert np.all(categorical_kl(torch.as_tensor(p), torch.as_tensor(p)).numpy() == 0)
    assert not np.allclose(got, categorical_kl(torch.as_tensor(q), torch.as_tensor(p)).numpy())


def test_the_anchor_adds_its_weighted_kl_to_the_loss():
    model = _model(learning_rate=1e-2)
    model.learn(128)
    anchor = _model().policy  # another policy: the anchor differs from the trained one
    with torch.no_grad():
        anchor.action_net.bias.copy_(torch.tensor([2.0, -2.0]))
    data = next(model.rollout_buffer.get(32))
    model.configure_finetune(FinetuneSchedule(anchor_coef=3.0, anchor_decay_steps=1000))
    plain, _ = model.minibatch_loss(data, 0.2, 500)  # no anchor policy: PPO's loss alone
    model.configure_finetune(FinetuneSchedule(anchor_coef=3.0, anchor_decay_steps=1000), anchor)
    anchored, logs = model.minibatch_loss(data, 0.2, 500)
    kl = categorical_kl(anchor.get_distribution(data.observations).distribution.logits,
                        model.policy.get_distribution(data.observations).distribution.logits)
    assert logs["anchor_kl"] == pytest.approx(kl.mean().item(), rel=1e-5)
    assert (anchored - plain).item() == pytest.approx(1.5 * kl.mean().item(), rel=1e-4)
    # the pull works: training with the anchor brings the policy nearer to it
    before = kl.mean().item()
    model.configure_finetune(FinetuneSchedule(anchor_coef=10.0), anchor)
    model.learn(512, reset_num_timesteps=False)
    with torch.no_grad():
        after = categorical_kl(anchor.get_distribution(data.observations).distribution.logits,
                               model.policy.get_distribution(data.observations)
                               .distribution.logits).mean().item()
    assert after < 0.2 * before


def test_the_critic_only_phase_moves_the_value_head_and_never_the_actor():
    model = _model(learning_rate=3e-3)
    model.configure_finetune(FinetuneSchedule(critic_steps=300, lr_warmup_steps=512))
    actor0, critic0 = _flat(actor_parameters(model.policy)), _flat(critic_parameters(model.policy))
    model.learn(256)  # two updates (at 128 and 256 steps), both before critic_steps
    loss, _ = model.minibatch_loss(next(model.rollout_buffer.get(32)), 0.2, 0)
    model.policy.optimizer.zero_grad()
    loss.backward()  # the critic-only loss reaches the value head alone
    assert all(p.grad is None or not p.grad.any() for p in actor_parameters(model.policy))
    assert any(p.grad is not None and p.grad.any() for p in critic_parameters(model.policy))
    assert torch.equal(_flat(actor_parameters(model.policy)), actor0)
    assert not torch.allclose(_flat(critic_parameters(model.policy)), critic0)
    model.learn(128, reset_num_timesteps=False)  # past it: the actor learns, warming up
    assert not torch.equal(_flat(actor_parameters(model.policy)), actor0)


def test_the_warm_up_scales_the_actors_step_and_leaves_the_critics():
    model = _model(learning_rate=3e-3, batch_size=128, n_epochs=1)  # one step per update
    model.learn(128)
    state = {k: v.clone() for k, v in model.policy.state_dict().items()}
    opt = model.policy.optimizer.state_dict()

    def one_update(schedule: FinetuneSchedule) -> tuple[torch.Tensor, torch.Tensor]:
        import copy

        model.policy.load_state_dict(state)
        model.policy.optimizer.load_state_dict(copy.deepcopy(opt))
        model.configure_finetune(schedule)
        model.num_timesteps = 124
        model.train()
        return (_flat(actor_parameters(model.policy)) - _flat(
            [state[k] for k in _actor_keys(model.policy)]),
            _flat(critic_parameters(model.policy)))

    full_actor, full_critic = one_update(FinetuneSchedule())
    warm_actor, warm_critic = one_update(FinetuneSchedule(critic_steps=100, lr_warmup_steps=50))
    assert FinetuneSchedule(critic_steps=100, lr_warmup_steps=50).actor_lr_scale(124) == 0.5
    torch.testing.assert_close(warm_actor, 0.5 * full_actor, rtol=1e-4, atol=1e-7)
    torch.testing.assert_close(warm_critic, full_critic)  # the critic at the full rate
    assert full_actor.abs().max() > 0


def test_a_fine_tuned_router_loads_as_a_plain_ppo(tmp_path):
    from stable_baselines3 import PPO

    model = _model()
    model.configure_finetune(FinetuneSchedule(critic_steps=64, lr_warmup_steps=64))
    model.learn(256)
    model.save(tmp_path / "m.zip")
    PPO.load(tmp_path / "m.zip")  # verify-models and the export load it so
    finetune_ppo_class().load(tmp_path / "m.zip")  # and --resume


def _actor_keys(policy) -> list[str]:
    ids = {id(p) for p in actor_parameters(policy)}
    return [k for k, p in policy.named_parameters() if id(p) in ids]


def test_the_actor_and_critic_groups_split_the_parameters():
    policy = _model().policy
    a, c = actor_parameters(policy), critic_parameters(policy)
    assert {id(p) for p in a}.isdisjoint({id(p) for p in c})
    assert len(a) + len(c) == len(list(policy.parameters()))
    assert any(p is policy.action_net.weight for p in a)
    assert any(p is policy.value_net.weight for p in c)
