"""Episodes: the one episode loop over the twin, their outcomes, and the run's files.

An episode on the twin is a reset, then per period a driver's decision (the car's
``ControlLoop.tick`` on the twin's clock, or a twin policy such as the expert), its command to
the twin and the twin's answer, until the twin says it is over (collision, deviation > 3 m, goal,
1500 steps). ``Episode`` is that loop a period at a time and ``run_episode`` the whole of it;
``onboard drive``, ``finetune``, ``reward-check``, ``sim run``/``sim eval``, ``offboard collect``
and ``RouterEnv`` all run it. The books are the driver's (``onboard.score.metrics``); the
privileged progress the paper's metrics need comes with the twin's last sensors. A run folder holds ``summary.json`` (the metrics), ``trajectories.json`` (for
``python -m sim plot --run``) and ``run.mcap``.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterator, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Protocol, TypeVar

import numpy as np

from onboard.loop.agent import TickOutput
from onboard.loop.control import ControlLoop
from onboard.score.metrics import (
    Decision,
    DecisionBook,
    EpisodeStats,
    episode_metrics,
    summarize,
)
from onboard.types import Command

R = TypeVar("R")
SEND_WAIT_S = 0.5  # for the bridge's sender to put the frame out (ends when it has: load only)
REFUSED_TICKS_MAX = 20  # a second of lockstep ticks the vehicle would not take: give up


class VehicleRefusedError(OSError):
    """The vehicle keeps refusing commands (disarmed, failsafe, e-stop): the run cannot go on
    (an OSError: like an absent device, the user fixes it on the vehicle's side)."""


@dataclass
class EpisodeOutcome:
    route: str
    seed: int
    reason: str
    steps: int
    stats: EpisodeStats
    trajectory: np.ndarray = field(repr=False)  # (T, 4): t, x, y, cloud
    barrier_timeouts: int = 0
    pedestrians: int | None = None
    sim_time_s: float = 0.0  # the twin's clock at the end

    def to_json(self) -> dict:
        """The episode's row: how it ended, its books and the paper's metrics."""
        out = {"route": self.route, "seed": self.seed, "pedestrians": self.pedestrians,
               "reason": self.reason, "steps": self.steps,
               "sim_time_s": round(self.sim_time_s, 6)}
        out.update({k: _round(v) for k, v in asdict(self.stats).items()})
        out.update({k: _round(v) for k, v in asdict(episode_metrics(self.stats)).items()})
        return out


def _round(v):
    return round(v, 6) if isinstance(v, float) else v


def episode_plan(routes: Sequence[R], episodes: int, seed: int) -> Iterator[tuple[R, int]]:
    """Episode i drives route i mod len(routes) with seed ``seed + i``."""
    for i in range(episodes):
        yield routes[i % len(routes)], seed + i


class Reading(Protocol):
    """What the twin says after each period (``onboard.twin.protocol.Sensors``): its clock,
    whether the episode is over and why, and the privileged truth the paper's metrics need."""

    k: int
    t: float
    done: bool
    reason: str | None
    truth: Any  # .x, .y (metres), .speed_mps
    progress: Any  # .route_length_m, .progress_m, .distance_m, .collisions, .max_deviation_m
    barrier_timeouts: int


class EpisodePorts(Protocol):
    """A twin seen episode by episode: ``onboard.twin.ports.TwinPorts`` over the link,
    ``sim.world_ports.WorldPorts`` in-process. ``request`` and ``receive`` are one period's
    two halves, so that the twin can simulate while the caller works (the learner)."""

    @property
    def now(self) -> float: ...

    def reset(self, seed: int, route: str, pedestrians: int | None = None,
              scenario: str | None = None) -> Reading: ...

    def request(self, command: Command) -> None: ...

    def receive(self) -> Reading: ...


class Driver(Protocol):
    """Who decides each tick of an episode: the car's ``ControlLoop`` (``LoopDriver``), or a
    twin policy (``sim.world_ports.PolicyDriver``: the expert). ``book`` counts its
    decisions the paper's way; ``act`` returns the decision whose command goes to the twin."""

    book: DecisionBook
    payload_bytes: int

    def reset(self, seed: int) -> None: ...

    def act(self, k: int, now: float) -> Decision: ...


class Stop(Protocol):
    """What ends a run early: a ``threading.Event``, or ``onboard drive``'s driving budget."""

    def is_set(self) -> bool: ...


class LoopDriver:
    """The car's control loop as an episode's driver: ``ControlLoop.tick`` on the twin's clock,
    the command as the bridge let it through, on the bus before the twin is told to step.
    ``agent_seed`` maps an episode's seed to the agent's (its network draws). On a car a failed
    stage stops the car for a tick and the loop goes on; ``fail_on_error`` (evaluation) raises
    instead, so that a broken agent is not scored as a careful one."""

    def __init__(self, loop: ControlLoop, agent_seed: Callable[[int], int] | None = None,
                 fail_on_error: bool = False) -> None:
        self.loop = loop
        self.agent_seed = agent_seed
        self.fail_on_error = fail_on_error
        self.refused = 0  # consecutive ticks the vehicle refused
        self.output: TickOutput | None = None

    @property
    def book(self) -> DecisionBook:
        return self.loop.book

    @property
    def energy_J(self) -> float:
        """What the last tick cost."""
        return self.loop.energy_J

    @property
    def payload_bytes(self) -> int:
        cloud = self.loop.agent.cloud
        return cloud.bytes_per_request if cloud else 0

    def reset(self, seed: int) -> None:
        self.loop.agent.reset(seed if self.agent_seed is None else self.agent_seed(seed))
        self.loop.reset_episode()
        self.refused = 0

    def act(self, k: int, now: float) -> Decision:
        loop = self.loop
        before, errors = loop.counts["refused"], loop.counts["errors"]
        out = self.output = loop.tick(k, now)
        if self.fail_on_error and loop.counts["errors"] > errors:
            raise RuntimeError(f"the agent failed: {loop.last_error}")
        self.refused = self.refused + 1 if loop.counts["refused"] > before else 0
        if self.refused >= REFUSED_TICKS_MAX:  # every step would wait out the barrier for nothing
            raise VehicleRefusedError(f"the vehicle refused {self.refused} commands in a row: "
                                      f"{loop.last_error}")
        loop.vehicle.wait_sent(SEND_WAIT_S)  # on the bus before the twin is told to step
        if out is None:  # stale inputs or a failed stage: the car stopped for this tick
            return Decision(loop.sent, new_decision=False, source="stale", decision_s=0.0)
        return replace(out.decision(), command=loop.sent)


class Episode:
    """One episode in progress: reset, then per period the driver's decision, the command to
    the twin and the twin's answer, until the twin ends it. The one episode loop: ``run_episode``
    drives it whole; a gym step or the learner drives it a period at a time."""

    def __init__(self, ports: EpisodePorts, driver: Driver, route: str, seed: int,
                 pedestrians: int | None = None, scenario: str | None = None) -> None:
        self.ports, self.driver = ports, driver
        self.route, self.seed, self.pedestrians = route, seed, pedestrians
        self.sensors = ports.reset(seed, route, pedestrians, scenario)
        driver.reset(seed)
        self.k = 0
        self.decision: Decision | None = None
        self.previous: Reading | None = None  # what the last decision was made on
        s = self.sensors
        self.trajectory = [(s.t, s.truth.x, s.truth.y, 0.0)]  # where each tick led

    @property
    def done(self) -> bool:
        return self.sensors.done

    def decide(self) -> Decision:
        """This period's decision (the driver's tick); its command is what ``send`` sends."""
        self.decision = self.driver.act(self.k, self.ports.now)
        return self.decision

    def send(self, command: Command | None = None) -> None:
        """The command on its way: the twin simulates the period meanwhile."""
        self.ports.request(self.decision.command if command is None else command)

    def settle(self) -> Reading:
        """The twin's answer to the last command completes the period."""
        self.previous = self.sensors
        s = self.sensors = self.ports.receive()
        d = self.decision
        self.trajectory.append((s.t, s.truth.x, s.truth.y,
                                float(d is not None and d.source in ("cloud", "hold"))))
        self.k += 1
        return s

    def step(self) -> Reading:
        self.decide()
        self.send()
        return self.settle()

    def stats(self) -> EpisodeStats:
        """The episode's counts so far (what ``outcome`` scores, without the trajectory)."""
        s, pr = self.sensors, self.sensors.progress
        return self.driver.book.stats(
            route_length_m=pr.route_length_m, progress_m=pr.progress_m, distance_m=pr.distance_m,
            collisions=pr.collisions, max_deviation_m=pr.max_deviation_m,
            success=s.reason == "goal", payload_bytes=self.driver.payload_bytes)

    def outcome(self) -> EpisodeOutcome:
        s, stats = self.sensors, self.stats()
        return EpisodeOutcome(self.route, self.seed, s.reason or "stopped", s.k, stats,
                              np.asarray(self.trajectory), s.barrier_timeouts,
                              self.pedestrians, s.t)


def run_episode(ports: EpisodePorts, driver: Driver, route: str, seed: int,
                pedestrians: int | None = None, scenario: str | None = None,
                on_step: Callable[[Episode], None] | None = None,
                stop: Stop | None = None) -> EpisodeOutcome:
    """One whole episode (``Episode``); ``on_step`` sees it after each period, ``stop`` ends
    it early."""
    ep = Episode(ports, driver, route, seed, pedestrians, scenario)
    while not ep.done and not (stop is not None and stop.is_set()):
        ep.step()
        if on_step is not None:
            on_step(ep)
    return ep.outcome()


def summarize_outcomes(outcomes: Sequence[EpisodeOutcome], timing: str) -> dict:
    """summary.json's content; ``timing`` says how FPS and energy were obtained (a key of
    onboard.score.report.TIMING)."""
    summary = {k: round(v, 6) if isinstance(v, float) else v
               for k, v in summarize([o.stats for o in outcomes]).items()}
    summary["barrier_timeouts"] = sum(o.barrier_timeouts for o in outcomes)
    summary["timing"] = timing
    episodes = []
    for o in outcomes:
        m = episode_metrics(o.stats)
        episodes.append({"route": o.route, "seed": o.seed, "reason": o.reason, "steps": o.steps,
                         "barrier_timeouts": o.barrier_timeouts,
                         **{k: round(v, 6) for k, v in vars(m).items()}})
    return {"summary": summary, "episodes": episodes}


def write_trajectories(path: str | Path, records: Sequence, routes: str, pedestrians: int
                       ) -> None:
    """Trajectories (t, x, y, cloud) per episode, in the file ``sim plot --run`` reads; any
    record with ``route``, ``seed``, ``reason`` and ``trajectory`` will do."""
    doc = {"routes": str(routes), "pedestrians": pedestrians, "episodes": [
        {"route": r.route, "seed": r.seed, "reason": r.reason,
         "trajectory": np.round(np.asarray(r.trajectory), 4).tolist()} for r in records]}
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(doc))


def progress_printer(name: str) -> Callable[[EpisodeOutcome], None]:
    """One stderr line per finished episode."""
    import sys

    def report(o: EpisodeOutcome) -> None:
        m = episode_metrics(o.stats)
        print(f"[{name}] episode {o.seed} {o.route}: {o.reason}, RC {m.RC:.1f}, NS {m.NS:.1f}, "
              f"cloud {m.cloud_fraction:.0%}", file=sys.stderr, flush=True)
    return report
