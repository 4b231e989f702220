"""Timestamped values that cross the twin's boundary.

Every value carries ``t``, the twin's simulated time in seconds since reset, so that a consumer can
tell a fresh value from a stale one (ARCHITECTURE.md: "a stale value is an error").
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class Command:
    """What the car's low-level controller is asked to do: front-wheel angle and target speed."""

    steering_rad: float
    speed_mps: float


NEUTRAL = Command(0.0, 0.0)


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


@dataclass(frozen=True)
class Image:
    """An RGB frame, uint8 (H, W, 3)."""

    t: float
    rgb: np.ndarray


@dataclass(frozen=True)
class VehicleState:
    """Ground truth of the car body (privileged: metrics, the expert and mock devices only)."""

    t: float
    pose: Pose2D
    speed_mps: float
    steering_rad: float
    battery_V: float = 8.0


@dataclass(frozen=True)
class Observation:
    """Everything the twin produces at one control tick."""

    t: float
    image: Image | None
    scan: LaserScan
    odom: Odometry
    goal: np.ndarray  # float32 (2,): the next route target in the car frame, metres
    truth: VehicleState = field(repr=False)
