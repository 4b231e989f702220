"""The mock VESC on a virtual CAN bus, in simulated time, fed frames by a plain python-can bus."""

import uuid

import can
import pytest

from firmware_bridge import vesc_codec as c
from sim.devices.vesc import MockVesc, VescDeviceConfig
from sim.types import Pose2D, VehicleState

STATE = VehicleState(0.0, Pose2D(0.0, 0.0, 0.0, 0.0), 1.0, 0.0, 7.9)


@pytest.fixture
def buses():
    ch = uuid.uuid4().hex
    dev_bus = can.Bus(interface="virtual", channel=ch)
    host = can.Bus(interface="virtual", channel=ch)
    dev = MockVesc(dev_bus, VescDeviceConfig(vesc_id=23))
    yield dev, host
    dev_bus.shutdown()
    host.shutdown()


def send(bus, frame_or_id, data=None, extended=True):
    if isinstance(frame_or_id, c.Frame):
        frame_or_id, data = frame_or_id.arbitration_id, frame_or_id.data
    bus.send(can.Message(arbitration_id=frame_or_id, data=data, is_extended_id=extended))


def test_commands_map_to_the_twin(buses):
    dev, host = buses
    send(host, c.set_rpm(23, 4614 * 1.2))
    send(host, c.set_servo(23, 0.5 - 0.75 * 0.2))  # gain -0.75, offset 0.5: 0.2 rad left
    dev.poll(0.0)
    out = dev.output(0.0)
    assert out.speed_mps == pytest.approx(1.2, abs=1e-3)
    assert out.steering_rad == pytest.approx(0.2, abs=1e-3)
    send(host, c.set_duty(255, -0.5))  # broadcast id: every VESC acts on it
    dev.poll(0.1)
    assert dev.output(0.1).speed_mps == pytest.approx(-0.75)
    send(host, c.set_current(23, 10.0))  # 10 A x 0.3 m/s^2/A for 0.5 s from -0.75 m/s
    dev.poll(0.2)
    dev.output(0.2)
    assert dev.output(0.7).speed_mps == pytest.approx(-0.75 + 1.5)
    send(host, c.set_current_brake(23, 10.0))
    dev.poll(0.7)
    assert dev.output(1.2).speed_mps == pytest.approx(0.0)


def test_foreign_and_malformed_frames_are_ignored_and_counted(buses):
    dev, host = buses
    send(host, c.set_rpm(23, 4614))
    dev.poll(0.0)
    before = dev.output(0.0)
    send(host, c.set_rpm(7, 99999))  # another VESC
    send(host, 0x0317, b"\x00\x00\x00\x01", extended=False)  # standard id
    send(host, 0x0317, b"\x00\x01")  # SET_RPM, 2 bytes
    send(host, 0x0817, b"\xfe\x02\x04\x00\x00")  # short buffer: COMM_GET_VALUES, not servo
    send(host, 0x0817, b"\xfe")  # truncated short buffer
    send(host, 0x6317, b"\x01\x02\x03")  # unknown command 0x63
    send(host, c.encode_status1(23, 1, 2, 0.3))  # a status frame (our echo) is no command
    dev.poll(0.1)
    assert dev.output(0.1) == before  # nothing changed
    k = dev.counters
    assert (k.foreign, k.malformed, k.echoed, k.commands) == (2, 4, 1, 1)


def test_app_timeout_releases_the_motor_but_keeps_the_servo(buses):
    dev, host = buses
    send(host, c.set_rpm(23, 4614))
    send(host, c.set_servo(23, 0.8))
    dev.poll(0.0)
    assert dev.output(1.0).speed_mps == pytest.approx(1.0)  # 1000 ms: still running
    send(host, c.set_servo(23, 0.8))  # servo commands do not feed the timeout
    dev.poll(1.0)
    out = dev.output(1.01)
    assert out.speed_mps == 0.0 and dev.counters.timeouts == 1
    assert out.steering_rad == pytest.approx((0.8 - 0.5) / -0.75)  # not re-centred
    send(host, c.set_rpm(23, 2307))
    dev.poll(2.0)
    assert dev.output(2.0).speed_mps == pytest.approx(0.5)


