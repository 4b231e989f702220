"""The mock ArduPilot Rover, driven in simulated time by a stock pymavlink ground station.

The device's clock is passed in (``poll/output/publish(now)``), so seconds-long ArduPilot timeouts
are checked without sleeping; the bytes still travel over real UDP loopback.
"""

import math
import os
import random
import socket
import time

import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

from sim.devices.mavlink_rover import MavlinkRover  # noqa: E402
from sim.types import NEUTRAL, Pose2D, VehicleState  # noqa: E402

m = mavutil.mavlink
STATE = VehicleState(0.0, Pose2D(0.0, 3.0, 4.0, math.radians(30)), 1.25, 0.1, 7.4)


class Gcs:
    """A stock pymavlink ground station pointed at the device."""

    def __init__(self, dev: MavlinkRover, sysid: int = 255):
        host, port = dev.address
        self.dev = dev
        self.c = mavutil.mavlink_connection(f"udpout:{host}:{port}", source_system=sysid,
                                            source_component=190, dialect="ardupilotmega")
        self.c.target_system, self.c.target_component = 1, 1
        self.inbox: list = []

    def heartbeat(self, now: float):
        self.c.mav.heartbeat_send(m.MAV_TYPE_GCS, m.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        self.dev.poll(now)

    def recv(self, kind: str | list[str], timeout: float = 1.0):
        """The oldest message of ``kind``; other messages stay queued (recv_match drops them)."""
        kinds = [kind] if isinstance(kind, str) else kind
        end = time.monotonic() + timeout
        while True:
            for i, msg in enumerate(self.inbox):
                if msg.get_type() in kinds:
                    del self.inbox[i]
                    return msg
            left = end - time.monotonic()
            if left <= 0:
                return None
            msg = self.c.recv_match(blocking=True, timeout=min(left, 0.05))
            if msg is not None and msg.get_type() != "BAD_DATA":
                self.inbox.append(msg)

    def command(self, now: float, cmd: int, *p: float) -> int:
        p = list(p) + [0.0] * (7 - len(p))
        self.c.mav.command_long_send(1, 1, cmd, 0, *p)
        self.dev.poll(now)
        ack = self.recv("COMMAND_ACK")
        assert ack is not None and ack.command == cmd
        return ack.result

    def close(self):
        self.c.close()


@pytest.fixture
def dev():
    made = []

    def make(**params):
        d = MavlinkRover(("127.0.0.1", 0), params=params or None)
        made.append(d)
        return d

    yield make
    for d in made:
        d.close()


@pytest.fixture
def gcs():
    made = []

    def make(d, sysid=255):
        g = Gcs(d, sysid)
        g.heartbeat(0.0)
        made.append(g)
        return g

    yield make
    for g in made:
        g.close()


def test_mavutil_recognises_a_rover_its_mode_and_arming(dev, gcs):
    d = dev()
    g = gcs(d)
    hb = g.recv("HEARTBEAT")  # answered at once, not up to 1 s later
    assert hb.type == m.MAV_TYPE_GROUND_ROVER and hb.autopilot == m.MAV_AUTOPILOT_ARDUPILOTMEGA
    assert g.c.flightmode == "MANUAL" and not g.c.motors_armed()
    assert g.c.mode_mapping()["GUIDED"] == 15
    g.c.set_mode("HOLD")
    d.poll(0.1)
    assert g.recv("COMMAND_ACK").result == m.MAV_RESULT_ACCEPTED
    g.c.arducopter_arm()
    d.poll(0.2)
    assert g.recv("COMMAND_ACK").result == m.MAV_RESULT_ACCEPTED
    d.publish(1.0, STATE)  # the 1 Hz heartbeat
    assert g.recv("HEARTBEAT") is not None
    assert g.c.flightmode == "HOLD" and g.c.motors_armed()


def test_garbage_bytes_are_ignored_and_counted(dev, gcs):
    d = dev()
    g = gcs(d)
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        good = g.c.mav.heartbeat_encode(m.MAV_TYPE_GCS, m.MAV_AUTOPILOT_INVALID, 0, 0, 0).pack(
            g.c.mav)
        bad_crc = bytearray(good)
        bad_crc[-1] ^= 0xFF
        junk_bytes = random.Random(7).randbytes(200)  # fixed: random junk can hold a packet
        for junk in (junk_bytes, b"\xfd\x09\x00\x00", bytes(bad_crc), b"\x00" * 64):
            raw.sendto(junk, d.address)
        d.poll(0.5)
        assert d.counters.bad_packets >= 4 and d.counters.bad_bytes > 60
        assert len(d._peers) == 1  # junk alone does not make a ground station
        raw.sendto(b"\xfe\x01" + good, d.address)  # junk glued in front of a valid packet
        d.poll(0.6)
        assert g.command(0.7, m.MAV_CMD_DO_SET_MODE, 1, 15) == m.MAV_RESULT_ACCEPTED
        assert d.mode_name == "GUIDED"
    finally:
        raw.close()


def test_rc_override_only_from_mygcs_and_expires(dev, gcs):
    d = dev()
    g, other = gcs(d), gcs(d, sysid=42)
    assert g.command(0.0, m.MAV_CMD_COMPONENT_ARM_DISARM, 1) == m.MAV_RESULT_ACCEPTED
    other.c.mav.rc_channels_override_send(1, 1, 1900, 65535, 2000, 65535, 0, 0, 0, 0)
    d.poll(0.1)
    assert d.counters.foreign_sysid == 1 and d.output(0.1) == NEUTRAL
    # full right stick = ArduPilot steering +1 = our -steering_max; throttle 1700 = half
    g.c.mav.rc_channels_override_send(1, 1, 1900, 65535, 1700, 65535, 65535, 65535, 65535, 65535)
    d.poll(1.0)
    out = d.output(1.0)
    assert out.steering_rad == pytest.approx(-0.45) and out.speed_mps == pytest.approx(0.75)
    g.c.mav.rc_channels_override_send(1, 1, 65535, 65535, 1300, 65535, 65535, 65535, 65535,
                                      65535)  # 65535: steering unchanged
    d.poll(2.0)
    assert d.output(2.0).steering_rad == pytest.approx(-0.45)
    assert d.output(2.0).speed_mps == pytest.approx(-0.75)
    assert d.output(3.99).steering_rad == pytest.approx(-0.45)  # RC_OVERRIDE_TIME = 3 s
    assert d.output(4.01).steering_rad == 0.0  # steering override (t=1.0) expired
    assert d.output(4.99).speed_mps == pytest.approx(-0.75)
    assert d.output(5.01) == NEUTRAL
    g.c.mav.rc_channels_override_send(1, 1, 1100, 0, 1900, 0, 0, 0, 0, 0)
    d.poll(6.0)
    assert d.output(6.0).speed_mps == pytest.approx(1.5)
    g.c.mav.rc_channels_override_send(1, 1, 0, 0, 0, 0, 0, 0, 0, 0)  # 0: back to the radio
    d.poll(6.1)
    assert d.output(6.1) == NEUTRAL


def test_manual_control_maps_the_rc_range(dev, gcs):
    d = dev()
    g = gcs(d)
    g.command(0.0, m.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    g.c.mav.manual_control_send(1, 0, 1000, -500, 0, 0)  # y steering, z throttle
    d.poll(0.1)
    out = d.output(0.1)  # y=1000 -> RC max (right); z=-500 -> 1300 us -> -0.5
    assert out.steering_rad == pytest.approx(-0.45) and out.speed_mps == pytest.approx(-0.75)
    g.c.mav.manual_control_send(1, 0, 32767, 32767, 0, 0)  # INT16_MAX releases the axes
    d.poll(0.2)
    assert d.output(0.2) == NEUTRAL


def test_guided_attitude_target_and_guid_timeout(dev, gcs):
    d = dev()
    g = gcs(d)
    yaw_rate_ned = -(1.0 * math.tan(0.2) / 0.325)  # left turn at 1 m/s with a 0.2 rad wheel
    g.c.mav.set_attitude_target_send(0, 1, 1, 0b10000011, [1, 0, 0, 0], 0, 0, yaw_rate_ned, 0.5)
    d.poll(0.0)
    assert d.counters.wrong_mode == 1  # ignored outside GUIDED
    assert g.command(0.0, m.MAV_CMD_DO_SET_MODE, 1, 15) == m.MAV_RESULT_ACCEPTED
    assert g.command(0.0, m.MAV_CMD_COMPONENT_ARM_DISARM, 1) == m.MAV_RESULT_ACCEPTED
    g.c.mav.set_attitude_target_send(0, 1, 1, 0b10000011, [1, 0, 0, 0], 0, 0, yaw_rate_ned, 0.5)
    d.poll(1.0)
    out = d.output(1.0)  # thrust 0.5 x WP_SPEED 2 = 1 m/s
    assert out.speed_mps == pytest.approx(1.0) and out.steering_rad == pytest.approx(0.2)
    assert d.output(4.0).speed_mps == pytest.approx(1.0)
    assert d.output(4.11) == NEUTRAL  # GUID_TIMEOUT = 3 s
    txt = g.recv("STATUSTEXT")
    assert txt.text.startswith("target not received last 3.0 secs, stopping")
    d.set_param("GUID_TIMEOUT", 0.5)
    g.c.mav.set_attitude_target_send(0, 1, 1, 0b11000011, [1, 0, 0, 0], 0, 0, 0, 1.0)
    d.poll(5.0)  # THROTTLE_IGNORE set: Rover needs the throttle, target rejected
    assert d.output(5.0) == NEUTRAL


def test_gcs_failsafe_moves_to_hold(dev, gcs):
    d = dev()
    g = gcs(d)
    g.command(0.0, m.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    g.c.mav.rc_channels_override_send(1, 1, 1500, 65535, 1900, 65535, 65535, 65535, 65535, 65535)
    d.poll(0.0)
    d.set_param("RC_OVERRIDE_TIME", -1)  # overrides never expire: only the failsafe stops it
    assert d.output(6.4).speed_mps == pytest.approx(1.5)  # FS_GCS_TIMEOUT 5 + FS_TIMEOUT 1.5
    assert d.mode_name == "MANUAL"
    assert d.output(6.6) == NEUTRAL and d.mode_name == "HOLD"
    assert any(t == "GCS Failsafe" for _, t in d.texts)
    assert g.recv("STATUSTEXT").text.startswith("GCS Failsafe")
    g.heartbeat(7.0)
    assert d.texts[-1][1] == "GCS Failsafe Cleared" and d.mode_name == "HOLD"
    assert d.output(7.0) == NEUTRAL  # overrides were cleared, and HOLD holds


def test_gcs_failsafe_needs_a_gcs_seen_and_enabled(dev):
    d = dev()
    d.armed = True
    d.output(100.0)
    assert d.mode_name == "MANUAL"  # never heard a GCS: never fires
    d2 = dev(FS_GCS_ENABLE=0)
    g = Gcs(d2)
    try:
        g.heartbeat(0.0)
        d2.output(100.0)
        assert d2.mode_name == "MANUAL"
    finally:
        g.close()


def test_arming_rules(dev, gcs):
    d = dev(BATT_ARM_VOLT=9.0)
    g = gcs(d)
    d.publish(0.0, STATE)  # battery 7.4 V
    assert g.command(0.1, m.MAV_CMD_COMPONENT_ARM_DISARM, 1) == m.MAV_RESULT_DENIED
    reason = g.recv("STATUSTEXT")
    assert reason.text.startswith("PreArm: Battery 1 below minimum arming voltage")
    assert reason.severity == m.MAV_SEVERITY_CRITICAL and not d.armed
    assert g.command(0.2, m.MAV_CMD_COMPONENT_ARM_DISARM, 1, 21196) == m.MAV_RESULT_ACCEPTED
    assert d.armed  # forced
    assert g.command(0.3, m.MAV_CMD_COMPONENT_ARM_DISARM, 0) == m.MAV_RESULT_ACCEPTED
    assert g.command(0.4, m.MAV_CMD_DO_SET_MODE, 1, 10) == m.MAV_RESULT_FAILED  # AUTO
    assert "not simulated" in g.recv("STATUSTEXT").text
    from dataclasses import replace

    d.cfg = replace(d.cfg, has_position=False)
    assert g.command(0.5, m.MAV_CMD_DO_SET_MODE, 1, 15) == m.MAV_RESULT_FAILED
    assert "requires position" in g.recv("STATUSTEXT").text
    d.mode = 15  # in GUIDED when the position estimate is lost
    d.set_param("BATT_ARM_VOLT", 0)
    assert g.command(0.6, m.MAV_CMD_COMPONENT_ARM_DISARM, 1) == m.MAV_RESULT_DENIED
    assert g.recv("STATUSTEXT").text == "PreArm: GUIDED requires position"


def test_parameters(dev, gcs):
    d = dev()
    g = gcs(d)
    g.c.mav.param_request_read_send(1, 1, b"WP_SPEED", -1)
    d.poll(0.1)
    pv = g.recv("PARAM_VALUE")
    assert pv.param_id == "WP_SPEED" and pv.param_value == pytest.approx(2.0)
    g.c.mav.param_set_send(1, 1, b"GUID_TIMEOUT", 1.0, m.MAV_PARAM_TYPE_REAL32)
    d.poll(0.2)
    assert g.recv("PARAM_VALUE").param_value == pytest.approx(1.0)
    assert d.params["GUID_TIMEOUT"] == 1.0
    g.c.mav.param_set_send(1, 1, b"NO_SUCH_PARAM", 1.0, m.MAV_PARAM_TYPE_REAL32)
    g.c.mav.param_request_list_send(1, 1)
    d.poll(0.3)
    names = set()
    while (pv := g.recv("PARAM_VALUE", timeout=0.2)) is not None:
        names.add(pv.param_id)
        assert pv.param_count == len(d.params)
    assert names == set(d.params)
    with pytest.raises(KeyError, match="unknown twin parameter"):
        d.set_param("NO_SUCH_PARAM", 1)


def test_message_intervals_and_telemetry_content(dev, gcs):
    d = dev()
    g = gcs(d)
    assert g.command(0.0, m.MAV_CMD_SET_MESSAGE_INTERVAL, m.MAVLINK_MSG_ID_VFR_HUD,
                     100000) == m.MAV_RESULT_ACCEPTED
    assert g.command(0.0, m.MAV_CMD_SET_MESSAGE_INTERVAL, m.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
                     500000) == m.MAV_RESULT_ACCEPTED
    assert g.command(0.0, m.MAV_CMD_SET_MESSAGE_INTERVAL, 9999, 1000) == m.MAV_RESULT_FAILED
    for k in range(100):  # 1 s of simulated time at 100 Hz
        d.publish(0.01 * k, STATE)
    counts = {"VFR_HUD": 0, "LOCAL_POSITION_NED": 0}
    last = {}
    while (msg := g.recv(list(counts), timeout=0.2)) is not None:
        counts[msg.get_type()] += 1
        last[msg.get_type()] = msg
    assert counts == {"VFR_HUD": 10, "LOCAL_POSITION_NED": 2}
    hud, lpn = last["VFR_HUD"], last["LOCAL_POSITION_NED"]
    assert hud.groundspeed == pytest.approx(1.25) and hud.heading == 60  # NED: 90 - 30 deg
    assert (lpn.x, lpn.y) == pytest.approx((4.0, 3.0))  # north = y, east = x
    assert math.atan2(lpn.vy, lpn.vx) == pytest.approx(math.radians(60), abs=1e-5)
    for mid, kind in ((m.MAVLINK_MSG_ID_SYS_STATUS, "SYS_STATUS"),
                      (m.MAVLINK_MSG_ID_BATTERY_STATUS, "BATTERY_STATUS"),
                      (m.MAVLINK_MSG_ID_ATTITUDE, "ATTITUDE")):
        assert g.command(1.1, m.MAV_CMD_REQUEST_MESSAGE, mid) == m.MAV_RESULT_ACCEPTED
        msg = g.recv(kind)
        if kind == "SYS_STATUS":
            assert msg.voltage_battery == 7400
        elif kind == "BATTERY_STATUS":
            assert msg.voltages[0] == 7400 and msg.voltages[1] == 65535
        else:
            assert msg.yaw == pytest.approx(math.radians(60), abs=1e-5)


def test_commands_for_another_system_are_ignored(dev, gcs):
    d = dev()
    g = gcs(d)
    g.c.mav.command_long_send(7, 1, m.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
    d.poll(0.1)
    assert not d.armed and d.counters.not_for_us == 1
    assert g.command(0.2, m.MAV_CMD_NAV_TAKEOFF) == m.MAV_RESULT_UNSUPPORTED
