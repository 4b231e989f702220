"""``RouterEnv``: the router's learning problem as a gymnasium environment, over the twin and the
car's own control loop.

One step is one control period of the car's ``ControlLoop``: the agent has already run its local
head on the frame (the observation), the action says local (0) or cloud (1), the loop ticks with
that decision (cloud head in process, network emulated in simulated time, safety supervisor on,
as on the car), and the world advances one period. What is learned here is what the car runs:
the observation vector is ``onboard.loop.routers.ObservationLayout.vector``, which the car's
``OnnxRouter`` builds the same way, and the reward is ``onboard.learn.reward.step_reward``.

- Observation: Box float32 = router features (the bundle manifest's layout: 38 today), the
  current local action, the last k (steering, speed, from-cloud) history entries (k = 0 is the
  no-history ablation), with ``stall=True`` the car's ``StallClock`` (how long and how often the
  local head has said stop), and with ``network=True`` the smoothed round-trip time and
  deadline-miss rate the car has seen.
- Action: Discrete(2); with ``continuous`` a Box(-1, 1, (1,)) through the car's hysteresis
  (cloud above +band, local below -band: CrossQ needs a Box). In blocking mode, ticks spent
  waiting for a reply ignore the action.
- Reward: the paper's (or the additive ablation, or the "ens" variant: the step's change of the
  episode's ENS), from the twin's truth: distance to the route,
  the car's speed, the tick's energy (the car profile's figures; idle power while waiting), the
  executed steering, collision. Every term is in ``info["reward_terms"]``.
- ``privileged=True`` appends ``PRIVILEGED_WIDTH`` values of the twin's truth for an asymmetric
  critic (``offboard/asymmetric_policy.py``): the actor reads the car's layout, the first
  ``layout.width`` values, and only the value head sees the rest (``privileged_vector``). The
  "ens" reward's value depends on the ENS the episode has already earned, its time left and the
  crowd around the car, none of which the car's layout holds.
- Episodes end as in the paper: collision, goal, > 3 m off the route (terminated), 1500 steps
  (truncated). The car's LiDAR supervisor is off by default (``supervisor``), as in the paper and
  the evaluation suite: the router learns to buy safety with the cloud. Each reset draws a route
  (of ``routes``), a density (of ``densities``) and an
  episode seed from the environment's generator; ``options={"route": i, "seed": s,
  "pedestrians": n}`` fixes them (evaluation).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

import gymnasium as gym
import numpy as np

from onboard.bundle import load_bundle
from onboard.cloud.link import EmulatedCloud
from onboard.inference import OnnxModel
from onboard.learn.reward import ENERGY_CAPS, energy_cap_J, step_reward
from onboard.loop.agent import Agent, AgentConfig
from onboard.loop.control import ControlLoop
from onboard.loop.episodes import Episode, LoopDriver
from onboard.loop.routers import ExternalRouter, Hysteresis, ObservationLayout
from onboard.loop.safety import SafetySupervisor
from onboard.score.energy import EnergyModel
from onboard.score.metrics import episode_metrics
from sim.conditions import condition
from sim.config import DENSITIES, TwinConfig
from sim.routes import load_routes
from sim.world import TwinWorld
from sim.world_ports import CommandSink, WorldPorts

PRIVILEGED_WIDTH = 12
NEAR_M, AHEAD_M, AHEAD_HALF_ANGLE, FAR_M = 3.0, 6.0, np.pi / 4, 10.0


def privileged_vector(time_frac: float, progress_frac: float, ens: float, ns: float,
                      speed_mps: float, deviation_m: float, car: tuple[float, float, float],
                      people: np.ndarray, local_action: np.ndarray, cloud_action: np.ndarray
                      ) -> np.ndarray:
    """What the critic alone sees, each value of order 1: the episode's time used and route
    done, its ENS and NS so far (/100), the car's true speed and deviation (/3 m), the nearest
    person and the nearest ahead (within 45 degrees of the heading; /10 m, 1 if none), the people
    within 3 m and within 6 m ahead (/10), and the cloud's answer minus the local head's
    (steering, speed; normalised actions)."""
    x, y, yaw = car
    rel = np.asarray(people, np.float64).reshape(-1, 2) - (x, y)
    dist = np.hypot(rel[:, 0], rel[:, 1])
    bearing = np.arctan2(rel[:, 1], rel[:, 0]) - yaw
    ahead = np.abs(np.arctan2(np.sin(bearing), np.cos(bearing))) <= AHEAD_HALF_ANGLE
    nearest = min(float(dist.min()) if dist.size else FAR_M, FAR_M)
    nearest_ahead = min(float(dist[ahead].min()) if ahead.any() else FAR_M, FAR_M)
    gap = np.asarray(cloud_action, np.float64).ravel()[:2] - \
        np.asarray(local_action, np.float64).ravel()[:2]
    return np.array([time_frac, progress_frac, ens / 100, ns / 100, speed_mps, deviation_m / 3,
                     nearest / FAR_M, nearest_ahead / FAR_M, np.sum(dist <= NEAR_M) / 10,
                     np.sum(ahead & (dist <= AHEAD_M)) / 10, gap[0], gap[1]], np.float32)


@dataclass(frozen=True)
class RouterEnvConfig:
    models: str = "models/default"
    densities: tuple[str, ...] = ("high",)
    routes: str = "train"
    condition: str = "none"  # sim.conditions: latency, cloud mode, deadline
    latency: str | None = None  # None: the condition's
    cloud_mode: str | None = None
    deadline_s: float | None = None
    history: int = 4
    network: bool = False
    stall: bool = False  # also observe the StallClock (onboard/loop/routers.py)
    privileged: bool = False  # append privileged_vector for an asymmetric critic
    reward: str = "paper"
    supervisor: bool = False  # as in the paper (and the eval suite): the router's own safety
    continuous: bool = False  # Box(-1, 1, (1,)) actions through a hysteresis (CrossQ)
    band: float = 0.1
    energy: EnergyModel = EnergyModel()
    # the reward's m_e: "period" a cloud step + idle power over one period (onboard/learn/reward.py),
    # "step" the cloud step alone (the metric's N_E per step: a cloud step earns 0 by itself)
    energy_cap: str = "period"
    max_steps: int = 1500

    def __post_init__(self) -> None:
        bad = [d for d in self.densities if d not in DENSITIES]
        if bad or not self.densities:
            raise ValueError(f"densities must be some of {', '.join(DENSITIES)}, got "
                             f"{list(self.densities)}")
        if self.history < 0:
            raise ValueError(f"history must be >= 0, got {self.history}")
        condition(self.condition)
        if self.energy_cap not in ENERGY_CAPS:
            raise ValueError(f"energy_cap must be one of {', '.join(ENERGY_CAPS)}, got "
                             f"{self.energy_cap!r}")

    @property
    def network_setting(self) -> tuple[str, str, float]:
        """(latency profile, cloud mode, deadline s): the condition's, with the overrides."""
        c = condition(self.condition)
        return (c.latency if self.latency is None else self.latency,
                c.mode if self.cloud_mode is None else self.cloud_mode,
                c.deadline_s if self.deadline_s is None else self.deadline_s)


