"""The bridge against real ArduPilot Rover firmware (SITL 4.7.0-dev): ``make test-sitl``.

Speeds are the firmware's own (VFR_HUD groundspeed from SITL's second port, 20 Hz), on the wall
clock. Limits: 1.5 m/s (the default); 1.5x the limit is 2.25 m/s.
"""

from __future__ import annotations

import contextlib
import json
import signal
import socket
import subprocess
import sys
import threading
import time

import pytest

from firmware_bridge.config import BridgeConfig
from firmware_bridge.connect import open_vehicle
from firmware_bridge.errors import ArmRefusedError, NotReadyError
from tests.sitl.sitl_rig import ROOT, Sitl

pytestmark = pytest.mark.sitl
LIMIT = 1.5
#: SITL's RC1/RC3 MIN/TRIM/MAX (the bridge's config must match the autopilot's)
SITL_RC = "[mavlink.rc_steering]\nmin = 1000\nmax = 2000\n[mavlink.rc_throttle]\nmin = 1000\nmax = 2000\n"
_started: list[subprocess.Popen] = []


@pytest.fixture(autouse=True)
def _kill_leftovers():
    """A failed test must not leave a bridge holding SITL's port for the next one."""
    yield
    while _started:
        p = _started.pop()
        if p.poll() is None:
            p.kill()
            p.wait(10)


def bridge(*args: str) -> subprocess.Popen:
    p = subprocess.Popen([sys.executable, "-m", "firmware_bridge", *args], cwd=ROOT,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         stdin=subprocess.DEVNULL)
    _started.append(p)
    return p


def sitl_config(tmp_path, extra: str = "") -> str:
    path = tmp_path / "bridge.toml"
    path.write_text(extra + SITL_RC)
    return str(path)


def run_bridge(*args: str, timeout: float = 60.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "firmware_bridge", *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=timeout,
                          stdin=subprocess.DEVNULL)


def moving_since(s: Sitl, after: float, timeout: float = 30.0, above: float = 0.1) -> float:
    assert s.listener.wait(lambda x: x.speed is not None and x.speed > above and x.t > after,
                           timeout), f"the rover never exceeded {above} m/s"
    return s.listener.first(lambda x: x.speed is not None and x.speed > above, after)


def longest_above(speeds: list[tuple[float, float]], bound: float) -> float:
    """The longest stretch (s) with the speed above ``bound``."""
    longest, since = 0.0, None
    for t, v in speeds:
        if v > bound:
            since = t if since is None else since
            longest = max(longest, t - since)
        else:
            since = None
    return longest


def test_probe_reads_the_real_rover_without_writing(sitl):
    r = run_bridge("probe", "--url", sitl.url, "--json", "--wait", "2")
    assert r.returncode == 0, r.stderr
    rep = json.loads(r.stdout)
    assert rep["vehicle_type"] == "rover" and rep["link_ok"] and rep["mode"] == "MANUAL"
    assert rep["gcs_sysid"] == 255 and rep["deadman"] is None
    assert set(rep["failsafes"]) >= {"FS_GCS_ENABLE", "FS_GCS_TIMEOUT", "FS_TIMEOUT",
                                     "FS_ACTION", "RC_OVERRIDE_TIME", "SCR_ENABLE"}
    assert all(v is not None for v in rep["failsafes"].values())  # each exists on 4.7


def test_default_style_holds_the_speed_it_is_asked(sitl):
    t0 = time.monotonic()
    p = bridge("drive", "--url", sitl.url, "--speed", "1.0", "--seconds", "20", "--quiet")
    start = moving_since(sitl, t0)
    assert p.wait(60) == 0, p.stderr.read()
    end = sitl.listener.first(lambda x: x.speed is not None and x.speed < 0.9, start + 5)
    held = sitl.listener.speeds(start + 3.0, end - 0.2)
    assert len(held) > 200  # about 15 s at 20 Hz
    worst = max(abs(v - 1.0) for _, v in held)
    assert worst <= 0.3, f"speed strayed {worst:.2f} m/s from 1.0 after the first 3 s"
    assert sitl.listener.wait(lambda x: not x.armed, 5.0)  # the bridge disarms on its way out
    off = sitl.listener.first(lambda x: not x.armed, end)
    armed = sitl.listener.speeds(end, off)
    assert armed and abs(armed[-1][1]) <= 0.1, "disarmed while still moving: it coasts"


@pytest.mark.parametrize("style", ["velocity", "attitude", "rc_override", "manual_control"])
def test_every_style_drives_and_stays_under_the_limit_uncalibrated(sitl, style, tmp_path):
    t0 = time.monotonic()
    p = bridge("drive", "--url", sitl.url, "--style", style, "--speed", str(LIMIT),
               "--seconds", "12", "--quiet", "--config", sitl_config(tmp_path))
    moving_since(sitl, t0)
    assert p.wait(60) == 0, p.stderr.read()
    speeds = sitl.listener.speeds(t0)
    assert max(v for _, v in speeds) > 0.5  # it moved
    assert longest_above(speeds, 1.5 * LIMIT) <= 0.5
    if style in ("rc_override", "manual_control"):
        assert "open-loop throttle and uncalibrated" in p.stderr.read()


