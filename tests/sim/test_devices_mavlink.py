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
from sim.serve import KinematicTwin  # noqa: E402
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

    def text(self, timeout: float = 1.0) -> str | None:
        """The next STATUSTEXT's text, its chunks joined (ArduPilot splits past 50 bytes)."""
        first = self.recv("STATUSTEXT", timeout)
        if first is None:
            return None
        text, last = first.text, first
        while last.id != 0 and len(last.text) == 50:
            last = self.recv("STATUSTEXT", timeout)
            assert last is not None and last.id == first.id, "a chunk is missing"
            text += last.text
        return text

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


def dz_norm(pwm: float, trim: int = 1500, lo: int = 1100, hi: int = 1900, dz: int = 30,
            high_in: int = 100) -> float:
    """RC_Channel::pwm_to_angle_dz_trim, written out independently of the device: the dead
    zone around trim, the pulse clamped to MIN..MAX, in whole 1/high_in truncated toward 0
    (Rover: throttle in percent, 100; steering in centidegrees, 4500)."""
    r = min(max(int(pwm), lo), hi)
    if r > trim + dz:
        return (high_in * (r - trim - dz) // (hi - trim - dz)) / high_in
    if r < trim - dz:
        return -(high_in * (trim - dz - r) // (trim - dz - lo)) / high_in
    return 0.0


def pwm_for(throttle: float, trim: float = 1500, hi: float = 1900, dz: float = 30) -> int:
    """The pulse for a throttle in whole percent: the middle of its step (Rover truncates)."""
    step = round(throttle * 100)
    return round(trim + dz + min((step + 0.5) / 100, 1.0) * (hi - trim - dz))


def test_rc_override_only_from_gcs_and_expires(dev, gcs):
    d = dev()
    g, other = gcs(d), gcs(d, sysid=42)
    assert g.command(0.0, m.MAV_CMD_COMPONENT_ARM_DISARM, 1) == m.MAV_RESULT_ACCEPTED
    other.c.mav.rc_channels_override_send(1, 1, 1900, 65535, 2000, 65535, 0, 0, 0, 0)
    d.poll(0.1)
    assert d.counters.foreign_sysid == 1 and d.output(0.1) == NEUTRAL and d.throttle == 0.0
    # full right stick = ArduPilot steering +1 = our -steering_max; throttle 1700 past RC3_DZ
    g.c.mav.rc_channels_override_send(1, 1, 1900, 65535, 1700, 65535, 65535, 65535, 65535, 65535)
    d.poll(1.0)
    assert d.output(1.0).steering_rad == pytest.approx(-0.45)
    assert d.throttle == pytest.approx(dz_norm(1700))  # 170 / 370 of the upper half
    g.c.mav.rc_channels_override_send(1, 1, 65535, 65535, 1300, 65535, 65535, 65535, 65535,
                                      65535)  # 65535: steering unchanged
    d.poll(2.0)
    assert d.output(2.0).steering_rad == pytest.approx(-0.45)
    assert d.throttle == pytest.approx(dz_norm(1300))
    assert d.output(3.99).steering_rad == pytest.approx(-0.45)  # RC_OVERRIDE_TIME = 3 s
    assert d.output(4.01).steering_rad == 0.0  # the steering override (t=1.0) lapsed
    d.output(4.99)
    assert d.throttle == pytest.approx(dz_norm(1300))
    d.output(5.01)
    assert d.throttle == 0.0  # the throttle override (t=2.0) lapsed too
    g.c.mav.rc_channels_override_send(1, 1, 1100, 0, 1900, 0, 0, 0, 0, 0)
    d.poll(6.0)
    d.output(6.0)
    assert d.throttle == pytest.approx(1.0)
    g.c.mav.rc_channels_override_send(1, 1, 0, 0, 0, 0, 0, 0, 0, 0)  # 0: back to the radio
    d.poll(6.1)
    assert d.output(6.1) == NEUTRAL and d.throttle == 0.0


def test_rc_dead_zone_around_trim(dev, gcs):
    d = dev(RC3_TRIM=1520)
    g = gcs(d)
    g.command(0.0, m.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    for pwm in (1490, 1520, 1550, 1551, 1553, 1554, 1560, 1489, 1480, 1800, 1900, 1100, 2100):
        g.c.mav.rc_channels_override_send(1, 1, 65535, 65535, pwm, 65535, 65535, 65535, 65535,
                                          65535)
        d.poll(0.1)
        d.output(0.1)
        want = max(-1.0, min(1.0, dz_norm(pwm, trim=1520)))
        assert d.throttle == pytest.approx(want), pwm
    assert dz_norm(1554, trim=1520) == 0.01 and dz_norm(1553, trim=1520) == 0.0


def test_manual_control_maps_the_rc_range(dev, gcs):
    d = dev()
    g = gcs(d)
    g.command(0.0, m.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    g.c.mav.manual_control_send(1, 0, 1000, -500, 0, 0)  # y steering, z throttle
    d.poll(0.1)
    out = d.output(0.1)  # y=1000 -> RC max (right); z=-500 -> 1300 us
    assert out.steering_rad == pytest.approx(-0.45) and d.throttle == pytest.approx(dz_norm(1300))
    g.c.mav.manual_control_send(1, 0, 32767, 32767, 0, 0)  # INT16_MAX releases the axes
    d.poll(0.2)
    assert d.output(0.2) == NEUTRAL and d.throttle == 0.0


# -- the car behind the firmware: driven through a kinematic twin on one clock ----------------

#: actuators far faster than the firmware's dynamics, so the twin shows the device's own
FAST_CAR = dict(max_speed_mps=30.0, max_reverse_mps=30.0, accel_mps2=1e4, decel_mps2=1e4,
                steering_rate_rad_s=1e4)


def drive(d: MavlinkRover, twin: KinematicTwin, t0: float, t1: float, *each) -> list:
    """The serve loop (poll, output, step, publish) from t0 to t1, the device's clock and the
    twin's advancing together;
    each ``each(t)`` runs before each tick (the ground station's sends).
    -> [(t, command, state)]"""
    out = []
    t, start = t0, twin.t
    while t < t1 - 1e-9:
        for send in each:
            send(t)
        d.poll(t)
        cmd = d.output(t)
        state = twin.step(cmd)
        t = t0 + twin.t - start
        d.publish(t, state)
        out.append((t, cmd, state))
    return out


def speed_at(log: list, t: float) -> float:
    return min(log, key=lambda row: abs(row[0] - t))[2].speed_mps


def every(period: float, send):
    """A sender that fires at most once per ``period`` of the loop's clock."""
    last = [-1e9]

    def each(t):
        if t - last[0] >= period - 1e-9:
            last[0] = t
            send(t)
    return each


def heartbeats(g: Gcs):
    return every(1.0, lambda t: g.c.mav.heartbeat_send(m.MAV_TYPE_GCS, m.MAV_AUTOPILOT_INVALID,
                                                       0, 0, 0))


def test_manual_is_open_loop_throttle_with_a_lag_and_coasting_fitted_to_sitl(dev, gcs):
    """RoverConfig's fit against what Rover SITL 4.7 measured (RoverConfig's comment): throttle
    outputs of 25 % and 57 % settle at 4.99 and 11.37 m/s; coasting from 11.0 m/s is at 2.45 m/s
    after 3.0 s and 0.24 m/s after 7.8 s."""
    d = dev()
    g = gcs(d)
    twin = KinematicTwin(**FAST_CAR)
    g.command(0.0, m.MAV_CMD_COMPONENT_ARM_DISARM, 1)

    def stick(pwm):
        return every(1.0, lambda t: (g.c.mav.rc_channels_override_send(
            1, 1, 1500, 65535, pwm, 65535, 65535, 65535, 65535, 65535)))

    quarter = drive(d, twin, 0.0, 15.0, stick(pwm_for(0.25)))
    assert d.throttle == pytest.approx(0.25, abs=0.003) and d.mode_name == "MANUAL"
    assert quarter[-1][2].speed_mps == pytest.approx(4.99, rel=0.02)
    assert speed_at(quarter, 2.0) == pytest.approx(0.632 * 5.0, rel=0.05)  # tau 2 s
    fast = drive(d, twin, 15.0, 35.0, stick(pwm_for(0.57)))
    assert d.throttle == pytest.approx(0.57, abs=0.003)
    assert fast[-1][2].speed_mps == pytest.approx(11.37, rel=0.02)
    v0 = fast[-1][2].speed_mps
    coast = drive(d, twin, 35.0, 45.0, stick(1500))  # neutral: no braking, the car rolls on
    assert d.throttle == 0.0 and all(c.speed_mps > 0 for _, c, _ in coast[:-1])
    assert speed_at(coast, 38.0) == pytest.approx(2.45 * v0 / 11.0, rel=0.08)
    assert speed_at(coast, 42.8) == pytest.approx(0.24 * v0 / 11.0, rel=0.15)


@pytest.mark.parametrize("mode", [1, 3])  # ACRO, STEERING
def test_acro_and_steering_close_the_speed_loop_on_the_stick(dev, gcs, mode):
    """SITL (CRUISE_SPEED 2, CRUISE_THROTTLE 50): RC3 1650 (stick 0.255) held 1.00 m/s in both."""
    d = dev()
    g = gcs(d)
    twin = KinematicTwin(**FAST_CAR)
    assert g.command(0.0, m.MAV_CMD_DO_SET_MODE, 1, mode) == m.MAV_RESULT_ACCEPTED
    g.command(0.0, m.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    stick = every(1.0, lambda t: g.c.mav.rc_channels_override_send(
        1, 1, 1500, 65535, 1650, 65535, 65535, 65535, 65535, 65535))
    log = drive(d, twin, 0.0, 1.0, stick)
    assert log[-1][1].speed_mps == pytest.approx(dz_norm(1650) * 2.0 / 0.5)  # 1.02 m/s at once
    assert d.throttle == pytest.approx(log[-1][1].speed_mps / d.cfg.full_throttle_mps)
    d.set_param("SPEED_MAX", 3.0)  # when set, full stick is SPEED_MAX
    assert drive(d, twin, 1.0, 1.1, stick)[-1][1].speed_mps == pytest.approx(dz_norm(1650) * 3)
    d.set_param("CRUISE_THROTTLE", 2.0)  # below 5 %: full stick is CRUISE_SPEED
    assert drive(d, twin, 1.1, 1.2, stick)[-1][1].speed_mps == pytest.approx(dz_norm(1650) * 2)


def test_hold_and_disarm_coast_like_neutral_throttle(dev, gcs):
    d = dev()
    g = gcs(d)
    twin = KinematicTwin(**FAST_CAR)
    g.command(0.0, m.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    full = every(1.0, lambda t: g.c.mav.rc_channels_override_send(
        1, 1, 1500, 65535, pwm_for(0.05), 65535, 65535, 65535, 65535, 65535))
    drive(d, twin, 0.0, 15.0, full)
    assert twin.state.speed_mps == pytest.approx(20.0 * d.throttle, rel=0.01)
    assert twin.state.speed_mps == pytest.approx(1.0, rel=0.05)
    assert g.command(15.0, m.MAV_CMD_DO_SET_MODE, 1, 4) == m.MAV_RESULT_ACCEPTED  # HOLD
    hold = drive(d, twin, 15.0, 21.0, full)  # the sticks are ignored in HOLD
    # SITL, HOLD from 1 m/s: below 0.2 m/s at ~3.0 s, 0.05 at 5.5 s (tau 2 s here: 3.2, 6.0)
    assert hold[-1][1].steering_rad == 0.0 and d.throttle == 0.0
    v0 = hold[0][2].speed_mps
    assert speed_at(hold, 16.0) == pytest.approx(v0 * math.exp(-0.5), rel=0.05)
    assert 2.8 < next(t for t, _, s in hold if s.speed_mps < 0.2) - 15.0 < 3.5
    assert speed_at(hold, 20.5) == pytest.approx(0.065, abs=0.02)
    assert g.command(21.0, m.MAV_CMD_DO_SET_MODE, 1, 0) == m.MAV_RESULT_ACCEPTED
    drive(d, twin, 21.0, 30.0, full)
    v0 = twin.state.speed_mps
    assert v0 == pytest.approx(20.0 * d.throttle, rel=0.02)
    g.command(30.0, m.MAV_CMD_COMPONENT_ARM_DISARM, 0)
    disarmed = drive(d, twin, 30.0, 31.0, full)
    assert speed_at(disarmed, 31.0) == pytest.approx(v0 * math.exp(-0.5), rel=0.05)


def body_velocity(g: Gcs, vx: float, yaw_rate: float | None = 0.0, vy: float = 0.0,
                  frame: int = m.MAV_FRAME_BODY_NED, mask: int | None = None, yaw: float = 0.0):
    """SET_POSITION_TARGET_LOCAL_NED velocity, with a yaw rate (mask 1479) or without (3527)."""
    if mask is None:
        mask = 1479 if yaw_rate is not None else 3527
    g.c.mav.set_position_target_local_ned_send(0, 1, 1, frame, mask, 0, 0, 0, vx, vy, 0, 0, 0,
                                               0, yaw, yaw_rate or 0.0)


def guided(dev, gcs, **params):
    d = dev(**params)
    g = gcs(d)
    assert g.command(0.0, m.MAV_CMD_DO_SET_MODE, 1, 15) == m.MAV_RESULT_ACCEPTED
    assert g.command(0.0, m.MAV_CMD_COMPONENT_ARM_DISARM, 1) == m.MAV_RESULT_ACCEPTED
    return d, g


def test_position_target_velocity_and_turn_rate_is_the_speed_loops_target(dev, gcs):
    d = dev()
    g = gcs(d)
    body_velocity(g, 1.0)
    d.poll(0.0)
    assert d.counters.wrong_mode == 1  # ignored outside GUIDED
    d, g = guided(dev, gcs)
    yaw_rate_ned = -(1.0 * math.tan(0.2) / 0.325)  # left turn at 1 m/s with a 0.2 rad wheel
    body_velocity(g, 1.0, yaw_rate_ned)
    d.poll(0.1)
    out = d.output(0.1)
    assert out.speed_mps == pytest.approx(1.0) and out.steering_rad == pytest.approx(0.2)
    assert d.throttle == pytest.approx(1.0 / d.cfg.full_throttle_mps)
    body_velocity(g, 8.0, 0.0)  # clamped to WP_SPEED (2)
    d.poll(0.2)
    assert d.output(0.2).speed_mps == pytest.approx(2.0)
    body_velocity(g, -1.0, yaw_rate_ned)  # with a yaw rate, vx < 0 reverses
    d.poll(0.3)
    out = d.output(0.3)
    assert out.speed_mps == pytest.approx(-1.0) and out.steering_rad == pytest.approx(-0.2)
    body_velocity(g, 0.6, 0.0, vy=0.8)  # the vector's length is the speed
    d.poll(0.4)
    assert d.output(0.4).speed_mps == pytest.approx(1.0)


def test_position_target_velocity_alone_is_heading_and_speed(dev, gcs):
    d, g = guided(dev, gcs)
    d.publish(0.0, STATE)  # heading 60 degrees NED (ENU yaw 30 degrees)
    body_velocity(g, 0.0, None, vy=1.5, frame=m.MAV_FRAME_LOCAL_NED)  # go east at 1.5
    d.poll(0.1)
    out = d.output(0.1)  # east is ENU 0: 30 degrees to the right of us
    assert out.speed_mps == pytest.approx(1.5)
    assert out.steering_rad == pytest.approx(max(-0.45, 2.0 * math.radians(-30)))
    assert d._guided.yaw == pytest.approx(0.0, abs=1e-9)
    body_velocity(g, 1.0, None, vy=1.0)  # body frame: 45 degrees right of our heading
    d.poll(0.2)
    d.output(0.2)
    assert d._guided.yaw == pytest.approx(math.radians(30 - 45))
    body_velocity(g, -1.0, None)  # velocity alone never reverses: it turns around
    d.poll(0.3)
    out = d.output(0.3)
    assert out.speed_mps == pytest.approx(1.0)
    assert abs(math.remainder(d._guided.yaw - math.radians(30 + 180), math.tau)) < 1e-9


def test_position_targets_rover_has_no_branch_for_are_ignored(dev, gcs):
    d, g = guided(dev, gcs)
    body_velocity(g, 1.0, 0.0)
    d.poll(0.0)
    unsupported = d.counters.unsupported
    body_velocity(g, 1.5, 0.0, mask=1479 & ~0x1C0)  # acceleration not ignored
    d.poll(0.1)
    assert d.output(0.1).speed_mps == pytest.approx(1.0)  # the previous target stands
    text = "Ignoring SET_POSITION_TARGET_LOCAL_NED; set ACC_IGNORE in mask"
    assert d.texts[-1][1] == text
    first, second = g.recv("STATUSTEXT"), g.recv("STATUSTEXT")  # 2 chunks of one message
    assert first.text + second.text == text and first.id == second.id != 0
    assert (first.chunk_seq, second.chunk_seq) == (0, 1)
    body_velocity(g, 1.5, 0.0, mask=0b110111111000)  # a position target: needs navigation
    body_velocity(g, 1.5, 0.0, frame=m.MAV_FRAME_GLOBAL_INT)
    body_velocity(g, 1.5, 0.0, mask=0b000111000111)  # yaw and yaw rate together
    d.poll(0.2)
    assert d.counters.unsupported == unsupported + 4
    assert d.output(0.2).speed_mps == pytest.approx(1.0)


def test_guided_target_expires_after_the_fixed_3_s_and_the_car_brakes(dev, gcs):
    d, g = guided(dev, gcs)
    twin = KinematicTwin(**FAST_CAR)
    with pytest.raises(KeyError, match="GUID_TIMEOUT"):
        d.set_param("GUID_TIMEOUT", 1.0)  # Copter's: Rover has none
    sending = every(0.1, lambda t: body_velocity(g, 1.0, 0.0))
    alive = heartbeats(g)  # targets alone do not keep the GCS failsafe away
    drive(d, twin, 0.0, 5.0, sending, alive)  # the last target at 4.9 s
    assert twin.state.speed_mps == pytest.approx(1.0)
    held = drive(d, twin, 5.0, 7.9, alive)
    assert all(c.speed_mps == pytest.approx(1.0) for _, c, _ in held)
    assert not any("target not received" in t for _, t in d.texts)
    braking = drive(d, twin, 7.9, 10.0, alive)
    said = [(t, x) for t, x in d.texts if "target not received" in x]
    assert said == [(pytest.approx(7.95, abs=0.051), "target not received last 3secs, stopping")]
    assert g.text() == "target not received last 3secs, stopping"
    # SITL: below 0.2 m/s ~1.2 s after the timeout (~4.1 s after the last target)
    stopped = next(t for t, _, s in braking if s.speed_mps < 0.2)
    assert 0.7 < stopped - 7.95 < 1.3
    assert speed_at(braking, 8.45) == pytest.approx(0.5, abs=0.06)  # ATC_ACCEL_MAX 1 m/s/s
    assert braking[-1][2].speed_mps == 0.0


def test_entering_guided_at_speed_brakes_at_the_decel_limit(dev, gcs):
    d = dev(ATC_DECEL_MAX=2.0)
    g = gcs(d)
    twin = KinematicTwin(**FAST_CAR)
    g.command(0.0, m.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    drive(d, twin, 0.0, 12.0, every(1.0, lambda t: g.c.mav.rc_channels_override_send(
        1, 1, 1500, 65535, pwm_for(0.1), 65535, 65535, 65535, 65535, 65535)))
    assert twin.state.speed_mps == pytest.approx(2.0, rel=0.01)
    assert g.command(12.0, m.MAV_CMD_DO_SET_MODE, 1, 15) == m.MAV_RESULT_ACCEPTED
    log = drive(d, twin, 12.0, 14.0)
    assert speed_at(log, 12.5) == pytest.approx(1.0, abs=0.11)  # ATC_DECEL_MAX, not ACCEL
    assert log[-1][2].speed_mps == 0.0


def test_guided_attitude_target_and_its_fixed_timeout(dev, gcs):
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
    assert d.output(4.01) == NEUTRAL  # 3 s after the target: stop (at standstill here)
    assert g.text() == "target not received last 3secs, stopping"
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
    d.output(6.4)  # FS_GCS_TIMEOUT 5 + FS_TIMEOUT 1.5 after the override
    assert d.mode_name == "MANUAL" and d.throttle == 1.0
    assert d.output(6.6) == NEUTRAL and d.mode_name == "HOLD" and d.throttle == 0.0
    assert any(t == "GCS Failsafe" for _, t in d.texts)
    assert g.text().startswith("GCS Failsafe")
    g.heartbeat(7.0)
    assert d.texts[-1][1] == "GCS Failsafe Cleared" and d.mode_name == "HOLD"
    g.command(7.1, m.MAV_CMD_DO_SET_MODE, 1, 0)
    d.output(7.2)
    assert d.throttle == 0.0  # the failsafe cleared the overrides


def test_rc_overrides_count_as_the_gcs_seen_but_only_from_its_sysid(dev, gcs):
    """Rover's failsafe watches the GCS's heartbeats *and* its RC overrides (sysid_mygcs_seen);
    a ground station of another sysid keeps nothing alive."""
    d = dev(RC_OVERRIDE_TIME=-1)
    g, other = gcs(d), gcs(d, sysid=42)  # both sent a heartbeat at 0
    g.command(0.0, m.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    for k in range(1, 21):  # 10 s of overrides at 2 Hz and other's heartbeats, no GCS heartbeat
        g.c.mav.rc_channels_override_send(1, 1, 1500, 65535, 1600, 65535, 65535, 65535, 65535,
                                          65535)
        other.heartbeat(0.5 * k)
        d.output(0.5 * k)
    assert d.mode_name == "MANUAL" and d.texts == []
    for k in range(21, 40):  # overrides stop at 10 s: HOLD after 10 + 5 + 1.5 s
        other.c.mav.rc_channels_override_send(1, 1, 1500, 65535, 1600, 65535, 65535, 65535,
                                              65535, 65535)
        other.heartbeat(0.5 * k)
        d.output(0.5 * k)
        assert d.mode_name == ("MANUAL" if 0.5 * k <= 16.5 else "HOLD"), 0.5 * k
    assert d.counters.foreign_sysid == 19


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
    assert g.text() == "4 < 9 V)"  # over 50 bytes: a second chunk
    assert g.command(0.2, m.MAV_CMD_COMPONENT_ARM_DISARM, 1, 21196) == m.MAV_RESULT_ACCEPTED
    assert d.armed  # forced
    assert g.command(0.3, m.MAV_CMD_COMPONENT_ARM_DISARM, 0) == m.MAV_RESULT_ACCEPTED
    assert g.command(0.4, m.MAV_CMD_DO_SET_MODE, 1, 10) == m.MAV_RESULT_FAILED  # AUTO
    assert "not simulated" in g.text()
    from dataclasses import replace

    d.cfg = replace(d.cfg, has_position=False)
    assert g.command(0.5, m.MAV_CMD_DO_SET_MODE, 1, 15) == m.MAV_RESULT_FAILED
    assert "requires position" in g.text()
    d.mode = 15  # in GUIDED when the position estimate is lost
    d.set_param("BATT_ARM_VOLT", 0)
    assert g.command(0.6, m.MAV_CMD_COMPONENT_ARM_DISARM, 1) == m.MAV_RESULT_DENIED
    assert g.text() == "PreArm: GUIDED requires position"


def test_parameters_are_rovers_and_unknown_names_get_no_answer(dev, gcs):
    d = dev()
    g = gcs(d)
    g.c.mav.param_request_read_send(1, 1, b"WP_SPEED", -1)
    d.poll(0.1)
    pv = g.recv("PARAM_VALUE")
    assert pv.param_id == "WP_SPEED" and pv.param_value == pytest.approx(2.0)
    g.c.mav.param_set_send(1, 1, b"FS_GCS_TIMEOUT", 2.0, m.MAV_PARAM_TYPE_REAL32)
    d.poll(0.2)
    pv = g.recv("PARAM_VALUE")  # the echo
    assert pv.param_id == "FS_GCS_TIMEOUT" and pv.param_value == pytest.approx(2.0)
    assert d.params["FS_GCS_TIMEOUT"] == 2.0
    g.c.mav.param_request_read_send(1, 1, b"MAV_GCS_SYSID", -1)
    d.poll(0.3)
    assert g.recv("PARAM_VALUE").param_value == 255.0
    # Copter's GUID_TIMEOUT and 4.6's SYSID_MYGCS / SYSID_THISMAV do not exist on Rover 4.7
    for name in (b"GUID_TIMEOUT", b"SYSID_MYGCS", b"SYSID_THISMAV", b"NO_SUCH_PARAM"):
        g.c.mav.param_set_send(1, 1, name, 1.0, m.MAV_PARAM_TYPE_REAL32)
        g.c.mav.param_request_read_send(1, 1, name, -1)
    d.poll(0.4)
    assert g.recv("PARAM_VALUE", timeout=0.3) is None
    assert "GUID_TIMEOUT" not in d.params and "SYSID_MYGCS" not in d.params
    g.c.mav.param_request_list_send(1, 1)
    d.poll(0.5)
    names = set()
    while (pv := g.recv("PARAM_VALUE", timeout=0.2)) is not None:
        names.add(pv.param_id)
        assert pv.param_count == len(d.params)
    assert names == set(d.params)
    for name in ("NO_SUCH_PARAM", "GUID_TIMEOUT", "SYSID_MYGCS"):
        with pytest.raises(KeyError, match="unknown twin parameter"):
            d.set_param(name, 1)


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


def test_the_heartbeat_rate_can_be_set_like_on_sitl(dev, gcs):
    d = dev()
    g = gcs(d)
    assert g.recv("HEARTBEAT") is not None  # the answer to our first packet

    def count(t0):
        for k in range(100):  # 1 s at 100 Hz
            d.publish(t0 + 0.01 * k, STATE)
        n = 0
        while g.recv("HEARTBEAT", timeout=0.2) is not None:
            n += 1
        return n

    assert count(0.0) == 1  # 1 Hz by default
    assert g.command(1.0, m.MAV_CMD_SET_MESSAGE_INTERVAL, m.MAVLINK_MSG_ID_HEARTBEAT,
                     100000) == m.MAV_RESULT_ACCEPTED
    assert count(1.0) == 10
    g.command(2.0, m.MAV_CMD_SET_MESSAGE_INTERVAL, m.MAVLINK_MSG_ID_HEARTBEAT, 0)
    assert count(2.0) == 1  # 0: back to the default


def test_commands_for_another_system_are_ignored(dev, gcs):
    d = dev()
    g = gcs(d)
    g.c.mav.command_long_send(7, 1, m.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
    d.poll(0.1)
    assert not d.armed and d.counters.not_for_us == 1
    assert g.command(0.2, m.MAV_CMD_NAV_TAKEOFF) == m.MAV_RESULT_UNSUPPORTED
