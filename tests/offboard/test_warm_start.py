"""The router's warm start: the teacher rule, the returns it fits, and that imitation learns it."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from offboard.warm_start import (
    Demonstrations,
    PatientGoTeacher,
    collect,
    discounted_returns,
    imitate,
)
from onboard.loop.routers import (
    ObservationLayout,
    RouterInput,
    StallClock,
    StallProbeRouter,
    patient_probe,
)


def _input(local_speed: float, history: list[tuple[float, float, float]],
           stall: tuple[float, float] = (0.0, 0.0)) -> RouterInput:
    return RouterInput(0.0, np.zeros(3, np.float32), np.asarray(history, np.float32).reshape(-1, 3),
                       None, np.array([0.0, local_speed], np.float32),
                       stall=np.asarray(stall, np.float32))


def test_stall_probe_asks_only_while_the_local_head_stops():
    r = StallProbeRouter()
    local = [(0.0, 0.5, 0.0)] * 4
    assert not r.decide(_input(0.8, local))  # the local head drives: local
    assert r.decide(_input(0.1, local))  # it stops after k local ticks: probe the cloud
    probed = local[1:] + [(0.0, 0.0, 1.0)]  # the cloud said stop too
    assert not r.decide(_input(0.1, probed))  # wait k ticks before the next probe
    go = local[1:] + [(0.0, 0.6, 1.0)]  # the cloud said go
    assert r.decide(_input(0.1, go))  # keep asking
    assert not r.decide(_input(0.5, go))  # the local head drives again


def test_the_stall_clock_counts_the_current_stall_and_the_stop_rate():
    c = StallClock(cap=4, window=2.0)
    for speed in (0.1, 0.2, 0.0):  # three ticks below STALL_SPEED
        c.push(speed)
    np.testing.assert_allclose(c.vector(), [3 / 4, 0.875])  # rate 0 -> .5 -> .75 -> .875
    c.push(0.1)
    c.push(0.1)
    assert c.vector()[0] == 1.0  # clipped at the cap
    c.push(0.9)  # the local head drives: the stall is over, the rate decays
    np.testing.assert_allclose(c.vector(), [0.0, 0.96875 / 2])
    c.reset()
    np.testing.assert_array_equal(c.vector(), [0.0, 0.0])


def test_patience_waits_out_short_stalls_unless_the_scene_is_busy():
    r = StallProbeRouter(patience=3, busy_patience=1, busy_rate=0.8, clock_cap=10)
    local = [(0.0, 0.5, 0.0)] * 4
    assert not r.decide(_input(0.1, local, (0.0, 0.0)))  # first stalled tick: wait
    assert not r.decide(_input(0.1, local, (0.1, 0.5)))  # second
    assert r.decide(_input(0.1, local, (0.2, 0.5)))  # third: the stall outlasted the patience
    assert r.decide(_input(0.1, local, (0.0, 0.8)))  # a busy scene: probe at once
    assert not r.decide(_input(0.5, local, (0.5, 0.9)))  # the local head drives: local
    with pytest.raises(ValueError, match="patience"):
        StallProbeRouter(patience=11, clock_cap=10)
    p = patient_probe()
    assert p.name == "patient-probe" and p.patience > p.busy_patience


def test_unpack_inverts_the_layout_vector():
    layout = ObservationLayout(5, 2, True, True, True)
    x = RouterInput(0.0, np.arange(5, dtype=np.float32), np.arange(6, dtype=np.float32)
                    .reshape(2, 3) + 10, None, np.array([0.2, 0.7], np.float32),
                    np.array([0.05, 0.3], np.float32), stall=np.array([0.4, 0.6], np.float32))
    v = layout.vector(x)
    np.testing.assert_allclose(v[-4:], [0.4, 0.6, 0.05, 0.3], rtol=1e-6)  # stall, then network
    back = layout.unpack(v)
    for a, b in [(back.features, x.features), (back.history, x.history),
                 (back.local_action, x.local_action), (back.network, x.network),
                 (back.stall, x.stall)]:
        np.testing.assert_array_equal(a, b)
    with pytest.raises(ValueError, match="wants 17"):
        layout.unpack(np.zeros(16))
    assert ObservationLayout.from_json(layout.to_json()) == layout
    old = {k: v for k, v in ObservationLayout(5, 2).to_json().items() if k != "stall"}
    assert ObservationLayout.from_json(old) == ObservationLayout(5, 2)  # older sidecars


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


def test_patient_go_asks_where_the_patient_probe_would_and_the_cloud_would_say_go():
    t = PatientGoTeacher()
    local = [(0.0, 0.5, 0.0)] * 4
    go, stop = np.array([0.0, 0.6]), np.array([0.0, 0.1])
    busy = (0.0, 0.9)  # a crowd: the patient probe asks at once
    assert t.decide(_input(0.1, local, busy), go)
    assert not t.decide(_input(0.1, local, busy), stop)  # the cloud would say stop too
    assert not t.decide(_input(0.1, local, (0.0, 0.0)), go)  # a fresh stall in a quiet scene
    assert t.decide(_input(0.1, local, (0.6, 0.0)), go)  # ... outlasted the patience
    assert not t.decide(_input(0.8, local, busy), go)  # the local head drives
    assert t.decide(_input(0.2, local, busy), np.array([0.0, 0.35]))  # a creep beats a stop
    assert not t.decide(_input(0.25, local, busy), np.array([0.0, 0.3]))  # ... a slow one does not


class _Answering(gym.Env):
    """A twin stand-in whose cloud answers go on odd ticks; the observation is a layout's."""

    observation_space = gym.spaces.Box(-5, 5, (ObservationLayout(1, 4, True, False, True).width,),
                                       np.float32)
    action_space = gym.spaces.Discrete(2)

    def _obs(self):
        v = np.zeros(self.observation_space.shape, np.float32)
        v[2] = 0.1  # the local head stops
        v[-1] = 0.9  # in a busy scene
        return v

    def reset(self, *, seed=None, options=None):
        self.k = 0
        return self._obs(), {}

    def step(self, action):
        self.k += 1
        self.taken = [*getattr(self, "taken", []), int(action)]
        return self._obs(), 0.0, False, self.k >= 50, {}

    def cloud_action(self):
        return np.array([0.0, 0.6 if self.k % 2 else 0.1], np.float32)


