"""The MAVLink backend against the twin's mock ArduPilot Rover over real UDP loopback."""

import contextlib
import json
import math
import socket
import threading
import time

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from firmware_bridge.cli import PROBE_KEYS
from firmware_bridge.errors import (
    ArmRefusedError,
    CommandRefusedError,
    NotReadyError,
    SilentVehicleError,
    UnsupportedVehicleError,
    UrlError,
)
from sim.routes import load_routes
from sim.serve import WorldTwin
from tests.firmware_bridge.bridge_rig import rover_url, run_cli, start_cli, start_serve, wait_for


def _pursuit(pose, line, lookahead=1.0, wheelbase=0.325):
    proj = line.project(np.array([pose.x, pose.y]))
    tx, ty = line.point_at(proj.s + lookahead)
    alpha = math.atan2(ty - pose.y, tx - pose.x) - pose.yaw
    alpha = math.atan2(math.sin(alpha), math.cos(alpha))
    return math.atan(2 * wheelbase * math.sin(alpha) / lookahead), proj.distance


def _gap(state, pose) -> float:
    return math.hypot(state.pose.x - pose.x, state.pose.y - pose.y)


def _nearest(rig, pose):
    """The twin state among the newest 40 nearest to ``pose``."""
    return min((s for _, _, s in list(rig.log)[-40:]), key=lambda s: _gap(s, pose))


def test_route_segment_telemetry_matches_twin_truth(rover, bridge):
    route = load_routes("train")[0]
    twin = WorldTwin(route, seed=0, pedestrians=0)
    rig = rover(twin=twin)
    v = bridge("mavlink", rover_url(rig))
    v.arm()
    assert rig.device.mode_name == "GUIDED" and rig.device.armed
    start = np.array([twin.state.pose.x, twin.state.pose.y])
    assert wait_for(lambda: v.telemetry().pose is not None, 1.0)  # first ATTITUDE + position
    checked, max_dev = 0, 0.0
    end = time.monotonic() + 3.0
    while time.monotonic() < end:
        tel = v.telemetry()
        assert tel.link_ok and tel.pose is not None and tel.t - tel.pose.t < 0.25  # fresh
        steer, dev = _pursuit(tel.pose, route.line)
        max_dev = max(max_dev, dev)
        v.command(steer, 1.0)
        # the telemetry is one of the states the twin produced (float32 on the wire); the twin
        # publishes a state before its log holds it, so the newest may be logged a moment later
        assert wait_for(lambda pose=tel.pose: _gap(_nearest(rig, pose), pose) < 1e-3, 5.0)
        best = _nearest(rig, tel.pose)
        # yaw comes from ATTITUDE, which may be one publish apart from LOCAL_POSITION_NED
        assert abs(math.remainder(best.pose.yaw - tel.pose.yaw, math.tau)) < 0.02
        assert tel.speed_mps == pytest.approx(best.speed_mps, abs=2e-3)
        assert tel.battery_V == pytest.approx(best.battery_V, abs=1e-3)
        checked += 1
        time.sleep(0.05)
    final = rig.truth
    assert checked > 30
    assert np.hypot(final.pose.x - start[0], final.pose.y - start[1]) > 2.0  # it drove
    assert max_dev < 0.5 and final.speed_mps > 0.7  # along the route


GUIDED_PARAMS = {"FS_GCS_ENABLE": 1.0, "FS_GCS_TIMEOUT": 3.0, "FS_TIMEOUT": 1.0, "FS_ACTION": 2.0,
                 "ATC_DECEL_MAX": 4.0}
RC_PARAMS = {"FS_GCS_ENABLE": 1.0, "FS_GCS_TIMEOUT": 3.0, "FS_TIMEOUT": 1.0, "FS_ACTION": 2.0,
             "RC_OVERRIDE_TIME": 0.5}