@pytest.mark.parametrize("style", ["rc_override", "manual_control"])
def test_the_overspeed_guard_stops_a_runaway(sitl, style, tmp_path):
    # the uncalibrated cap raised by hand: the speed limit maps to 25 % throttle past the dead
    # zone (~4.9 m/s; the 30 % pulse that held 4.9 m/s before the bridge passed RC3_DZ)
    cfg = sitl_config(tmp_path, "[mavlink]\nuncalibrated_throttle_max = 0.25\n")
    t0 = time.monotonic()
    p = bridge("drive", "--url", sitl.url, "--style", style, "--config", cfg,
               "--speed", str(LIMIT), "--seconds", "20", "--quiet")
    assert p.wait(60) == 1
    err = p.stderr.read()
    assert "e-stop latched: overspeed: measured" in err and "OVERSPEED" in err
    assert sitl.listener.wait(lambda x: not x.armed, 3.0)
    time.sleep(1.0)
    speeds = sitl.listener.speeds(t0)
    print(f"{style} runaway: top {max(v for _, v in speeds):.2f} m/s, above 1.5x the limit "
          f"for {longest_above(speeds, 1.5 * LIMIT):.2f} s")
    assert longest_above(speeds, 1.5 * LIMIT) <= 0.5
    rep = json.loads(run_bridge("probe", "--url", sitl.url, "--json").stdout)
    assert rep["last_trip"]["reason"].startswith("overspeed: measured")


@pytest.mark.parametrize("style, speed, stop_s", [("velocity", 1.0, 4.0), ("attitude", 1.0, 4.0),
                                                  ("rc_override", LIMIT, 6.0),
                                                  ("manual_control", LIMIT, 6.0)])
def test_sigkill_mid_drive_stops_the_car(sitl, style, speed, stop_s, tmp_path):
    """GUIDED brakes on its 3 s target timeout; MANUAL only coasts once RC_OVERRIDE_TIME (0.5 s)
    has lapsed (uncalibrated at the limit: ~1.55 m/s). Either way HOLD comes with the GCS
    failsafe the bridge configured, FS_GCS_TIMEOUT 3 + FS_TIMEOUT 1 s (+ one heartbeat)."""
    hold_s = 4.0 + 0.5
    t0 = time.monotonic()
    p = bridge("drive", "--url", sitl.url, "--style", style, "--speed", str(speed),
               "--seconds", "60", "--quiet", "--config", sitl_config(tmp_path))
    start = moving_since(sitl, t0, above=0.5)
    time.sleep(max(0.0, start + 5.0 - time.monotonic()))
    p.send_signal(signal.SIGKILL)
    killed = time.monotonic()
    p.wait(10)
    lst = sitl.listener
    assert lst.wait(lambda x: x.mode == "HOLD" or not x.armed, hold_s + 1.0)
    assert lst.wait(lambda x: x.speed is not None and x.speed < 0.2, stop_s + 2.0)
    stopped = lst.first(lambda x: x.speed is not None and x.speed < 0.2, killed)
    held = lst.first(lambda x: x.mode == "HOLD" or not x.armed, killed)
    assert stopped is not None and stopped - killed <= stop_s, \
        f"{style}: below 0.2 m/s {stopped - killed:.2f} s after SIGKILL"
    assert held - killed <= hold_s, f"{style}: HOLD {held - killed:.2f} s after SIGKILL"
    before = [v for t, v in lst.speeds(killed - 1.0, killed)]
    print(f"{style}: SIGKILL at {max(before):.2f} m/s: < 0.2 m/s at {stopped - killed:.2f} s, "
          f"HOLD at {held - killed:.2f} s")


def test_small_commands_pass_the_real_dead_zone(sitl, tmp_path):
    """Rover reads an override within RCn_DZ (30 us) of trim as centre. A steering of 4 % of
    full stick and a throttle of 3 % (sent plain: 20 and 15 us) reach the servos, as the
    bridge sends them past the dead zone; a profile with another dead zone cannot arm."""
    def config(steering_dead_zone: int) -> BridgeConfig:
        return BridgeConfig.model_validate({"mavlink": {
            "command_style": "rc_override", "rc_full_throttle_mps": 20.0,
            "rc_steering": {"min": 1000, "max": 2000, "dead_zone": steering_dead_zone},
            "rc_throttle": {"min": 1000, "max": 2000}}}).with_url("mavlink", sitl.url)
    with open_vehicle(config=config(0)) as v, pytest.raises(ArmRefusedError,
                                                           match="RC1_DZ is 30"):
        v.arm()
    cfg = config(30)
    steer = -0.04 * cfg.mavlink.rc_full_steering_rad
    with open_vehicle(config=cfg) as v:
        v.arm()
        t0 = time.monotonic()
        while time.monotonic() - t0 < 2.0:
            v.command(steer, 0.6)  # 3 % of the 20 m/s stick
            time.sleep(0.05)
        late = [(s1, s3) for t, s1, s3 in sitl.listener.servos if t > t0 + 1.0]
    assert late, "no SERVO_OUTPUT_RAW from SITL"
    s1, s3 = late[-1]
    # past the dead zone a servo moves by the command's share of its half range (500 us), in
    # Rover's integer units: steering centidegrees of 4500, throttle whole percent (truncated:
    # the bridge sends the middle of the 3 % step; a plain 3 % pulse read 2 %)
    assert abs(s1 - (1500 + 0.04 * 500)) <= 2 and s3 == 1500 + 5 * 3, late[-3:]


