"""The shared safety layer: clamp/slew maths, config validation, and SafeVehicle's state machine
over an in-memory Link (the protocol backends are tested end to end in the other files)."""

import math
import threading
import time

import numpy as np
import pytest

from firmware_bridge.backend import LinkState
from firmware_bridge.config import BridgeConfig, ConfigError, Limits, config_from_dict, load_config
from firmware_bridge.errors import ArmRefusedError, NotReadyError
from firmware_bridge.safety import SafeVehicle, SlewLimiter
from firmware_bridge.vehicle import NEUTRAL, Setpoint, Vehicle

LIM = Limits(steering_max_rad=0.4, speed_max_mps=2.0, speed_min_mps=-1.0,
             steering_slew_rad_s=2.0, accel_mps2=1.0, decel_mps2=4.0)


def test_clamp():
    s = SlewLimiter(LIM)
    assert s.clamp(Setpoint(1.0, 5.0)) == Setpoint(0.4, 2.0)
    assert s.clamp(Setpoint(-1.0, -5.0)) == Setpoint(-0.4, -1.0)
    assert s.clamp(Setpoint(0.1, -0.5)) == Setpoint(0.1, -0.5)
    assert SlewLimiter(Limits()).clamp(Setpoint(0.0, -1.0)).speed_mps == 0.0  # no reverse default


def test_slew_steering_and_asymmetric_speed():
    s = SlewLimiter(LIM)
    out = s.step(Setpoint(0.4, 2.0), 0.1)
    assert out.steering_rad == pytest.approx(0.2)  # 2 rad/s x 0.1 s
    assert out.speed_mps == pytest.approx(0.1)  # accel 1 m/s^2
    for _ in range(30):
        out = s.step(Setpoint(0.4, 2.0), 0.1)
    assert out == Setpoint(0.4, 2.0)
    out = s.step(Setpoint(0.0, 0.0), 0.1)
    assert out.speed_mps == pytest.approx(1.6)  # decel 4 m/s^2
    assert out.steering_rad == pytest.approx(0.2)


def test_direction_change_brakes_through_zero():
    s = SlewLimiter(LIM)
    s.reset(Setpoint(0.0, 0.3))
    assert s.step(Setpoint(0.0, -1.0), 0.05).speed_mps == pytest.approx(0.1)  # braking at 4
    assert s.step(Setpoint(0.0, -1.0), 0.05).speed_mps == pytest.approx(0.0)
    assert s.step(Setpoint(0.0, -1.0), 0.05).speed_mps == pytest.approx(-0.05)  # accel at 1


def test_config_defaults_and_validation(tmp_path):
    cfg = BridgeConfig()
    assert cfg.watchdog_s == 0.25 and cfg.limits.steering_max_rad == 0.45
    assert cfg.mavlink.source_system == 255 and cfg.mavlink.command_style == "velocity"
    with pytest.raises(ConfigError, match="rc_override_time_s"):
        config_from_dict({"watchdog_s": 0.5, "mavlink": {"rc_override_time_s": 0.4}})
    with pytest.raises(ConfigError, match=r"limits\.speed_max_mps"):
        config_from_dict({"limits": {"speed_max_mps": -1}})
    with pytest.raises(ConfigError, match="bogus"):
        config_from_dict({"mavlink": {"bogus": 1}})
    with pytest.raises(ConfigError, match="command_style"):
        config_from_dict({"mavlink": {"command_style": "joystick"}})
    p = tmp_path / "car.toml"
    p.write_text('link = "can"\n[limits]\nspeed_max_mps = 1.0\n[vesc]\nvesc_id = 23\n'
                 'motor_mode = "duty"\n')
    cfg = load_config(p)
    assert cfg.link == "can" and cfg.vesc.vesc_id == 23 and cfg.limits.speed_max_mps == 1.0
    assert cfg.with_url("can", "can:virtual:x").vesc.url == "can:virtual:x"
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "missing.toml")


