"""The analytic LiDAR caster (sim/sensors.py ``first_hits``, the twin's default) against geometry
and against PyBullet's ray casts, the twin's first caster, kept for cross-checks."""

import numpy as np
import pytest

from sim.config import ConfigError, LidarConfig, TwinConfig
from sim.routes import Obstacle, load_routes
from sim.sensors import Lidar
from sim.types import Command
from sim.world import TwinWorld
from tests.sim.conftest import straight_route

MOUNT_X = 0.265


def _beam_angles(scan):
    return scan.angle_min + np.arange(len(scan.ranges)) * scan.angle_increment


def test_analytic_ranges_to_a_wall_and_a_pole_match_geometry(exact_world):
    wall = Obstacle("wall", 5.0, 0.0, yaw=np.pi / 2, length=6.0, width=0.2, height=1.0)
    pole = Obstacle("pole", 3.0, 2.0, radius=0.3, height=2.0)
    exact_world.lidar.caster = "analytic"
    obs = exact_world.reset(0, straight_route(obstacles=(wall, pole)), 0)
    angles = _beam_angles(obs.scan)
    ox, oy = obs.truth.pose.x + MOUNT_X, obs.truth.pose.y
    front = np.abs(angles) < 0.3
    np.testing.assert_allclose(obs.scan.ranges[front],
                               (5.0 - 0.1 - ox) / np.cos(angles[front]), atol=2e-4)
    d = np.stack([np.cos(angles), np.sin(angles)], 1)
    rel = np.array([3.0 - ox, 2.0 - oy])
    b = d @ rel
    disc = b**2 - (rel @ rel - 0.3**2)
    hit = (disc > 0) & (b > 0)
    assert hit.sum() >= 4
    np.testing.assert_allclose(obs.scan.ranges[hit], b[hit] - np.sqrt(disc[hit]), atol=2e-4)


@pytest.mark.parametrize("caster", ["bullet", "analytic"])
def test_beams_pass_over_what_is_lower_than_the_mount(exact_world, caster):
    """A 0.2 m box ahead is below the 0.325 m mount: the beam goes on to the pole behind it;
    a 0.4 m box is hit. Both casters agree (the ray casts respect heights the same way)."""
    low = Obstacle("bench", 2.0, 0.0, yaw=np.pi / 2, length=1.0, width=0.3, height=0.2)
    tall = Obstacle("bench", 2.0, 2.0, yaw=0.0, length=0.3, width=0.3, height=0.4)
    pole = Obstacle("pole", 4.0, 0.0, radius=0.1, height=2.0)
    exact_world.lidar.caster = caster
    obs = exact_world.reset(0, straight_route(obstacles=(low, tall, pole)), 0)
    ox = obs.truth.pose.x + MOUNT_X
    assert obs.scan.ranges[180] == pytest.approx(4.0 - 0.1 - ox, abs=1e-3)
    to_tall = np.arctan2(2.0, 2.0 - ox)
    beam = int(round((to_tall + np.pi) / obs.scan.angle_increment))
    assert obs.scan.ranges[beam] == pytest.approx(np.hypot(2.0 - ox, 2.0) - 0.2, abs=0.05)


def test_the_caster_draws_the_same_random_numbers_and_changes_nothing_else():
    """Odometry noise and everything downstream come from the episode's one random stream: the
    analytic caster must leave it exactly as the ray casts do; images and poses are identical."""
    route = load_routes("eval")[1]
    runs = []
    for caster in ("bullet", "analytic"):
        w = TwinWorld()
        w.lidar.caster = caster
        w.reset(5, route, 30)
        frames = []
        for k in range(15):
            res = w.step(Command(0.1 * np.sin(k / 3), 1.2))
            frames.append(res.obs.image.rgb)
        runs.append((np.stack(frames), res.obs.truth.pose, res.obs.odom.pose, w.rng.random()))
        w.close()
    (fa, pa, oa, ra), (fb, pb, ob, rb) = runs
    assert np.array_equal(fa, fb) and pa == pb and oa == ob and ra == rb


def test_analytic_ranges_versus_the_ray_casts():
    """Boxes: the same ranges (flat faces, PyBullet's cast is exact there). Pedestrians: within
    millimetres, except rays grazing a cylinder, where PyBullet's iterative cast stops short or
    reports a hit up to ~1 mm outside the surface (measured: every difference over 1 cm is such
    a ray)."""
    w = TwinWorld(TwinConfig(render=False))
    try:
        w.reset(0, load_routes("eval")[1], 30)  # a wall and benches beside the start
        box_ok = box_n = 0
        diffs = []
        for k in range(60):
            res = w.step(Command(0.05 * np.sin(k / 6), 1.0))
            pos, orn = w._car_pose
            w.lidar.caster = "analytic"
            ana = w.lidar.true_ranges(pos, orn, w._lidar_scene())
            w.lidar.caster = "bullet"
            ref = w.lidar.true_ranges(pos, orn)
            both = np.isfinite(ana) & np.isfinite(ref)
            diff = np.abs(np.where(both, ana, 0.0) - np.where(both, ref, 0.0))
            diffs.append(diff[both])
            assert (np.isfinite(ana) != np.isfinite(ref)).sum() <= 4  # grazing rays only
            walls = _box_beams(w, pos, orn) & both
            box_n += walls.sum()
            box_ok += (diff[walls] < 1e-9).sum()
            assert not res.done
        d = np.concatenate(diffs)
        assert box_n > 100 and box_ok >= 0.98 * box_n
        assert np.median(d) < 1e-3 and np.quantile(d, 0.95) < 5e-3
    finally:
        w.close()


def _box_beams(world: TwinWorld, pos, orn) -> np.ndarray:
    """Beams whose PyBullet hit is an obstacle box (a wall or a bench)."""
    from sim.sensors import mount_frame

    lidar = world.lidar
    origin, rot = mount_frame(pos, orn, lidar.cfg.mount)
    ends = origin + (lidar._dirs @ rot.T) * lidar.cfg.range_max_m
    boxes = {oid for o, oid in zip(world.route.obstacles, world.obstacle_ids, strict=True)
             if not o.is_round}
    hits = world._p.rayTestBatch([origin.tolist()] * len(ends), ends.tolist())
    return np.array([h[0] in boxes for h in hits])


def test_unknown_caster_is_refused():
    with pytest.raises(ValueError, match="caster"):
        Lidar(None, TwinConfig().lidar, caster="magic")
    with pytest.raises(ConfigError, match="caster"):
        LidarConfig(caster="magic")


def test_the_twin_casts_analytically_by_default():
    w = TwinWorld(TwinConfig(render=False))
    try:
        assert w.lidar.caster == "analytic"
        w.reset(0, load_routes("eval")[1], 30)
        assert w._lidar_scene() is not None
    finally:
        w.close()