def test_estop_disarms_and_latches(sitl):
    v = open_vehicle(config=BridgeConfig().with_url("mavlink", sitl.url))
    with v:
        v.arm()
        t0 = time.monotonic()
        while time.monotonic() - t0 < 6.0:
            v.command(0.0, 1.0)
            time.sleep(0.05)
        assert v.telemetry().speed_mps > 0.7
        v.estop()
        assert sitl.listener.wait(lambda x: not x.armed, 2.0)
        with pytest.raises(NotReadyError, match="e-stop"):
            v.command(0.0, 1.0)
        with pytest.raises(ArmRefusedError, match="e-stop"):
            v.arm()
        assert v.telemetry().estop_reason == "operator"
        v.clear_estop()
        with pytest.raises(NotReadyError, match="arm"):  # still no motion without arm()
            v.command(0.0, 1.0)


class Blackhole:
    """A TCP relay between the bridge and SITL that can stop passing bytes (a radio dropout)
    while keeping both connections open."""

    def __init__(self, target: tuple[str, int]) -> None:
        self.target = target
        self.passing = threading.Event()
        self.passing.set()
        self.srv = socket.create_server(("127.0.0.1", 0))
        self.port = self.srv.getsockname()[1]
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self) -> None:
        a, _ = self.srv.accept()
        b = socket.create_connection(self.target)
        for src, dst in ((a, b), (b, a)):
            threading.Thread(target=self._pump, args=(src, dst), daemon=True).start()

    def _pump(self, src: socket.socket, dst: socket.socket) -> None:
        while True:
            try:
                data = src.recv(4096)
            except OSError:
                return
            if not data:
                return
            if self.passing.is_set():
                dst.sendall(data)


def test_no_motion_after_a_dropped_link_until_armed_again(sitl):
    relay = Blackhole(("127.0.0.1", sitl.port))
    v = open_vehicle(config=BridgeConfig().with_url("mavlink", f"tcp:127.0.0.1:{relay.port}"))
    with v:
        v.arm()
        t0 = time.monotonic()
        while time.monotonic() - t0 < 5.0:
            v.command(0.0, 1.0)
            time.sleep(0.05)
        relay.passing.clear()  # the link drops: the firmware's timers must stop the car
        lost = time.monotonic()
        while time.monotonic() - lost < 6.0:
            with contextlib.suppress(NotReadyError):
                v.command(0.0, 1.0)
            time.sleep(0.05)
        assert not v.telemetry().link_ok
        lst = sitl.listener
        assert lst.wait(lambda x: x.speed is not None and x.speed < 0.2, 3.0)
        relay.passing.set()
        back = time.monotonic()
        while not v.telemetry().link_ok and time.monotonic() - back < 5.0:
            time.sleep(0.05)
        assert v.telemetry().link_ok and v.telemetry().needs_arm
        with pytest.raises(NotReadyError, match="arm"):
            v.command(0.0, 1.0)
        time.sleep(1.0)
        assert max(s for _, s in lst.speeds(back)) < 0.2  # nothing moved it meanwhile
        v.arm()
        t1 = time.monotonic()
        while time.monotonic() - t1 < 6.0:
            v.command(0.0, 1.0)
            time.sleep(0.05)
        assert v.telemetry().speed_mps > 0.7  # driving again, after an explicit arm()


def test_deadman_stops_the_car_within_2s_of_sigkill(sitls):
    s = sitls["scripting"]
    r = run_bridge("install-deadman", "--url", s.url, "--json", timeout=120)
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["running"] is True
    rep = json.loads(run_bridge("probe", "--url", s.url, "--json", "--wait", "2.5").stdout)
    assert rep["deadman"] == "disarmed" and rep["failsafes"]["SCR_ENABLE"] == 1
    t0 = time.monotonic()
    p = bridge("drive", "--url", s.url, "--speed", "1.0", "--seconds", "60", "--quiet")
    start = moving_since(s, t0, above=0.9)
    time.sleep(max(0.0, start + 3.0 - time.monotonic()))
    p.send_signal(signal.SIGKILL)
    killed = time.monotonic()
    p.wait(10)
    assert s.listener.wait(lambda x: not x.armed, 4.0)
    stopped = s.listener.first(lambda x: x.speed is not None and x.speed < 0.2, killed)
    assert stopped is not None and stopped - killed <= 2.0, \
        f"below 0.2 m/s only {stopped - killed:.2f} s after SIGKILL"
    assert any(t.startswith("deadman: companion silent") for _, t in s.listener.texts)
    print(f"deadman: < 0.2 m/s at {stopped - killed:.2f} s after SIGKILL")
