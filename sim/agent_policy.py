"""The onboard agent as a twin policy: the car's own control loop, run in simulated time.

``python -m sim run --policy agent --router R`` and the bundle policies (``local``: router local,
no supervisor; ``cloud``: router cloud on the embedding; ``cloud-raw``: router cloud on the raw
image; the paper's blocking mode with the emulated network) all drive the twin through the car's
``onboard.loop.control.ControlLoop`` and ``onboard.loop.agent.Agent``, with an in-process cloud head
(``onboard.cloud.link.EmulatedCloud``), so evaluation measures exactly what the car runs. The
twin's observation is the loop's ports; the loop's command is what the runner steps the world
with.
"""

from __future__ import annotations

from pathlib import Path

from onboard.bundle import load_bundle
from onboard.cloud.link import EmulatedCloud
from onboard.inference import OnnxModel
from onboard.loop.agent import Agent, AgentConfig
from onboard.loop.control import ControlLoop
from onboard.loop.episodes import LoopDriver
from onboard.loop.routers import make_router
from onboard.loop.safety import SafetySupervisor, SupervisorConfig
from onboard.score.energy import EnergyModel
from onboard.score.metrics import Decision
from sim.conditions import SIM_RUN_DEADLINE_MS
from sim.types import Observation
from sim.world_ports import CommandSink, WorldPorts

BUNDLE_POLICIES = {  # --policy -> (router, payload, supervisor)
    "local": ("local", "embedding", False),
    "cloud": ("cloud", "embedding", False),
    "cloud-raw": ("cloud", "image", False),
}


class AgentPolicy:
    """``router`` is a router name (``onboard.loop.routers.make_router``) or a router object, or a
    callable ``(bundle, cloud) -> router`` for routers that need the bundle or the cloud link."""

    def __init__(self, bundle_dir: str | Path, router="local", payload: str = "embedding",
                 supervisor: bool = True, latency: str = "none", mode: str = "blocking",
                 deadline_s: float = SIM_RUN_DEADLINE_MS / 1e3, seed: int = 0, period: int = 5,
                 lidar_threshold_m: float = 2.0, history: int = 4, name: str | None = None,
                 supervisor_config: SupervisorConfig | None = None,
                 energy: EnergyModel | None = None, measure_time: bool = False) -> None:
        self.bundle = load_bundle(bundle_dir)
        kind = "cloud_head" if payload == "embedding" else "cloud_raw"
        cloud = None
        if router != "local":
            cloud = EmulatedCloud(OnnxModel.load(self.bundle.model(kind)), network=latency,
                                  payload=payload, seed=seed)
        if isinstance(router, str):
            router = make_router(router, period=period, lidar_threshold_m=lidar_threshold_m,
                                 bundle=self.bundle)
        elif callable(router) and not hasattr(router, "decide"):
            router = router(self.bundle, cloud)
        self.agent = Agent(
            self.bundle, router, cloud,
            SafetySupervisor(supervisor_config) if supervisor else None,
            AgentConfig(mode=mode, deadline_s=deadline_s, history=history,
                        measure_time=measure_time))
        self.measure_time = measure_time
        self.energy = energy or EnergyModel()
        self.ports, self.vehicle = WorldPorts(), CommandSink()
        self.loop = ControlLoop(self.agent, self.ports, self.vehicle, energy=self.energy)
        # the one episode loop drives this loop; its network draws are seeded per episode
        self.driver = LoopDriver(self.loop, agent_seed=lambda _: self._next_episode(),
                                 fail_on_error=True)
        self.name = name or f"agent:{self.agent.router.name}"
        self.payload_bytes = cloud.bytes_per_request if cloud else 0
        self.seed = seed
        self._episode = 0
        self._k = 0

    def seed_episodes(self, seed: int) -> None:
        """Restart the episode count: the next episode's network delays depend on ``seed``
        alone (an evaluation worker can then run any episode and get the same draws)."""
        self.seed, self._episode = seed, 0

    def _next_episode(self) -> int:
        """The agent's seed for the next episode: (seed, episode number), whatever route and
        seed the episode has, so that an evaluation worker can run any episode alone."""
        self._episode += 1
        self._k = 0
        return self.seed * 100003 + self._episode - 1

    def reset(self, world) -> None:
        """Per episode, when this agent rides along in another driver's episode (``offboard
        collect``'s learner); its own episodes go through ``driver``."""
        self.driver.reset(0)

    def act(self, obs: Observation) -> Decision:
        """One tick on ``obs`` (nested in another driver's episode)."""
        self.ports.obs = obs
        decision = self.driver.act(self._k, obs.t)
        self._k += 1
        return decision


def make_bundle_policy(kind: str, bundle_dir: str | Path, latency: str = "none", seed: int = 0,
                       **kw) -> AgentPolicy:
    """``python -m sim run --policy {local,cloud,cloud-raw} --models DIR``."""
    if kind not in BUNDLE_POLICIES:
        raise ValueError(f"unknown bundle policy {kind!r}; choose {', '.join(BUNDLE_POLICIES)}")
    router, payload, supervisor = BUNDLE_POLICIES[kind]
    return AgentPolicy(bundle_dir, router=router, payload=payload, supervisor=supervisor,
                       latency=latency, seed=seed, name=kind, **kw)