@pytest.mark.parametrize("style", ["velocity", "attitude", "rc_override", "manual_control"])
def test_command_styles_reach_the_firmware(rover, bridge, style):
    rig = rover(params={"FS_GCS_ENABLE": 0})  # Rover's dead zones: 30 us, sent past
    v = bridge("mavlink", rover_url(rig), mavlink={"command_style": style})
    closed = style in ("velocity", "attitude")
    want = GUIDED_PARAMS if closed else RC_PARAMS
    assert {k: rig.device.params[k] for k in want} == want  # configured at connect
    assert v.link.failsafes == want | ({"guided_target_timeout_s": 3.0} if closed else {})
    with pytest.raises(NotReadyError, match="arm"):
        v.command(0.2, 1.0)
    v.arm()
    assert rig.device.mode_name == ("GUIDED" if closed else "MANUAL")
    end = time.monotonic() + 1.5
    stick = v.link.cfg.throttle_stick(1.0, v.link.limits.speed_max_mps)  # open loop: 8 % / 1.5
    tol = 1e-4 if closed else 5e-3  # integer PWM steps
    while time.monotonic() < end and not (  # the bridge ramps the speed: wait for the end
            rig.output and (abs(rig.output.speed_mps - 1.0) <= tol if closed else
                            abs(rig.device.throttle - stick) < 1e-3)):
        v.command(0.2, 1.0)
        time.sleep(0.02)
    out = rig.output
    assert out.steering_rad == pytest.approx(0.2, abs=tol)
    if closed:  # the firmware's speed loop: the speed asked for
        assert out.speed_mps == pytest.approx(1.0, abs=tol)
    else:  # open loop: the throttle stick the uncalibrated cap allows
        assert stick == pytest.approx(0.08 / 1.5)
        assert rig.device.throttle == pytest.approx(stick, abs=tol)


def test_a_parameter_the_firmware_lacks_refuses_the_drive_by_name(rover, bridge):
    rig = rover()
    del rig.device.params["ATC_DECEL_MAX"]  # an older or trimmed firmware: no PARAM_VALUE
    with pytest.raises(CommandRefusedError, match="no parameter ATC_DECEL_MAX"):
        bridge("mavlink", rover_url(rig))
    v = bridge("mavlink", rover_url(rig), mavlink={"set_firmware_decel": False})
    assert "ATC_DECEL_MAX" not in v.link.failsafes  # asked for nothing it lacks


def test_small_commands_pass_the_firmwares_dead_zone(rover, bridge):
    """A pulse within RCn_DZ of trim is centre to ArduPilot: a 5 % stick sent as a plain
    pulse (20 us) would not move the car. The bridge sends past the dead zone the autopilot
    has, and refuses a profile whose dead zone is not the autopilot's."""
    rig = rover(params={"RC3_DZ": 40})
    wrong = bridge("mavlink", rover_url(rig), mavlink={"command_style": "rc_override"})
    with pytest.raises(ArmRefusedError, match=r"RC3_DZ is 40 us .*rc_throttle.dead_zone "
                                              r"is 30.*set rc_throttle.dead_zone = 40"):
        wrong.arm()
    assert not rig.device.armed
    wrong.close()
    v = bridge("mavlink", rover_url(rig),
               mavlink={"command_style": "rc_override", "rc_throttle": {"dead_zone": 40}})
    v.arm()
    # a 5 % stick, uncalibrated (the limit at 8 %): 20 us past trim
    speed = 0.05 / 0.08 * v.link.limits.speed_max_mps
    stick = v.link.cfg.throttle_stick(speed, v.link.limits.speed_max_mps)
    assert stick == pytest.approx(0.05)
    end = time.monotonic() + 1.5
    while time.monotonic() < end and abs(rig.device.throttle - stick) > 5e-3:
        v.command(-0.03, speed)  # and a steering 7 % of full stick: 28 us, inside RC1_DZ
        time.sleep(0.02)
    assert rig.device.throttle == pytest.approx(stick, abs=5e-3)
    assert rig.output.steering_rad == pytest.approx(-0.03, abs=5e-3)
    # a closed-loop style sends no pulses: the dead zone is not its business
    v2 = bridge("mavlink", rover_url(rover(params={"RC3_DZ": 40})))
    v2.arm()
    assert not any("DZ" in w for w in v2.link.warnings)


