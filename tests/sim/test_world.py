"""Collision and termination rules, pedestrian counts, determinism, the expert's halt."""

from dataclasses import replace

import numpy as np
import pytest

from sim.config import DENSITIES, ConfigError, PedestrianConfig, TwinConfig, pedestrian_count
from sim.expert import Expert, in_view
from sim.geometry import box_circle_distance
from sim.routes import Obstacle, load_routes
from sim.types import Command
from sim.world import TwinWorld
from tests.sim.conftest import straight_route


def drive(world, command, steps):
    for _ in range(steps):
        res = world.step(command)
        if res.done:
            return res
    return res


def test_car_reaches_commanded_speed_and_drives_straight(world):
    obs = world.reset(0, straight_route(20.0), 0)
    res = drive(world, Command(0.0, 1.0), 60)
    assert not res.done
    assert res.obs.truth.speed_mps == pytest.approx(1.0, abs=0.08)
    assert abs(res.obs.truth.pose.y) < 0.1
    assert res.obs.odom.speed_mps == pytest.approx(1.0, abs=0.1)
    assert res.obs.t == pytest.approx(60 * 0.05)
    assert obs.t == 0.0


def test_steering_turns_the_car_the_right_way(world):
    world.reset(0, straight_route(20.0), 0)
    res = drive(world, Command(0.3, 1.0), 30)
    assert res.obs.truth.pose.yaw > 0.3 and res.obs.truth.pose.y > 0  # left is positive


def test_collision_with_a_pedestrian_ends_the_episode(world):
    world.reset(0, straight_route(), 0)
    world.add_pedestrians([[2.5, 0.0]])
    res = drive(world, Command(0.0, 1.5), 100)
    assert res.done and res.reason == "collision" and res.collided_with == "pedestrian"
    assert world.progress.collisions == 1
    assert 1.5 < res.obs.truth.pose.x < 2.5


def test_collision_with_an_obstacle_ends_the_episode(world):
    pole = Obstacle("pole", 3.0, 0.05, radius=0.1, height=2.0)
    world.reset(0, straight_route(obstacles=(pole,)), 0)
    res = drive(world, Command(0.0, 1.5), 100)
    assert res.reason == "collision" and res.collided_with == "obstacle"


def test_deviation_beyond_3_m_ends_the_episode(world):
    world.reset(0, straight_route(30.0), 0)
    res = drive(world, Command(0.12, 1.5), 400)
    assert res.reason == "deviation"
    assert world.progress.deviation_m > 3.0


def test_goal_and_timeout(world):
    world.reset(0, straight_route(4.0), 0)
    res = drive(world, Command(0.0, 1.5), 200)
    assert res.reason == "goal"
    assert world.progress.progress_m == pytest.approx(world.line.length)
    short = TwinWorld(replace(TwinConfig(render=False), max_steps=10))
    short.reset(0, straight_route(), 0)
    res = drive(short, Command(0.0, 0.0), 20)
    assert res.reason == "timeout" and short.k == 10
    short.close()


def test_progress_counts_along_the_route_not_distance_driven(world):
    world.reset(0, straight_route(20.0), 0)
    drive(world, Command(0.25, 1.0), 60)  # a curve: drives further than it progresses
    assert world.progress.distance_m > world.progress.progress_m + 0.2


@pytest.mark.parametrize("density", list(DENSITIES))
def test_pedestrian_counts_per_density(world, density):
    route = load_routes("eval")[0]
    world.reset(1, route, pedestrian_count(density, None))
    assert world.crowd.n == len(world.ped_ids) == DENSITIES[density]
    # all of them are along the route, within a few metres of it
    d = [route.line.min_distance(p) for p in world.crowd.positions()]
    assert max(d) < 5.0


def test_pedestrian_count_errors():
    assert pedestrian_count("high", 3) == 3
    with pytest.raises(ConfigError, match="unknown density"):
        pedestrian_count("dense", None)
    with pytest.raises(ConfigError, match="non-negative"):
        pedestrian_count(None, -1)


def test_same_seed_same_episode_bit_for_bit():
    route = load_routes("eval")[1]
    runs = []
    for _ in range(2):
        w = TwinWorld()
        obs = w.reset(5, route, 30)
        frames = [obs.image.rgb.copy()]
        scans = [obs.scan.ranges.copy()]
        poses = []
        for k in range(40):
            res = w.step(Command(0.1 * np.sin(k / 5), 1.2))
            frames.append(res.obs.image.rgb.copy())
            scans.append(res.obs.scan.ranges.copy())
            poses.append((res.obs.truth.pose.x, res.obs.truth.pose.y, res.obs.truth.pose.yaw))
        runs.append((np.stack(frames), np.stack(scans), np.array(poses),
                     w.crowd.positions().copy()))
        w.close()
    for a, b in zip(runs[0], runs[1], strict=True):
        assert np.array_equal(a, b)


def test_different_seeds_give_different_crowds(world):
    route = load_routes("eval")[0]
    world.reset(1, route, 15)
    a = world.crowd.positions().copy()
    world.reset(2, route, 15)
    assert not np.allclose(a, world.crowd.positions())


