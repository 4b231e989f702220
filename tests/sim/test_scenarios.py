"""The reward's test scenarios (sim/scenarios.py): crossers that hit the car at varied angles,
brushers that pass inside 0.2 m without touching it, and the twin's clearance that says so."""

import numpy as np
import pytest

from onboard.learn.reward_check import pursuit
from onboard.twin.protocol import Progress, decode, encode
from sim.config import TwinConfig
from sim.geometry import Box2D, box_circle_distance, box_push_out
from sim.pedestrians import Crowd
from sim.scenarios import NEAR_MISS_GAP_M
from sim.twin_link import LinkedWorld
from sim.types import Command
from sim.world import episode_rng
from tests.sim.conftest import straight_route


@pytest.fixture(scope="module")
def linked():
    w = LinkedWorld([straight_route(14.0)], TwinConfig(render=False), pedestrians=0)
    yield w
    w.close()


def _drive(w: LinkedWorld, seed: int, scenario: str, speed: float, steer_bias: float = 0.0):
    """Pursuit through a scenario; (end reason, smallest clearance, the person in the car frame
    at the end)."""
    w.reset(seed, "test_straight", 0, scenario)
    smallest = np.inf
    for _ in range(400):
        s = w.sensors()
        w.step(Command(pursuit(s.goal, 0.325, 0.6) + steer_bias, speed))
        s = w.sensors()
        smallest = min(smallest, s.progress.clearance_m)
        if s.done or s.progress.progress_m > 10.5:
            break
    pose = w.state.pose
    rel = w.world.crowd.positions()[-1] - (pose.x, pose.y)
    c, sn = np.cos(pose.yaw), np.sin(pose.yaw)
    return s.reason, smallest, np.array([c * rel[0] + sn * rel[1], -sn * rel[0] + c * rel[1]])


def test_crossers_hit_the_car_at_varied_angles_and_speeds(linked):
    ends = [_drive(linked, seed, "pedestrian-crossing", speed)
            for seed, speed in ((1, 0.6), (2, 1.0), (3, 1.4), (4, 0.8))]
    assert [e[0] for e in ends].count("collision") >= 3
    bearings = [np.degrees(np.arctan2(e[2][1], e[2][0] - 0.2)) for e in ends if e[0]]
    assert np.ptp(bearings) > 30  # not all head on: the person met the car at other places


def test_brushers_pass_inside_a_fifth_of_a_metre_without_contact(linked):
    for seed in range(3):
        reason, smallest, _ = _drive(linked, seed, "near-miss", 1.0)
        assert reason != "collision"
        assert 0 < smallest < 0.2


def test_a_brusher_keeps_their_gap_from_a_car_steering_at_them(linked):
    """The car drifts towards the brusher's side: they step aside and keep their gap."""
    side = np.sign(_brusher_side(linked, 5))
    reason, smallest, _ = _drive(linked, 5, "near-miss", 1.0, steer_bias=0.04 * side)
    assert reason != "collision" and smallest >= NEAR_MISS_GAP_M[0] - 0.02


def _brusher_side(w: LinkedWorld, seed: int) -> float:
    w.reset(seed, "test_straight", 0, "near-miss")
    return float(w.world.crowd.a[-1][1])


def test_push_out_leaves_exactly_the_clearance():
    box = Box2D(0.0, 0.0, 0.3, 0.25, 0.155)
    # beside the body, off its corner, inside it, and already clear of it
    centres = np.array([[0.1, 0.3], [0.35, 0.45], [0.05, 0.0], [2.0, 0.0]])
    clearance = np.array([0.1, 0.15, 0.05, 0.1])
    before = box_circle_distance(box, centres, 0.2)
    assert np.all(before[:3] < clearance[:3]) and before[3] > clearance[3]
    moved = centres + box_push_out(box, centres, 0.2, clearance)
    gaps = box_circle_distance(box, moved, 0.2)
    np.testing.assert_allclose(gaps[:3], clearance[:3], atol=1e-9)
    np.testing.assert_array_equal(moved[3], centres[3])  # already clear: not moved


def test_crowd_clearance_only_moves_those_who_keep_one():
    n = 2
    crowd = Crowd(kind=np.zeros(n, int), a=np.array([[0.3, 0.4], [0.3, -0.4]]),
                  b=np.array([[-3.0, 0.4], [-3.0, -0.4]]), speed=np.zeros(n), wait=np.zeros(n),
                  u=np.zeros(n), direction=np.ones(n), timer=np.zeros(n),
                  offset=np.zeros((n, 2)), radius=0.2, yield_gap=np.zeros(n),
                  clearance=np.array([0.15, 0.0]))
    car = Box2D(0.3, 0.0, 0.0, 0.25, 0.155)  # 0.045 m from both
    crowd.step(0.05, car, 1.0)
    gaps = box_circle_distance(car, crowd.positions(), 0.2)
    assert gaps[0] == pytest.approx(0.15)
    assert gaps[1] == pytest.approx(0.045)


def test_scenarios_leave_the_episode_stream_alone(linked):
    """A scenario draws from its own stream: the crowd, noise and odometry of the episode are
    the ones the seed gives without it."""
    draws = {}
    for scenario in (None, "pedestrian-crossing", "near-miss", "pedestrian-ahead"):
        linked.reset(11, "test_straight", 5, scenario)
        draws[scenario] = linked.world.rng.random()
    assert len(set(draws.values())) == 1
    assert episode_rng(11).random() != draws[None]  # the reset consumed the stream


@pytest.mark.parametrize("clearance", [0.12, float("inf")])
def test_clearance_crosses_the_twin_link(clearance):
    from onboard.twin.protocol import Sensors, Truth
    from onboard.types import Image, LaserScan, Odometry, Pose2D

    s = Sensors(k=1, t=0.05, done=False, reason=None, goal=np.zeros(2, np.float32),
                odom=Odometry(0.05, 0.0, 0.0, Pose2D(0.05, 0, 0, 0)),
                image=Image(0.05, np.zeros((4, 4, 3), np.uint8)),
                scan=LaserScan(0.05, -np.pi, 0.1, 0.1, 8.0, np.zeros(8, np.float32)),
                truth=Truth(0, 0, 0, 0),
                progress=Progress("r", 10.0, 1.0, 1.0, 0.1, 0, 0.05, clearance))
    header, blobs = encode(s)
    import json

    back = decode(json.loads(json.dumps(header)), list(blobs))
    assert back.progress.clearance_m == clearance
