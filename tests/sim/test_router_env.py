"""RouterEnv: a valid gymnasium env over the car's loop; the router it trains is what the car runs."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from onboard.bundle import preprocess
from onboard.inference import OnnxModel
from onboard.loop.routers import STALL_SPEED
from sim.router_env import RouterEnv, RouterEnvConfig


@pytest.fixture(scope="module")
def env(exported_bundle):
    e = RouterEnv(RouterEnvConfig(models=str(exported_bundle), densities=("low",),
                                  routes="eval", max_steps=60), seed=0)
    yield e
    e.close()


def test_check_env_passes(env):
    check_env(env, skip_render_check=True)


def test_the_observation_is_the_layout_the_car_builds(env):
    obs, info = env.reset(seed=3, options={"route": 0, "seed": 11})
    assert obs.shape == env.observation_space.shape == (env.layout.width,)
    # what the car's router would see, computed here from the bundle's local head on the
    # twin's frame: its router features, its action, and an empty history (4 x 3 zeros)
    o = env.ports.obs
    local = OnnxModel.load(env.bundle.model("local_head")).run(
        {"image": preprocess(o.image.rgb, env.bundle.preprocessing),
         "goal": np.asarray(o.goal, np.float32).reshape(1, 2)})
    f = local["router_features"].shape[-1]
    assert env.layout.width == f + 2 + 3 * 4
    np.testing.assert_allclose(obs[:f], local["router_features"][0], rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(obs[f:f + 2], local["action"][0], rtol=1e-6, atol=1e-6)
    np.testing.assert_array_equal(obs[f + 2:], np.zeros(12, np.float32))
    assert info["seed"] == 11 and info["route"] == env.routes[0].name
    # after a cloud step the newest history row is that tick's command and its source
    obs, _, _, _, info = env.step(1)
    cmd = env.vehicle.last
    newest = np.array([cmd.steering_rad / env.bundle.steering_max_rad,
                       cmd.speed_mps / env.bundle.speed_max_mps, 1.0], np.float32)
    np.testing.assert_allclose(obs[-3:], newest, rtol=1e-5, atol=1e-6)


def test_actions_route_the_tick_and_the_reward_charges_the_cloud(env):
    env.reset(seed=0, options={"route": 0, "seed": 5})
    sources, rewards = [], []
    for a in [0, 1] * 10:
        _, r, term, trunc, info = env.step(a)
        sources.append(info["source"])
        rewards.append((a, r, info["reward_terms"]["r_energy"]))
        assert not term
    assert sources == ["local", "cloud"] * 10
    # m_e is a cloud step waiting out its period: a cloud step with no wait keeps that wait's share
    cloud_J = env.cfg.energy.step_J(True, env.agent.cloud.bytes_per_request)
    assert env.max_step_J == pytest.approx(cloud_J + env.cfg.energy.idle_W * env.world.cfg.dt)
    assert all(e == pytest.approx(1 - cloud_J / env.max_step_J) for a, _, e in rewards if a == 1)
    assert all(e < 0.1 for a, _, e in rewards if a == 1)
    assert all(e > 0.9 for a, _, e in rewards if a == 0)


def test_cloud_action_is_what_the_cloud_answers_this_tick(env):
    env.reset(seed=0, options={"route": 0, "seed": 5})
    for _ in range(5):
        answer = env.cloud_action()  # asked before the tick, as a teacher does
        env.step(1)  # no latency: the reply acts in its tick
        assert env.vehicle.last == env.agent.to_command(answer)


def test_episodes_end_as_in_the_paper_and_report_their_metrics(env):
    env.reset(seed=0, options={"route": 0, "seed": 1})
    for _ in range(200):
        _, _, term, trunc, info = env.step(0)
        if term or trunc:
            break
    assert trunc and info["reason"] == "timeout"  # max_steps = 60 here (1500 by default)
    assert 0 <= info["episode_metrics"]["NS"] <= 100 and info["episode_metrics"]["RC"] > 0


def test_history_zero_and_network_inputs_change_the_layout(exported_bundle):
    e = RouterEnv(RouterEnvConfig(models=str(exported_bundle), densities=("low",), history=0,
                                  network=True, condition="wifi", max_steps=20), seed=0)
    try:
        obs, _ = e.reset(seed=0)
        features = e.bundle.model("local_head").output("router_features").shape[-1]
        assert obs.shape == (features + 2 + 2,)
        for _ in range(5):
            obs, *_ = e.step(1)
        assert obs[-2] > 0.0  # the smoothed round-trip time of the WiFi replies
    finally:
        e.close()


def test_the_stall_clock_input_is_the_agents(exported_bundle):
    e = RouterEnv(RouterEnvConfig(models=str(exported_bundle), densities=("low",), stall=True,
                                  network=True, max_steps=30), seed=0)
    try:
        obs, _ = e.reset(seed=0)
        features = e.bundle.model("local_head").output("router_features").shape[-1]
        assert obs.shape == (features + 2 + 12 + 2 + 2,) and e.layout.stall
        stops = 0
        for _ in range(25):
            np.testing.assert_array_equal(obs[-4:-2], e.agent.stall.vector())
            stops = stops + 1 if obs[features + 1] < STALL_SPEED else 0  # the local speed
            obs, *_ = e.step(0)
            assert obs[-4] == pytest.approx(min(stops, 100) / 100)  # its consecutive stops
    finally:
        e.close()


def test_sync_mode_waits_for_the_reply_in_simulated_time(exported_bundle):
    e = RouterEnv(RouterEnvConfig(models=str(exported_bundle), densities=("low",),
                                  latency="const:0.4", cloud_mode="sync", max_steps=20), seed=0)
    try:
        e.reset(seed=0)
        _, _, _, _, info = e.step(1)
        out = e.loop.output
        assert info["source"] == "cloud" and out.wait_s == pytest.approx(0.4)
        assert out.decision_s == pytest.approx(0.41)  # latency costs FPS, not position
    finally:
        e.close()


@pytest.mark.parametrize("flags, message", [
    (["--dagger-rounds", "1", "--timesteps", "10"], "needs a --warm-start teacher"),
    (["--warm-start", "patient-go", "--timesteps", "0"], "patient-go decides on the stall clock"),
])
def test_train_router_refuses_a_recipe_it_cannot_run(flags, message, tmp_path):
    r = subprocess.run([sys.executable, "-m", "offboard", "train-router", "--models",
                        str(tmp_path / "none"), *flags], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 2 and message in r.stderr


def test_train_router_exports_what_the_car_runs(exported_bundle, tmp_path):
    bundle = tmp_path / "bundle"
    shutil.copytree(exported_bundle, bundle)
    out = tmp_path / "run"
    r = subprocess.run([sys.executable, "-m", "offboard", "train-router", "--models", str(bundle),
                        "--timesteps", "256", "--envs", "1", "--density", "low", "--routes",
                        "eval", "--out", str(out), "--install", "--no-tune", "--no-progress",
                        "--json", "--warm-start", "patient-go", "--stall-clock",
                        "--warm-start-steps", "64", "--dagger-rounds", "1",
                        "--checkpoint-every", "256"],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    summary = json.loads(r.stdout.strip().splitlines()[-1])
    assert summary["parity_max_abs"] <= 1e-5 and summary["timesteps"] >= 256
    assert (out / "checkpoints").is_dir() and list((out / "tb").iterdir())
    warm = summary["warm_start"]  # the imitation ran first, and --resume would go on from it
    assert warm["teacher"] == "patient-go" and warm["transitions"] == 128  # + 1 DAgger round
    assert len(warm["dagger"]) == 1 and warm["dagger"][0]["transitions"] == 64
    assert (out / "checkpoints" / "router_0_steps.zip").is_file()

    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    from onboard.bundle import load_bundle
    from onboard.loop.routers import make_router

    loaded = load_bundle(bundle)
    router = make_router("onnx", bundle=loaded)  # the agent's onnx router loads it
    assert router.layout.width == loaded.manifest["models"]["router"]["observation"]["width"]
    zip_path, norm_path = out / "router_model.zip", out / "router_vecnormalize.pkl"
    assert router.layout.stall  # the car builds the stall clock input it was trained on
    cfg = RouterEnvConfig(models=str(bundle), densities=("low",), routes="eval", max_steps=80,
                          stall=True)
    env = RouterEnv(cfg, seed=4)
    vec = VecNormalize.load(str(norm_path), DummyVecEnv([lambda: RouterEnv(cfg, seed=4)]))
    model = PPO.load(str(zip_path))
    agree = 0
    obs, _ = env.reset(seed=4)
    for _ in range(40):
        o = env.ports.obs
        ri = env.agent.observe(o.t, o.image.rgb, o.goal, o.scan)
        car = router.decide(ri)
        learned, _ = model.predict(vec.normalize_obs(obs[None]), deterministic=True)
        agree += car == bool(learned[0])
        obs, *_ = env.step(int(car))
    env.close()
    assert agree == 40  # the car's ONNX router decides as the trained policy does

    from offboard.verify import verify_models

    report, problems = verify_models(bundle, frames=4)
    assert report["router"]["loads"] and report["router"]["parity_max_abs"] <= 1e-5, problems


def test_skipping_the_lidar_changes_nothing_the_router_or_the_metrics_see(exported_bundle):
    """Without the supervisor nothing reads the scan: a twin without ray casts drives the same
    episode (same trajectory, same metrics) in less time."""
    from dataclasses import replace

    from sim.agent_policy import AgentPolicy
    from sim.config import TwinConfig
    from sim.routes import load_routes
    from sim.runner import run_policy_episode
    from sim.world import TwinWorld

    route = load_routes("eval")[1]
    runs = []
    for lidar in (True, False):
        world = TwinWorld(replace(TwinConfig(), lidar_scans=lidar, max_steps=150))
        policy = AgentPolicy(exported_bundle, router="periodic", period=3, supervisor=False)
        runs.append(run_policy_episode(world, policy, route, 7, 30))
        world.close()
    with_lidar, without = runs
    np.testing.assert_array_equal(with_lidar.trajectory, without.trajectory)
    assert with_lidar.stats == without.stats


def test_the_energy_cap_is_a_cloud_step_with_or_without_a_period_of_idle_power(exported_bundle):
    cfg = RouterEnvConfig(models=str(exported_bundle), densities=("low",), routes="eval",
                          max_steps=20)
    period, step = (RouterEnv(replace(cfg, energy_cap=c)) for c in ("period", "step"))
    try:
        e, payload = cfg.energy, period.agent.cloud.bytes_per_request
        assert step.max_step_J == pytest.approx(e.max_step_J(payload))
        assert period.max_step_J == pytest.approx(e.max_step_J(payload) + e.idle_W * 0.05)
        step.reset(seed=0, options={"route": 0, "seed": 5})
        _, _, _, _, info = step.step(1)  # with m_e = the cloud step, a cloud step earns 0
        assert info["reward_terms"]["r_energy"] == pytest.approx(0.0, abs=1e-6)
    finally:
        period.close()
        step.close()
    with pytest.raises(ValueError, match="energy_cap"):
        replace(cfg, energy_cap="official")


class Arrived:
    """A twin reading as on the goal step (the rest as the twin said)."""

    done, reason = True, "goal"

    def __init__(self, reading):
        self._reading = reading

    def __getattr__(self, name):
        return getattr(self._reading, name)


@pytest.mark.parametrize("reward,bonus", [("paper", 0.0), ("paper-goal", 100.0)])
def test_the_goal_step_pays_the_variants_bonus(exported_bundle, reward, bonus):
    e = RouterEnv(RouterEnvConfig(models=str(exported_bundle), densities=("low",),
                                  routes="eval", max_steps=60, reward=reward), seed=0)
    try:
        e.reset(seed=0, options={"route": 0, "seed": 1})
        _, before, *_ = e.step(0)
        step = e.episode.step
        e.episode.step = lambda: Arrived(step())
        _, r, term, trunc, info = e.step(0)
        assert term and not trunc and info["reason"] == "goal"
        assert r == pytest.approx(info["reward_terms"]["reward"])
        assert r - bonus == pytest.approx(before, abs=0.5)  # a driving step's reward besides
        assert (r > 50.0) == (bonus > 0)
    finally:
        e.close()


def test_the_ens_rewards_add_up_to_the_episodes_ens(exported_bundle):
    """Undiscounted, the "ens" reward's return is the episode's ENS (a telescoping sum of its
    changes), whatever the router does: here a mix of local and cloud ticks."""
    from onboard.learn.reward import ENS_SCALE

    e = RouterEnv(RouterEnvConfig(models=str(exported_bundle), densities=("low",),
                                  routes="eval", max_steps=60, reward="ens"), seed=0)
    try:
        e.reset(seed=0, options={"route": 0, "seed": 1})
        total, done, k, info = 0.0, False, 0, {}
        while not done:
            _, r, term, trunc, info = e.step(int(k % 3 == 0))
            total += r + info["reward_terms"]["r_collision"]
            done, k = term or trunc, k + 1
        ens = info["episode_metrics"]["ENS"]
        assert ens > 1.0 and info["episode_metrics"]["cloud_fraction"] > 0.2
        assert total / ENS_SCALE == pytest.approx(ens, rel=1e-9, abs=1e-9)
    finally:
        e.close()


def test_privileged_vector_reads_the_crowd_around_the_car_by_its_heading():
    from sim.router_env import PRIVILEGED_WIDTH, privileged_vector

    people = np.array([[2.0, 0.0], [-1.0, 0.0], [0.0, 5.0], [20.0, 0.0]])
    local, cloud = np.array([0.1, 0.5]), np.array([-0.2, 0.9])
    v = privileged_vector(0.25, 0.5, 40.0, 60.0, 1.2, 1.5, (0.0, 0.0, 0.0), people, local, cloud)
    assert v.shape == (PRIVILEGED_WIDTH,) and v.dtype == np.float32
    np.testing.assert_allclose(v, [0.25, 0.5, 0.4, 0.6, 1.2, 0.5, 0.1, 0.2, 0.2, 0.1, -0.3, 0.4],
                               atol=1e-6)
    # turned around, the person behind is the one ahead; an angle past pi wraps
    for yaw in (np.pi, -np.pi, 3 * np.pi):
        back = privileged_vector(0, 0, 0, 0, 0, 0, (0.0, 0.0, yaw), people, local, cloud)
        assert back[7] == pytest.approx(0.1) and back[9] == pytest.approx(0.1)
    alone = privileged_vector(0, 0, 0, 0, 0, 0, (3.0, 4.0, 1.0), np.zeros((0, 2)), local, cloud)
    np.testing.assert_allclose(alone[6:10], [1.0, 1.0, 0.0, 0.0])


def test_the_privileged_observation_appends_the_truth_to_the_cars_layout(exported_bundle):
    """What the actor reads is the car's layout, value for value; the critic's extra values
    follow it and count the episode's time."""
    from sim.router_env import PRIVILEGED_WIDTH

    cfg = RouterEnvConfig(models=str(exported_bundle), densities=("low",), routes="eval",
                          max_steps=60, reward="ens")
    plain, wide = RouterEnv(cfg), RouterEnv(replace(cfg, privileged=True))
    try:
        assert wide.observation_space.shape == (plain.layout.width + PRIVILEGED_WIDTH,)
        opts = {"route": 0, "seed": 7}
        a, _ = plain.reset(seed=0, options=opts)
        b, _ = wide.reset(seed=0, options=opts)
        np.testing.assert_array_equal(b[:plain.layout.width], a)
        assert b[plain.layout.width] == 0.0  # no time used yet
        for k in range(1, 4):
            a, ra, *_ = plain.step(k % 2)
            b, rb, _, _, info = wide.step(k % 2)
            np.testing.assert_array_equal(b[:plain.layout.width], a)
            assert ra == rb  # the reward is the same problem's
            extra = b[plain.layout.width:]
            assert extra[0] == pytest.approx(k / 60)
            assert extra[2] == pytest.approx(wide._ens / 100) and extra[4] > 0  # moving
    finally:
        plain.close()
        wide.close()