def test_a_foreign_gcs_sysid_refuses_the_drive(rover, bridge):
    rig = rover(params={"MAV_GCS_SYSID": 200})
    with pytest.raises(CommandRefusedError, match="MAV_GCS_SYSID is 200 but the bridge is sysid 255"):
        bridge("mavlink", rover_url(rig))


def test_the_overspeed_guard_stops_a_runaway_on_the_twin(rover, bridge):
    """The twin side of tests/sitl's runaway: open-loop throttle with a wrong calibration (the
    car is far faster than the bridge thinks), under a limit the twin's car can exceed."""
    rig = rover()
    v = bridge("mavlink", rover_url(rig), limits={"speed_max_mps": 0.6},
               mavlink={"command_style": "rc_override", "rc_full_throttle_mps": 1.0})
    v.arm()
    end = time.monotonic() + 10.0
    while time.monotonic() < end and not v.telemetry().estop:
        with contextlib.suppress(NotReadyError):
            v.command(0.0, 0.6)  # 60 % throttle: the mock's car heads for 12 m/s
        time.sleep(0.02)
    tel = v.telemetry()
    assert tel.estop and tel.estop_reason.startswith("overspeed: measured"), tel
    assert wait_for(lambda: not rig.device.armed, 1.0)  # forced disarm
    with pytest.raises(NotReadyError, match="e-stop"):
        v.command(0.0, 0.6)


def test_preconditions_are_explained(rover, bridge):
    rig = rover()
    v = bridge("mavlink", rover_url(rig))
    v.arm()
    rig.device.mode = 4  # a pilot (or failsafe) switches to HOLD behind the bridge's back
    assert wait_for(lambda: v.telemetry().mode == "HOLD", 2.0)
    with pytest.raises(NotReadyError, match="arm"):
        v.command(0.0, 0.5)
    assert "needs GUIDED" in v.link.ready()


def test_refused_arm_surfaces_the_prearm_reason(rover, bridge):
    rig = rover(params={"BATT_ARM_VOLT": 9.0})  # the twin's battery reads 8 V
    v = bridge("mavlink", rover_url(rig))
    with pytest.raises(ArmRefusedError, match=r"DENIED.*PreArm: Battery 1 below minimum"):
        v.arm()
    assert not rig.device.armed


def test_silent_vehicle_and_wrong_urls(bridge):
    silent = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    silent.bind(("127.0.0.1", 0))
    try:
        t0 = time.monotonic()
        with pytest.raises(SilentVehicleError, match="no HEARTBEAT"):
            bridge("mavlink", f"udpout:127.0.0.1:{silent.getsockname()[1]}",
                   mavlink={"connect_timeout_s": 0.3})
        assert time.monotonic() - t0 < 1.5
    finally:
        silent.close()
    for url in ("udpout:127.0.0.1", "bogus:thing", "udpout:127.0.0.1:99999",
                "udpout:no-such-host.invalid:14550"):
        with pytest.raises(UrlError):
            bridge("mavlink", url)


def test_not_a_rover_is_refused(bridge):
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.settimeout(0.1)
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    stop = threading.Event()

    def copter():
        while not stop.is_set():
            try:
                _, addr = sock.recvfrom(2048)
            except OSError:
                continue
            hb = mav.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR,
                                      mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 3)
            sock.sendto(hb.pack(mav), addr)

    t = threading.Thread(target=copter, daemon=True)
    t.start()
    try:
        with pytest.raises(UnsupportedVehicleError, match="QUADROTOR"):
            bridge("mavlink", f"udpout:127.0.0.1:{sock.getsockname()[1]}")
    finally:
        stop.set()
        t.join()
        sock.close()


