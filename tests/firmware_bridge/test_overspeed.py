"""The overspeed guard: property tests over sequences of speed readings (``OverspeedMonitor``
is pure: times are passed in), then the trip through ``SafeVehicle`` (latched e-stop, neutral,
forced disarm, the reason in telemetry and in the trip log that ``probe`` reads)."""

from __future__ import annotations

import numpy as np
import pytest

from firmware_bridge.backend import LinkState
from firmware_bridge.config import BridgeConfig, Limits, OverspeedGuard
from firmware_bridge.errors import NotReadyError
from firmware_bridge.safety import OverspeedMonitor, SafeVehicle, last_trip
from firmware_bridge.vehicle import NEUTRAL

GUARD = OverspeedGuard()  # margin 0.5 m/s, 0.2 s, window 3 s
LIMITS = Limits(speed_max_mps=1.5)
DT = 0.02  # the sender's 50 Hz


def run(commands, speeds, guard=GUARD, limits=LIMITS, speed_age=0.0):
    """Feed per-tick (command, measured) pairs; returns the tick index of the trip or None."""
    m = OverspeedMonitor(guard, limits)
    for k, (c, v) in enumerate(zip(commands, speeds, strict=True)):
        t = k * DT
        if m.update(t, c, v, t - speed_age) is not None:
            return k
    return None


def follower(commands, tau, noise, rng):
    """A speed loop that lags its command (first order, time constant ``tau``) with noise."""
    v, out = 0.0, []
    for c in commands:
        v += (c - v) * min(1.0, DT / tau)
        out.append(v + rng.uniform(-noise, noise))
    return np.array(out)


