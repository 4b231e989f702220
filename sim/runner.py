"""Episodes in simulated time: a policy drives the twin, the runner keeps the books.

A policy returns a ``Decision`` per tick (``onboard.score.metrics``): the command, whether the cloud
was used, the bytes it sent and the time the decision took. In simulated time that time is
modelled (a nominal local compute time plus the emulated network delay), so that the same seed
prints the same figures; ``measure_time=True`` uses the wall clock instead. The books are the
car's own (``onboard.score.metrics.DecisionBook``).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from typing import TYPE_CHECKING, Protocol

import numpy as np

from onboard.loop.episodes import episode_plan
from onboard.score.energy import EnergyModel
from onboard.score.metrics import Decision, DecisionBook, EpisodeStats, episode_metrics, summarize
from sim.routes import Route
from sim.types import Observation

if TYPE_CHECKING:  # type hints only: importing the runner (and Policy) needs no PyBullet
    from sim.world import StepResult, TwinWorld


class Policy(Protocol):
    """Anything that drives the twin: the expert, bundle policies, routers, agents."""

    name: str
    payload_bytes: int  # bytes a cloud step sends (0 for a policy that never uses the cloud)

    def reset(self, world: TwinWorld) -> None: ...

    def act(self, obs: Observation) -> Decision: ...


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
