"""What the car itself knows of a training episode on the twin (``finetune --reward onboard``).

On a car there is no simulator truth: the router's goal input comes from the car's own pose
estimate on its route (``CarPorts``: the autopilot's pose, or dead reckoning), and an episode
ends when the car's own evidence says so. ``OwnEpisode`` gives the twin run exactly that:

- the goal input from the twin's odometry pose (dead reckoning, with the odometry's bias) on the
  episode's route, with the car's ``RouteTracker`` (``OwnGoalPorts`` puts it in the loop's
  snapshot in place of the twin's true-pose goal, and strips the truth, progress and the twin's
  end flags from what the loop sees);
- the stored transition's terminal flag from the self-reward's verdicts: a return inside the
  footprint (contact), commanded but not moving (stuck), or the route's end reached by the car's
  own progress (``RouteTracker.arrived``, CarPorts's rule); and a truncation after the car's own
  tick budget.

The twin's own end (its true collision, deviation, goal or timeout) is not evidence: when the
twin stops the world (it then holds the car still until a reset) the episode is cut there as a
truncation, the operator picking the car up, never as a terminal or a penalty. (Waiting for
the car's verdict there would store every goal the twin saw as "stuck", since a held car is
commanded and not moving.)
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from onboard.learn.self_reward import SelfReward

GOAL_TOLERANCE_M = 0.75  # as CarPorts's: the route is done this close to its end
EPISODE_TICKS = 1500  # the car's own budget for one training episode (75 s at 20 Hz)


@dataclass(frozen=True)
class EpisodeEnd:
    """How a tick's transition ends its episode: ``terminated`` (the car's own verdict, with
    ``why``), ``truncated`` (its tick budget, or the twin stopping the world), or neither."""

    terminated: bool = False
    truncated: bool = False
    why: str | None = None

    @property
    def over(self) -> bool:
        return self.terminated or self.truncated


def twin_end(sensors) -> EpisodeEnd:
    """The privileged reading (``--reward privileged``): the twin's own flags."""
    if not sensors.done:
        return EpisodeEnd()
    if sensors.reason == "timeout":
        return EpisodeEnd(truncated=True, why="timeout")
    return EpisodeEnd(terminated=True, why=sensors.reason)


class OwnEpisode:
    """One episode as the car knows it; see the module docstring. ``self_reward`` is the
    episode's ``SelfReward`` (its route tracker is the car's)."""

    def __init__(self, self_reward: SelfReward, goal_tolerance_m: float = GOAL_TOLERANCE_M,
                 max_ticks: int = EPISODE_TICKS) -> None:
        self.tracker = self_reward.tracker
        self.tolerance = goal_tolerance_m
        self.max_ticks = max_ticks
        self.ticks = 0
        self._seen: tuple[float, np.ndarray, bool] | None = None  # (stamp, goal, arrived)

    def goal(self, pose) -> tuple[np.ndarray, bool]:
        """The goal vector from the car's pose, and whether its route is done (once per
        reading: the tracker follows each pose once)."""
        if self._seen is None or self._seen[0] != pose.t:
            g, done = self.tracker.follow(pose, self.tolerance)
            self._seen = (pose.t, g, done)
        return self._seen[1], self._seen[2]

    def view(self, sensors):
        """The twin's sensors as the car knows them: the goal from its own pose; the twin's
        end flags gone (the truth and progress stay for the plots and the metrics only)."""
        goal, _ = self.goal(sensors.odom.pose)
        return replace(sensors, goal=goal, done=False, reason=None)

    def end(self, sensors, evidence: dict[str, float]) -> EpisodeEnd:
        """This tick's end from the car's evidence (``SelfReward.step``'s contact and stuck)
        and its own progress; the twin's stop only as a truncation."""
        self.ticks += 1
        _, arrived = self.goal(sensors.odom.pose)
        for why in ("contact", "stuck"):
            if evidence.get(why):
                return EpisodeEnd(terminated=True, why=why)
        if arrived:
            return EpisodeEnd(terminated=True, why="arrived")
        if self.ticks >= self.max_ticks:
            return EpisodeEnd(truncated=True, why="tick budget")
        if sensors.done:
            return EpisodeEnd(truncated=True, why="the twin stopped the world")
        return EpisodeEnd()


class OwnGoalPorts:
    """The loop's twin ports, read as the car knows them (``OwnEpisode.view``); everything
    else (reset, request, receive, now) is the twin's."""

    def __init__(self, ports, episode: OwnEpisode) -> None:
        self.ports, self.episode = ports, episode

    def read(self, now: float):
        snap = self.ports.read(now)
        goal, _ = self.episode.goal(snap.pose)
        return replace(snap, goal=goal, done=False, reason=None, truth=None, progress=None)

    def __getattr__(self, name: str):
        return getattr(self.ports, name)
