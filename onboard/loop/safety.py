"""The safety supervisor: LiDAR time-to-collision braking and speed limits near obstacles.

It sits after the policy and before the vehicle link, and can only make a command safer: the
output speed is never larger than the input speed, and the steering is never changed. Every
intervention is reported so the loop can log it. (The bridge below it owns clamps, slew limits and
the command watchdog; this layer owns what the LiDAR sees.)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from firmware_bridge.geometry import DEFAULT_GEOMETRY, CarGeometry, curvature
from onboard.types import LaserScan


@dataclass(frozen=True)
class SupervisorConfig:
    enabled: bool = True
    ttc_brake_s: float = 0.8  # stop when the first obstacle in the corridor is nearer in time
    ttc_slow_s: float = 1.5  # slow down below this
    slow_speed_mps: float = 0.5
    min_clearance_m: float = 0.35  # free space to keep in front of the bumper
    corridor_half_width_m: float = 0.25  # beside the body (half width of the body is added)
    decel_mps2: float = 4.0  # braking the supervisor may count on
    lookahead_m: float = 4.0


@dataclass(frozen=True)
class Verdict:
    steering_rad: float
    speed_mps: float
    intervened: bool
    reason: str  # "" | "brake" | "slow" | "clearance"
    free_m: float  # free distance along the path ahead of the bumper (inf if nothing seen)
    ttc_s: float


def swept_path(steer: float, wheelbase: float, length: float, step: float = 0.15) -> np.ndarray:
    """Points (x, y, arclength) of the rear-axle arc for a steering angle, in the car frame."""
    s = np.arange(0.0, length + step, step)
    kappa = curvature(steer, wheelbase)
    if abs(kappa) < 1e-6:
        return np.stack([s, np.zeros_like(s), s], 1)
    return np.stack([np.sin(kappa * s) / kappa, (1 - np.cos(kappa * s)) / kappa, s], 1)


class SafetySupervisor:
    """Reads the car's body and the LiDAR's mount from the one geometry record."""

    def __init__(self, config: SupervisorConfig | None = None,
                 geometry: CarGeometry = DEFAULT_GEOMETRY) -> None:
        self.cfg = config or SupervisorConfig()
        self.geometry = geometry
        self.interventions = 0

    def points(self, scan: LaserScan) -> np.ndarray:
        """Valid returns as (x, y) in the car's base frame."""
        return scan.points(self.geometry.lidar_mount)

    def free_distance(self, scan: LaserScan, steer: float) -> float:
        """Distance the front bumper can travel along the commanded arc before a LiDAR return
        enters its corridor (body half width + margin either side), or inf."""
        c, g = self.cfg, self.geometry
        pts = self.points(scan)
        if not len(pts):
            return float("inf")
        kappa = curvature(steer, g.wheelbase_m)
        if abs(kappa) < 1e-6:
            free, lateral = pts[:, 0] - g.front_m, pts[:, 1]
        else:
            radius = 1.0 / kappa  # signed: the turning centre is at (0, radius)
            rel = pts - (0.0, radius)
            bumper = np.array([g.front_m, -radius])
            r_front = float(np.hypot(*bumper))
            ang = np.arctan2(rel[:, 1], rel[:, 0]) - np.arctan2(bumper[1], bumper[0])
            ang = (ang + np.pi) % (2 * np.pi) - np.pi
            free = ang * np.sign(kappa) * r_front
            lateral = np.hypot(rel[:, 0], rel[:, 1]) - r_front
        hit = (np.abs(lateral) < g.half_width_m + c.corridor_half_width_m) & (free > -0.05)
        hit &= free < c.lookahead_m
        return float(max(free[hit].min(), 0.0)) if hit.any() else float("inf")

    def check(self, steering_rad: float, speed_mps: float, scan: LaserScan | None,
              measured_speed_mps: float) -> Verdict:
        c = self.cfg
        if not c.enabled or speed_mps <= 0 or scan is None:
            return Verdict(steering_rad, speed_mps, False, "", float("inf"), float("inf"))
        free = self.free_distance(scan, steering_rad)
        room = free - c.min_clearance_m
        v = max(abs(measured_speed_mps), speed_mps, 0.05)
        ttc = room / v if room > 0 else 0.0
        cap, reason = speed_mps, ""
        if room <= 0:
            cap, reason = 0.0, "clearance"
        elif ttc < c.ttc_brake_s:
            cap, reason = 0.0, "brake"
        else:
            v_stop = float(np.sqrt(2 * c.decel_mps2 * room))  # can still stop within the room
            limit = min(v_stop, c.slow_speed_mps) if ttc < c.ttc_slow_s else v_stop
            if limit < cap:
                cap, reason = limit, "slow"
        intervened = cap < speed_mps
        self.interventions += intervened
        return Verdict(steering_rad, min(cap, speed_mps), intervened, reason if intervened else "",
                       free, ttc)
