"""Sensor faults on a car's ports, driven through the real loop on an injected clock: a frozen
camera (same bytes, fresh timestamps), a blind LiDAR (no valid return), a LiDAR or odometry that
stops publishing. Each stops the car at the first tick past its limit, says why once, and the
car drives again when the input recovers."""

from __future__ import annotations

import logging
from types import SimpleNamespace

import numpy as np
import pytest

from onboard.bundle import load_bundle
from onboard.loop.agent import Agent
from onboard.loop.control import CarPorts, ControlLoop, DirectVehicle, Staleness
from onboard.loop.route import Polyline, RouteTracker
from onboard.loop.routers import LocalRouter
from onboard.sensors.health import FrozenFrame, blind
from onboard.types import Image, LaserScan

PERIOD = 0.05
RNG = np.random.default_rng(0)


class Clock:
    t = 50.0

    def __call__(self) -> float:
        return self.t


class Camera:
    """Fresh frames, or (``frozen``) the last frame's bytes again with a fresh timestamp."""

    def __init__(self, clock) -> None:
        self.clock, self.frozen = clock, False
        self.rgb = RNG.integers(0, 255, (96, 96, 3), dtype=np.uint8)

    def read(self) -> Image:
        if not self.frozen:
            self.rgb = RNG.integers(0, 255, (96, 96, 3), dtype=np.uint8)
        return Image(self.clock(), self.rgb.copy())

    def close(self) -> None:
        pass


class Lidar:
    """Returns 4 m all round; ``blind``: no valid return; ``silent``: stops publishing (the
    driver keeps handing over its last scan)."""

    def __init__(self, clock) -> None:
        self.clock, self.blind, self.silent, self.last = clock, False, False, None

    def read(self) -> LaserScan:
        if self.silent and self.last is not None:
            return self.last
        ranges = np.zeros(360, np.float32) if self.blind else np.full(360, 4.0, np.float32)
        self.last = LaserScan(self.clock(), -np.pi, 2 * np.pi / 360, 0.1, 8.0, ranges)
        return self.last

    def close(self) -> None:
        pass


class Vehicle(DirectVehicle):
    """Odometry and pose from the bridge; ``silent``: the speed stops updating."""

    def __init__(self, clock) -> None:
        self.clock, self.silent, self.commands, self.speed_t = clock, False, [], None

    def command(self, steering: float, speed: float) -> None:
        self.commands.append((steering, speed))

    def telemetry(self):
        t = self.clock()
        if not self.silent:
            self.speed_t = t
        pose = SimpleNamespace(t=t, x=0.0, y=0.0, yaw=0.0)
        return SimpleNamespace(speed_mps=0.5, speed_t=self.speed_t, pose=pose, command=None)


@pytest.fixture(scope="module")
def bundle(exported_bundle):
    return load_bundle(exported_bundle)


def rig(bundle):
    clock = Clock()
    cam, lidar, vehicle = Camera(clock), Lidar(clock), Vehicle(clock)
    ports = CarPorts(cam, lidar, vehicle, RouteTracker(Polyline(np.array([[0, 0], [30.0, 0]]))),
                     frozen_after_s=0.27)
    events = []
    recorder = SimpleNamespace(scalars=lambda topic, t, d: events.append((topic, d)),
                               image=lambda *a: None, scan=lambda *a: None,
                               pose=lambda *a: None)
    loop = ControlLoop(Agent(bundle, LocalRouter()), ports, vehicle,
                       Staleness(camera_s=0.27, lidar_s=0.52, odometry_s=0.27), recorder)
    return SimpleNamespace(clock=clock, cam=cam, lidar=lidar, vehicle=vehicle, loop=loop,
                           events=events)


def run(r, ticks: int) -> list[bool]:
    """``ticks`` ticks at 20 Hz; for each, whether the agent drove (False: the car stopped)."""
    drove = []
    for k in range(ticks):
        drove.append(r.loop.tick(k, r.clock()) is not None)
        r.clock.t += PERIOD
    return drove


def stale_why(r) -> list[str]:
    return [d["why"] for topic, d in r.events if topic == "/events/stale"]


@pytest.mark.parametrize("fault, name, limit_s, words", [
    ("frozen camera", "camera", 0.27, "frozen: the same frame"),
    ("silent lidar", "lidar", 0.52, "s old (limit 0.52 s)"),
    ("silent odometry", "odometry", 0.27, "s old (limit 0.27 s)"),
])
def test_an_input_that_stops_changing_stops_the_car_at_its_limit(bundle, fault, name, limit_s,
                                                                 words, caplog):
    r = rig(bundle)
    assert all(run(r, 10))  # healthy: it drives
    part = {"frozen camera": r.cam, "silent lidar": r.lidar, "silent odometry": r.vehicle}[fault]
    setattr(part, "frozen" if fault == "frozen camera" else "silent", True)
    with caplog.at_level(logging.WARNING, logger="onboard.loop.control"):
        drove = run(r, 20)
    # the last fresh value came a tick before these 20 (limits off the 50 ms grid): it
    # drives while that value's age is within the limit, stops at the first tick past it
    within = int(limit_s // PERIOD)
    assert drove == [True] * within + [False] * (20 - within), drove
    assert r.vehicle.commands[-1] == (0.0, 0.0)
    why = stale_why(r)
    assert len(why) == 20 - within and all(w.startswith(f"{name}: ") and words in w
                                           for w in why), why
    said = [m for m in caplog.messages if m.startswith("car stopped")]
    assert len(said) == 1 and name in said[0]  # said once, not once a tick
    setattr(part, "frozen" if fault == "frozen camera" else "silent", False)
    with caplog.at_level(logging.WARNING, logger="onboard.loop.control"):
        assert all(run(r, 5))  # recovered: it drives again
    assert any("fresh again" in m for m in caplog.messages)


def test_a_blind_lidar_stops_the_car_at_once_and_is_not_all_clear(bundle):
    r = rig(bundle)
    assert all(run(r, 3))
    r.lidar.blind = True
    assert run(r, 4) == [False] * 4
    assert all(w.startswith("lidar: blind: no valid return in any of its 360 beams")
               for w in stale_why(r))
    r.lidar.blind = False
    assert all(run(r, 2))


def test_blindness_and_frozen_frames_over_random_scans_and_frame_streams():
    rng = np.random.default_rng(1)
    for _ in range(200):
        ranges = np.where(rng.random(360) < rng.random(), rng.uniform(0.1, 8, 360), 0.0)
        if rng.random() < 0.2:
            ranges[rng.integers(360)] = np.nan
        scan = LaserScan(0.0, -np.pi, 2 * np.pi / 360, 0.1, 8.0, ranges.astype(np.float32))
        assert blind(scan) == (not (np.nan_to_num(ranges) > 0).any())
    frozen = FrozenFrame()
    frame, since = rng.integers(0, 255, (8, 8, 3), dtype=np.uint8), 0.0
    for k in range(300):
        t = k * PERIOD
        if rng.random() < 0.3:  # a new frame (one pixel is enough)
            frame = frame.copy()
            frame[rng.integers(8), rng.integers(8), rng.integers(3)] ^= 1
            since = t
        assert frozen.content_age(Image(t, frame.copy())) == pytest.approx(t - since)
