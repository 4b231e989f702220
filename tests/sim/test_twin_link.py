"""The twin link, driven from both ends: the typed protocol, and the lockstep barrier contract
(the twin does not advance before its device holds the command the agent sent on the bus)."""

from __future__ import annotations

import socket
import threading
import time
from dataclasses import replace

import numpy as np
import pytest

from firmware_bridge.config import BridgeConfig, Limits
from firmware_bridge.connect import open_vehicle
from onboard.twin.ports import TwinLink, TwinPorts
from onboard.twin.protocol import (
    PROTOCOL,
    Bye,
    Error,
    Hello,
    LinkError,
    Progress,
    Reset,
    Sensors,
    Step,
    Truth,
    Welcome,
    decode,
    encode,
    recv,
    send,
)
from onboard.types import Command, Image, LaserScan, Odometry, Pose2D
from sim.config import TwinConfig
from sim.devices.mavlink_rover import MavlinkRover
from sim.serve import Server
from sim.twin_link import LinkedWorld, TwinLinkServer
from tests.sim.conftest import straight_route

SHORT_BARRIER_S = 0.6  # the barrier-timeout test: only a lower bound is checked on it
LONG_BARRIER_S = 30.0  # the others: never reached once the command arrives (margin under load)
EVENT_WAIT_S = 30.0  # how long a test waits for an event that must come


def sensors(k: int = 3) -> Sensors:
    t = 0.15
    return Sensors(
        k, t, False, None, np.array([2.0, -0.5], np.float32),
        Odometry(t, 1.1, 0.2, Pose2D(t, 1.0, 2.0, 0.3)),
        Image(t, np.arange(8 * 6 * 3, dtype=np.uint8).reshape(8, 6, 3)),
        LaserScan(t, -np.pi, 0.1, 0.1, 8.0, np.linspace(0, 7, 63, dtype=np.float32)),
        Truth(1.01, 2.02, 0.31, 1.05), Progress("r", 12.0, 3.0, 3.1, 0.2, 1), 2)


@pytest.mark.parametrize("msg", [
    Hello(), Welcome(PROTOCOL, True, 0.05, ("a", "b"), "eval", 30), Reset(4, "a", None),
    Reset(4, "a", 12), Step(Command(0.12, 0.9)), Error("boom"), Bye(), sensors()])
def test_every_message_round_trips_through_the_one_codec(msg):
    header, blobs = encode(msg)
    back = decode(header, list(blobs))
    if isinstance(msg, Sensors):
        assert (back.k, back.t, back.done, back.truth, back.progress, back.barrier_timeouts) == (
            msg.k, msg.t, msg.done, msg.truth, msg.progress, msg.barrier_timeouts)
        assert back.odom == msg.odom
        np.testing.assert_array_equal(back.image.rgb, msg.image.rgb)
        np.testing.assert_array_equal(back.scan.ranges, msg.scan.ranges)
        np.testing.assert_array_equal(back.goal, msg.goal)
    else:
        assert back == msg


@pytest.mark.parametrize("header, blobs, words", [
    ({"op": "step"}, [], "'step'"),
    ({"op": "step", "command": [0.1, "fast"]}, [], "'step'"),
    ({"op": "step", "command": [0.1, float("nan")]}, [], "finite"),
    ({"op": "reset", "route": "a"}, [], "'reset'"),
    ({"op": "teleport"}, [], "unknown twin-link op 'teleport'"),
])
def test_malformed_messages_are_link_errors_naming_the_message(header, blobs, words):
    with pytest.raises(LinkError, match=words):
        decode(header, blobs)


def test_sensors_with_wrong_blob_sizes_are_refused():
    header, blobs = encode(sensors())
    with pytest.raises(LinkError, match="blob sizes"):
        decode(header, [blobs[0][:-3], blobs[1]])


