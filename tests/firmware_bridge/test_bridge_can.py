"""The CAN backend against the twin's mock VESC: virtual CAN in-process, udp_multicast across
processes (the SIGKILL test and ``python -m sim serve --vehicle vesc``)."""

import json
import math
import time
import uuid

import can
import pytest

from firmware_bridge import vesc_codec as codec
from firmware_bridge.cli import PROBE_KEYS
from firmware_bridge.errors import NotReadyError, SilentVehicleError, UrlError
from sim.devices.vesc import MockVesc
from sim.routes import load_routes
from sim.serve import WorldTwin
from tests.firmware_bridge.bridge_rig import (
    Rig,
    mcast_url,
    run_cli,
    start_cli,
    start_serve,
    wait_for,
)


@pytest.fixture
def vesc():
    rigs = []

    def make(url=None, **kw):
        url = url or f"can:virtual:{uuid.uuid4().hex}"
        rig = Rig(MockVesc(url), **kw).start()
        rig.url = url
        rigs.append(rig)
        return rig

    yield make
    for r in rigs:
        r.close()


def test_route_segment_telemetry_matches_twin_truth(vesc, bridge):
    route = load_routes("train")[0]
    twin = WorldTwin(route, seed=0, pedestrians=0)
    rig = vesc(twin=twin)
    v = bridge("can", rig.url)
    v.arm()
    assert wait_for(lambda: v.telemetry().battery_V is not None, 0.5)  # STATUS_5 at 10 Hz
    checked = 0
    end = time.monotonic() + 2.5
    while time.monotonic() < end:
        truth = rig.truth  # the agent's own localisation stands in for the pose a VESC lacks
        proj = route.line.project([truth.pose.x, truth.pose.y])
        tx, ty = route.line.point_at(proj.s + 1.0)
        alpha = math.atan2(ty - truth.pose.y, tx - truth.pose.x) - truth.pose.yaw
        v.command(math.atan(2 * 0.325 * math.sin(alpha)), 1.0)
        tel = v.telemetry()
        assert tel.link_ok and tel.pose is None and tel.t - tel.speed_t < 0.25  # fresh enough
        # one of the twin's states, to the ERPM's resolution (the twin publishes a state before
        # its log holds it: the newest may be logged a moment later)
        assert wait_for(lambda speed=tel.speed_mps: min(abs(s.speed_mps - speed)
                                                        for _, _, s in list(rig.log)[-10:])
                        < 1e-3, 5.0)
        assert tel.battery_V == pytest.approx(8.0)
        checked += 1
        time.sleep(0.05)
    assert checked > 25
    assert rig.truth.speed_mps > 0.8 and rig.truth.pose.x > 1.5


@pytest.mark.parametrize("mode", ["rpm", "duty", "current"])
def test_motor_modes_and_servo(vesc, bridge, mode):
    rig = vesc()
    v = bridge("can", rig.url, vesc={"motor_mode": mode})
    with pytest.raises(NotReadyError, match="arm"):
        v.command(0.2, 1.0)
    v.arm()
    target = 0.95 if mode == "current" else 0.999
    end = time.monotonic() + 2.0
    while time.monotonic() < end and not (rig.output and rig.output.speed_mps > target):
        v.command(0.2, 1.0)
        time.sleep(0.02)
    out = rig.output
    assert out.steering_rad == pytest.approx(0.2, abs=2e-3)  # servo position in 1/1000 steps
    assert out.speed_mps == pytest.approx(1.0, abs=0.05 if mode == "current" else 1e-3)
    assert rig.device.counters.malformed == 0 and rig.device.counters.servo > 0


def test_hung_agent_watchdog_stops_and_recentres_within_300ms(vesc, bridge):
    rig = vesc()
    v = bridge("can", rig.url)
    v.arm()
    for _ in range(25):
        v.command(0.3, 1.0)
        time.sleep(0.02)
    v.command(0.3, 1.0)
    t_last = time.monotonic()
    assert rig.output.speed_mps > 0.9 and rig.output.steering_rad > 0.29
    dt = rig.stop_time_after(t_last, timeout=1.0)
    assert dt is not None and dt < 0.3, dt
    # the VESC would keep the servo where it was: the bridge re-centred it with the neutral
    assert wait_for(lambda: abs(rig.output.steering_rad) < 1e-9, 0.1)
    assert rig.device.servo == pytest.approx(0.5)


