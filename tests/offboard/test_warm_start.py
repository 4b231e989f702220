"""The router's warm start: the teacher rule, the returns it fits, and that imitation learns it."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from offboard.warm_start import Demonstrations, discounted_returns, imitate
from onboard.routers import ObservationLayout, RouterInput, StallProbeRouter


def _input(local_speed: float, history: list[tuple[float, float, float]]) -> RouterInput:
    return RouterInput(0.0, np.zeros(3, np.float32), np.asarray(history, np.float32).reshape(-1, 3),
                       None, np.array([0.0, local_speed], np.float32))


def test_stall_probe_asks_only_while_the_local_head_stops():
    r = StallProbeRouter(0.3)
    local = [(0.0, 0.5, 0.0)] * 4
    assert not r.decide(_input(0.8, local))  # the local head drives: local
    assert r.decide(_input(0.1, local))  # it stops after k local ticks: probe the cloud
    probed = local[1:] + [(0.0, 0.0, 1.0)]  # the cloud said stop too
    assert not r.decide(_input(0.1, probed))  # wait k ticks before the next probe
    go = local[1:] + [(0.0, 0.6, 1.0)]  # the cloud said go
    assert r.decide(_input(0.1, go))  # keep asking
    assert not r.decide(_input(0.5, go))  # the local head drives again


def test_unpack_inverts_the_layout_vector():
    layout = ObservationLayout(5, 2, True, True)
    x = RouterInput(0.0, np.arange(5, dtype=np.float32), np.arange(6, dtype=np.float32)
                    .reshape(2, 3) + 10, None, np.array([0.2, 0.7], np.float32),
                    np.array([0.05, 0.3], np.float32))
    back = layout.unpack(layout.vector(x))
    for a, b in [(back.features, x.features), (back.history, x.history),
                 (back.local_action, x.local_action), (back.network, x.network)]:
        np.testing.assert_array_equal(a, b)
    with pytest.raises(ValueError, match="wants 15"):
        layout.unpack(np.zeros(14))


def test_discounted_returns_stop_at_episode_ends():
    rewards = np.array([[1.0, 1.0], [1.0, 2.0], [1.0, 3.0]], np.float32)
    dones = np.array([[0, 0], [1, 0], [0, 0]], np.float32)
    out = discounted_returns(rewards, dones, 0.5)
    np.testing.assert_allclose(out[:, 0], [1.5, 1.0, 1.0])  # env 0 ends at t = 1
    np.testing.assert_allclose(out[:, 1], [1 + 0.5 * 2 + 0.25 * 3, 2 + 0.5 * 3, 3])


class _Box(gym.Env):
    observation_space = gym.spaces.Box(-5, 5, (4,), np.float32)
    action_space = gym.spaces.Discrete(2)

    def reset(self, *, seed=None, options=None):
        return np.zeros(4, np.float32), {}

    def step(self, action):
        return np.zeros(4, np.float32), 0.0, True, False, {}


def test_imitation_learns_a_rare_rule_and_the_returns():
    from stable_baselines3 import PPO

    rng = np.random.default_rng(0)
    obs = rng.normal(size=(4000, 4)).astype(np.float32)
    actions = (obs[:, 1] < -1.0).astype(np.int64)  # ~16 % "cloud", as the teacher asks
    returns = (2.0 * obs[:, 0]).astype(np.float32)
    model = PPO("MlpPolicy", _Box(), policy_kwargs={"net_arch": {"pi": [16, 16],
                                                                 "vf": [64, 64]}}, seed=0)
    fig = imitate(model, Demonstrations(obs, actions, returns), epochs=30, progress=False)
    assert fig["held_out_agreement"] > 0.95 and fig["held_out_cloud_recall"] > 0.9
    assert fig["held_out_value_rmse"] < 0.5  # returns spread with std 2
    pred, _ = model.predict(obs[:200], deterministic=True)
    assert (pred == actions[:200]).mean() > 0.95
