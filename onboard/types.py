"""Timestamped sensor values, shared by the car's ports and the twin.

Every value carries ``t`` in seconds on the producer's clock (simulated time in the twin, the
monotonic clock on the car), so that a consumer can tell a fresh value from a stale one
(docs/architecture.md: "a stale value is an error").
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Pose2D:
    """Planar pose in the world frame (x forward/east, y left/north, yaw counter-clockwise)."""

    t: float
    x: float
    y: float
    yaw: float


@dataclass(frozen=True)
class Odometry:
    """Wheel odometry as the car measures it (noisy): speed, yaw rate and the dead-reckoned pose."""

    t: float
    speed_mps: float
    yaw_rate: float
    pose: Pose2D


@dataclass(frozen=True)
class LaserScan:
    """A 2-D scan, counter-clockwise from ``angle_min``; invalid returns are 0.0 like a YDLIDAR X2."""

    t: float
    angle_min: float
    angle_increment: float
    range_min: float
    range_max: float
    ranges: np.ndarray  # float32 (n_beams,), metres; 0.0 = no valid return

    def valid(self) -> np.ndarray:
        """Which beams hold a real return: > 0 (0 is "none") and >= ``range_min`` (under it is
        the blind zone, where the car's own mount posts answer) and finite (NaN from a bad
        driver). The one rule every reader of a scan applies."""
        with np.errstate(invalid="ignore"):
            return np.isfinite(self.ranges) & (self.ranges > 0) & (self.ranges >= self.range_min)

    def points(self, mount) -> np.ndarray:
        """Valid returns (``valid``) as (x, y) in the car's base frame, for a LiDAR at
        ``mount`` (``firmware_bridge.geometry.Mount``): the one transform the safety
        supervisor and the car's own reward share."""
        valid = self.valid()
        r = self.ranges[valid].astype(np.float64)
        a = self.angle_min + np.nonzero(valid)[0] * self.angle_increment + mount.yaw
        return np.stack([mount.x + r * np.cos(a), mount.y + r * np.sin(a)], 1)


@dataclass(frozen=True)
class Image:
    """An RGB frame, uint8 (H, W, 3)."""

    t: float
    rgb: np.ndarray


@dataclass(frozen=True)
class Command:
    """What the car's low-level controller is asked to do: front-wheel angle and target speed."""

    steering_rad: float
    speed_mps: float


NEUTRAL = Command(0.0, 0.0)