class FakeLink:
    """An in-memory ``backend.Link`` that records what the safety layer sends."""

    url = "fake:"

    def __init__(self):
        self.sent: list[Setpoint] = []
        self.sent_t: list[float] = []
        self.events: list[str] = []
        self.armed = False
        self.link_ok = True
        self.outages = 0  # silences that have ended, as a backend counts them
        self.fail_send = False
        self.lock = threading.Lock()

    def connect(self):
        self.events.append("connect")

    def arm(self):
        self.armed = True
        self.events.append("arm")

    def disarm(self, *, force=False, wait=True):
        self.armed = False
        self.events.append("disarm-force" if force else "disarm")

    def send(self, sp):
        if self.fail_send:
            raise RuntimeError("boom")
        with self.lock:
            self.sent.append(sp)
            self.sent_t.append(time.monotonic())
            self.events.append("neutral" if sp == NEUTRAL else "move")

    def ready(self):
        return None if self.armed and self.link_ok else "fake not ready"

    def state(self):
        return LinkState("fake", self.link_ok, 0.0, self.armed, "FAKE", outages=self.outages)

    def close(self):
        self.events.append("close")

    def last(self):
        with self.lock:
            return self.sent[-1] if self.sent else None


def _wait(pred, timeout=1.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.005)
    return False


@pytest.fixture
def fake():
    link = FakeLink()
    v = SafeVehicle(link, BridgeConfig(rate_hz=100))
    v.connect()
    yield link, v
    v.close()


def test_protocol_and_no_motion_before_arm(fake):
    link, v = fake
    assert isinstance(v, Vehicle)
    with pytest.raises(NotReadyError, match="arm"):
        v.command(0.1, 1.0)
    time.sleep(0.05)
    assert link.last() == NEUTRAL and "move" not in link.events


def test_estop_is_latched_until_cleared_and_rearmed(fake):
    link, v = fake
    v.arm()
    v.command(0.1, 1.0)
    assert _wait(lambda: link.last() != NEUTRAL)
    v.estop()
    assert "disarm-force" in link.events and link.last() == NEUTRAL
    assert v.telemetry().estop
    with pytest.raises(NotReadyError, match="e-stop"):
        v.command(0.1, 1.0)
    with pytest.raises(ArmRefusedError, match="clear_estop"):
        v.arm()
    v.clear_estop()
    with pytest.raises(NotReadyError, match="arm"):  # cleared, but still needs an explicit arm
        v.command(0.1, 1.0)
    time.sleep(0.05)
    assert link.last() == NEUTRAL
    v.arm()
    v.command(0.1, 1.0)
    assert _wait(lambda: link.last() != NEUTRAL)


def test_watchdog_and_fresh_command_after_arm(fake):
    link, v = fake
    with pytest.raises(NotReadyError):
        v.command(0.2, 1.0)  # before arm: discarded by arm()
    v.arm()
    time.sleep(0.05)
    assert link.last() == NEUTRAL  # the pre-arm command does not count
    v.command(0.2, 1.0)
    t0 = time.monotonic()
    assert _wait(lambda: link.last() != NEUTRAL)
    assert _wait(lambda: link.last() == NEUTRAL, timeout=1.0)
    with link.lock:  # when the sender switched to neutral, not when this thread noticed
        sends = [(t, sp) for t, sp in zip(link.sent_t, link.sent, strict=True) if t > t0]
    first_move = next(i for i, (_, sp) in enumerate(sends) if sp != NEUTRAL)
    t_neutral = next(t for t, sp in sends[first_move:] if sp == NEUTRAL)
    assert 0.24 <= t_neutral - t0 < 0.3
    assert v.telemetry().watchdog_tripped and v.watchdog_trips == 1


def test_link_loss_requires_rearm(fake):
    link, v = fake
    v.arm()
    v.command(0.0, 1.0)
    assert _wait(lambda: link.last() != NEUTRAL)
    link.link_ok = False
    assert _wait(lambda: v.telemetry().needs_arm)
    link.link_ok = True
    with pytest.raises(NotReadyError, match="arm"):
        v.command(0.0, 1.0)
    time.sleep(0.05)
    assert link.last() == NEUTRAL


def test_a_command_right_after_an_unseen_outage_needs_a_rearm():
    """The sender ticks at 5 Hz here: an outage that began and ended since its last look is
    caught by the command itself, not only by the next tick."""
    link = FakeLink()
    v = SafeVehicle(link, BridgeConfig(rate_hz=5))
    v.connect()
    try:
        v.arm()
        v.command(0.0, 1.0)
        link.outages += 1  # silence, then back, between two looks of the sender
        with pytest.raises(NotReadyError, match="arm"):
            v.command(0.0, 1.0)
    finally:
        v.close()


def test_sender_exception_forces_neutral_and_rearm(fake):
    link, v = fake
    v.arm()
    v.command(0.0, 1.0)
    assert _wait(lambda: link.last() != NEUTRAL)
    link.fail_send = True
    assert _wait(lambda: v.faults > 0)
    link.fail_send = False
    assert _wait(lambda: link.last() == NEUTRAL)
    assert v.telemetry().needs_arm and "boom" in v.last_fault