class RouterEnv(gym.Env):
    metadata = {"render_modes": []}

    def __init__(self, config: RouterEnvConfig | None = None, seed: int | None = None) -> None:
        self.cfg = cfg = config or RouterEnvConfig()
        latency, mode, deadline_s = cfg.network_setting
        self.bundle = load_bundle(cfg.models)
        self.router = ExternalRouter()
        cloud = EmulatedCloud(OnnxModel.load(self.bundle.model("cloud_head")),
                              network=latency, seed=seed or 0)
        self.agent = Agent(self.bundle, self.router, cloud,
                           SafetySupervisor() if cfg.supervisor else None,
                           AgentConfig(mode=mode, deadline_s=deadline_s, history=cfg.history))
        self.ports, self.vehicle = WorldPorts(), CommandSink()
        self.loop = ControlLoop(self.agent, self.ports, self.vehicle, energy=cfg.energy)
        self.driver = LoopDriver(self.loop, fail_on_error=True)
        features = self.bundle.model("local_head").output("router_features").shape[-1]
        self.layout = ObservationLayout(features, cfg.history, True, cfg.network, cfg.stall)
        width = self.layout.width + PRIVILEGED_WIDTH * cfg.privileged
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (width,), np.float32)
        self.action_space = (gym.spaces.Box(-1.0, 1.0, (1,), np.float32) if cfg.continuous
                             else gym.spaces.Discrete(2))
        self.hysteresis = Hysteresis(cfg.band)
        # the LiDAR is read only by the supervisor here: without it, no ray casts (the driving
        # is the same: nothing else the agent sees depends on the episode's random stream)
        self.world = TwinWorld(replace(TwinConfig(), max_steps=cfg.max_steps,
                                       lidar_scans=cfg.supervisor))
        self.routes = load_routes(cfg.routes)
        self.ports.attach(self.world, self.routes)
        # the reward's m_e (onboard/learn/reward.py)
        self.max_step_J = energy_cap_J(cfg.energy, cloud.bytes_per_request, self.world.cfg.dt,
                                       cfg.energy_cap)
        self.episode: Episode | None = None
        if seed is not None:
            self.reset(seed=seed)

    # -- gymnasium ---------------------------------------------------------------------------

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        opts = options or {}
        rng = self.np_random
        route = self.routes[int(opts.get("route", rng.integers(len(self.routes))))]
        density = self.cfg.densities[int(rng.integers(len(self.cfg.densities)))]
        peds = int(opts.get("pedestrians", DENSITIES[density]))
        episode_seed = int(opts.get("seed", rng.integers(2**31 - 1)))
        self.hysteresis.reset()
        self.episode = Episode(self.ports, self.driver, route.name, episode_seed, peds)
        self._episode = {"route": route.name, "seed": episode_seed, "pedestrians": peds}
        self._ens = self._ns = 0.0  # the episode's ENS and NS so far (the "ens" reward's last)
        return self._vector(), dict(self._episode)

    def step(self, action):
        if self.cfg.continuous:
            self.router.choice = self.hysteresis(float(np.asarray(action).ravel()[0]))
        else:
            self.router.choice = bool(int(action))
        s = self.episode.step()
        out = self.driver.output
        if out is None:
            raise RuntimeError(f"the agent could not tick: {self.loop.last_error}")
        ens_delta = self._score() if self.cfg.reward == "ens" or self.cfg.privileged else None
        terms = step_reward(
            self.cfg.reward, s.progress.deviation_m, s.truth.speed_mps,
            self.loop.energy_J, self.max_step_J,
            out.command.steering_rad / self.bundle.steering_max_rad, out.command.speed_mps,
            s.reason == "collision", reached_goal=s.reason == "goal",
            ens_delta=ens_delta if self.cfg.reward == "ens" else None)
        terminated = s.done and s.reason != "timeout"
        truncated = s.reason == "timeout"
        info = {"source": out.source, "reward_terms": terms.as_dict(), **self._episode}
        if s.done:
            info["reason"] = s.reason
            info["episode_metrics"] = vars(episode_metrics(self.episode.outcome().stats))
        return self._vector(), float(terms.reward), terminated, truncated, info

    def close(self) -> None:
        self.world.close()

    def cloud_action(self) -> np.ndarray:
        """What the cloud head would answer for the current observation (the embedding as it
        crosses the wire): privileged, for a teacher's labels."""
        o = self.ports.obs
        x = self.agent.observe(o.t, o.image.rgb, o.goal, o.scan)
        return self.agent.cloud.answer(x.embedding, x.goal)

    # -- helpers -----------------------------------------------------------------------------

    def _score(self) -> float:
        """Score the episode as if it ended now; how much this step changed its ENS."""
        m = episode_metrics(self.episode.stats())
        delta, self._ens, self._ns = m.ENS - self._ens, m.ENS, m.NS
        return delta

    def _vector(self) -> np.ndarray:
        o = self.ports.obs
        x = self.agent.observe(o.t, o.image.rgb, o.goal, o.scan)
        v = self.layout.vector(x)
        if not self.cfg.privileged:
            return v
        s, pr = self.episode.sensors, self.episode.sensors.progress
        truth = s.truth
        people = self.world.crowd.pose()[0] if self.world.crowd.n else np.zeros((0, 2))
        extra = privileged_vector(
            self.episode.k / self.cfg.max_steps, pr.progress_m / max(pr.route_length_m, 1e-9),
            self._ens, self._ns, truth.speed_mps, pr.deviation_m, (truth.x, truth.y, truth.yaw),
            people, x.local_action, self.agent.cloud.answer(x.embedding, x.goal))
        return np.concatenate([v, extra])
