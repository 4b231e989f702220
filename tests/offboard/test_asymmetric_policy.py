"""``train-router --privileged-critic``: a fine-tune whose critic reads the twin's truth starts
as the saved router, its actor never reads the privileged values, and what is exported is the
car's router of the car's layout."""

from __future__ import annotations

import shutil
from pathlib import Path

import gymnasium as gym
import numpy as np
import onnxruntime as ort
import pytest
import torch

SRC = Path("models/default")
EXTRA = 12


class _Wide(gym.Env):
    """Only the spaces matter: load_init builds the model over them."""

    def __init__(self, width: int) -> None:
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (width,), np.float32)
        self.action_space = gym.spaces.Discrete(2)

    def reset(self, *, seed=None, options=None):
        return np.zeros(self.observation_space.shape, np.float32), {}

    def step(self, action):
        return np.zeros(self.observation_space.shape, np.float32), 0.0, True, False, {}


@pytest.fixture(scope="module")
def widened():
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import DummyVecEnv

    from offboard.train_router import PPO_PARAMS, load_init

    width = PPO.load(str(SRC / "checkpoints/router_model.zip"), device="cpu"
                     ).observation_space.shape[0]
    venv = DummyVecEnv([lambda: _Wide(width + EXTRA)])
    model, vecnorm = load_init(SRC / "checkpoints", venv, dict(PPO_PARAMS), 0, None, 0.0, EXTRA)
    return width, model, vecnorm


def _obs(width: int, n: int = 512, seed: int = 0) -> torch.Tensor:
    return torch.as_tensor(np.random.default_rng(seed).normal(0, 2, (n, width + EXTRA)),
                           dtype=torch.float32)


def test_the_widened_fine_tune_starts_as_the_saved_router_and_critic(widened):
    from stable_baselines3 import PPO

    width, model, _ = widened
    old = PPO.load(str(SRC / "checkpoints/router_model.zip"), device="cpu").policy
    x = _obs(width)
    with torch.no_grad():
        torch.testing.assert_close(model.policy.get_distribution(x).distribution.logits,
                                   old.get_distribution(x[:, :width]).distribution.logits)
        torch.testing.assert_close(model.policy.predict_values(x),
                                   old.predict_values(x[:, :width]))


def test_the_actor_never_reads_the_privileged_values_and_the_critic_does(widened):
    import copy

    width, model, _ = widened
    policy = copy.deepcopy(model.policy)  # the fixture's stays the saved router
    with torch.no_grad():
        for p in policy.parameters():  # any weights at all, as training may leave them
            p.copy_(torch.randn_like(p))
        x = _obs(width)
        y = x.clone()
        y[:, width:] = _obs(width, seed=1)[:, width:]
        torch.testing.assert_close(policy.get_distribution(x).distribution.logits,
                                   policy.get_distribution(y).distribution.logits)
        assert (policy.predict_values(x) - policy.predict_values(y)).abs().max() > 1e-3


def test_save_load_and_export_keep_the_car_layout(widened, tmp_path):
    from offboard.ppo_finetune import finetune_ppo_class
    from offboard.router_export import export_router, parity
    from onboard.loop.routers import ObservationLayout, read_sidecar

    width, model, vecnorm = widened
    model.save(str(tmp_path / "m.zip"))
    loaded = finetune_ppo_class().load(str(tmp_path / "m.zip"), device="cpu")
    assert loaded.policy.actor_width == width
    layout = ObservationLayout.from_json(read_sidecar(SRC / "router.onnx")["observation"])
    assert layout.width == width
    onnx = export_router(loaded, vecnorm, layout, tmp_path / "router.onnx")
    assert ort.InferenceSession(str(onnx)).get_inputs()[0].shape[-1] == width
    rows = np.random.default_rng(2).normal(0, 2, (256, width + EXTRA)).astype(np.float32)
    assert parity(loaded, vecnorm, onnx, rows) <= 1e-5
    # the exported router is the shipped one: widening and export changed no decision input
    x = rows[:, :width]
    want = ort.InferenceSession(str(SRC / "router.onnx")).run(["logits"], {"features": x})[0]
    got = ort.InferenceSession(str(onnx)).run(["logits"], {"features": x})[0]
    np.testing.assert_allclose(got, want, atol=1e-5)


def test_a_mismatched_or_asymmetric_init_is_refused(widened, tmp_path):
    from stable_baselines3.common.vec_env import DummyVecEnv

    from offboard.train_router import PPO_PARAMS, load_init

    width, model, vecnorm = widened
    venv = DummyVecEnv([lambda: _Wide(width + EXTRA + 1)])
    with pytest.raises(ValueError, match="inputs, this environment gives"):
        load_init(SRC / "checkpoints", venv, dict(PPO_PARAMS), 0, None, 0.0, EXTRA)
    run = tmp_path / "asym"
    run.mkdir()
    model.save(str(run / "router_model.zip"))
    shutil.copyfile(SRC / "checkpoints/router_vecnormalize.pkl", run / "router_vecnormalize.pkl")
    venv = DummyVecEnv([lambda: _Wide(width + 2 * EXTRA)])
    with pytest.raises(ValueError, match="an asymmetric router"):
        load_init(run, venv, dict(PPO_PARAMS), 0, None, 0.0, EXTRA)
