"""``finetune --reward onboard`` on the twin learns from what the car itself knows: the goal input
from its dead-reckoned pose, episode ends from its own contact / stuck / arrival verdicts; the
twin's true pose, goal and end flags never reach what is stored (they fail these tests when
they leak back in)."""

from __future__ import annotations

from dataclasses import replace
from types import SimpleNamespace

import numpy as np

from onboard.learn.own_episode import EpisodeEnd, OwnEpisode, OwnGoalPorts, twin_end
from onboard.learn.self_reward import SelfReward
from onboard.loop.route import Polyline, RouteTracker
from onboard.twin.ports import TwinPorts
from onboard.twin.protocol import PROTOCOL, Progress, Sensors, Truth, Welcome
from onboard.types import Command, Image, LaserScan, Odometry, Pose2D
from tests.onboard.test_finetune_car import car, finetune_args  # noqa: F401  (fixture)

ROUTE = ((0.0, 0.0), (40.0, 0.0))
TWIN_GOAL = np.array([9.0, -9.0], np.float32)  # what the twin's true pose gives: a marker
CONTACT_AT, TWIN_STOP_AT = 10, 20


def scan(t: float, contact: bool) -> LaserScan:
    """A wall 3 m ahead; with ``contact`` also a return 5 cm in front of the LiDAR (inside the
    footprint)."""
    ranges = np.zeros(360, np.float32)
    ranges[170:190] = 3.0
    if contact:
        ranges[178:182] = 0.15
    return LaserScan(t, -np.pi, 2 * np.pi / 360, 0.1, 8.0, ranges)


class FakeTwinLink:
    """A lockstep twin link: the car drives along x; its true pose is 0.5 m off the route and
    the twin's goal is a marker. Odd episodes: the twin ends the episode itself ("collision")
    at tick ``TWIN_STOP_AT`` with nothing in the LiDAR; even ones: a return inside the
    footprint at tick ``CONTACT_AT``, the twin saying nothing."""

    def __init__(self) -> None:
        self.welcome = Welcome(PROTOCOL, True, 0.05, ("straight",), "test", 0,
                               {"straight": ROUTE})
        self.episode, self.k = 0, 0
        self.rng = np.random.default_rng(0)
        self.twin_stops = self.contacts = 0

    def sensors(self) -> Sensors:
        k, t = self.k, self.k * 0.05
        odd = self.episode % 2 == 1
        done = odd and k >= TWIN_STOP_AT
        contact = not odd and k == CONTACT_AT
        self.twin_stops += done and k == TWIN_STOP_AT
        self.contacts += contact
        x = 0.04 * k
        rgb = self.rng.integers(0, 255, (96, 96, 3), dtype=np.uint8)
        return Sensors(k, t, done, "collision" if done else None, TWIN_GOAL,
                       Odometry(t, 0.8, 0.0, Pose2D(t, 0.97 * x, 0.0, 0.0)), Image(t, rgb),
                       scan(t, contact), Truth(x, 0.5, 0.0, 0.8),
                       Progress("straight", 40.0, x, x, 0.5, int(done), 0.5))

    def reset(self, seed, route, pedestrians=None, scenario=None) -> Sensors:
        self.episode += 1
        self.k = 0
        return self.sensors()

    def step_request(self, command: Command) -> None:
        self.k += 1

    def step_reply(self) -> Sensors:
        return self.sensors()


def test_the_fake_scan_is_contact_to_the_self_reward():
    sr = SelfReward(Polyline(np.array(ROUTE)), 1.0)
    assert sr.contact(scan(0.0, True)) and not sr.contact(scan(0.0, False))


def sensors_at(k: int, done=False, reason=None, contact=False) -> Sensors:
    """One reading at tick k, on the route by the car's own pose."""
    t = k * 0.05
    return replace(FakeTwinLink().sensors(), k=k, t=t, done=done, reason=reason,
                   scan=scan(t, contact), odom=Odometry(t, 0.8, 0.0, Pose2D(t, 0.04 * k, 0, 0)))


