"""``sim.serve``: the device/twin loop in lockstep and real time, the kinematic stand-in, the CLI."""

import argparse
import math
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from sim.args import add_world_args
from sim.devices.device import Every
from sim.devices.mavlink_rover import MavlinkRover, _Guided
from sim.serve import KinematicTwin, Server
from sim.types import Command

ROOT = Path(__file__).resolve().parents[2]


def test_every_is_drift_free_and_never_bursts():
    e = Every(10.0)
    hits = [k for k in range(1000) if e.due(k * 0.001)]  # 1 s at 1 kHz
    assert hits == list(range(0, 1000, 100))
    e = Every(10.0)
    assert e.due(0.0) and not e.due(0.05) and e.due(0.1)
    assert e.due(1.0) and not e.due(1.01)  # a long stall gives one tick, not ten
    assert not Every(0.0).due(5.0)


def test_kinematic_twin_follows_the_bicycle_model():
    twin = KinematicTwin(period_s=0.01, steering_rate_rad_s=100.0, accel_mps2=100.0)
    for _ in range(300):
        s = twin.step(Command(0.3, 1.0))
    assert s.speed_mps == pytest.approx(1.0) and s.steering_rad == pytest.approx(0.3)
    before = s.pose.yaw
    s = twin.step(Command(0.3, 1.0))
    assert s.pose.yaw - before == pytest.approx(1.0 * math.tan(0.3) / 0.325 * 0.01, rel=1e-6)
    assert s.t == pytest.approx(3.01)


def test_lockstep_moves_the_world_in_simulated_time_and_the_device_on_the_wall_clock():
    """The firmware's timers run on the devices' (wall) clock, the car's dynamics (here the
    braking after the GUIDED timeout) on the twin's simulated clock."""
    dev = MavlinkRover(("127.0.0.1", 0))
    wall = [100.0]
    try:
        server = Server(KinematicTwin(), dev, clock=lambda: wall[0])
        dev.armed, dev.mode = True, 15  # GUIDED
        dev._guided = _Guided(speed=1.0, t=0.0, yaw_rate=0.0)
        speeds = []
        for _ in range(80):  # 4 s of simulated time in 0.8 s of wall time (5x real time)
            wall[0] += 0.01
            speeds.append(server.tick().speed_mps)
        assert server.sim_t == pytest.approx(4.0) and server.device_t == pytest.approx(0.8)
        assert min(speeds[20:]) > 0.99  # the 3 s GUIDED timeout has not passed on the wall clock
        wall[0] += 2.5  # the agent hangs: 3.3 s since the target on the wall clock
        server.idle()
        assert server.tick().speed_mps < 1.0 and server.last_command.steering_rad == 0.0
        assert [t for _, t in dev.texts] == ["target not received last 3secs, stopping"]
        braking = []
        for _ in range(10):  # 0.5 s of simulated time in 0.05 s of wall time
            wall[0] += 0.005
            braking.append(server.tick().speed_mps)
        # ATC_ACCEL_MAX = 1 m/s/s in simulated time: 0.5 s brakes 0.5 m/s, not the wall's 0.05
        assert speeds[-1] - braking[-1] == pytest.approx(0.55, abs=0.01)
    finally:
        dev.close()


def test_realtime_run_keeps_the_control_rate():
    dev = MavlinkRover(("127.0.0.1", 0))
    try:
        ticks = []
        server = Server(KinematicTwin(period_s=0.05), dev,
                        on_tick=lambda now, cmd, state: ticks.append(now))
        stop = threading.Event()
        t0 = time.monotonic()
        server.run(stop, duration_s=0.5)
        assert time.monotonic() - t0 == pytest.approx(0.5, abs=0.1)
        assert 8 <= len(ticks) <= 11  # 20 Hz
        gaps = [b - a for a, b in zip(ticks, ticks[1:], strict=False)]
        assert min(gaps) > 0.02  # a late tick is skipped, never followed by a burst
        assert ticks[-1] - ticks[0] == pytest.approx(0.05 * (len(ticks) - 1), abs=0.03)
    finally:
        dev.close()


