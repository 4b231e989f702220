"""The router's reward from what the car itself senses: LiDAR, odometry, its route, its books.

A real car has no simulator truth, so ``SelfReward`` computes the paper's terms (the same
``onboard.learn.reward.step_reward``, so twin training and on-car fine-tuning optimise one thing)
from the car's own sensors, per tick:

- collision: the nearest valid LiDAR return inside the car's footprint grown by ``margin_m``
  (footprint and LiDAR pose from the geometry record; the X2 reports returns under its 0.1 m
  blind zone, and no return, as 0.0: those are never evidence of anything), or "stuck": the
  car commands at least ``stuck_speed_mps`` while odometry says under 0.05 m/s for
  ``stuck_s`` (pushing against something the LiDAR cannot see);
- speed: the odometry's;
- distance to the route: the car's own pose estimate (the autopilot's, or dead reckoning from
  odometry) against its route, with a ``RouteTracker`` (windowed, so a folded route cannot jump);
- energy: the tick's joules from the car's books (the energy model of its profile);
- action: the executed command (steering normalised by its limit, speed).

Optionally a near-miss term (``ttc_penalty``): the time to collision along the heading over the
nearest return in the corridor, penalising ttc below ``ttc_s`` linearly (off by default, so that
the reward is the paper's).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from firmware_bridge.geometry import DEFAULT_GEOMETRY, CarGeometry
from onboard.learn.reward import RewardTerms, step_reward
from onboard.loop.route import Polyline, RouteTracker
from onboard.types import LaserScan, Pose2D

STOPPED_MPS = 0.05


@dataclass(frozen=True)
class SelfRewardConfig:
    # The footprint grown by this: one noise sigma of the X2 at the body's range (5 mm + 1 %).
    # Not more: contact is the nearest of the 10-50 returns a body in contact gives, already
    # about a sigma nearer than the surface, and at 3 cm (929bccb) a slow approach (a person
    # creeping at 1-2 cm a tick, a car at 0.5 m/s) read as contact 2-4 ticks early (BENCHMARKS.md).
    margin_m: float = 0.01
    stuck_s: float = 1.0
    stuck_speed_mps: float = 0.3
    ttc_s: float = 0.0  # > 0: near-miss term below this time to collision
    ttc_penalty: float = 0.5
    reward: str = "paper"


class SelfReward:
    """Per-tick reward from the car's own sensors; ``reset`` at the start of a run/episode."""

    def __init__(self, route: Polyline, max_step_J: float,
                 geometry: CarGeometry = DEFAULT_GEOMETRY,
                 config: SelfRewardConfig | None = None) -> None:
        self.cfg = config or SelfRewardConfig()
        self.geometry = geometry
        self.tracker = RouteTracker(route)
        self.max_step_J = max_step_J
        self.reset()

    def reset(self) -> None:
        self.tracker.reset()
        self._stopped_since: float | None = None

    # -- the evidence --------------------------------------------------------------------------

    def points(self, scan: LaserScan) -> np.ndarray:
        """Valid returns (x, y) in the car's base frame."""
        return scan.points(self.geometry.lidar_mount)

    def contact(self, scan: LaserScan | None) -> bool:
        """A return inside the footprint grown by the margin."""
        if scan is None:
            return False
        p = self.points(scan)
        g, mg = self.geometry, self.cfg.margin_m
        inside = ((p[:, 0] >= -g.rear_m - mg) & (p[:, 0] <= g.front_m + mg)
                  & (np.abs(p[:, 1]) <= g.half_width_m + mg))
        return bool(inside.any())

    def stuck(self, t: float, commanded_mps: float, measured_mps: float) -> bool:
        """Commanded to move, not moving, for ``stuck_s``."""
        if commanded_mps >= self.cfg.stuck_speed_mps and abs(measured_mps) < STOPPED_MPS:
            if self._stopped_since is None:
                self._stopped_since = t
            return t - self._stopped_since >= self.cfg.stuck_s
        self._stopped_since = None
        return False

    def time_to_collision(self, scan: LaserScan | None, speed_mps: float) -> float:
        """Straight-ahead time to the nearest return in the body's corridor (inf if none)."""
        if scan is None or speed_mps <= 0.05:
            return float("inf")
        p = self.points(scan)
        g = self.geometry
        ahead = (p[:, 0] > g.front_m) & (np.abs(p[:, 1]) <= g.half_width_m + self.cfg.margin_m)
        if not ahead.any():
            return float("inf")
        return float((p[ahead, 0].min() - g.front_m) / speed_mps)

    # -- the reward ----------------------------------------------------------------------------

    def step(self, t: float, pose: Pose2D | None, scan: LaserScan | None, measured_mps: float,
             commanded_mps: float, steering_norm: float, energy_J: float
             ) -> tuple[RewardTerms, dict[str, float]]:
        """This tick's reward terms, and what the evidence was (for telemetry)."""
        d_geo = 0.0
        if pose is not None:
            d_geo = self.tracker.update(pose.x, pose.y).distance
        hit = self.contact(scan)
        jammed = self.stuck(t, commanded_mps, measured_mps)
        terms = step_reward(self.cfg.reward, d_geo, measured_mps, energy_J, self.max_step_J,
                            steering_norm, commanded_mps, hit or jammed)
        evidence = {"d_geo_m": d_geo, "contact": float(hit), "stuck": float(jammed)}
        if self.cfg.ttc_s > 0:
            ttc = self.time_to_collision(scan, measured_mps)
            evidence["ttc_s"] = min(ttc, 1e3)
            if ttc < self.cfg.ttc_s:
                penalty = self.cfg.ttc_penalty * (1.0 - ttc / self.cfg.ttc_s)
                terms = RewardTerms(terms.geo, terms.speed, terms.energy, terms.action,
                                    terms.collision, terms.reward - penalty)
        return terms, evidence
