"""The learner's transitions, one function for the car and the twin.

A tick's transition is (what the router saw, the action it took, the reward that action earned,
what the router sees next). The reward is only known from the next reading, so the decision is
held (``Decided``) until then. What the router saw is taken from the router itself
(``GaussianRouter.last_observation``, the very vector it ran), never rebuilt after the tick: by
then the tick's own action is in the history and the vector differs from the one it decided
on (the car path at 929bccb stored that one).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from onboard.types import Command


@dataclass(frozen=True)
class Decided:
    """One tick's decision, waiting for its reward."""

    obs: np.ndarray  # the router's input vector this tick
    action: float  # the action it took (drawn, before the hysteresis)
    command: Command  # what went to the vehicle, as the bridge let it through
    energy_J: float  # what the tick cost
    router_version: int  # which router decided (``GaussianRouter.version``)


@dataclass(frozen=True)
class Transition:
    obs: np.ndarray
    action: float
    reward: float
    next_obs: np.ndarray
    terminated: bool
    truncated: bool

    def nonfinite(self) -> str | None:
        """The first part holding NaN or Inf ("reward", "action", "observation"): the learner
        must not store it; None when all are finite."""
        if not np.isfinite(self.reward):
            return "reward"
        if not np.isfinite(self.action):
            return "action"
        if not (np.isfinite(self.obs).all() and np.isfinite(self.next_obs).all()):
            return "observation"
        return None


class DecisionLog:
    """Reads, after each tick, whether the router decided in it and on what."""

    def __init__(self, router) -> None:
        self.router = router
        self._count = router.decisions

    def after_tick(self, loop) -> Decided | None:
        """The decision of the tick just run; None when the router made none (a stale or
        failed tick, a blocking hold)."""
        r = self.router
        if r.decisions == self._count or loop.output is None:
            self._count = r.decisions
            return None
        self._count = r.decisions
        return Decided(r.last_observation, r.last_action, loop.sent, loop.energy_J, r.version)


def transition(prev: Decided, reward: float, next_obs: np.ndarray, terminated: bool,
               truncated: bool) -> Transition:
    """The stored tuple of ``prev``: its observation and action, the reward, the next
    observation."""
    return Transition(prev.obs, prev.action, float(reward), np.asarray(next_obs, np.float32),
                      bool(terminated), bool(truncated))
