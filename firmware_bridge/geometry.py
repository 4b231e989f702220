"""The car's body: the one record of its dimensions and sensor mounts.

Everything that needs the car's shape reads this record: the bridge (steering angle <-> yaw rate
on MAVLink), the agent's dead reckoning, the safety supervisor (footprint, LiDAR pose), the twin
(the racecar model, its camera and LiDAR) and its mock autopilot. It lives in the lowest package
that needs it, so nothing copies a wheelbase. A car profile's ``[car]`` section is this model.

Frames: the base frame sits at the rear axle's centre on the ground, x forward, y left, z up,
yaw counter-clockwise; a mount's pitch > 0 tilts the sensor down.

The bicycle model's maths lives here too, once (tests/architecture/test_one_copy.py): curvature
of a wheel angle, the wheel angle of a curvature, yaw rate, pure pursuit, Ackermann wheel angles.
"""

from __future__ import annotations

import math

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator


class Mount(BaseModel):
    """Where a sensor sits in the base frame, and where its +x axis (0 degree mark) points."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    x: float = Field(0.265, description="forward of the rear axle, m")
    y: float = Field(0.0, description="left of the centre line, m")
    z: float = Field(0.3, ge=0, description="above the ground, m")
    pitch: float = Field(0.0, ge=-math.pi / 2, le=math.pi / 2,
                         description="downward tilt of the sensor's axis, rad")
    yaw: float = Field(0.0, ge=-2 * math.pi, le=2 * math.pi,
                       description="direction of the sensor's 0 degree mark in the car, rad CCW")


class CarGeometry(BaseModel):
    """A 1/10 RC car (the defaults are pybullet_data's racecar.urdf, which the twin drives)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    wheelbase_m: float = Field(0.325, gt=0, description="axle distance, m (steering <-> yaw rate)")
    track_m: float = Field(0.2, gt=0, description="distance between the front wheels, m")
    wheel_radius_m: float = Field(0.05, gt=0, description="wheel radius, m")
    front_m: float = Field(0.43, gt=0, description="front bumper ahead of the rear axle, m")
    rear_m: float = Field(0.08, ge=0, description="rear bumper behind the rear axle, m")
    half_width_m: float = Field(0.155, gt=0, description="half the body's width, m")
    camera_mount: Mount = Field(Mount(x=0.38, z=0.30, pitch=0.12),
                                description="the forward camera")
    lidar_mount: Mount = Field(Mount(x=0.265, z=0.325), description="the 2-D LiDAR")

    @model_validator(mode="after")
    def _body(self) -> CarGeometry:
        if self.front_m <= self.wheelbase_m * 0.5:
            raise ValueError(f"car.front_m ({self.front_m}) must reach past the middle of the "
                             f"wheelbase ({self.wheelbase_m})")
        return self

    @property
    def footprint_x(self) -> tuple[float, float]:
        """The body's extent along x in the base frame: (rear, front)."""
        return (-self.rear_m, self.front_m)

    def yaw_rate(self, speed_mps: float, steering_rad: float) -> float:
        """Bicycle model: the yaw rate (CCW) a front-wheel angle gives at a speed."""
        return yaw_rate(speed_mps, steering_rad, self.wheelbase_m)

    def steering(self, yaw_rate: float, speed_mps: float) -> float:
        """The inverse: the wheel angle for a yaw rate at a speed (0 at standstill)."""
        if abs(speed_mps) < 1e-3:
            return 0.0
        return math.atan(yaw_rate * self.wheelbase_m / speed_mps)


DEFAULT_GEOMETRY = CarGeometry()


class CarLimits(BaseModel):
    """What the car itself can do, beside its geometry (the defaults: the twin's racecar): the
    wheel angle and speed a normalised action spans, and how fast each can change. The bridge's
    safety envelope (``firmware_bridge.config.Limits``) starts from the same range and may be
    tighter."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    steering_max_rad: float = Field(0.45, gt=0, le=1.0, description="largest wheel angle, rad")
    speed_max_mps: float = Field(1.5, gt=0, le=20.0, description="highest forward speed, m/s")
    reverse_max_mps: float = Field(0.0, ge=0, description="highest reverse speed, m/s")
    steering_rate_rad_s: float = Field(5.0, gt=0, description="servo slew, rad/s")
    accel_mps2: float = Field(3.0, gt=0, description="speed magnitude growth, m/s^2")
    decel_mps2: float = Field(6.0, gt=0, description="speed magnitude fall (braking), m/s^2")

    def action_scale(self) -> dict[str, float]:
        """A bundle manifest's ``action`` entry: what steering and speed 1.0 mean."""
        return {"steering_max_rad": self.steering_max_rad, "speed_max_mps": self.speed_max_mps}


DEFAULT_LIMITS = CarLimits()


def curvature(steering_rad, wheelbase_m: float):
    """Bicycle model: the rear axle's path curvature (1/m, + = left) for a wheel angle (a float
    or an array)."""
    return np.tan(steering_rad) / wheelbase_m


def steering_for_curvature(curvature_per_m: float, wheelbase_m: float) -> float:
    """The inverse: the wheel angle that drives a curvature."""
    return math.atan(curvature_per_m * wheelbase_m)


def yaw_rate(speed_mps: float, steering_rad: float, wheelbase_m: float) -> float:
    """The yaw rate (rad/s, CCW) a wheel angle gives at a speed."""
    return speed_mps * math.tan(steering_rad) / wheelbase_m


def pure_pursuit(target_xy, lookahead_m: float, wheelbase_m: float) -> float:
    """The wheel angle of the arc through a target point in the car's frame, with the
    lookahead distance as its chord (Coulter 1992: atan(2 L sin(alpha) / ld))."""
    alpha = np.arctan2(target_xy[1], target_xy[0])
    return float(np.arctan2(2 * wheelbase_m * np.sin(alpha), lookahead_m))


def ackermann(steering_rad: float, wheelbase_m: float, track_m: float) -> tuple[float, float]:
    """Left and right wheel angles for a bicycle-model wheel angle (the inner wheel turns
    more)."""
    if abs(steering_rad) < 1e-6:
        return 0.0, 0.0
    radius = wheelbase_m / np.tan(steering_rad)
    left = float(np.arctan(wheelbase_m / (radius - track_m / 2)))
    right = float(np.arctan(wheelbase_m / (radius + track_m / 2)))
    return left, right
