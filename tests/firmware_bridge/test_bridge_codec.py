"""VESC CAN codec against the firmware documentation's vectors, and the shipped DBC against it."""

import struct

import cantools
import pytest

from firmware_bridge import vesc_codec as c


def test_doc_example_51A_to_id_23():
    # vedderb/bldc documentation/comm_can.md: SET_CURRENT 51 A to VESC 23 -> 0x0117, 00 00 C7 38
    f = c.set_current(23, 51.0)
    assert f.arbitration_id == 0x0117
    assert f.data == bytes([0x00, 0x00, 0xC7, 0x38])


@pytest.mark.parametrize("frame, arb_id, data", [
    # derived from the doc's table: id = cmd << 8 | vesc_id, big-endian int32 of value x scale
    (c.set_duty(23, 0.5), 0x0017, "0000c350"),  # 0.5 x 100000 = 50000
    (c.set_duty(1, -1.0), 0x0001, "fffe7960"),  # -100000
    (c.set_current_brake(23, 10.0), 0x0217, "00002710"),  # 10000
    (c.set_rpm(5, 4614), 0x0305, "00001206"),  # ERPM, scale 1 (comm_can_set_rpm)
    (c.set_rpm(5, -4614), 0x0305, "ffffedfa"),
    (c.encode_simple(c.CanPacket.SET_POS, 2, 90.0), 0x0402, "055d4a80"),  # 90e6
    # COMM_SET_SERVO_POS (12) in PROCESS_SHORT_BUFFER (8): [sender, 2, 12, int16 pos x 1000]
    (c.set_servo(23, 0.5, sender_id=254), 0x0817, "fe020c01f4"),
])
def test_derived_vectors(frame, arb_id, data):
    assert frame.arbitration_id == arb_id
    assert frame.data.hex() == data


def test_enum_values_from_datatypes_h():
    assert c.Comm.SET_SERVO_POS == 12
    assert c.CanPacket.PROCESS_SHORT_BUFFER == 8
    assert c.CanPacket.STATUS == 9 and c.CanPacket.STATUS_4 == 16 and c.CanPacket.STATUS_5 == 27


def test_commands_round_trip():
    for frame, packet, value in [(c.set_duty(3, -0.25), c.CanPacket.SET_DUTY, -0.25),
                                 (c.set_current(3, 12.345), c.CanPacket.SET_CURRENT, 12.345),
                                 (c.set_current_brake(3, 4.0), c.CanPacket.SET_CURRENT_BRAKE, 4.0),
                                 (c.set_rpm(3, -12000), c.CanPacket.SET_RPM, -12000)]:
        cmd = c.decode_command(frame.arbitration_id, frame.data)
        assert cmd.packet == packet and cmd.value == pytest.approx(value)
    servo = c.decode_command(*_frame(c.set_servo(9, 0.731)))
    assert isinstance(servo, c.ServoCommand) and servo.position == pytest.approx(0.731)
    # SET_CURRENT's optional 6-byte form carries an off delay (float16 x 1e3)
    six = c.set_current(3, 2.0).data + struct.pack(">h", 1500)
    assert c.decode_command(0x0103, six).off_delay_s == pytest.approx(1.5)


def _frame(f):
    return f.arbitration_id, f.data


@pytest.mark.parametrize("arb_id, data", [
    (0x0017, b"\x00\x00\xc3"),  # SET_DUTY, 3 bytes
    (0x0317, b"\x00" * 5),  # SET_RPM, 5 bytes
    (0x0817, b"\xfe\x02\x0c\x01"),  # servo, truncated
    (0x0817, b"\xfe\x02\x04\x00\x00"),  # short buffer with COMM_GET_VALUES, not a servo command
    (0x0917, b"\x00" * 8),  # STATUS is not a command
])
def test_malformed_commands_raise(arb_id, data):
    with pytest.raises(c.CodecError):
        c.decode_command(arb_id, data)


def test_status_frames():
    s1 = c.encode_status1(23, -4614, -12.3, -0.25)
    assert s1.arbitration_id == 0x0917 and s1.data.hex() == "ffffedfaff85ff06"
    assert c.decode_status(*_frame(s1)) == c.Status1(-4614.0, -12.3, -0.25)
    s5 = c.encode_status5(23, 123456, 7.9)
    # tachometer int32, V_in int16 x 10, 2 reserved bytes (comm_can_send_status5)
    assert s5.arbitration_id == 0x1B17 and s5.data.hex() == "0001e240004f0000"
    assert c.decode_status(*_frame(s5)) == c.Status5(123456, pytest.approx(7.9))
    s4 = c.encode_status4(23, 31.5, 40.2, -1.5, 180.0)
    assert s4.arbitration_id == 0x1017
    assert c.decode_status(*_frame(s4)) == c.Status4(31.5, pytest.approx(40.2), -1.5, 180.0)
    with pytest.raises(c.CodecError):
        c.decode_status(0x0917, b"\x00" * 7)


def test_out_of_range_values_are_refused():
    with pytest.raises(ValueError):
        c.set_servo(1, 1.2)
    with pytest.raises(ValueError):
        c.encode_status1(1, 0, 4000.0, 0)  # current does not fit int16 x 10