def test_estop_and_reconnect_need_explicit_rearm(vesc, bridge):
    rig = vesc()
    v = bridge("can", rig.url, vesc={"status_timeout_s": 0.4})
    v.arm()
    v.command(0.0, 1.0)
    assert rig.wait_until(lambda c: c.speed_mps > 0.5, 1.0)
    v.estop()
    assert rig.wait_until(lambda c: c.speed_mps == 0.0, 0.2)
    with pytest.raises(NotReadyError, match="e-stop"):
        v.command(0.0, 1.0)
    v.clear_estop()
    v.arm()
    v.command(0.0, 1.0)
    assert rig.wait_until(lambda c: c.speed_mps > 0.5, 1.0)
    rig.stop()  # the VESC goes silent (bus unplugged)
    assert wait_for(lambda: not v.telemetry().link_ok, 3.0)  # generous: a loaded CI machine
    rig.start()
    assert wait_for(lambda: v.telemetry().link_ok, 3.0)
    t_back = time.monotonic()
    for _ in range(10):
        with pytest.raises(NotReadyError, match="arm"):
            v.command(0.0, 1.0)
        time.sleep(0.02)
    assert rig.wait_until(lambda c: c.speed_mps != 0.0, 0.05, after=t_back) is None
    v.arm()
    v.command(0.0, 1.0)
    assert rig.wait_until(lambda c: c.speed_mps > 0.5, 1.0)


def test_silent_vesc_and_wrong_urls(bridge):
    t0 = time.monotonic()
    with pytest.raises(SilentVehicleError, match="no STATUS frames from VESC id 0"):
        bridge("can", f"can:virtual:{uuid.uuid4().hex}", vesc={"connect_timeout_s": 0.2})
    assert time.monotonic() - t0 < 1.0
    for url in ("can:nosuch:x", "can:virtual", "virtual", "can:socketcan:nosuch0"):
        with pytest.raises(UrlError):
            bridge("can", url)


def test_bridge_ignores_and_counts_foreign_and_malformed_status(vesc, bridge):
    rig = vesc()
    v = bridge("can", rig.url)
    other = can.Bus(interface="virtual", channel=rig.url.rsplit(":", 1)[1])
    try:
        foreign = codec.encode_status1(7, 99999, 50.0, 0.9)  # another VESC on the bus
        for arb, data, ext in [(foreign.arbitration_id, foreign.data, True),
                               (0x0900, b"\x00\x01", True),  # our STATUS id, 2 bytes
                               (0x1B00, b"\x00", True),  # our STATUS_5 id, 1 byte
                               (0x123, b"\x01\x02", False)]:  # a standard-id frame
            other.send(can.Message(arbitration_id=arb, data=data, is_extended_id=ext))
        assert wait_for(lambda: v.link.counters["foreign"] >= 1
                        and v.link.counters["malformed"] >= 2, 1.0)
        assert wait_for(lambda: v.telemetry().battery_V is not None, 0.5)  # STATUS_5 at 10 Hz
        tel = v.telemetry()
        assert tel.link_ok and tel.speed_mps == 0.0 and tel.battery_V == pytest.approx(8.0)
    finally:
        other.shutdown()


def test_sigkill_of_the_commanding_process_stops_the_car_within_1_2s(vesc):
    rig = vesc(url=mcast_url())  # across processes: udp_multicast on loopback
    proc = start_cli("drive", "--link", "can", "--url", rig.url, "--speed", "1.0",
                     "--seconds", "30", "--quiet")
    try:
        assert rig.wait_until(lambda c: c.speed_mps > 0.9, 15.0), proc.stderr.read1()
        proc.kill()
        t_kill = time.monotonic()
        dt = rig.stop_time_after(t_kill, timeout=3.0)
        assert dt is not None and dt < 1.2, dt
        assert dt > 0.5  # not instant: the VESC's own app timeout (1000 ms) fired
        assert rig.device.counters.timeouts >= 1
    finally:
        proc.kill()
        proc.wait()


def test_probe_against_sim_serve_vesc():
    url = mcast_url()
    proc, banner = start_serve("--vehicle", "vesc", "--address", url[len("can:"):], "--realtime",
                               "--twin", "kinematic")
    try:
        assert banner.endswith(url)
        r = run_cli("probe", "--link", "can", "--url", url, "--json")
        assert r.returncode == 0, r.stderr
        rep = json.loads(r.stdout)
        assert tuple(rep) == PROBE_KEYS
        assert rep == {"vehicle_type": "vesc", "mode": "rpm", "armed": False, "speed_mps": 0.0,
                       "battery_V": 8.0, "link_ok": True, "failsafes": None, "gcs_sysid": None,
                       "deadman": None, "overspeed_guard": rep["overspeed_guard"],
                       "last_trip": None}
        assert rep["overspeed_guard"]["margin_mps"] == 0.5
    finally:
        proc.terminate()
        proc.wait(10)
