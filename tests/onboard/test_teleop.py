"""`onboard drive --teleop`: each source's decoding, the supervisor still limiting the person's
command, and what the loop records (/teleop, /route, the executed command as the label).
(Scripted teleop through the real bus and sim serve: tests/sim/test_drive_twin.py.)"""

from __future__ import annotations

import json

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from firmware_bridge.config import MavlinkConfig, RcChannel
from firmware_bridge.mavlink_backend import MavlinkLink
from onboard.loop.control import ControlLoop, DirectVehicle, Snapshot
from onboard.loop.safety import SafetySupervisor
from onboard.teleop import TELEOP_TOPIC, TeleopError, make_source, teleop_tick
from onboard.teleop.sources import (
    RC_STALE_S,
    GamepadTeleop,
    KeyboardTeleop,
    RcTeleop,
    ScriptedTeleop,
)
from onboard.types import Command, Image, LaserScan, Pose2D


class Clock:
    def __init__(self, t: float = 100.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


def rc_channels_message(pwm: dict[int, int], chancount: int = 8, rssi: int = 200):
    """A real RC_CHANNELS message: encoded by pymavlink to bytes and parsed back."""
    chans = [pwm.get(i, 1500 if i <= chancount else UINT16_MAX) for i in range(1, 19)]
    sender = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    raw = sender.rc_channels_encode(12345, chancount, *chans, rssi).pack(sender)
    msg = mavlink.MAVLink(None).parse_buffer(bytearray(raw))[0]
    assert msg.get_type() == "RC_CHANNELS"
    return msg


UINT16_MAX = 65535


def rc_source(cfg: MavlinkConfig, clock: Clock, speed_max: float = 1.5):
    link = MavlinkLink(cfg, clock=clock)
    return link, RcTeleop(link.rc_sticks, cfg, speed_max, clock)


def test_rc_sticks_decode_through_the_profiles_calibration():
    clock = Clock()
    cfg = MavlinkConfig(steering_channel=1, throttle_channel=3,
                        rc_steering=RcChannel(min=1000, trim=1520, max=2000),
                        rc_throttle=RcChannel(min=1100, trim=1500, max=1900),
                        rc_full_throttle_mps=3.0)
    link, rc = rc_source(cfg, clock)
    assert rc.read(clock(), None).lost  # nothing received yet
    # half throttle past RC3_DZ (30 us): 1530 + 0.5 * 370, as MANUAL reads it
    link._handle(rc_channels_message({1: 2000, 3: 1715}))  # full right, half throttle
    got = rc.read(clock(), None)
    assert not got.lost and got.source == "rc" and got.t_input == clock()
    assert got.command.steering_rad == pytest.approx(-cfg.rc_full_steering_rad)
    assert got.command.speed_mps == pytest.approx(1.5)
    assert got.sticks["steering_pwm"] == 2000 and got.sticks["throttle_pwm"] == 1715
    link._handle(rc_channels_message({1: 1245, 3: 1520}))  # half left (1490 - 0.5 * 490), idle
    # (20 us of throttle is inside the dead zone: the autopilot reads centre)
    got = rc.read(clock(), None)
    assert got.command.steering_rad == pytest.approx(0.5 * cfg.rc_full_steering_rad)
    assert got.command.speed_mps == pytest.approx(0.0)


def test_rc_decoding_inverts_what_the_rc_override_style_sends():
    """Property: sticks_command(pulse(x)) == x over the range: the steering within one
    microsecond of PWM, the throttle to the whole percent the autopilot reads (half a step)."""
    rng = np.random.default_rng(0)
    for calibrated in (None, 2.5):
        cfg = MavlinkConfig(rc_full_throttle_mps=calibrated,
                            rc_steering=RcChannel(min=1050, trim=1480, max=1950))
        for steer, speed in rng.uniform([-0.45, 0.0], [0.45, 1.5], (200, 2)):
            sp = cfg.rc_steering.pulse(-steer / cfg.rc_full_steering_rad)
            tp = cfg.rc_throttle.pulse(cfg.throttle_stick(speed, 1.5), cfg.throttle_steps)
            s2, v2 = cfg.sticks_command(sp, tp, 1.5)
            assert abs(s2 - steer) <= cfg.rc_full_steering_rad / 400 + 1e-9
            full = calibrated or 1.5 / cfg.uncalibrated_throttle_max
            assert abs(v2 - speed) <= 0.5 * full / cfg.throttle_steps + 1e-9


def test_rc_signal_lost_stale_or_missing_channel_holds_neutral():
    clock = Clock()
    cfg = MavlinkConfig(throttle_channel=3)
    link, rc = rc_source(cfg, clock)
    link._handle(rc_channels_message({1: 1900, 3: 1900}))
    assert not rc.read(clock(), None).lost
    clock.t += RC_STALE_S + 0.01
    stale = rc.read(clock(), None)
    assert stale.lost and stale.command == Command(0.0, 0.0)
    link._handle(rc_channels_message({1: 1900, 3: 1900}, chancount=0))  # receiver: no signal
    assert rc.read(clock(), None).lost
    link._handle(rc_channels_message({1: 1900}, chancount=2))  # throttle channel 3 not sent
    assert rc.read(clock(), None).lost


def test_rc_refuses_a_vehicle_it_cannot_read_sticks_from():
    class Vesc:
        link = object()

    with pytest.raises(TeleopError, match="mavlink"):
        RcTeleop.from_vehicle(Vesc())

    class Manual:
        link = MavlinkLink(MavlinkConfig(command_style="rc_override"))

    with pytest.raises(TeleopError, match="velocity"):
        RcTeleop.from_vehicle(Manual())


def test_keyboard_keys_map_to_commands_estop_and_quit():
    typed = [["w", "w", "a"], [], ["d", "d", "d"], [" "], ["e"], ["r"], ["q"]]
    calls = []

    class Vehicle:
        def estop(self, reason):
            calls.append(("estop", reason))

        def clear_estop(self):
            calls.append(("clear",))

        def arm(self):
            calls.append(("arm",))

    clock = Clock()
    kb = KeyboardTeleop(lambda: typed.pop(0), Vehicle(), clock)
    got = kb.read(0.0, None)
    assert got.command == Command(pytest.approx(0.05), pytest.approx(0.2))
    assert got.t_input == clock() and got.sticks["key"] == ord("a")
    clock.t += 1.0
    held = kb.read(0.05, None)  # no key: the last command holds, as in `drive --keyboard`
    assert held.command == got.command and held.t_input == 100.0
    assert kb.read(0.1, None).command.steering_rad == pytest.approx(-0.1)
    assert kb.read(0.15, None).command == Command(0.0, 0.0)
    kb.read(0.2, None)
    kb.read(0.25, None)
    assert calls == [("estop", "operator (keyboard)"), ("clear",), ("arm",)]
    assert kb.read(0.3, None).quit


def test_scripted_issues_the_twins_expert_and_is_lost_without_one():
    s = ScriptedTeleop()
    snap = Snapshot(None, None, 0.0, 0.0, np.zeros(2), expert=Command(0.1, 1.2))
    got = s.read(3.0, snap)
    assert got.command == Command(0.1, 1.2) and not got.lost and got.t_input == 3.0
    assert s.read(3.0, Snapshot(None, None, 0.0, 0.0, np.zeros(2))).lost


def test_gamepad_axes_map_to_steering_and_speed():
    events = [[("ABS_X", 1.0), ("ABS_RZ", 1.0)], [("ABS_Z", 1.0)], [("ABS_X", -0.5)]]
    pad = GamepadTeleop(lambda: events.pop(0), 0.45, 1.5, Clock())
    first = pad.read(0.0, None)
    assert first.command == Command(pytest.approx(-0.45), pytest.approx(1.5))
    assert pad.read(0.05, None).command.speed_mps == 0.0  # the brake trigger wins
    assert pad.read(0.1, None).command.steering_rad == pytest.approx(0.225)


def test_gamepad_without_evdev_is_one_clear_error():
    try:
        import evdev  # noqa: F401
    except ImportError:
        with pytest.raises(TeleopError, match="pip install evdev"):
            make_source("gamepad")
    else:
        pytest.skip("evdev is installed here")


def wall_scan(distance_m: float, beams: int = 360, t: float = 0.0) -> LaserScan:
    ranges = np.zeros(beams, np.float32)
    inc = 2 * np.pi / beams
    front = int(round(np.pi / inc)) % beams
    ranges[front - 20:front + 21] = distance_m  # a wall across the path ahead
    return LaserScan(t, -np.pi, inc, 0.1, 8.0, ranges)


class FixedSource:
    name = "fixed"

    def __init__(self, commands):
        self.commands = list(commands)

    def read(self, now, snap):
        from onboard.teleop import TeleopInput

        return TeleopInput(self.name, self.commands.pop(0), now, {"n": float(len(self.commands))})

    def close(self):
        pass


@pytest.fixture(scope="module")
def agent(exported_bundle):
    from onboard.bundle import load_bundle
    from onboard.loop.agent import Agent
    from onboard.loop.routers import make_router

    return Agent(load_bundle(exported_bundle), make_router("local"), None, SafetySupervisor())


def test_the_supervisor_limits_every_teleop_command(agent):
    """Property over random commands and obstacle distances: what goes to the vehicle is the
    supervisor's verdict on the person's command, never the command itself when it intervenes."""
    rng = np.random.default_rng(1)
    sup = agent.supervisor
    cases = [(Command(*rng.uniform([-0.45, 0.0], [0.45, 1.5])), float(rng.uniform(0.3, 6.0)),
              float(rng.uniform(0, 1.5))) for _ in range(200)]
    source = FixedSource([c for c, _, _ in cases])
    intervened = 0
    for cmd, dist, speed in cases:
        scan = wall_scan(dist)
        snap = Snapshot(None, scan, speed, 0.0, np.zeros(2))
        out, given = teleop_tick(agent, source, 0.0, snap)
        v = sup.check(cmd.steering_rad, cmd.speed_mps, scan, speed)
        assert given.command == cmd and out.policy_command == cmd and out.source == "teleop"
        assert out.command == Command(v.steering_rad, v.speed_mps)
        assert out.command.speed_mps <= cmd.speed_mps + 1e-9
        intervened += v.intervened
    assert 20 < intervened < 190  # both cases were exercised
    near = teleop_tick(agent, FixedSource([Command(0.0, 1.5)]), 0.0,
                       Snapshot(None, wall_scan(0.5), 1.5, 0.0, np.zeros(2)))[0]
    assert near.command.speed_mps == 0.0 and near.verdict.intervened


class Ports:
    def __init__(self, n: int, scan_m: float = 8.0) -> None:
        self.n, self.k, self.scan_m = n, 0, scan_m

    def read(self, now):
        self.k += 1
        rgb = np.full((96, 96, 3), 40 + self.k, np.uint8)
        return Snapshot(Image(now, rgb), wall_scan(self.scan_m, t=now), 1.0, now,
                        np.array([2.0, 0.1 * self.k], np.float32),
                        pose=Pose2D(now, 0.05 * self.k, 0.0, 0.0))


class Car(DirectVehicle):
    def __init__(self):
        self.sent = []

    def command(self, steering_rad, speed_mps):
        self.sent.append(Command(steering_rad, speed_mps))


def test_teleop_ticks_record_teleop_route_and_the_executed_label(agent, tmp_path):
    from mcap.reader import make_reader

    from offboard.mcap_dataset import read_drive
    from onboard.telemetry import Recorder

    asked = [Command(0.1, 1.5)] * 10 + [Command(-0.2, 0.8)] * 10
    car = Car()
    rec = Recorder(tmp_path / "run.mcap")
    loop = ControlLoop(agent, Ports(20, scan_m=1.2), car, recorder=rec,
                       teleop=FixedSource(asked))
    for k in range(20):
        loop.tick(k, 0.05 * k)
    rec.close()
    topics: dict[str, list[dict]] = {}
    with open(tmp_path / "run.mcap", "rb") as f:
        for _, ch, msg in make_reader(f).iter_messages():
            if ch.topic != "/camera":
                topics.setdefault(ch.topic, []).append(json.loads(msg.data))
    tele = topics[TELEOP_TOPIC]
    assert len(tele) == 20 and {t["source"] for t in tele} == {"fixed"}
    assert [(t["steering_rad"], t["speed_mps"]) for t in tele] == [
        (c.steering_rad, c.speed_mps) for c in asked]
    assert tele[0]["t_input"] == 0.0 and "stick_n" in tele[0]
    decided = topics["/agent/decision"]
    assert [d["source"] for d in decided] == ["teleop"] * 20
    assert [Command(d["steering_rad"], d["speed_mps"]) for d in decided] == car.sent
    slowed = [d["speed_mps"] < a.speed_mps for d, a in zip(decided, asked, strict=True)]
    assert any(slowed)  # the wall ahead slowed the person down
    assert len(topics["/route"]) == 20 and topics["/route"][3]["goal_y"] == pytest.approx(0.4)
    drive = read_drive(tmp_path / "run.mcap")  # what `offboard dataset --from-mcap` reads
    assert drive.command_topic == "/agent/decision" and len(drive.frame_t) == 20
    assert drive.goals is not None and len(drive.goals) == 20


def test_the_driving_budget_ends_a_drive_on_minutes_quit_or_stop():
    """Property over random tick counts: a lockstep drive stops exactly when ticks x period
    reach the budget; the wall clock ends a real-time one; a quit or a signal ends either."""
    import threading

    from onboard.drive import DrivingBudget
    from onboard.teleop import TeleopInput

    class Welcome:
        period_s = 0.05

    class LockstepPorts:
        lockstep = True
        link = type("Link", (), {"welcome": Welcome()})()

    class Loop:
        def __init__(self, ports):
            self.ports, self.counts, self.teleop_input = ports, {"ticks": 0}, None

    rng = np.random.default_rng(2)
    for seconds in rng.uniform(0.05, 30.0, 50):
        loop, stop = Loop(LockstepPorts()), threading.Event()
        budget = DrivingBudget(stop, loop, float(seconds), Welcome.period_s)
        while not budget.is_set():
            loop.counts["ticks"] += 1
        assert loop.counts["ticks"] == int(np.ceil(round(seconds / 0.05, 9)))
    clock = Clock(0.0)
    loop, stop = Loop(object()), threading.Event()
    wall = DrivingBudget(stop, loop, 60.0, clock=clock)
    clock.t = 59.9
    assert not wall.is_set()
    clock.t = 60.0
    assert wall.is_set()
    open_ended = DrivingBudget(stop, loop, None, clock=clock)
    clock.t = 1e6
    assert not open_ended.is_set()
    loop.teleop_input = TeleopInput("keyboard", Command(0.0, 0.0), 0.0, quit=True)
    assert open_ended.is_set()
    loop.teleop_input = None
    stop.set()
    assert open_ended.is_set()


def test_with_a_router_asked_for_the_agent_decides_in_shadow_never_executed(agent, tmp_path):
    from mcap.reader import make_reader

    from onboard.telemetry import Recorder

    car = Car()
    rec = Recorder(tmp_path / "run.mcap")
    loop = ControlLoop(agent, Ports(5), car, recorder=rec,
                       teleop=FixedSource([Command(0.3, 0.2)] * 5))
    loop.shadow = True
    for k in range(5):
        loop.tick(k, 0.05 * k)
    rec.close()
    assert car.sent == [Command(0.3, 0.2)] * 5  # the person drove
    with open(tmp_path / "run.mcap", "rb") as f:
        shadow = [json.loads(m.data) for _, _, m in make_reader(f).iter_messages(
            topics=["/agent/shadow"])]
    assert len(shadow) == 5 and {s["source"] for s in shadow} == {"local"}
    assert all(Command(s["steering_rad"], s["speed_mps"]) != Command(0.3, 0.2) for s in shadow)


def test_a_lockstep_drive_records_on_one_clock_across_episodes():
    """The twin's time restarts at 0 each episode; the recording's must not (a converter would
    pair frames with another episode's commands). Property over random episode lengths."""
    from onboard.drive import EPISODE_GAP_S, EpisodeClock

    class Sink:
        def __init__(self):
            self.stamps = []

        def image(self, t, rgb):
            self.stamps.append(t)

        scan = pose = image

        def scalars(self, topic, t, values):
            self.stamps.append(t)

    sink = Sink()
    clock = EpisodeClock(sink)
    rng = np.random.default_rng(3)
    ends = []
    for episode in range(20):
        if episode:
            clock.next_episode()
        for k in range(int(rng.integers(1, 200))):
            t = 0.05 * k
            clock.image(t, None)
            clock.scan(t, None)
            clock.scalars("/agent/decision", t, {})
        ends.append(sink.stamps[-1])
    assert all(b >= a for a, b in zip(sink.stamps, sink.stamps[1:], strict=False))
    starts = [s for s, prev in zip(sink.stamps[1:], sink.stamps, strict=False) if s > prev + 0.5]
    assert len(starts) == 19
    assert all(s == pytest.approx(e + EPISODE_GAP_S) for s, e in zip(starts, ends, strict=False))


def test_the_twin_link_carries_the_experts_command_and_none_without_it():
    """The twin's expert rides with the sensors (privileged, like the truth) for --teleop
    scripted; an older twin's sensors decode with no expert."""
    import dataclasses

    from onboard.twin.protocol import LinkError, decode, encode
    from tests.sim.test_twin_link import sensors

    with_expert = dataclasses.replace(sensors(), expert=Command(-0.21, 1.3))
    header, blobs = encode(with_expert)
    assert decode(header, list(blobs)).expert == Command(-0.21, 1.3)
    header, blobs = encode(sensors())
    assert "expert" not in header and decode(header, list(blobs)).expert is None
    with pytest.raises(LinkError, match="sensors"):
        decode({**header, "expert": [0.1, "fast"]}, list(blobs))