class Rig:
    """A lockstep twin (straight route, small camera) behind a real link and a real MAVLink
    rover; ``commands`` records what the device output at each twin tick."""

    def __init__(self, barrier_s: float = LONG_BARRIER_S) -> None:
        cfg = TwinConfig(randomize=False).with_resolution(16, 16)
        self.world = LinkedWorld([straight_route(12.0)], replace(cfg, max_steps=10_000))
        self.rover = MavlinkRover("127.0.0.1:0")
        self.commands: list[Command] = []
        self.ticked = threading.Event()  # the twin advanced (its device's output is recorded)
        self.server = Server(self.world, self.rover, on_tick=self._on_tick)
        self.link_server = TwinLinkServer(self.world, self.server, "127.0.0.1:0",
                                          barrier_s=barrier_s)
        self.link_server.start()
        host, port = self.rover.address
        limits = Limits(steering_slew_rad_s=100.0, accel_mps2=100.0, decel_mps2=100.0)
        self.vehicle = open_vehicle(config=BridgeConfig(limits=limits).with_url(
            "mavlink", f"udpout:{host}:{port}"))
        self.vehicle.connect()
        self.vehicle.arm()
        self.ports = TwinPorts(TwinLink(self.link_server.address))

    def _on_tick(self, now, cmd: Command, state) -> None:
        self.commands.append(cmd)
        self.ticked.set()

    def polls_while_waiting(self, n: int) -> threading.Event:
        """An event set once the twin has polled its device ``n`` times inside one step's
        barrier, with no tick yet: the twin is waiting for the command, not past it."""
        reached, polls = threading.Event(), [0]
        poll = self.rover.poll

        def counting_poll(now_s: float) -> None:
            poll(now_s)
            polls[0] += 1
            if polls[0] >= n and not self.commands:
                reached.set()
        self.rover.poll = counting_poll
        return reached

    def close(self) -> None:
        self.ports.close()
        self.vehicle.close()
        self.link_server.stop()
        self.rover.close()
        self.world.close()


@pytest.fixture
def rig():
    r = Rig()
    yield r
    r.close()


@pytest.fixture
def short_barrier_rig():
    r = Rig(SHORT_BARRIER_S)
    yield r
    r.close()


def test_the_twin_does_not_advance_before_the_device_holds_the_command(rig):
    start = rig.ports.reset(0, "test_straight")
    assert rig.ports.link.welcome.lockstep and start.k == 0
    cmd = Command(0.2, 1.0)
    waiting = rig.polls_while_waiting(20)
    sent_while_waiting = []

    def send_once_the_twin_waits():
        sent_while_waiting.append(waiting.wait(EVENT_WAIT_S))
        rig.vehicle.command(cmd.steering_rad, cmd.speed_mps)

    threading.Thread(target=send_once_the_twin_waits, daemon=True).start()
    after = rig.ports.advance(cmd)  # the twin is told to step before the command is on the bus
    assert sent_while_waiting == [True], "the twin stepped without waiting for the command"
    assert after.barrier_timeouts == 0
    assert after.k == 1 and len(rig.commands) == 1
    assert rig.commands[0].speed_mps == pytest.approx(cmd.speed_mps, abs=1e-3)
    assert rig.commands[0].steering_rad == pytest.approx(cmd.steering_rad, abs=1e-3)


def test_each_step_carries_exactly_the_command_just_sent(rig):
    rig.ports.reset(0, "test_straight")
    wanted = [Command(0.0, 0.5), Command(0.1, 0.52), Command(0.1, 0.521), Command(-0.2, 0.8)]
    for cmd in wanted:  # nearly equal consecutive commands too: no step may use the older one
        rig.vehicle.command(cmd.steering_rad, cmd.speed_mps)
        assert rig.vehicle.wait_sent(EVENT_WAIT_S)
        rig.ports.advance(cmd)
    got = [(round(c.steering_rad, 4), round(c.speed_mps, 4)) for c in rig.commands]
    assert got == [(c.steering_rad, c.speed_mps) for c in wanted]
    assert rig.ports.sensors.barrier_timeouts == 0


def test_a_requested_step_runs_while_the_caller_works_and_must_be_collected(rig):
    rig.ports.reset(0, "test_straight")
    cmd = Command(0.1, 0.7)
    rig.vehicle.command(cmd.steering_rad, cmd.speed_mps)
    assert rig.vehicle.wait_sent(EVENT_WAIT_S)
    rig.ports.request(cmd)
    with pytest.raises(LinkError, match="before the twin's answer to the last step"):
        rig.ports.reset(1, "test_straight")
    assert rig.ticked.wait(EVENT_WAIT_S)
    assert len(rig.commands) == 1  # the twin stepped before anyone waited for it
    after = rig.ports.receive()
    assert after.k == 1 and rig.ports.now == after.t and after.barrier_timeouts == 0
    assert rig.commands[0].speed_mps == pytest.approx(cmd.speed_mps, abs=1e-3)
    with pytest.raises(LinkError, match="nothing was asked of the twin"):
        rig.ports.receive()
    assert rig.ports.reset(1, "test_straight").k == 0  # the session goes on


