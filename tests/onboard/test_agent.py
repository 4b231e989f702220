"""The agent's tick: routing, deadline fallback, the paper's blocking mode, supervision."""

import numpy as np
import pytest

from onboard.bundle import load_bundle, preprocess
from onboard.cloud.link import EmulatedCloud
from onboard.inference import OnnxModel
from onboard.loop.agent import NOMINAL_LOCAL_S, Agent, AgentConfig
from onboard.loop.routers import CloudRouter, LocalRouter, PeriodicRouter, StallClock
from onboard.loop.safety import SafetySupervisor
from onboard.types import LaserScan

RNG = np.random.default_rng(0)
FRAME = RNG.integers(0, 255, (96, 96, 3), dtype=np.uint8)
GOAL = np.array([2.0, 0.1], np.float32)


@pytest.fixture(scope="module")
def bundle(exported_bundle):
    return load_bundle(exported_bundle)


def make_agent(bundle, router, latency="none", mode="deadline", supervisor=None, deadline=0.03):
    cloud = EmulatedCloud(OnnxModel.load(bundle.model("cloud_head")), network=latency)
    return Agent(bundle, router, cloud, supervisor,
                 AgentConfig(mode=mode, deadline_s=deadline, history=3))


def empty_scan():
    return LaserScan(0.0, -np.pi, 2 * np.pi / 360, 0.1, 8.0, np.zeros(360, np.float32))


def test_local_router_acts_locally_within_limits(bundle):
    agent = make_agent(bundle, LocalRouter())
    out = agent.tick(0.0, FRAME, GOAL, None, 0.0)
    assert out.source == "local" and not out.cloud_request and out.bytes_sent == 0
    assert abs(out.command.steering_rad) <= bundle.steering_max_rad
    assert 0 <= out.command.speed_mps <= bundle.speed_max_mps
    assert out.decision_s == NOMINAL_LOCAL_S
    assert set(out.timings) >= {"preprocess", "local", "router"}
    assert agent.history.array()[-1, 2] == 0.0


def test_cloud_reply_in_time_is_used(bundle):
    agent = make_agent(bundle, CloudRouter())
    out = agent.tick(0.0, FRAME, GOAL, None, 0.0)
    assert out.source == "cloud" and out.cloud_request
    assert out.bytes_sent == 24 * 24 * 2 + 8  # fp16 embedding + fp32 goal
    assert agent.history.array()[-1, 2] == 1.0
    assert agent.counters.cloud == 1
    # the command is the cloud head's action on the embedding as it crossed the wire (fp16),
    # computed here from the ONNX files, and not the local head's
    local = OnnxModel.load(bundle.model("local_head")).run(
        {"image": preprocess(FRAME, bundle.preprocessing), "goal": GOAL.reshape(1, 2)})
    wire = local["embedding"].astype(np.float16).astype(np.float32)
    cloud = OnnxModel.load(bundle.model("cloud_head")).run(
        {"embedding": wire, "goal": GOAL.reshape(1, 2)})["action"][0]
    assert not np.allclose(cloud, local["action"][0], atol=1e-3)  # the test can tell them apart
    assert out.command == agent.to_command(cloud)
    assert out.command != agent.to_command(out.local_action)


def test_late_cloud_reply_falls_back_to_the_local_action(bundle):
    agent = make_agent(bundle, CloudRouter(), latency="const:0.1", deadline=0.03)
    out = agent.tick(0.0, FRAME, GOAL, None, 0.0)
    assert out.source == "fallback" and out.cloud_request
    local = agent.to_command(out.local_action)
    assert out.command == local
    assert out.decision_s == pytest.approx(NOMINAL_LOCAL_S + 0.03)
    assert agent.counters.fallbacks == 1


