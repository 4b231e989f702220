"""One LiDAR point transform: the safety supervisor and the car's own reward see the same
points, and a return closer than the scan's ``range_min`` is no point for either."""

from __future__ import annotations

import numpy as np

from firmware_bridge.geometry import DEFAULT_GEOMETRY
from onboard.learn.self_reward import SelfReward
from onboard.loop.route import Polyline
from onboard.loop.safety import SafetySupervisor
from onboard.types import LaserScan


def scan(ranges) -> LaserScan:
    return LaserScan(0.0, -np.pi, 2 * np.pi / 4, 0.1, 8.0, np.asarray(ranges, np.float32))


def test_supervisor_and_self_reward_see_the_same_points():
    s = scan([0.0, 0.05, 1.0, 2.5])  # no return, closer than range_min, two valid ones
    sup = SafetySupervisor().points(s)
    own = SelfReward(Polyline(np.array([[0.0, 0.0], [10.0, 0.0]])), 1.0).points(s)
    np.testing.assert_array_equal(sup, own)
    m = DEFAULT_GEOMETRY.lidar_mount
    angles = -np.pi + np.array([2, 3]) * np.pi / 2 + m.yaw
    expect = np.stack([m.x + np.array([1.0, 2.5]) * np.cos(angles),
                       m.y + np.array([1.0, 2.5]) * np.sin(angles)], 1)
    np.testing.assert_allclose(sup, expect, atol=1e-6)
