import numpy as np
import pytest

from sim.config import LidarConfig, TwinConfig
from sim.routes import Obstacle, Route
from sim.world import TwinWorld


def straight_route(length: float = 12.0, obstacles: tuple[Obstacle, ...] = ()) -> Route:
    xs = np.arange(0.0, length + 1e-9, 0.25)
    return Route("test_straight", np.stack([xs, np.zeros_like(xs)], 1), obstacles)


@pytest.fixture
def exact_world():
    """A twin whose LiDAR has no noise or dropout, and no randomised appearance."""
    from dataclasses import replace

    cfg = TwinConfig(randomize=False)
    cfg = replace(cfg, lidar=LidarConfig(noise_frac=0.0, noise_floor_m=0.0, dropout=0.0))
    w = TwinWorld(cfg)
    yield w
    w.close()


@pytest.fixture(scope="module")
def world():
    w = TwinWorld()
    yield w
    w.close()
