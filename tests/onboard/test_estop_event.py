"""A bridge e-stop reaches the car's recording: the overspeed guard of a real SafeVehicle trips,
and the control loop writes /events/estop with the reason, once per latch."""

from __future__ import annotations

import numpy as np

from firmware_bridge.backend import LinkState
from firmware_bridge.config import BridgeConfig
from firmware_bridge.safety import SafeVehicle
from onboard.loop.agent import Agent, AgentConfig
from onboard.loop.control import ControlLoop, Snapshot, Staleness
from onboard.loop.routers import LocalRouter
from onboard.types import Image, LaserScan

FRAME = np.zeros((96, 96, 3), np.uint8)


class Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


class RunawayLink:
    """A Link whose car runs at 3 m/s whatever it is told (open-loop throttle gone wrong)."""

    url = "fake:runaway"

    def __init__(self, clock) -> None:
        self.clock, self.armed, self.warnings = clock, False, []

    def connect(self) -> None: ...
    def close(self) -> None: ...
    def send(self, sp) -> None: ...

    def arm(self) -> None:
        self.armed = True

    def disarm(self, *, force=False, wait=True) -> None:
        self.armed = False

    def ready(self):
        return None if self.armed else "disarmed"

    def state(self) -> LinkState:
        return LinkState("fake", True, 0.0, self.armed, "FAKE", speed_mps=3.0,
                         speed_t=self.clock())


class Ports:
    def read(self, now):
        scan = LaserScan(now, -np.pi, 2 * np.pi / 360, 0.1, 8.0, np.full(360, 5.0, np.float32))
        return Snapshot(Image(now, FRAME), scan, 1.0, now, np.array([2.0, 0.0], np.float32))


class Recorder:
    def __init__(self) -> None:
        self.events: list[tuple[str, float, dict]] = []

    def scalars(self, topic, t, data) -> None:
        if topic.startswith("/events/"):
            self.events.append((topic, t, data))

    def __getattr__(self, name):  # image, scan, pose: not what this test reads
        return lambda *a, **k: None


def test_an_overspeed_trip_is_recorded_once_with_its_reason(exported_bundle):
    from onboard.bundle import load_bundle

    clock = Clock()
    vehicle = SafeVehicle(RunawayLink(clock), BridgeConfig(), clock=clock)
    vehicle._connected = vehicle._link_was_ok = True  # ticked by the test, no sender thread
    vehicle.arm()
    agent = Agent(load_bundle(exported_bundle), LocalRouter(), None, None, AgentConfig())
    rec = Recorder()
    loop = ControlLoop(agent, Ports(), vehicle, Staleness(), recorder=rec, clock=clock)
    for k in range(60):  # 3 s at 20 Hz; the bridge's sender ticks between the loop's ticks
        clock.t += 0.05
        loop.tick(k, clock.t)
        vehicle._tick(clock.t, 0.05)
    estops = [e for e in rec.events if e[0] == "/events/estop"]
    assert len(estops) == 1, rec.events
    assert estops[0][2]["reason"].startswith("overspeed: measured 3.00 m/s")
    assert loop.counts["refused"] > 10  # every tick after the trip is refused, recorded once
