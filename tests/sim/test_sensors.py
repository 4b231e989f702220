"""LiDAR against analytic geometry; camera shape, dtype and mount pose."""

import numpy as np
import pytest

from sim.bullet import p
from sim.routes import Obstacle
from sim.sensors import mount_frame
from tests.sim.conftest import straight_route

MOUNT_X = 0.265


def test_lidar_range_to_a_wall_matches_geometry(exact_world):
    wall = Obstacle("wall", 5.0, 0.0, yaw=np.pi / 2, length=6.0, width=0.2, height=1.0)
    obs = exact_world.reset(0, straight_route(obstacles=(wall,)), 0)
    scan = obs.scan
    angles = scan.angle_min + np.arange(len(scan.ranges)) * scan.angle_increment
    origin_x = obs.truth.pose.x + MOUNT_X
    near_front = np.abs(angles) < 0.5
    expected = (5.0 - 0.1 - origin_x) / np.cos(angles[near_front])
    assert len(scan.ranges) == 360
    np.testing.assert_allclose(scan.ranges[near_front], expected, atol=0.01)
    # nothing else in the world: every other beam is no return (0) or one of the car's own
    # mount posts, inside the blind zone (never a valid return)
    behind = np.abs(angles) > 2.0
    assert not scan.valid()[behind].any()
    assert np.all((scan.ranges[behind] == 0.0) | (scan.ranges[behind] < scan.range_min))


def test_lidar_range_to_a_cylinder_matches_geometry(exact_world):
    pole = Obstacle("pole", 3.0, 2.0, radius=0.3, height=2.0)
    obs = exact_world.reset(0, straight_route(obstacles=(pole,)), 0)
    scan = obs.scan
    angles = scan.angle_min + np.arange(len(scan.ranges)) * scan.angle_increment
    ox, oy = obs.truth.pose.x + MOUNT_X, obs.truth.pose.y
    d = np.stack([np.cos(angles), np.sin(angles)], 1)
    rel = np.array([3.0 - ox, 2.0 - oy])
    b = d @ rel
    disc = b**2 - (rel @ rel - 0.3**2)
    hit = (disc > 0.01) & (b > 0)  # beams clearly through the disc (not grazing)
    expected = b[hit] - np.sqrt(disc[hit])
    assert hit.sum() >= 4
    np.testing.assert_allclose(scan.ranges[hit], expected, atol=0.01)


def test_lidar_reports_out_of_range_and_too_close_as_zero(exact_world):
    near = Obstacle("pole", MOUNT_X + 0.12, 0.0, radius=0.06, height=2.0)  # 6 cm from the mount
    far = Obstacle("wall", 0.0, 9.5, yaw=0.0, length=6.0, width=0.2, height=1.0)  # 9.4 m away
    obs = exact_world.reset(0, straight_route(obstacles=(near, far)), 0)
    scan = obs.scan
    assert scan.ranges[180] == 0.0  # straight ahead: under range_min (0.1 m)
    assert scan.ranges[270] == 0.0  # 90 deg left: beyond range_max (8 m)
    assert scan.range_min == pytest.approx(0.1) and scan.range_max == pytest.approx(8.0)


def test_lidar_noise_is_small_and_dropout_reports_zero(world):
    wall = Obstacle("wall", 4.0, 0.0, yaw=np.pi / 2, length=8.0, width=0.2, height=1.0)
    obs = world.reset(0, straight_route(obstacles=(wall,)), 0)
    front = obs.scan.ranges[170:191]
    valid = front[front > 0]
    assert len(valid) >= 15
    angles = obs.scan.angle_min + np.arange(170, 191)[front > 0] * obs.scan.angle_increment
    truth = (4.0 - 0.1 - obs.truth.pose.x - MOUNT_X) / np.cos(angles)
    err = valid - truth
    assert 0 < np.abs(err).max() < 0.15


def test_camera_frame_shape_dtype_and_timestamp(world):
    obs = world.reset(0, straight_route(), 0)
    assert obs.image.rgb.shape == (96, 96, 3)
    assert obs.image.rgb.dtype == np.uint8
    assert obs.image.t == obs.t == 0.0


def test_mount_pose_is_applied_in_the_car_frame():
    from sim.config import MountPose

    orn = p.getQuaternionFromEuler([0, 0, np.pi / 2])
    origin, rot = mount_frame([1.0, 2.0, 0.0], orn, MountPose(x=0.38, z=0.3, pitch=0.0))
    np.testing.assert_allclose(origin, [1.0, 2.38, 0.3], atol=1e-9)
    np.testing.assert_allclose(rot[:, 0], [0, 1, 0], atol=1e-9)  # looks along the car's +x


def test_camera_sees_an_obstacle_ahead_in_the_image_centre(exact_world):
    wall = Obstacle("wall", 2.0, 0.0, yaw=np.pi / 2, length=0.6, width=0.2, height=2.0)
    obs = exact_world.reset(0, straight_route(obstacles=(wall,)), 0)
    img = obs.image.rgb.astype(int)
    centre, edge = img[5:40, 42:54], img[5:40, :10]
    # the grey wall fills the centre columns above the horizon; beside it is the bright sky
    assert np.abs(centre - centre.mean(axis=2, keepdims=True)).max() <= 10  # the wall is grey
    assert centre.std(axis=(0, 1)).max() < 3  # and uniform
    assert centre.max() < 200 < edge.min()