def test_a_command_that_never_arrives_is_a_counted_barrier_timeout(short_barrier_rig):
    rig = short_barrier_rig
    rig.ports.reset(0, "test_straight")
    t0 = time.monotonic()
    after = rig.ports.advance(Command(0.0, 1.2))  # nothing was sent on the bus
    assert time.monotonic() - t0 >= SHORT_BARRIER_S - 0.01  # a lower bound: holds under load
    assert after.k == 1 and after.barrier_timeouts == 1
    rig.vehicle.command(0.0, 1.2)
    assert rig.vehicle.wait_sent(EVENT_WAIT_S)
    assert rig.ports.advance(Command(0.0, 1.2)).barrier_timeouts == 1  # counted once


def test_the_link_answers_bad_requests_with_errors_and_keeps_the_session(rig):
    with pytest.raises(LinkError, match="unknown route 'nowhere'"):
        rig.ports.reset(0, "nowhere")
    sock = rig.ports.link.sock
    raw = b'{"op":"step","command":[0.1]}'
    sock.sendall(len(raw).to_bytes(4, "big") + raw)
    assert isinstance(recv(sock), Error)
    assert rig.ports.reset(1, "test_straight").k == 0  # still talking


def test_a_client_of_another_protocol_version_is_told_so():
    listener = socket.create_server(("127.0.0.1", 0))
    port = listener.getsockname()[1]

    def old_twin():
        conn, _ = listener.accept()
        with conn:
            recv(conn)
            send(conn, Welcome("unilcd-twin-link/1", True, 0.05, ("a",), "eval", 0))

    threading.Thread(target=old_twin, daemon=True).start()
    with pytest.raises(LinkError, match="speaks unilcd-twin-link/1"):
        TwinLink(f"127.0.0.1:{port}")
    listener.close()


def test_a_new_lockstep_session_finds_the_car_at_rest(rig):
    """An agent killed mid-drive leaves the frozen twin's car at speed; the next agent's bridge
    would read that speed forever (nothing steps the world) and trip its overspeed guard."""
    rig.ports.reset(0, "test_straight")
    for _ in range(30):
        rig.vehicle.command(0.0, 1.0)
        assert rig.vehicle.wait_sent(EVENT_WAIT_S)
        moving = rig.ports.advance(Command(0.0, 1.0))
    assert moving.truth.speed_mps > 0.3
    rig.ports.close()  # the agent dies
    rig.ports = TwinPorts(TwinLink(rig.link_server.address))  # the next one says Hello
    assert rig.world.state.speed_mps == 0.0
    assert rig.ports.link.latest().k == 0


def test_the_device_keeps_talking_while_the_world_resets(rig):
    """A reset that takes long (a crowd on a busy machine took over the bridge's 3 s heartbeat
    timeout) must not silence the device: the bridge would call the link lost."""
    resetting, release = threading.Event(), threading.Event()
    reset = rig.world.reset

    def slow_reset(*args, **kwargs):
        resetting.set()
        release.wait(EVENT_WAIT_S)
        return reset(*args, **kwargs)

    rig.world.reset = slow_reset
    published = []
    publish = rig.rover.publish
    rig.rover.publish = lambda now_s, state: (published.append(now_s), publish(now_s, state))[1]
    done = threading.Thread(target=rig.ports.reset, args=(0, "test_straight"), daemon=True)
    done.start()
    try:
        assert resetting.wait(EVENT_WAIT_S)
        n = len(published)
        deadline = time.monotonic() + EVENT_WAIT_S
        while len(published) < n + 3 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert len(published) >= n + 3, "the device fell silent during the reset"
    finally:
        release.set()
        done.join(EVENT_WAIT_S)
    assert rig.vehicle.telemetry().link_ok


def test_the_device_keeps_talking_while_a_step_waits_for_its_command(short_barrier_rig):
    """A step waiting for a command that does not come (a starved agent) must not silence the
    device either: the bridge would call the link lost on top of the late command."""
    rig = short_barrier_rig
    rig.ports.reset(0, "test_straight")
    published = []
    publish = rig.rover.publish
    rig.rover.publish = lambda now_s, state: (published.append(now_s), publish(now_s, state))[1]
    before = len(published)
    after = rig.ports.advance(Command(0.0, 1.2))  # nothing was sent: the barrier runs out
    assert after.barrier_timeouts == 1
    # the step's own publish is one; the idle pump can slip in one or two before the step
    # takes the device: the rest came while the step waited (without them, none)
    assert len(published) - before >= 10, len(published) - before
