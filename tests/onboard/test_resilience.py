"""The loop under failure: a dead cloud server, a pedestrian dead ahead, stale sensors."""

import time
from dataclasses import replace

import numpy as np
import pytest

from offboard.serving.server import InferenceServer, ServerConfig
from onboard.bundle import load_bundle
from onboard.cloud.client import CloudClient
from onboard.loop.agent import Agent, AgentConfig
from onboard.loop.control import ControlLoop, DirectVehicle, Snapshot, Staleness
from onboard.loop.routers import CloudRouter, LocalRouter
from onboard.loop.safety import SafetySupervisor
from onboard.types import Image, LaserScan
from sim.config import TwinConfig
from sim.world import TwinWorld
from tests.sim.conftest import straight_route

FRAME = np.random.default_rng(0).integers(0, 255, (96, 96, 3), dtype=np.uint8)


class FreshPorts:
    """Sensors that are always fresh: the test is about the cloud, not the sensors. Keeps the
    time of every read, so a test can tell when something happened."""

    def __init__(self):
        self.times = []

    def read(self, now):
        self.times.append(now)
        scan = LaserScan(now, -np.pi, 2 * np.pi / 360, 0.1, 8.0, np.zeros(360, np.float32))
        return Snapshot(Image(now, FRAME), scan, 0.0, now, np.array([2.0, 0.0], np.float32))


class NullVehicle(DirectVehicle):
    def __init__(self):
        self.commands = []

    def command(self, steering, speed):
        self.commands.append((steering, speed))


DEADLINE_S = 1.0  # far above a loopback reply on a loaded machine: the test times nothing
EVENT_WAIT_S = 60.0  # how long a phase may take before it is a failure, not a slow machine
BREAKER_OPEN_S = 3600.0  # the breaker reopens only when the test moves the client's clock on


class SkippableClock:
    """The monotonic clock plus a skip: the test lets the breaker's open hour pass at once."""

    def __init__(self) -> None:
        self.skipped = 0.0

    def __call__(self) -> float:
        return time.monotonic() + self.skipped


def tick_until(loop, done) -> list[str]:
    """Tick until ``done(sources)`` is true of the sources since the call (fails after
    EVENT_WAIT_S: a limit for a hung test, not a timing)."""
    n, end = len(loop.sources), time.monotonic() + EVENT_WAIT_S
    while not done(loop.sources[n:]):
        assert time.monotonic() < end, f"gave up after {len(loop.sources) - n} ticks"
        loop.tick(len(loop.sources), time.monotonic())
    return loop.sources[n:]


def test_agent_survives_a_dead_cloud_server_and_comes_back(exported_bundle):
    bundle = load_bundle(exported_bundle)
    server = InferenceServer.from_bundle(exported_bundle, ServerConfig(port=0, log_every_s=0))
    server.start()
    port = server.port
    clock = SkippableClock()
    cloud = CloudClient(f"127.0.0.1:{port}", breaker_failures=3, breaker_open_s=BREAKER_OPEN_S,
                        max_backoff_s=0.2, clock=clock)
    assert cloud.wait_ready(EVENT_WAIT_S)
    agent = Agent(bundle, CloudRouter(), cloud, None, AgentConfig(deadline_s=DEADLINE_S))
    vehicle = NullVehicle()
    loop = ControlLoop(agent, FreshPorts(), vehicle, Staleness())
    tick_until(loop, lambda s: s[-5:] == ["cloud"] * 5)  # the cloud answers on loopback

    server.stop(grace=0)
    outage = tick_until(loop, lambda s: cloud.stats.breaker_opens > 0)
    assert set(outage) == {"fallback"}, outage  # carries on with the local action, every tick
    assert cloud.breaker.state == cloud.breaker.OPEN
    sent = cloud.stats.sent
    tick_until(loop, lambda s: len(s) >= 20)  # open: the local action, and nothing goes out
    assert cloud.stats.sent == sent, "the car kept asking a dead server"
    assert loop.sources[-20:] == ["fallback"] * 20
    assert len(vehicle.commands) == len(loop.sources)  # the car was commanded on every tick

    restarted = InferenceServer.from_bundle(exported_bundle,
                                            ServerConfig(port=port, log_every_s=0))
    restarted.start()
    assert tick_until(loop, lambda s: len(s) >= 5) == ["fallback"] * 5  # still open
    clock.skipped += BREAKER_OPEN_S  # the hour is over: the next request is the probe
    after = tick_until(loop, lambda s: s[-5:] == ["cloud"] * 5)
    assert set(after) <= {"fallback", "cloud"}  # back, and it stays back
    assert cloud.breaker.state == cloud.breaker.CLOSED
    restarted.stop(grace=0)
    cloud.close()


