"""The car's own reward: contact from the LiDAR, stuck from odometry, the route from its pose."""

import numpy as np
import pytest

from firmware_bridge.geometry import CarGeometry, Mount
from onboard.learn.reward import COLLISION_PENALTY, step_reward
from onboard.learn.self_reward import SelfReward, SelfRewardConfig
from onboard.loop.route import Polyline
from onboard.types import LaserScan, Pose2D

LINE = Polyline(np.array([[0.0, 0.0], [20.0, 0.0]]))


def scan_at(points, mount_x=0.265, yaw=0.0, beams=720):
    """A scan (sensor frame) with one return per car-frame point."""
    ranges = np.zeros(beams, np.float32)
    inc = 2 * np.pi / beams
    for x, y in points:
        dx, dy = x - mount_x, y
        i = int(round((np.arctan2(dy, dx) - yaw + np.pi) / inc)) % beams
        ranges[i] = np.hypot(dx, dy)
    return LaserScan(0.0, -np.pi, inc, 0.1, 8.0, ranges)


@pytest.fixture
def sr():
    return SelfReward(LINE, 1.65)


@pytest.mark.parametrize("point, hit", [
    ((0.435, 0.0), True),  # 5 mm ahead of the bumper: within the 1 cm margin
    ((0.45, 0.0), False),  # 2 cm ahead
    ((0.2, 0.16), True),  # against the left flank
    ((0.2, 0.175), False),
    ((-0.085, 0.0), True),  # at the rear bumper
    ((-0.1, 0.0), False),
])
def test_contact_is_a_return_inside_the_grown_footprint(sr, point, hit):
    assert sr.contact(scan_at([point])) is hit


def test_invalid_returns_are_never_contact(sr):
    blind = LaserScan(0.0, -np.pi, 2 * np.pi / 360, 0.1, 8.0, np.full(360, 0.05, np.float32))
    assert not sr.contact(blind)  # under the X2's 0.1 m blind zone: invalid
    assert not sr.contact(LaserScan(0.0, -np.pi, 2 * np.pi / 360, 0.1, 8.0,
                                    np.zeros(360, np.float32)))


def test_contact_follows_the_lidar_mount():
    turned = SelfReward(LINE, 1.65, CarGeometry(lidar_mount=Mount(x=0.265, z=0.3, yaw=np.pi)))
    # the sensor's own forward beam, 0.2 m: behind the LiDAR on this car = inside the body
    ranges = np.zeros(360, np.float32)
    ranges[180] = 0.2  # beam 180 looks along the sensor's +x
    scan = LaserScan(0.0, -np.pi, 2 * np.pi / 360, 0.1, 8.0, ranges)
    assert turned.points(scan)[0] == pytest.approx([0.065, 0.0], abs=1e-6)
    assert turned.contact(scan)
    assert not SelfReward(LINE, 1.65).contact(LaserScan(0.0, -np.pi, 2 * np.pi / 360, 0.1,
                                                         8.0, np.where(
                                                             np.arange(360) == 180, 0.5,
                                                             0.0).astype(np.float32)))


def test_stuck_needs_a_command_and_no_motion_for_long_enough(sr):
    assert not sr.stuck(0.0, 1.0, 0.0)
    assert not sr.stuck(0.95, 1.0, 0.01)
    assert sr.stuck(1.0, 1.0, 0.01)
    assert not sr.stuck(1.05, 1.0, 0.5)  # moving again: the clock restarts
    assert not sr.stuck(3.0, 0.1, 0.0)  # not commanded to move


def test_the_step_is_the_paper_reward_of_the_cars_own_evidence(sr):
    terms, ev = sr.step(0.0, Pose2D(0.0, 3.0, 0.4, 0.0), scan_at([(3.0, 0.0)]), 1.0, 1.0, 0.1,
                        0.15)
    want = step_reward("paper", 0.4, 1.0, 0.15, 1.65, 0.1, 1.0, False)
    assert terms == want and ev["d_geo_m"] == pytest.approx(0.4) and ev["contact"] == 0.0
    hit, ev = sr.step(0.05, Pose2D(0.05, 3.05, 0.4, 0.0), scan_at([(0.44, 0.0)]), 1.0, 1.0,
                      0.1, 0.15)
    assert hit.collision == COLLISION_PENALTY and ev["contact"] == 1.0


def test_the_near_miss_term_is_off_unless_asked(sr):
    near = scan_at([(0.9, 0.0)])
    plain, _ = sr.step(0.0, None, near, 1.0, 1.0, 0.0, 0.15)
    ttc = SelfReward(LINE, 1.65, config=SelfRewardConfig(ttc_s=1.0))
    shaped, ev = ttc.step(0.0, None, near, 1.0, 1.0, 0.0, 0.15)
    assert ev["ttc_s"] == pytest.approx(0.47, abs=0.02)
    assert shaped.reward == pytest.approx(plain.reward - 0.5 * (1 - ev["ttc_s"]))