def test_close_sends_neutral_then_disarms_once():
    link = FakeLink()
    v = SafeVehicle(link, BridgeConfig())
    v.connect()
    v.arm()
    v.close()
    v.close()
    assert link.events[-3:] == ["neutral", "disarm", "close"]  # neutral, then disarm, once
    assert link.events.count("close") == 1


def test_non_finite_command_rejected(fake):
    _, v = fake
    with pytest.raises(ValueError):
        v.command(float("nan"), 0.0)


class RollingLink(FakeLink):
    """A car still rolling: each neutral it receives while armed takes ``step`` off its speed
    (a zero-speed target braking it), and it reports the speed with the time it measured it;
    with ``stale`` > 0 some reports are old ones."""

    def __init__(self, clock, speed: float, step: float, stale: float = 0.0, seed: int = 0):
        super().__init__()
        self.clock, self.speed, self.step = clock, speed, step
        self.reported: tuple[float | None, float | None] = (speed, clock())
        self.rng = np.random.default_rng(seed)
        self.stale = stale
        self.at_disarm: tuple[float, float | None] | None = None  # (speed, reading's time)

    def send(self, sp):
        super().send(sp)
        if not self.armed or self.speed is None:
            return
        if sp != NEUTRAL:  # driving: the car holds what it is sent
            self.speed = sp.speed_mps
        else:
            self.speed = max(0.0, self.speed - self.step)
        if self.rng.random() >= self.stale:  # else the report stays the last one
            self.reported = (self.speed, self.clock())

    def disarm(self, *, force=False, wait=True):
        if self.at_disarm is None:
            self.at_disarm = self.reported
        super().disarm(force=force, wait=wait)

    def state(self):
        return LinkState("fake", self.link_ok, 0.0, self.armed, "FAKE", *self.reported,
                         outages=self.outages)


def rolling(seed: int, speed: float, limit_s: float = 5.0, **link):
    """A car driven up to ``speed`` through the bridge, about to be stopped."""
    car = RollingLink(time.monotonic, speed=0.0, **link, seed=seed)
    cfg = BridgeConfig(rate_hz=100, stop_before_disarm_s=limit_s,
                       limits=Limits(speed_max_mps=3.0, accel_mps2=50.0, decel_mps2=50.0))
    v = SafeVehicle(car, cfg)
    v.connect()
    v.arm()
    assert _wait(lambda: v.command(0.0, speed) or car.reported[0] == speed)
    return car, v


@pytest.mark.parametrize("seed", range(8))
@pytest.mark.parametrize("end", ["close", "disarm"])
def test_ending_a_drive_brakes_to_rest_before_disarming(seed, end):
    """Disarmed, a moving Rover coasts: close() and disarm() stream neutral until a reading
    taken since they began says the car is at rest, whatever the speed and braking."""
    rng = np.random.default_rng(seed)
    car, v = rolling(seed, speed=rng.uniform(0.3, 3.0), step=rng.uniform(0.05, 0.2),
                     stale=rng.uniform(0.0, 0.5))
    v0 = car.speed
    began = time.monotonic()
    getattr(v, end)()
    speed, read_t = car.at_disarm
    assert speed <= 0.05 and read_t > began  # disarmed at rest, on a fresh reading
    assert car.events.count("neutral") >= math.ceil((v0 - 0.05) / car.step)
    v.close()


def test_a_car_that_never_stops_is_disarmed_after_the_limit():
    car, v = rolling(0, speed=1.0, step=0.0, limit_s=0.3)
    began = time.monotonic()
    v.close()
    assert car.at_disarm[0] == 1.0 and car.events[-2:] == ["disarm", "close"]
    assert time.monotonic() - began >= 0.3
    assert not v.telemetry().estop


@pytest.mark.parametrize("why", ["estop", "link lost", "no speed", "limit 0"])
def test_nothing_to_wait_for_disarms_at_once(why):
    car, v = rolling(0, speed=1.0, step=0.0)
    if why == "estop":
        v.estop()
    elif why == "link lost":
        car.link_ok = False
    elif why == "no speed":
        car.speed, car.reported = None, (None, None)
    else:
        v.cfg = BridgeConfig(rate_hz=100, stop_before_disarm_s=0.0)
    polls = car.events.count("neutral")
    v.close()
    assert car.at_disarm is not None
    assert car.events.count("neutral") - polls <= 3  # no wait: a neutral or two, then disarm