def test_blocking_mode_holds_the_previous_command_until_the_reply(bundle):
    agent = make_agent(bundle, CloudRouter(), latency="const:0.12", mode="blocking")
    first = agent.tick(0.0, FRAME, GOAL, None, 0.0)
    assert first.source == "hold" and first.cloud_request and first.new_decision
    holds = [agent.tick(t, FRAME, GOAL, None, 0.0) for t in (0.05, 0.10)]
    assert all(h.source == "hold" and not h.new_decision and not h.cloud_request for h in holds)
    done = agent.tick(0.15, FRAME, GOAL, None, 0.0)
    assert done.source == "cloud" and not done.new_decision
    assert done.decision_s == pytest.approx(0.12)
    nxt = agent.tick(0.20, FRAME, GOAL, None, 0.0)
    assert nxt.cloud_request and nxt.new_decision  # a fresh decision after the reply
    assert agent.counters.holds == 4  # 3 while waiting + the new request's own tick


def test_periodic_router_mixes_sources(bundle):
    agent = make_agent(bundle, PeriodicRouter(2))
    sources = [agent.tick(k * 0.05, FRAME, GOAL, None, 0.0).source for k in range(4)]
    assert sources == ["cloud", "local", "cloud", "local"]


def test_supervisor_can_only_slow_the_agent(bundle):
    ranges = np.zeros(360, np.float32)
    ranges[175:186] = 0.5  # something 0.5 m in front of the LiDAR
    scan = LaserScan(0.0, -np.pi, 2 * np.pi / 360, 0.1, 8.0, ranges)
    agent = make_agent(bundle, LocalRouter(), supervisor=SafetySupervisor())
    out = agent.tick(0.0, FRAME, GOAL, scan, 1.0)
    assert out.command.speed_mps == 0.0
    assert out.command.steering_rad == out.policy_command.steering_rad
    assert (out.verdict.intervened) == (out.policy_command.speed_mps > 0)
    clear = agent.tick(0.05, FRAME, GOAL, empty_scan(), 1.0)
    assert clear.command == clear.policy_command


def test_router_hot_swap_between_ticks(bundle):
    agent = make_agent(bundle, LocalRouter())
    assert agent.tick(0.0, FRAME, GOAL, None, 0.0).source == "local"
    agent.swap_router(CloudRouter())
    assert agent.tick(0.05, FRAME, GOAL, None, 0.0).source == "cloud"


def test_bad_mode_is_refused():
    with pytest.raises(ValueError, match="cloud mode"):
        AgentConfig(mode="sometimes")


def test_the_router_sees_the_stall_clock_the_agent_keeps(bundle):
    agent = make_agent(bundle, LocalRouter())
    agent.stall = StallClock(cap=10, window=2.0, stop_below=1.01)  # every local action a stop
    for i in range(3):
        assert agent.observe(float(i), FRAME, GOAL, None).stall[0] == pytest.approx(i / 10)
        agent.tick(float(i), FRAME, GOAL, None, 0.0)
    np.testing.assert_allclose(agent.observe(3.0, FRAME, GOAL, None).stall, [0.3, 0.875])
    agent.reset()
    np.testing.assert_array_equal(agent.observe(4.0, FRAME, GOAL, None).stall, [0.0, 0.0])


class SlowLink(EmulatedCloud):
    """An in-process cloud whose answer takes ``real_s`` of wall clock to come back, whatever
    the network model says (a loaded machine, a slow real server)."""

    real_s = 0.06

    def reply(self, seq, elapsed_s, wait_s):
        import time

        time.sleep(self.real_s)
        return super().reply(seq, elapsed_s, wait_s)


@pytest.mark.parametrize("latency,source", [("const:0.01", "cloud"), ("const:0.1", "fallback")])
def test_modelled_waits_book_the_links_time_and_fps_the_wall_clock(bundle, latency, source):
    cloud = SlowLink(OnnxModel.load(bundle.model("cloud_head")), network=latency)
    booked = {}
    for modelled in (False, True):
        agent = Agent(bundle, CloudRouter(), cloud, None,
                      AgentConfig(deadline_s=0.03, history=3, measure_time=True,
                                  modelled_waits=modelled))
        out = agent.tick(0.0, FRAME, GOAL, None, 0.0)
        assert out.source == source
        assert out.decision_s >= SlowLink.real_s  # FPS stays on the wall clock either way
        booked[modelled] = out.wait_s
    assert booked[False] >= SlowLink.real_s  # the car's own: what it waited
    assert booked[True] == pytest.approx(0.01 if source == "cloud" else 0.03)  # the link's