def random_commands(rng, n):
    """Piecewise-constant commands within the limit, including hard stops to zero."""
    levels = rng.choice([0.0, 0.3, 0.8, 1.0, 1.5], size=n // 50 + 1)
    return np.repeat(levels, 50)[:n]


@pytest.mark.parametrize("seed", range(20))
def test_a_car_that_follows_its_commands_never_trips(seed):
    rng = np.random.default_rng(seed)
    cmds = random_commands(rng, 1500)
    speeds = follower(cmds, tau=rng.uniform(0.1, 1.0), noise=0.2, rng=rng)
    assert run(cmds, speeds) is None


@pytest.mark.parametrize("seed", range(10))
def test_braking_or_coasting_from_a_recent_command_is_not_a_runaway(seed):
    rng = np.random.default_rng(100 + seed)
    v0 = rng.uniform(0.5, 1.5)
    n = 400
    cmds = np.r_[np.full(100, v0), np.zeros(n - 100)]  # a hard stop at tick 100
    tau = rng.uniform(0.5, 1.9)  # from GUIDED braking to MANUAL coasting (SITL: ~1.9 s)
    speeds = np.r_[np.full(100, v0 + 0.3), (v0 + 0.3) * np.exp(-DT * np.arange(n - 100) / tau)]
    assert run(cmds, speeds) is None


@pytest.mark.parametrize("seed", range(20))
def test_a_runaway_trips_within_the_guard_time(seed):
    rng = np.random.default_rng(200 + seed)
    n, start = 400, int(rng.integers(20, 200))
    cmd = rng.uniform(0.3, 1.5)
    cmds = np.full(n, cmd)
    bound = min(LIMITS.speed_max_mps, cmd) + GUARD.margin_mps
    speeds = np.full(n, cmd)
    speeds[start:] = bound + rng.uniform(0.01, 3.0)  # open-loop throttle ran past everything
    k = run(cmds, speeds)
    assert k is not None
    assert (k - start) * DT == pytest.approx(GUARD.time_s, abs=DT + 1e-9)


@pytest.mark.parametrize("seed", range(10))
def test_spikes_shorter_than_the_guard_time_do_not_trip(seed):
    rng = np.random.default_rng(300 + seed)
    n = 1000
    cmds = np.full(n, 1.0)
    speeds = np.full(n, 1.0)
    width = int(GUARD.time_s / DT) - 1
    for s in rng.choice(np.arange(0, n - width, width + 1), size=10, replace=False):
        speeds[s:s + width] = 5.0  # a GPS glitch
    assert run(cmds, speeds) is None


def test_over_the_limit_trips_even_when_the_commands_were_higher():
    # the limiter never sends more than the limit, but a caller could; the limit still binds
    cmds = np.full(100, 3.0)
    speeds = np.full(100, LIMITS.speed_max_mps + GUARD.margin_mps + 0.1)
    assert run(cmds, speeds) is not None


def test_stale_or_missing_readings_are_not_judged():
    cmds = np.full(100, 0.5)
    fast = np.full(100, 5.0)
    assert run(cmds, fast, speed_age=GUARD.stale_s + 0.01) is None
    assert run(cmds, [None] * 100) is None
    assert run(cmds, fast, guard=OverspeedGuard(enabled=False)) is None
    assert run(cmds, fast) is not None  # the same readings, fresh, trip


def test_reverse_uses_the_magnitude():
    limits = Limits(speed_max_mps=1.5, speed_min_mps=-1.0)
    assert run(np.full(100, -0.5), np.full(100, -0.6), limits=limits) is None
    assert run(np.full(100, -0.5), np.full(100, -1.2), limits=limits) is not None


class SpeedLink:
    """An in-memory Link whose measured speed the test sets."""

    url = "fake:"

    def __init__(self, clock):
        self.clock = clock
        self.warnings: list[str] = []
        self.armed = False
        self.speed = 0.0
        self.sent = []
        self.events: list[str] = []

    def connect(self): ...

    def arm(self):
        self.armed = True

    def disarm(self, *, force=False, wait=True):
        self.armed = False
        self.events.append("disarm-force" if force else "disarm")

    def send(self, sp):
        self.sent.append(sp)

    def ready(self):
        return None if self.armed else "not armed"

    def state(self):
        now = self.clock()
        return LinkState("fake", True, 0.0, self.armed, "FAKE", speed_mps=self.speed,
                         speed_t=now)

    def close(self): ...


class Clock:
    def __init__(self):
        self.t = 1000.0

    def __call__(self):
        return self.t


def test_a_trip_latches_the_estop_disarms_and_is_reported(caplog):
    clock = Clock()
    link = SpeedLink(clock)
    v = SafeVehicle(link, BridgeConfig(), clock=clock)
    v._connected = v._link_was_ok = True  # no sender thread: the test ticks it itself
    v.arm()
    for _ in range(200):  # 4 s of a car at 2.5 m/s while asked for 1.0
        clock.t += DT
        v.command(0.0, 1.0)
        link.speed = 2.5
        v._tick(clock.t, DT)
        if v.telemetry().estop:
            break
    tel = v.telemetry()
    assert tel.estop and tel.estop_reason.startswith("overspeed: measured 2.50 m/s")
    assert link.events == ["disarm-force"] and link.sent[-1] == NEUTRAL
    assert "OVERSPEED" in caplog.text
    trip = last_trip()
    assert trip["reason"] == tel.estop_reason and trip["url"] == "fake:"
    with pytest.raises(NotReadyError, match="e-stop"):
        v.command(0.0, 1.0)


@pytest.mark.parametrize("seed", range(10))
def test_a_car_still_rolling_when_armed_may_slow_down(seed):
    """Armed while it coasts (its last driver was killed, or it was pushed): the speed at arming
    bounds it like a command, so coasting down over the window is not a runaway."""
    rng = np.random.default_rng(400 + seed)
    v0 = rng.uniform(0.9, 1.5)
    n = int(GUARD.window_s / DT)
    speeds = v0 * np.exp(-DT * np.arange(n) / rng.uniform(0.5, 2.0))
    m = OverspeedMonitor(GUARD, LIMITS)
    m.reset(0.0, v0, 0.0)  # armed at t = 0 with a fresh reading of v0
    assert all(m.update(k * DT, 0.0, v, k * DT) is None for k, v in enumerate(speeds))
    m = OverspeedMonitor(GUARD, LIMITS)  # without the speed at arming it would trip
    assert any(m.update(k * DT, 0.0, v, k * DT) for k, v in enumerate(speeds))


def test_arming_a_rolling_car_does_not_trip_the_guard():
    clock = Clock()
    link = SpeedLink(clock)
    link.speed = 1.0  # coasting when the new bridge arms
    v = SafeVehicle(link, BridgeConfig(), clock=clock)
    v._connected = v._link_was_ok = True
    v.arm()
    for _ in range(100):  # 2 s of coasting down while the agent asks for nothing
        clock.t += DT
        link.speed *= 0.98
        v._tick(clock.t, DT)
    assert not v.telemetry().estop