def test_cli_needs_realtime_and_reports_bad_params():
    r = subprocess.run([sys.executable, "-m", "sim", "serve", "--twin", "kinematic"],
                       capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert r.returncode == 2 and "--realtime" in r.stderr
    r = subprocess.run([sys.executable, "-m", "sim", "serve", "--realtime", "--twin", "kinematic",
                        "--address", "127.0.0.1:0", "--param", "NOPE=1"],
                       capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert r.returncode == 1 and "unknown twin parameter 'NOPE'" in r.stderr
    assert "Traceback" not in r.stderr


@pytest.mark.parametrize("flags, named", [
    (["--appearance", "dusk"], "--appearance"),
    (["--density", "crowd", "--camera", "128x128"], "--density, --camera"),
    (["--routes", "train", "--route-index", "2", "--seed", "5"], "--routes, --route-index, --seed"),
    (["--pedestrians", "3"], "--pedestrians"),
    (["--link", "127.0.0.1:0"], "--link"),
])
def test_cli_refuses_scene_flags_the_kinematic_twin_would_ignore(flags, named):
    r = subprocess.run([sys.executable, "-m", "sim", "serve", "--realtime", "--twin", "kinematic",
                        "--address", "127.0.0.1:0", "--seconds", "0.1", *flags],
                       capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert r.returncode == 2, r.stderr
    assert named in r.stderr and r.stderr.count("\n") == 1 and "Traceback" not in r.stderr


def test_kinematic_twin_accepts_its_own_flags():
    from sim.serve import add_arguments, kinematic_refusal

    p = argparse.ArgumentParser()
    add_arguments(p)
    add_world_args(p)
    ok = p.parse_args(["--realtime", "--twin", "kinematic", "--max-speed", "2", "--density", "high"])
    assert kinematic_refusal(ok) is None
    assert kinematic_refusal(p.parse_args(["--link", "127.0.0.1:0", "--density", "crowd"])) is None


class _StallingClock:
    """A fake clock for ``Server.run``: ``wait`` advances it instead of sleeping, and the tick
    numbers in ``stalls`` take that many seconds (the CPU was busy elsewhere)."""

    def __init__(self, stalls: dict[int, float]) -> None:
        self.t, self.stalls, self.ticks = 0.0, stalls, 0

    def __call__(self) -> float:
        return self.t

    def on_tick(self, now, cmd, state) -> None:
        self.ticks, self.last_tick = self.ticks + 1, now
        self.t += self.stalls.get(self.ticks, 0.0)

    def is_set(self) -> bool:  # also the stop event: never set, run() ends by duration_s
        return False

    def wait(self, timeout: float) -> bool:
        self.t += max(timeout, 1e-4)
        return False


@pytest.mark.parametrize("stalls", [{}, {5: 0.047}, {3: 0.2, 40: 0.033, 41: 0.031},
                                    {10: 0.013, 20: 0.26, 21: 0.12, 60: 0.09}])
def test_realtime_world_keeps_the_wall_clock_through_stalls(stalls):
    """However the loop is delayed (stalls of 1-26 periods, back to back), the world's time stays
    within one period of the wall clock's and the skipped periods move the car under the
    command it held (bursting is test_realtime_run_keeps_the_control_rate's)."""
    dev = MavlinkRover(("127.0.0.1", 0))
    clock = _StallingClock(stalls)
    try:
        twin = KinematicTwin(period_s=0.01, accel_mps2=0.5)
        server = Server(twin, dev, clock=clock, on_tick=clock.on_tick)
        server.last_command = Command(0.0, 1.0)
        dev.armed, dev.mode = True, 15  # GUIDED: the device drives 1 m/s throughout
        dev._guided = _Guided(speed=1.0, t=0.0, yaw_rate=0.0)
        server.run(clock, duration_s=1.0)
        assert twin.t == pytest.approx(clock.last_tick + 0.01, abs=0.0101)
        assert (server.held_periods > 0) == bool(stalls)
        assert server.frozen_s == 0.0
        # accelerating at 0.5 m/s/s from rest the whole second: the speed says 1 s of world time
        assert server.state.speed_mps == pytest.approx(0.5 * twin.t, abs=1e-6)
    finally:
        dev.close()


def test_a_hang_longer_than_the_hold_limit_freezes_the_world_and_says_so():
    from sim.serve import MAX_HOLD_S

    dev = MavlinkRover(("127.0.0.1", 0))
    clock = _StallingClock({5: 2.0})
    try:
        twin = KinematicTwin(period_s=0.01)
        server = Server(twin, dev, clock=clock, on_tick=clock.on_tick)
        server.run(clock, duration_s=2.5)
        assert server.held_periods == round(MAX_HOLD_S / 0.01)
        assert server.frozen_s == pytest.approx(2.0 - MAX_HOLD_S, abs=0.021)
        assert twin.t == pytest.approx(clock.last_tick + 0.01 - server.frozen_s, abs=0.0101)
    finally:
        dev.close()
