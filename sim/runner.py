"""Episodes in simulated time: a policy drives the twin, the runner keeps the books.

A policy returns a ``Decision`` per tick: the command, whether the cloud was used, the bytes it
sent and the time the decision took. In simulated time that time is modelled (a nominal local
compute time plus the emulated network delay), so that the same seed prints the same figures;
``measure_time=True`` uses the wall clock instead.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import asdict, dataclass, field
from typing import Protocol

import numpy as np

from onboard.agent import NOMINAL_LOCAL_S
from onboard.energy import EnergyModel
from sim.metrics import EpisodeStats, episode_metrics, summarize
from sim.routes import Route
from sim.types import Command, Observation
from sim.world import StepResult, TwinWorld


@dataclass(frozen=True)
class Decision:
    """What a policy did this tick. ``new_decision`` is False on ticks that only hold the
    previous command while a blocking cloud reply is on its way: the paper counts decisions
    (N_local + N_cloud), not ticks, in energy and FPS."""

    command: Command
    cloud: bool = False
    bytes_sent: int = 0
    decision_s: float = NOMINAL_LOCAL_S
    new_decision: bool = True
    source: str = "local"


class Policy(Protocol):
    """Anything that drives the twin: the expert, bundle policies, routers, agents."""

    name: str
    payload_bytes: int  # bytes a cloud step sends (0 for a policy that never uses the cloud)

    def reset(self, world: TwinWorld) -> None: ...

    def act(self, obs: Observation) -> Decision: ...


@dataclass
class DecisionBook:
    """Counts decisions, energy and decision time the paper's way (decisions, not ticks)."""

    energy: EnergyModel = field(default_factory=EnergyModel)
    n_local: int = 0
    n_cloud: int = 0
    energy_J: float = 0.0
    decision_s: float = 0.0

    def add(self, d: Decision, wall_s: float | None = None) -> None:
        self.decision_s += d.decision_s if wall_s is None else wall_s
        if d.new_decision:
            self.n_cloud += d.cloud
            self.n_local += not d.cloud
            self.energy_J += self.energy.step_J(d.cloud, d.bytes_sent)

    def stats(self, *, route_length_m: float, progress_m: float, distance_m: float,
              collisions: int, max_deviation_m: float, success: bool, payload_bytes: int
              ) -> EpisodeStats:
        return EpisodeStats(
            route_length_m=route_length_m, progress_m=progress_m, distance_m=distance_m,
            collisions=collisions, max_deviation_m=max_deviation_m, success=success,
            n_local=self.n_local, n_cloud=self.n_cloud, energy_J=self.energy_J,
            max_step_J=self.energy.max_step_J(payload_bytes), decision_s=self.decision_s)


@dataclass
class EpisodeRecord:
    route: str
    seed: int
    pedestrians: int
    reason: str
    steps: int
    sim_time_s: float
    stats: EpisodeStats
    trajectory: np.ndarray = field(repr=False)  # (T, 4): t, x, y, cloud

    def to_json(self) -> dict:
        out = {"route": self.route, "seed": self.seed, "pedestrians": self.pedestrians,
               "reason": self.reason, "steps": self.steps,
               "sim_time_s": round(self.sim_time_s, 6)}
        out.update({k: _round(v) for k, v in asdict(self.stats).items()})
        out.update({k: _round(v) for k, v in asdict(episode_metrics(self.stats)).items()})
        return out


def _round(v):
    return round(v, 6) if isinstance(v, float) else v


def run_episode(world: TwinWorld, policy: Policy, route: Route, seed: int, pedestrians: int,
                energy: EnergyModel | None = None, measure_time: bool = False,
                on_step: Callable[[Observation, Decision, StepResult], None] | None = None
                ) -> EpisodeRecord:
    book = DecisionBook(energy or EnergyModel())
    obs = world.reset(seed, route, pedestrians)
    policy.reset(world)
    traj = [(obs.t, obs.truth.pose.x, obs.truth.pose.y, 0.0)]
    while True:
        t0 = time.perf_counter()
        decision = policy.act(obs)
        book.add(decision, time.perf_counter() - t0 if measure_time else None)
        result = world.step(decision.command)
        if on_step is not None:
            on_step(obs, decision, result)
        obs = result.obs
        traj.append((obs.t, obs.truth.pose.x, obs.truth.pose.y,
                     float(decision.source in ("cloud", "hold"))))
        if result.done:
            break
    pr = world.progress
    stats = book.stats(route_length_m=world.line.length, progress_m=pr.progress_m,
                       distance_m=pr.distance_m, collisions=pr.collisions,
                       max_deviation_m=pr.max_deviation_m, success=result.reason == "goal",
                       payload_bytes=policy.payload_bytes or 0)
    return EpisodeRecord(route.name, seed, pedestrians, result.reason, world.k, obs.t, stats,
                         np.asarray(traj))


def episode_plan(routes: Sequence[Route], episodes: int, seed: int) -> Iterator[tuple[Route, int]]:
    """Episode i drives route i mod len(routes) with seed ``seed + i``."""
    for i in range(episodes):
        yield routes[i % len(routes)], seed + i


def run_many(world: TwinWorld, policy: Policy, routes: Sequence[Route], episodes: int,
             seed: int, pedestrians: int, progress: bool = False, **kw) -> list[EpisodeRecord]:
    plan = list(episode_plan(routes, episodes, seed))
    if progress:
        from tqdm import tqdm
        plan = tqdm(plan, desc=f"{policy.name}", unit="ep", leave=False)
    return [run_episode(world, policy, r, s, pedestrians, **kw) for r, s in plan]


def report(records: Sequence[EpisodeRecord]) -> dict:
    summary = {k: _round(v) for k, v in summarize([r.stats for r in records]).items()}
    return {"summary": summary, "episodes": [r.to_json() for r in records]}