def test_own_verdicts_end_the_episode_and_the_twins_flags_only_cut_it():
    """Over every combination of the twin's flags and the car's evidence: terminal only on
    the car's contact, stuck or arrival; the twin's collision, deviation or goal without the
    car's evidence is a truncation (the world stopped), never a terminal."""
    for reason in ("collision", "deviation", "goal", "timeout", None):
        for evidence in ({}, {"contact": 1.0}, {"stuck": 1.0}):
            own = OwnEpisode(SelfReward(Polyline(np.array(ROUTE)), 1.0))
            end = own.end(sensors_at(5, done=reason is not None, reason=reason), evidence)
            if evidence:
                assert end == EpisodeEnd(terminated=True, why=next(iter(evidence)))
            elif reason is not None:
                assert end == EpisodeEnd(truncated=True, why="the twin stopped the world")
            else:
                assert not end.over
    own = OwnEpisode(SelfReward(Polyline(np.array(ROUTE)), 1.0))
    assert own.end(sensors_at(990), {}).why == "arrived"  # 39.6 m of 40 by its own pose
    own = OwnEpisode(SelfReward(Polyline(np.array(ROUTE)), 1.0), max_ticks=3)
    ends = [own.end(sensors_at(k), {}) for k in range(3)]
    assert [e.over for e in ends] == [False, False, True] and ends[-1].truncated
    # the privileged reading, for --reward privileged
    assert twin_end(sensors_at(5, True, "collision")).terminated
    assert twin_end(sensors_at(5, True, "timeout")).truncated


def test_the_goal_comes_from_the_cars_own_pose_and_the_loop_sees_no_truth():
    own = OwnEpisode(SelfReward(Polyline(np.array(ROUTE)), 1.0))
    ports = TwinPorts(FakeTwinLink())
    ports.reset(1, "straight")
    for _ in range(30):
        ports.request(Command(0.0, 0.8))
        s = ports.receive()
        snap = OwnGoalPorts(ports, own).read(s.t)
        want, _ = RouteTracker(Polyline(np.array(ROUTE))).follow(s.odom.pose, 0.75)
        assert np.allclose(snap.goal, want) and not np.allclose(snap.goal, TWIN_GOAL)
        assert snap.truth is None and snap.progress is None and not snap.done
        seen = own.view(s)
        assert np.array_equal(seen.goal, snap.goal) and not seen.done and seen.reason is None


def test_train_on_twin_with_the_onboard_reward_stores_only_what_the_car_knows(car, tmp_path):  # noqa: F811
    """Driven through ``Finetune.train_on_twin`` on a fake lockstep twin: every goal the local
    head (and through it the router) got is the car's own, never the twin's; the stored
    terminal flags are the car's contacts, and the twin's own episode ends are truncations."""
    from onboard.learn.finetune import Finetune, router_layout

    layout = router_layout(car.parts, SimpleNamespace(network=False))
    link = FakeTwinLink()
    ports = TwinPorts(link)
    args = finetune_args(tmp_path, layout.width, rate=0.0, reward="onboard", pedestrians=None)
    ft = Finetune(car.parts, ports, args, tmp_path / "out")
    goals = []
    local = car.parts.agent.local
    run = local.run

    def spying(feeds):
        goals.append(np.asarray(feeds["goal"]).copy())
        return run(feeds)

    local.run = spying
    try:
        got = ft.train_on_twin(4.0 / 60.0)
    finally:
        local.run = run
        ft.recorder.close()
    assert link.twin_stops >= 1 and link.contacts >= 1, (link.twin_stops, link.contacts)
    assert goals and not any(np.allclose(g, TWIN_GOAL) for g in goals)
    assert all(abs(g[0, 0] - 2.0) < 0.2 and abs(g[0, 1]) < 0.05 for g in goals)
    stored = []
    while not ft.learner.inbox.empty():
        stored.append(ft.learner.inbox.get_nowait())
    terminals = sum(bool(t[4]) for t in stored)
    truncations = sum(bool(t[5]) for t in stored)
    assert terminals == link.contacts, "a terminal that was not the car's own contact"
    assert truncations >= link.twin_stops
    assert got["episodes"] >= link.twin_stops + link.contacts
    assert ft.loop.ports is ports  # evaluation after training reads the twin as it is


def test_the_privileged_reward_reads_the_twins_flags(car, tmp_path):  # noqa: F811
    """The control: with ``--reward privileged`` the same fake twin's goal and collision do
    reach the learner, so the test above can see a leak."""
    from onboard.learn.finetune import Finetune, router_layout

    layout = router_layout(car.parts, SimpleNamespace(network=False))
    link = FakeTwinLink()
    args = finetune_args(tmp_path, layout.width, rate=0.0, reward="privileged",
                         pedestrians=None)
    ft = Finetune(car.parts, TwinPorts(link), args, tmp_path / "out")
    ft.train_on_twin(3.0 / 60.0)
    ft.recorder.close()
    stored = []
    while not ft.learner.inbox.empty():
        stored.append(ft.learner.inbox.get_nowait())
    assert link.twin_stops >= 1 and sum(bool(t[4]) for t in stored) >= link.twin_stops