def test_status_frames_rates_and_content(buses):
    dev, host = buses
    for k in range(100):  # 1 s at 100 Hz of publish calls
        dev.publish(0.01 * k, STATE)
    frames = []
    while (msg := host.recv(timeout=0)) is not None:
        frames.append(msg)
    kinds = [c.split_id(f.arbitration_id) for f in frames]
    assert kinds.count((c.CanPacket.STATUS, 23)) == 50
    assert kinds.count((c.CanPacket.STATUS_4, 23)) == 10
    assert kinds.count((c.CanPacket.STATUS_5, 23)) == 10
    s1 = [c.decode_status(f.arbitration_id, f.data) for f in frames
          if c.split_id(f.arbitration_id)[0] == c.CanPacket.STATUS][-1]
    assert s1.erpm == 4614 and s1.duty == pytest.approx(1 / 1.5, abs=1e-3)
    s5 = [c.decode_status(f.arbitration_id, f.data) for f in frames
          if c.split_id(f.arbitration_id)[0] == c.CanPacket.STATUS_5][-1]
    assert s5.v_in == pytest.approx(7.9)
    # 6 steps per electrical revolution: 4614 ERPM for 0.9 s (first frame at t=0)
    assert s5.tachometer == pytest.approx(6 * 4614 / 60 * 0.9, abs=2)
    assert all(f.is_extended_id and len(f.data) == 8 for f in frames)


def test_the_lockstep_barrier_tells_the_new_command_from_the_one_before(buses):
    """Property over random commands through the real codec: the device's output for the
    command just sent passes the barrier (``command_reached`` at the device's quantum), and
    the output for a previous command one wire step away or more never does (a whole quantum
    of tolerance, as before, took the previous for it: the demo's runs then differed)."""
    import numpy as np

    from sim.twin_link import command_reached
    from sim.types import Command

    dev, host = buses
    cfg = dev.cfg
    rng = np.random.default_rng(11)

    def hold(cmd: Command) -> Command:
        send(host, c.set_rpm(23, cmd.speed_mps * cfg.erpm_per_mps))
        send(host, c.set_servo(23, cfg.servo_gain * cmd.steering_rad + cfg.servo_offset))
        dev.poll(0.0)
        return dev.output(0.0)

    for _ in range(200):
        sent = Command(rng.uniform(-0.3, 0.3), rng.uniform(0.1, 2.0))
        out = hold(sent)
        q = dev.command_quantum()
        assert command_reached(out, sent, q), (sent, out, q)
        steps = rng.integers(1, 20, size=2) * rng.choice([-1, 1], size=2)
        which = rng.integers(0, 2)  # the previous command differs in speed or in steering
        prev = Command(sent.steering_rad + (steps[0] * q.steering_rad if which else 0.0),
                       sent.speed_mps + (0.0 if which else steps[1] * q.speed_mps))
        held = hold(prev)
        assert held != out and not command_reached(held, sent, q), (sent, prev, held, q)


def test_current_control_is_waited_for_on_the_servo_alone(buses):
    """SET_CURRENT drives an acceleration, not a speed: the barrier cannot compare the speed
    (inf) and waits for the servo alone, instead of timing out every step."""
    from sim.twin_link import command_reached
    from sim.types import Command

    dev, host = buses
    cfg = dev.cfg
    for packet in (c.set_current(23, 10.0), c.set_current_brake(23, 10.0)):
        send(host, packet)
        send(host, c.set_servo(23, cfg.servo_gain * 0.2 + cfg.servo_offset))
        dev.poll(0.0)
        q = dev.command_quantum()
        assert q.speed_mps == float("inf")
        out = dev.output(0.0)
        assert command_reached(out, Command(0.2, 1.0), q)  # moving: the servo is compared
        assert not command_reached(out, Command(0.25, 1.0), q)