def test_hung_agent_watchdog_stops_within_300ms(rover, bridge):
    rig = rover()
    v = bridge("mavlink", rover_url(rig))
    v.arm()
    for _ in range(25):
        v.command(0.1, 1.0)
        time.sleep(0.02)
    v.command(0.1, 1.0)
    t_last = time.monotonic()  # the agent hangs here
    assert rig.output.speed_mps > 0.9
    dt = rig.stop_time_after(t_last, timeout=1.0)
    assert dt is not None and dt < 0.3, dt
    assert v.telemetry().watchdog_tripped
    assert rig.device.armed  # the watchdog stops, it does not disarm


def test_estop_forces_disarm(rover, bridge):
    rig = rover()
    v = bridge("mavlink", rover_url(rig))
    v.arm()
    v.command(0.0, 1.0)
    assert rig.wait_until(lambda c: c.speed_mps > 0.5, 1.0)
    v.estop()
    assert wait_for(lambda: not rig.device.armed, 0.5)
    with pytest.raises(NotReadyError, match="e-stop"):
        v.command(0.0, 1.0)
    with pytest.raises(ArmRefusedError):
        v.arm()
    v.clear_estop()
    v.arm()
    v.command(0.0, 1.0)
    assert rig.wait_until(lambda c: c.speed_mps > 0.5, 1.0)


def test_no_motion_after_reconnect_without_rearm(rover, bridge):
    rig = rover()
    v = bridge("mavlink", rover_url(rig), mavlink={"heartbeat_timeout_s": 0.4})
    v.arm()
    v.command(0.0, 1.0)
    assert rig.wait_until(lambda c: c.speed_mps > 0.5, 1.0)
    rig.stop()  # the radio link drops: the vehicle goes silent
    assert wait_for(lambda: not v.telemetry().link_ok, 1.5)
    rig.start()
    assert wait_for(lambda: v.telemetry().link_ok, 1.5)
    assert wait_for(lambda: not rig.device.armed, 1.0)  # the bridge disarmed it on return
    coasting = rig.truth.speed_mps  # disarmed, the car coasts down; nothing may push it again
    t_back = time.monotonic()
    for _ in range(10):  # the agent keeps commanding: refused, nothing moves
        with pytest.raises(NotReadyError, match="arm"):
            v.command(0.0, 1.0)
        assert not rig.device.armed and rig.device.throttle == 0.0
        time.sleep(0.02)
    after = [truth.speed_mps for t, _, truth in list(rig.log) if t >= t_back]
    assert after and max(after) <= coasting + 1e-9  # the car's own speed only falls
    v.arm()
    v.command(0.0, 1.0)
    assert rig.wait_until(lambda c: c.speed_mps > 0.5, 1.0)


@pytest.mark.parametrize("style, speed, stop_s", [("velocity", 1.0, 4.0), ("rc_override", 1.5, 6.0)])
def test_sigkill_of_the_commanding_process_stops_the_car(rover, style, speed, stop_s):
    """The mock side of tests/sitl's SIGKILL test, same bounds: GUIDED brakes after its fixed
    3 s target timeout, MANUAL coasts after RC_OVERRIDE_TIME, and the GCS failsafe the bridge
    configured (3 + 1 s) selects HOLD."""
    rig = rover()
    proc = start_cli("drive", "--link", "mavlink", "--url", rover_url(rig), "--style", style,
                     "--speed", str(speed), "--seconds", "30", "--quiet")
    try:
        assert rig.wait_until(lambda c: c.speed_mps > 0.9, 15.0), proc.stderr.read()
        time.sleep(1.0)
        proc.kill()  # SIGKILL: no cleanup runs, only the firmware's own timers can stop it
        t_kill = time.monotonic()
        stopped = rig.wait_until(lambda c: c.speed_mps < 0.2, stop_s + 1.0, after=t_kill)
        assert stopped is not None and stopped - t_kill <= stop_s, stopped
        assert stopped - t_kill > 0.4  # not instant: the firmware's timers did it
        assert wait_for(lambda: rig.device.mode_name == "HOLD", 4.5 - (time.monotonic() - t_kill))
    finally:
        proc.kill()
        proc.wait()