def test_dbc_loads_and_decodes_like_the_codec():
    raw = cantools.database.load_file(str(c.DBC_PATH))
    assert {m.name for m in raw.messages} >= {"SET_DUTY", "SET_CURRENT", "SET_CURRENT_BRAKE",
                                              "SET_RPM", "STATUS_1", "STATUS_4", "STATUS_5"}
    assert all(m.is_extended_frame for m in raw.messages)
    db = c.load_dbc(23)
    doc = c.set_current(23, 51.0)
    assert db.decode_message(doc.arbitration_id, doc.data, force_extended_id=True) == \
        {"current": 51.0}
    cases = [
        (c.set_duty(23, -0.3), "duty", -0.3),
        (c.set_current_brake(23, 7.5), "current_brake", 7.5),
        (c.set_rpm(23, 9228), "erpm", 9228),
        (c.set_servo(23, 0.42), "servo_pos", 0.42),
    ]
    for frame, signal, value in cases:
        decoded = db.decode_message(frame.arbitration_id, frame.data, force_extended_id=True)
        assert decoded[signal] == pytest.approx(value)
        assert c.decode_command(frame.arbitration_id, frame.data)  # and the codec agrees
    s1 = c.encode_status1(23, 12000, 3.4, 0.512)
    d1 = db.decode_message(s1.arbitration_id, s1.data, force_extended_id=True)
    k1 = c.decode_status(*_frame(s1))
    assert (d1["erpm"], d1["current"], d1["duty"]) == pytest.approx((k1.erpm, k1.current_a, k1.duty))
    s4 = c.encode_status4(23, 30.0, 45.5, 2.5, -90.0)
    d4 = db.decode_message(s4.arbitration_id, s4.data, force_extended_id=True)
    k4 = c.decode_status(*_frame(s4))
    assert (d4["temp_fet"], d4["temp_motor"], d4["current_in"], d4["pid_pos"]) == \
        pytest.approx((k4.temp_fet_c, k4.temp_motor_c, k4.current_in_a, k4.pid_pos_deg))
    s5 = c.encode_status5(23, -7777, 11.1)
    d5 = db.decode_message(s5.arbitration_id, s5.data, force_extended_id=True)
    assert d5["tachometer"] == -7777 and d5["v_in"] == pytest.approx(11.1)  # not the public DBC's
    # and cantools encodes byte-identical frames
    assert db.encode_message("STATUS_5", {"tachometer": -7777, "v_in": 11.1, "reserved": 0}) \
        == s5.data
    assert db.encode_message("SET_CURRENT", {"current": 51.0}) == doc.data


def test_dbc_relocates_to_other_ids():
    db0, db7 = c.load_dbc(0), c.load_dbc(7)
    assert db0.get_message_by_name("STATUS_5").frame_id == 0x1B00
    assert db7.get_message_by_name("STATUS_5").frame_id == 0x1B07
    f = c.set_rpm(7, 100)
    assert db7.decode_message(f.arbitration_id, f.data, force_extended_id=True) == {"erpm": 100}


def test_rc_pulses_are_read_back_by_rovers_dead_zone_normalisation():
    """Over random channels and commands: the pulse the bridge sends, read the way ArduPilot
    reads it (RC_Channel::pwm_to_angle_dz_trim, integer maths, here and not through the
    bridge's own ``norm``), is the command: to within a centidegree of steering, and exactly
    the nearest whole percent of throttle (Rover truncates, the bridge aims at the middle of
    the step); a non-zero command is read as centre only when under a microsecond."""
    import numpy as np

    from firmware_bridge.config import RcChannel

    def ardupilot(pwm: int, ch: RcChannel, high_in: int) -> int:
        hi, lo = ch.trim + ch.dead_zone, ch.trim - ch.dead_zone
        r = min(max(pwm, ch.min), ch.max)
        if r > hi:
            return high_in * (r - hi) // (ch.max - hi)
        if r < lo:
            return -(high_in * (lo - r) // (lo - ch.min))
        return 0

    rng = np.random.default_rng(7)
    for _ in range(300):
        ch = RcChannel(min=int(rng.integers(900, 1200)), trim=int(rng.integers(1400, 1600)),
                       max=int(rng.integers(1800, 2100)), dead_zone=int(rng.integers(0, 80)))
        for cmd in (*rng.uniform(-1, 1, 8), -1.0, 1.0, 0.0, 0.004, -0.004, 0.006, -0.03):
            span = (ch.max if cmd >= 0 else ch.min) - ch.trim
            steer = ardupilot(ch.pulse(cmd), ch, 4500) / 4500
            assert abs(steer - cmd) <= 1.0 / (abs(span) - ch.dead_zone) + 1 / 4500, (ch, cmd)
            # zero only for zero, or for less than a microsecond past the dead zone
            assert (steer == 0.0) == (cmd == 0.0) or abs(cmd) * (abs(span) - ch.dead_zone) < 1, \
                (ch, cmd)
            percent = ardupilot(ch.pulse(cmd, steps=100), ch, 100)
            assert percent == round(cmd * 100), (ch, cmd, percent)
            assert ch.norm(ch.pulse(cmd, steps=100), steps=100) == percent / 100
            assert ch.norm(ch.pulse(cmd)) == pytest.approx(cmd, abs=1.0 / (abs(span) -
                                                                           ch.dead_zone))