def test_a_privileged_teacher_hears_each_twins_cloud_before_it_decides():
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    venv = VecNormalize(DummyVecEnv([_Answering, _Answering]))
    demos = collect(venv, PatientGoTeacher(), ObservationLayout(1, 4, True, False, True), 40,
                    0.99, progress=False)
    assert demos.actions.tolist() == [0, 0, 1, 1] * 10  # cloud on the ticks it answers go


class _Cautious:
    """A driver policy that never asks the cloud, and counts what it was shown."""

    def __init__(self) -> None:
        self.seen = 0

    def predict(self, obs, deterministic=True):
        self.seen += len(obs)
        return np.zeros(len(obs), np.int64), None


def test_a_dagger_round_lets_the_router_drive_and_the_teacher_label():
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    from offboard.warm_start import merge

    venv = VecNormalize(DummyVecEnv([_Answering, _Answering]))
    layout = ObservationLayout(1, 4, True, False, True)
    first = collect(venv, PatientGoTeacher(), layout, 20, 0.99, progress=False)
    driver = _Cautious()
    before = [len(e.taken) for e in venv.venv.envs]
    more = collect(venv, PatientGoTeacher(), layout, 20, 0.99, progress=False, driver=driver)
    assert driver.seen == 20 and more.driver_actions.tolist() == [0] * 20
    assert all(set(e.taken[n:]) == {0} for e, n in zip(venv.venv.envs, before, strict=True))
    assert more.actions.tolist() == [0, 0, 1, 1] * 5  # still the teacher's labels
    assert more.agreement()["agreement"] == 0.5 and first.agreement() == {}
    both = merge(first, more, venv)
    assert len(both.actions) == 40
    np.testing.assert_allclose(both.obs, venv.normalize_obs(both.raw), rtol=1e-6)
