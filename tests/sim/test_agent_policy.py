"""The onboard agent driving the twin in simulated time (sim run --policy agent|local|cloud)."""

import json
import subprocess
import sys
from dataclasses import replace

import pytest

from onboard.score.energy import EnergyModel
from sim.agent_policy import AgentPolicy, make_bundle_policy
from sim.config import TwinConfig
from sim.routes import load_routes
from sim.runner import run_policy_episode
from sim.world import TwinWorld


@pytest.fixture(scope="module")
def short_world():
    w = TwinWorld(replace(TwinConfig(), max_steps=80))
    yield w
    w.close()


def test_periodic_agent_books_cloud_decisions_and_energy(short_world, exported_bundle):
    policy = AgentPolicy(exported_bundle, router="periodic", period=4, supervisor=True)
    rec = run_policy_episode(short_world, policy, load_routes("eval")[0], 0, 5)
    s = rec.stats
    assert s.n_local + s.n_cloud == rec.steps
    assert s.n_cloud == pytest.approx(rec.steps / 4, abs=1)
    e = EnergyModel()
    cloud_J = e.step_J(True, 24 * 24 * 2 + 8)  # fp16 embedding + the fp32 goal
    assert s.energy_J == pytest.approx(s.n_local * e.step_J(False) + s.n_cloud * cloud_J)


def test_blocking_cloud_with_latency_counts_decisions_not_ticks(short_world, exported_bundle):
    policy = make_bundle_policy("cloud", exported_bundle, latency="const:0.2")
    rec = run_policy_episode(short_world, policy, load_routes("eval")[0], 0, 5)
    s = rec.stats
    # each decision waits 0.2 s = 4 ticks, so about a quarter of the ticks start a decision
    assert s.n_local == 0 and s.n_cloud == pytest.approx(rec.steps / 5, abs=2)
    assert s.decision_s == pytest.approx(s.n_cloud * (0.01 + 0.2), rel=0.15)


def test_cloud_raw_sends_the_image(short_world, exported_bundle):
    policy = make_bundle_policy("cloud-raw", exported_bundle)
    assert policy.payload_bytes == 96 * 96 * 3 + 8
    rec = run_policy_episode(short_world, policy, load_routes("eval")[0], 0, 5)
    assert rec.stats.n_cloud == rec.steps


def test_sim_run_agent_cli_is_reproducible(exported_bundle):
    cmd = [sys.executable, "-m", "sim", "run", "--policy", "agent", "--router", "lidar",
           "--models", str(exported_bundle), "--density", "low", "--episodes", "1",
           "--seed", "2", "--json", "--latency", "gaussian:0.5,0.1"]
    a = subprocess.run(cmd, capture_output=True, text=True, timeout=240)
    b = subprocess.run(cmd, capture_output=True, text=True, timeout=240)
    assert a.returncode == 0, a.stderr
    assert a.stdout == b.stdout
    assert json.loads(a.stdout)["config"]["policy"] == "agent"