def test_cli_errors_are_one_line(rover, tmp_path):
    bad = run_cli("probe", "--url", "nonsense")
    assert bad.returncode == 1 and bad.stderr.count("\n") == 1 and "UrlError" in bad.stderr
    cfg = tmp_path / "fast.toml"
    cfg.write_text("[mavlink]\nconnect_timeout_s = 0.3\n")
    silent = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    silent.bind(("127.0.0.1", 0))
    try:
        r = run_cli("probe", "--config", str(cfg), "--url",
                    f"udpout:127.0.0.1:{silent.getsockname()[1]}")
    finally:
        silent.close()
    assert r.returncode == 1 and r.stderr.count("\n") == 1 and "SilentVehicleError" in r.stderr
    rig = rover(params={"BATT_ARM_VOLT": 9.0})
    r = run_cli("drive", "--url", rover_url(rig), "--speed", "0.5", "--seconds", "1")
    assert r.returncode == 1 and r.stderr.count("\n") == 1
    assert "ArmRefusedError" in r.stderr and "PreArm: Battery 1" in r.stderr
    kb = run_cli("drive", "--keyboard", "--url", rover_url(rig))  # stdin is not a terminal
    assert kb.returncode == 1 and "interactive terminal" in kb.stderr
    for res in (bad, r, kb):
        assert "Traceback" not in res.stderr + res.stdout
        assert res.stderr.count("\n") == 1


def test_probe_against_sim_serve_reports_rover_mode_arming_speed():
    proc, banner = start_serve("--vehicle", "mavlink", "--address", "127.0.0.1:0", "--realtime",
                               "--pedestrians", "0")
    url = banner.rsplit(" ", 1)[-1]
    drive = None
    try:
        r = run_cli("probe", "--url", url, "--json")
        assert r.returncode == 0, r.stderr
        rep = json.loads(r.stdout)
        assert tuple(rep) == PROBE_KEYS
        link_keys = ("vehicle_type", "mode", "armed", "speed_mps", "battery_V", "link_ok")
        assert {k: rep[k] for k in link_keys} == {
            "vehicle_type": "rover", "mode": "MANUAL", "armed": False,
            "speed_mps": pytest.approx(0.0, abs=0.02), "battery_V": 8.0, "link_ok": True}
        assert rep["gcs_sysid"] == 255 and rep["deadman"] is None and rep["last_trip"] is None
        drive = start_cli("drive", "--url", url, "--speed", "1.0", "--seconds", "20", "--quiet")
        deadline = time.monotonic() + 15
        while time.monotonic() < deadline:
            rep = json.loads(run_cli("probe", "--url", url, "--json").stdout)
            if rep["speed_mps"] > 0.8:
                break
        assert rep["mode"] == "GUIDED" and rep["armed"] is True
        assert rep["speed_mps"] == pytest.approx(1.0, abs=0.2)  # the twin's physics speed
        drive.terminate()  # SIGTERM: the bridge sends neutral, then disarms, on the way out
        assert drive.wait(10) == 143
        rep = json.loads(run_cli("probe", "--url", url, "--json").stdout)
        assert rep["armed"] is False and rep["mode"] in ("GUIDED", "HOLD")
        # the drive configured the GCS failsafe, and the probe reads it back unchanged
        fs = rep["failsafes"]
        assert {k: fs[k] for k in GUIDED_PARAMS} == GUIDED_PARAMS
    finally:
        if drive is not None:
            drive.kill()
            drive.wait(10)
        proc.terminate()
        proc.wait(10)
