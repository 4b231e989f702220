"""Timestamped values that cross the twin's boundary.

Every value carries ``t``, the twin's simulated time in seconds since reset, so that a consumer can
tell a fresh value from a stale one (docs/architecture.md: "a stale value is an error").
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from onboard.types import NEUTRAL, Command, Image, LaserScan, Odometry, Pose2D

__all__ = ["NEUTRAL", "Command", "Image", "LaserScan", "Observation", "Odometry", "Pose2D",
           "VehicleState"]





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
