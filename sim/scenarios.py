"""Scenarios a Reset can ask for (onboard/twin/protocol.py ``SCENARIOS``): people placed to test
the car's own collision evidence, on top of the episode's crowd.

- ``pedestrian-ahead``: someone standing on the route 4-8 m ahead (a head-on hit);
- ``pedestrian-crossing``: someone crossing the route 4-8 m ahead at 30-150 degrees to it, at
  0.5-1.5 m/s, who sets off when the car, at its speed now, would reach the crossing as they
  do, and does not wait for the car: hits on the front, the corners and the sides;
- ``near-miss``: someone walking towards the car beside the route, who keeps 5-19 cm from its
  body as it goes by (they step aside as needed) and never touches it.

Each draws from its own stream of the seed (``[seed, 99]``), not the episode's, so the rest of
the episode (crowd, noise) is the one the same seed gives without a scenario. What happened is
the twin's to say (collisions, ``EpisodeProgress.clearance_m``), not the scenario's intent:
the car may pass a crossing person or come closer to a brusher than planned. Every person is
placed within ``onboard.twin.protocol.SCENARIO_ZONE_M`` of route from the start (9 m at most),
where reward-check ends a forced episode."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

NEAR_MISS_GAP_M = (0.05, 0.19)  # a brusher's kept gap: inside 0.2 m, beyond the LiDAR's noise
CROSSING_ANGLE_DEG = (30.0, 150.0)
CROSSING_SPEED_MPS = (0.5, 1.5)
CROSSING_RUN_M = 3.0  # a crosser starts this far from the route point
NEAR_MISS_WALK_M = 4.0
MIN_CAR_MPS = 0.3  # a crosser's timing assumes at least this speed (the car may still be slow)


def scenario_rng(seed: int) -> np.random.Generator:
    """A scenario's own stream of the seed (the episode's is ``sim.world.episode_rng``)."""
    return np.random.default_rng([int(seed), 99])


@dataclass
class Crossing:
    """A crosser waiting to set off: released by ``step`` when the car's time to the crossing
    point is what they need to walk to it."""

    person: int
    s: float  # the crossing point, metres along the route
    walk_s: float  # their time from the start to the crossing point
    released: bool = False

    def step(self, world, car_speed_mps: float) -> None:
        if self.released:
            return
        ahead = self.s - world.progress.progress_m
        speed = max(car_speed_mps, MIN_CAR_MPS)
        if ahead / speed <= self.walk_s:
            world.crowd.timer[self.person] = 0.0
            self.released = True


def start(world, name: str | None, seed: int):
    """Place ``name``'s people in a freshly reset ``world``; returns what must run before each
    of its steps (an object with ``step(world, car_speed_mps)``), or None."""
    if name is None:
        return None
    rng = scenario_rng(seed)
    if name == "pedestrian-ahead":
        s = float(rng.uniform(4.0, 8.0))
        world.add_pedestrians(world.line.point_at(s)[None])
        return None
    if name == "pedestrian-crossing":
        return _crossing(world, rng)
    if name == "near-miss":
        _near_miss(world, rng)
        return None
    raise ValueError(f"unknown scenario {name!r}")


def _frame(line, s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The route's point, tangent and left normal at ``s``."""
    h = line.heading_at(s)
    t = np.array([np.cos(h), np.sin(h)])
    return line.point_at(s), t, np.array([-t[1], t[0]])


def _crossing(world, rng: np.random.Generator) -> Crossing:
    s = float(rng.uniform(4.0, 8.0))
    angle = np.radians(rng.uniform(*CROSSING_ANGLE_DEG)) * rng.choice([-1.0, 1.0])
    speed = float(rng.uniform(*CROSSING_SPEED_MPS))
    p, t, n = _frame(world.line, s)
    heading = np.cos(angle) * t + np.sin(angle) * n  # walking direction, to the route's side
    a, b = p - heading * CROSSING_RUN_M, p + heading * CROSSING_RUN_M
    (person,) = world.add_pedestrians(a[None], b[None], speed=speed, delay_s=1e9,
                                      yield_gap_m=-np.inf)  # walks into the car
    return Crossing(person, s, CROSSING_RUN_M / speed)


def _near_miss(world, rng: np.random.Generator) -> None:
    s = float(rng.uniform(5.0, 9.0))
    side = float(rng.choice([-1.0, 1.0]))
    gap = float(rng.uniform(*NEAR_MISS_GAP_M))
    speed = float(rng.uniform(0.4, 1.2))
    car = world.cfg.car
    offset = side * (car.footprint_half_width_m + world.crowd.radius + gap)
    p0, _, n0 = _frame(world.line, s)
    p1, _, n1 = _frame(world.line, max(s - NEAR_MISS_WALK_M, 0.5))
    world.add_pedestrians((p0 + n0 * offset)[None], (p1 + n1 * offset)[None], speed=speed,
                          yield_gap_m=0.0, clearance_m=gap)
