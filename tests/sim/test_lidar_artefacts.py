"""The twin LiDAR's X2 artefacts (sim/sensors.py): the car's own parts inside the blind zone and
mixed pixels at edges; and that every reader of a scan drops the blind zone's returns."""

from dataclasses import replace

import numpy as np
import pytest

from firmware_bridge.geometry import DEFAULT_GEOMETRY
from onboard.learn.self_reward import SelfReward
from onboard.loop.route import Polyline
from onboard.loop.routers import LidarProximityRouter, RouterInput
from onboard.sensors.health import blind
from sim.config import ConfigError, LidarConfig, TwinConfig
from sim.routes import Obstacle
from sim.sensors import body_ranges, mix_edges
from sim.types import Command, LaserScan
from sim.world import TwinWorld, episode_rng
from tests.sim.conftest import straight_route

EXACT = LidarConfig(noise_frac=0.0, noise_floor_m=0.0, dropout=0.0)


def _world(lidar: LidarConfig) -> TwinWorld:
    return TwinWorld(TwinConfig(randomize=False, render=False, lidar=lidar))


@pytest.fixture(scope="module")
def empty_scan() -> LaserScan:
    """A scan (with noise and dropouts) of an empty world: only the car's own parts answer."""
    w = _world(LidarConfig())
    try:
        return w.reset(0, straight_route(), 0).scan
    finally:
        w.close()


def test_the_mount_posts_return_short_ranges_inside_the_blind_zone(empty_scan):
    cfg = LidarConfig()
    angles = empty_scan.angle_min + np.arange(len(empty_scan.ranges)) * empty_scan.angle_increment
    on_post = np.isfinite(body_ranges(angles, cfg.body_returns))
    assert on_post.sum() >= 8  # four posts, a few beams each
    r = empty_scan.ranges
    # dropouts may blank a post's beam, but most come back, all short
    assert (r[on_post] > 0).mean() > 0.8
    assert np.all(r[on_post] < cfg.range_min_m)
    assert np.all(r[~on_post] == 0.0)  # nothing else in the world


def test_no_reader_takes_the_blind_zone_for_an_obstacle(empty_scan):
    """The one rule (LaserScan.valid): the points, the car's reward, the LiDAR router and the
    blind-scan check all ignore returns under range_min. The posts lie inside the grown
    footprint, so a reader that kept them would see a permanent collision."""
    assert not empty_scan.valid().any()
    assert len(empty_scan.points(DEFAULT_GEOMETRY.lidar_mount)) == 0
    sr = SelfReward(Polyline(np.array([[0.0, 0.0], [10.0, 0.0]])), 1.8)
    assert not sr.contact(empty_scan)
    x = RouterInput(0.0, np.zeros(4, np.float32), np.zeros((1, 3), np.float32), empty_scan)
    assert not LidarProximityRouter().decide(x)
    assert blind(empty_scan)


def test_a_body_part_beyond_the_blind_zone_is_refused():
    with pytest.raises(ConfigError, match="body_returns"):
        LidarConfig(body_returns=((0.0, 0.03, 0.15),))


def test_a_beam_straddling_an_edge_reads_between_its_two_surfaces():
    """A pole 2 m ahead in front of a wall 5 m ahead: the beams at the pole's two edges whose
    footprint straddles them read between 2 and 5 m; without the beam's width none do."""
    pole = Obstacle("pole", 2.3, 0.0, radius=0.12, height=2.0)
    wall = Obstacle("wall", 5.5, 0.0, yaw=np.pi / 2, length=8.0, width=0.2, height=1.0)
    between = {}
    for name, cfg in (("mixed", EXACT), ("sharp", replace(EXACT, beam_width_rad=0.0))):
        found = 0
        for y in np.linspace(-0.02, 0.02, 9):  # slide the pole across the beams
            w = _world(cfg)
            try:
                w.reset(0, straight_route(obstacles=(replace(pole, y=y), wall)), 0)
                r = w.observe().scan.ranges
            finally:
                w.close()
            front = r[150:211]
            found += int(((front > 2.05) & (front < 5.0)).sum())
        between[name] = found
    assert between["sharp"] == 0
    assert between["mixed"] >= 5  # about one per edge and pose (the footprint is half a beam)


def test_the_mixed_range_weights_each_surface_by_its_share_of_the_footprint():
    """mix_edges on a synthetic scene: foreground 1 m left of bearing e, background 3 m right
    of it. A beam at 0 with e inside its footprint reads 1 + 2 * share(beyond e)."""
    angles = np.arange(8) * 0.1 - 0.35  # beams at -0.35, ..., 0.35; beam 3 at -0.05, 4 at 0.05
    edge = 0.06  # inside beam 4's footprint (0.05 +- 0.02)
    r = np.where(angles < edge, 1.0, 3.0)  # beam 4's centre (0.05) is on the foreground
    out = mix_edges(r, angles, 0.02, lambda a: np.where(a < edge, 1.0, 3.0))
    share = (0.02 - 0.01) / 0.04  # the footprint [0.03, 0.07] beyond 0.06: a quarter
    assert out[4] == pytest.approx(1.0 + 2.0 * share, abs=2.0 / 8)  # to 1/8 of the width
    assert 1.0 < out[4] < 3.0
    untouched = np.delete(np.arange(8), 4)
    np.testing.assert_array_equal(out[untouched], r[untouched])  # beam 5's footprint is clear
    # no background (no return) beyond the edge: the beam keeps its foreground range
    gone = mix_edges(np.where(angles < edge, 1.0, np.inf), angles, 0.02,
                     lambda a: np.where(a < edge, 1.0, np.inf))
    assert gone[4] == 1.0


def test_artefacts_are_deterministic_and_draw_no_random_numbers():
    """The same seed gives the same scans; the artefacts come from geometry, so the episode's
    random stream is left exactly as without them (crowd, odometry, noise unchanged)."""
    scans, nxt = {}, {}
    for name, cfg in (("a", LidarConfig()), ("b", LidarConfig()),
                      ("plain", LidarConfig().without_artefacts())):
        w = _world(cfg)
        try:
            w.reset(7, straight_route(), 12)
            scans[name] = [w.step(Command(0.0, 1.0)).obs.scan.ranges for _ in range(20)]
            nxt[name] = w.rng.random()
        finally:
            w.close()
    np.testing.assert_array_equal(np.array(scans["a"]), np.array(scans["b"]))
    assert nxt["a"] == nxt["b"] == nxt["plain"]
    assert not np.array_equal(np.array(scans["a"]), np.array(scans["plain"]))
    assert episode_rng(7).random() == episode_rng(7).random()
