"""Episodes in simulated time: a policy drives the twin in-process, through the one episode loop.

A policy returns a ``Decision`` per tick (``onboard.score.metrics``): the command, whether the cloud
was used, the bytes it sent and the time the decision took. In simulated time that time is
modelled (a nominal local compute time plus the emulated network delay), so that the same seed
prints the same figures; ``measure_time=True`` uses the wall clock instead. The car's agent
(``sim.agent_policy.AgentPolicy``) drives as its ``ControlLoop`` (``LoopDriver``, its own books);
any other policy (the expert) through ``sim.world_ports.PolicyDriver``. The loop itself is
``onboard.loop.episodes.run_episode``.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING

from onboard.loop.episodes import Driver, Episode, EpisodeOutcome, episode_plan, run_episode
from onboard.score.energy import EnergyModel
from onboard.score.metrics import summarize
from sim.routes import Route
from sim.world_ports import Policy, PolicyDriver, WorldPorts

if TYPE_CHECKING:  # type hints only: importing the runner (and Policy) needs no PyBullet
    from sim.world import TwinWorld


def policy_driver(world: TwinWorld, policy: Policy, route: Route,
                  energy: EnergyModel | None = None, measure_time: bool = False
                  ) -> tuple[WorldPorts, Driver]:
    """The ports over ``world`` and who drives: the agent's own loop, or ``PolicyDriver``."""
    from sim.agent_policy import AgentPolicy

    if isinstance(policy, AgentPolicy):
        if measure_time != policy.measure_time:
            raise ValueError("the agent's decision times are measured as it was built: "
                             f"AgentPolicy(measure_time={measure_time})")
        if energy is not None and energy != policy.energy:
            raise ValueError("the agent books with its own energy model: AgentPolicy(energy=)")
        policy.ports.attach(world, [route])
        return policy.ports, policy.driver
    ports = WorldPorts(world, [route])
    return ports, PolicyDriver(policy, ports, energy, measure_time)


def run_policy_episode(world: TwinWorld, policy: Policy, route: Route, seed: int,
                       pedestrians: int, energy: EnergyModel | None = None,
                       measure_time: bool = False,
                       on_step: Callable[[Episode], None] | None = None) -> EpisodeOutcome:
    """One episode of ``policy`` on ``route``; ``on_step`` sees the episode after each period
    (``previous``: what the decision was made on, ``decision``, ``sensors``: the answer)."""
    ports, driver = policy_driver(world, policy, route, energy, measure_time)
    return run_episode(ports, driver, route.name, seed, pedestrians, on_step=on_step)


def run_many(world: TwinWorld, policy: Policy, routes: Sequence[Route], episodes: int,
             seed: int, pedestrians: int, progress: bool = False, **kw) -> list[EpisodeOutcome]:
    plan = list(episode_plan(routes, episodes, seed))
    if progress:
        from tqdm import tqdm
        plan = tqdm(plan, desc=f"{policy.name}", unit="ep", leave=False)
    return [run_policy_episode(world, policy, r, s, pedestrians, **kw) for r, s in plan]


def report(records: Sequence[EpisodeOutcome]) -> dict:
    summary = {k: round(v, 6) if isinstance(v, float) else v
               for k, v in summarize([r.stats for r in records]).items()}
    return {"summary": summary, "episodes": [r.to_json() for r in records]}