def test_expert_stops_for_a_pedestrian_on_its_path_and_resumes_when_clear(world):
    world.reset(0, straight_route(20.0), 0)
    (idx,) = world.add_pedestrians([[4.0, 0.0]])
    expert = Expert()
    expert.reset(world)
    obs = world.step(Command(0.0, 0.0)).obs
    speeds = []
    for _ in range(120):
        res = world.step(expert.act(obs).command)
        assert not res.done, res.reason
        obs = res.obs
        speeds.append(obs.truth.speed_mps)
    assert max(speeds[:30]) > 0.6  # it drove off (slowly: someone is near its path)...
    assert abs(speeds[-1]) < 0.05  # ...and stood still in front of the pedestrian
    gap = 4.0 - world.crowd.radius - (obs.truth.pose.x + world.cfg.car.footprint_x[1])
    assert 0.2 < gap < 2.5
    world.crowd.a[idx] = world.crowd.b[idx] = (4.0, 5.0)  # the pedestrian steps aside
    for _ in range(60):
        res = world.step(expert.act(obs).command)
        obs = res.obs
    assert obs.truth.speed_mps > 1.0
    assert obs.truth.pose.x > 4.0


def test_expert_passes_a_crossing_pedestrian_without_collision(world):
    world.reset(0, straight_route(14.0), 0)
    world.add_pedestrians([[5.0, -3.0]], b=[[5.0, 3.0]], speed=0.8, delay_s=1.5)
    expert = Expert()
    expert.reset(world)
    obs = world.step(Command(0.0, 0.0)).obs
    for _ in range(600):
        res = world.step(expert.act(obs).command)
        obs = res.obs
        if res.done:
            break
    assert res.reason == "goal"


@pytest.mark.parametrize(("lateral_m", "ahead_m", "blocked"), [
    (0.0, 1.5, True),   # on the path, inside the stopping corridor
    (0.7, 1.5, True),   # beside the body, but within the corridor margin
    (1.0, 1.5, False),  # clear of the corridor: walk on (slowly)
    (0.0, 3.5, False),  # on the path but beyond the stopping distance
])
def test_expert_halt_rule_reads_current_positions_only(world, lateral_m, ahead_m, blocked):
    """What the camera shows decides the halt: position in the corridor, not true velocity."""
    world.reset(0, straight_route(20.0), 0)
    nose = world.cfg.car.footprint_x[1]
    world.add_pedestrians([[nose + ahead_m, lateral_m]], b=[[nose + ahead_m, -lateral_m - 5]],
                          speed=1.2)
    expert = Expert()
    expert.reset(world)
    obs = world.step(Command(0.0, 0.0)).obs
    got, near = expert.pedestrian_threat(obs, 0.0)
    assert got is blocked
    assert near  # everyone here is close enough to the path to slow down for


def test_expert_ignores_people_outside_the_camera_view(world):
    """Someone beside the front bumper is inside the old corridor margin but out of view: the
    expert drives on, as a camera policy would have to (people never walk into the car)."""
    world.reset(0, straight_route(20.0), 0)
    nose = world.cfg.car.footprint_x[1]
    world.add_pedestrians([[nose + 0.2, 0.7]])
    expert = Expert()
    expert.reset(world)
    obs = world.step(Command(0.0, 0.0)).obs
    assert expert.pedestrian_threat(obs, 0.0) == (False, False)
    assert in_view(np.array([[nose + 1.5, 0.7], [nose + 0.2, 0.7], [-1.0, 0.0]]),
                   world.cfg.camera).tolist() == [True, False, False]


def test_people_wait_rather_than_walk_into_a_moving_car(world):
    """A pedestrian timed to walk into the car's flank stops short and crosses behind it."""
    world.reset(0, straight_route(12.0), 0)
    (idx,) = world.add_pedestrians([[2.9, -1.4]], b=[[2.9, 3.0]], speed=1.0, delay_s=2.0)
    gaps = []
    for _ in range(120):
        res = world.step(Command(0.0, 1.0))
        assert res.reason != "collision"
        gaps.append(box_circle_distance(world.car_box(res.obs.truth.pose),
                                        world.crowd.positions()[idx], world.crowd.radius)[0])
    assert min(gaps) > 0.1
    assert world.crowd.positions()[idx][1] > 1.0  # it walked on once the car had passed


@pytest.mark.parametrize("avoid", [True, False])
def test_people_side_step_around_a_stopped_car_unless_told_not_to(avoid):
    """Walking at a stopped car's nose: around it (avoid_stopped_car), else wait before it."""
    cfg = TwinConfig(render=False, pedestrians=PedestrianConfig(avoid_stopped_car=avoid))
    w = TwinWorld(cfg)
    try:
        w.reset(0, straight_route(12.0), 0)
        (idx,) = w.add_pedestrians([[2.0, 0.05]], b=[[-3.0, 0.05]], speed=1.0)
        for _ in range(120):
            res = w.step(Command(0.0, 0.0))
            assert res.reason != "collision"
        x = w.crowd.positions()[idx][0]
        assert (x < -1.0) if avoid else (0.5 < x < 1.0)
    finally:
        w.close()


def test_bad_resolution_is_a_config_error():
    with pytest.raises(ConfigError, match="camera width"):
        TwinConfig().with_resolution(1000, 96)