class FullSpeedAhead:
    """A local head that always says: straight on, full speed (whatever it sees)."""

    def __init__(self, spec):
        self.spec = spec

    def run(self, feeds):
        n = feeds["image"].shape[0]
        return {"embedding": np.zeros((n, 1, 24, 24), np.float32),
                "router_features": np.zeros((n, 38), np.float32),
                "action": np.tile(np.array([[0.0, 1.0]], np.float32), (n, 1))}


def charge_at_pedestrian(world, agent, distance_m: float) -> str | None:
    world.reset(0, straight_route(14.0), 0)
    world.add_pedestrians([[distance_m, 0.0]])
    agent.reset()
    obs = world.step(replace_cmd()).obs
    for _ in range(200):
        out = agent.tick(obs.t, FRAME, obs.goal, obs.scan, obs.odom.speed_mps)
        res = world.step(out.command)
        obs = res.obs
        if res.done:
            return res.reason
    return None


def replace_cmd():
    from onboard.types import Command

    return Command(0.0, 0.0)


@pytest.mark.parametrize("supervised", [True, False])
def test_forced_full_speed_at_a_pedestrian(exported_bundle, supervised):
    bundle = load_bundle(exported_bundle)
    world = TwinWorld(replace(TwinConfig(render=False), max_steps=400))  # LiDAR only
    agent = Agent(bundle, LocalRouter(), None, SafetySupervisor() if supervised else None,
                  local=FullSpeedAhead(bundle.model("local_head")))
    rng = np.random.default_rng(1)
    outcomes = [charge_at_pedestrian(world, agent, float(d)) for d in rng.uniform(2.0, 9.0, 20)]
    world.close()
    collisions = outcomes.count("collision")
    if supervised:
        assert collisions == 0, outcomes
        assert agent.counters.interventions > 0
    else:
        assert collisions == 20, outcomes


def test_stale_sensor_stops_the_car(exported_bundle):
    bundle = load_bundle(exported_bundle)

    class FrozenCamera(FreshPorts):
        def read(self, now):
            snap = super().read(now)
            return Snapshot(Image(now - 1.0, FRAME), snap.scan, 1.0, now, snap.goal)

    vehicle = NullVehicle()
    agent = Agent(bundle, LocalRouter())
    loop = ControlLoop(agent, FrozenCamera(), vehicle, Staleness(camera_s=0.25))
    for k in range(3):
        loop.tick(k, 10.0 + 0.05 * k)
    assert vehicle.commands == [(0.0, 0.0)] * 3 and loop.counts["stale"] == 3
    assert agent.counters.ticks == 0  # the agent never acted on a stale frame


def test_a_stage_that_throws_stops_the_car_for_that_tick(exported_bundle):
    class Broken(FreshPorts):
        def read(self, now):
            raise RuntimeError("camera driver fell over")

    vehicle = NullVehicle()
    loop = ControlLoop(Agent(load_bundle(exported_bundle), LocalRouter()), Broken(), vehicle)
    loop.tick(0, 10.0)
    assert vehicle.commands == [(0.0, 0.0)] and loop.counts["errors"] == 1
    assert "camera driver" in loop.last_error
