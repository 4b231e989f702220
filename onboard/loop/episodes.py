"""Episodes of a run: the lockstep driver over the twin, their outcomes, and the run's files.

An episode on the twin is a reset, then ``ControlLoop.tick`` on the twin's clock until the twin
says it is over (collision, deviation > 3 m, goal, 1500 steps). The books are the loop's own
(``onboard.score.metrics``); the privileged progress the paper's metrics need comes with the twin's
last sensors. A run folder holds ``summary.json`` (the metrics), ``trajectories.json`` (for
``python -m sim plot --run``) and ``run.mcap``.
"""

from __future__ import annotations

import json
import threading
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TypeVar

import numpy as np

from onboard.loop.control import ControlLoop
from onboard.score.metrics import EpisodeStats, episode_metrics, summarize

R = TypeVar("R")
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


def episode_plan(routes: Sequence[R], episodes: int, seed: int) -> Iterator[tuple[R, int]]:
    """Episode i drives route i mod len(routes) with seed ``seed + i``."""
    for i in range(episodes):
        yield routes[i % len(routes)], seed + i


def drive_twin_episode(loop: ControlLoop, ports, route: str, seed: int,
                       pedestrians: int | None = None, stop: threading.Event | None = None
                       ) -> EpisodeOutcome:
    """One lockstep episode: tick on the twin's clock, then let the twin advance once the
    command is on the bus, until the twin ends the episode (or ``stop`` is set)."""
    start = ports.reset(seed, route, pedestrians)
    loop.agent.reset(seed)
    loop.reset_episode()
    traj = [(start.t, start.truth.x, start.truth.y, 0.0)]  # as sim run: where each tick led
    k = refused = 0
    while True:
        before = loop.counts["refused"]
        out = loop.tick(k, ports.now)
        refused = refused + 1 if loop.counts["refused"] > before else 0
        if refused >= REFUSED_TICKS_MAX:  # every step would wait out the barrier for nothing
            raise VehicleRefusedError(f"the vehicle refused {refused} commands in a row: "
                                      f"{loop.last_error}")
        loop.vehicle.wait_sent(0.1)  # the frame is on the bus before the twin is told to step
        sensors = ports.advance(loop.sent)
        traj.append((sensors.t, sensors.truth.x, sensors.truth.y,
                     float(out is not None and out.source in ("cloud", "hold"))))
        k += 1
        if sensors.done or (stop is not None and stop.is_set()):
            break
    pr = sensors.progress
    cloud = loop.agent.cloud
    stats = loop.book.stats(route_length_m=pr.route_length_m, progress_m=pr.progress_m,
                            distance_m=pr.distance_m, collisions=pr.collisions,
                            max_deviation_m=pr.max_deviation_m, success=sensors.reason == "goal",
                            payload_bytes=cloud.bytes_per_request if cloud else 0)
    return EpisodeOutcome(route, seed, sensors.reason or "stopped", sensors.k, stats,
                          np.asarray(traj), sensors.barrier_timeouts)


def summarize_outcomes(outcomes: Sequence[EpisodeOutcome], timing: str) -> dict:
    """summary.json's content; ``timing`` says how FPS was obtained ("wall clock" or
    "modelled")."""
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
