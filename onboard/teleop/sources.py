"""The teleop sources behind ``onboard.teleop.TeleopSource`` (one per ``--teleop`` choice).

Each reads its input without blocking the control tick and turns it into a ``TeleopInput``; an
input that stops arriving (no transmitter signal, an unplugged gamepad, a twin without its
expert) is ``lost`` and holds the car at neutral, as a stale sensor does.
"""

from __future__ import annotations

import time
from collections.abc import Callable

from onboard.teleop import TeleopError, TeleopInput
from onboard.types import Command

RC_STALE_S = 0.5  # RC_CHANNELS older than this: the transmitter is lost
RC_RATE_HZ = 20.0  # asked of the autopilot: one reading per control tick


class ScriptedTeleop:
    """The twin's privileged expert, sent by ``sim serve --link`` with each tick's sensors."""

    name = "scripted"

    def read(self, now: float, snap) -> TeleopInput:
        cmd = getattr(snap, "expert", None)
        if cmd is None:  # an older twin, or a car: nobody is driving
            return TeleopInput(self.name, Command(0.0, 0.0), None, lost=True)
        return TeleopInput(self.name, cmd, now, {"steering_rad": cmd.steering_rad,
                                                 "speed_mps": cmd.speed_mps})

    def close(self) -> None:
        pass


class KeyboardTeleop:
    """The bridge's keyboard teleop (``firmware_bridge.keyboard.Teleop``) driving the loop:
    w/s speed, a/d steer, space stop, e e-stop (latched on the bridge), r clear and re-arm,
    q quit. Holding no key keeps the last command, as ``firmware_bridge drive --keyboard``."""

    name = "keyboard"

    def __init__(self, keys: Callable[[], list[str]], vehicle=None,
                 clock: Callable[[], float] = time.monotonic, on_close=None) -> None:
        from firmware_bridge.keyboard import Teleop

        self.keys, self.vehicle, self.clock = keys, vehicle, clock
        self.state = Teleop()
        self.t_input: float | None = None
        self.quit = False
        self._on_close = on_close

    @classmethod
    def on_terminal(cls, vehicle=None) -> KeyboardTeleop:
        """Single keys from this terminal (cbreak mode until ``close``)."""
        from firmware_bridge.keyboard import raw_terminal, read_keys

        try:
            raw = raw_terminal()
            raw.__enter__()
        except OSError as e:
            raise TeleopError(f"--teleop keyboard: {e}") from None
        return cls(lambda: read_keys(0.0), vehicle,
                   on_close=lambda: raw.__exit__(None, None, None))

    def read(self, now: float, snap) -> TeleopInput:
        last_key = ""
        for key in self.keys():
            last_key = key
            self.t_input = self.clock()
            action = self.state.apply(key)
            if action == "quit":
                self.quit = True
            elif action == "estop" and self.vehicle is not None:
                self.vehicle.estop("operator (keyboard)")
            elif action == "rearm" and self.vehicle is not None:
                self.vehicle.clear_estop()
                self.vehicle.arm()
        s = self.state
        return TeleopInput(self.name, Command(s.steering_rad, s.speed_mps), self.t_input,
                           {"key": float(ord(last_key)) if last_key else 0.0},
                           quit=self.quit)

    def close(self) -> None:
        if self._on_close is not None:
            self._on_close()
            self._on_close = None


class RcTeleop:
    """The transmitter's sticks from ArduPilot's RC_CHANNELS, through the profile's RC
    calibration (``MavlinkConfig.sticks_command``: the inverse of the rc_override style)."""

    name = "rc"

    def __init__(self, sticks: Callable[[], object], cfg, speed_max_mps: float,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.sticks, self.cfg, self.speed_max_mps, self.clock = sticks, cfg, speed_max_mps, clock

    @classmethod
    def from_vehicle(cls, vehicle, clock: Callable[[], float] = time.monotonic) -> RcTeleop:
        """The bridge's MAVLink link; TeleopError where the sticks cannot be read."""
        from firmware_bridge.mavlink_backend import MavlinkLink

        link = vehicle.link
        if not isinstance(link, MavlinkLink):
            raise TeleopError("--teleop rc reads the transmitter from ArduPilot's RC_CHANNELS: "
                              "it needs vehicle.backend = \"mavlink\"")
        cfg = link.cfg
        if cfg.command_style in ("rc_override", "manual_control"):
            raise TeleopError(f"--teleop rc with command_style {cfg.command_style!r}: the "
                              "bridge's own MANUAL inputs would replace the transmitter's "
                              "sticks in RC_CHANNELS; use command_style = \"velocity\"")
        link.request_rc_channels(RC_RATE_HZ)
        return cls(link.rc_sticks, cfg, vehicle.cfg.limits.speed_max_mps, clock)

    def read(self, now: float, snap) -> TeleopInput:
        rc = self.sticks()
        c = self.cfg
        if rc is None:
            return TeleopInput(self.name, Command(0.0, 0.0), None, lost=True)
        steer, throttle = rc.channel(c.steering_channel), rc.channel(c.throttle_channel)
        raw = {"steering_pwm": float(steer or 0), "throttle_pwm": float(throttle or 0),
               "rssi": float(rc.rssi), "chancount": float(rc.chancount)}
        if steer is None or throttle is None or self.clock() - rc.t > RC_STALE_S:
            return TeleopInput(self.name, Command(0.0, 0.0), rc.t, raw, lost=True)
        steering, speed = c.sticks_command(steer, throttle, self.speed_max_mps)
        return TeleopInput(self.name, Command(steering, speed), rc.t, raw)

    def close(self) -> None:
        pass


# evdev absolute axes: left stick x steers, right trigger / left stick y drives
AXIS_STEER = "ABS_X"
AXIS_THROTTLE = "ABS_RZ"
AXIS_BRAKE = "ABS_Z"


def axis_norm(value: int, lo: int, hi: int) -> float:
    """An evdev axis reading to -1..1 (the middle of its range is 0)."""
    mid, half = (lo + hi) / 2.0, (hi - lo) / 2.0
    return min(max((value - mid) / half, -1.0), 1.0) if half > 0 else 0.0


class GamepadTeleop:
    """A joystick through evdev (``pip install evdev``): left stick steers, the right trigger
    drives forward, the left trigger brakes (speed = max(0, RT - LT) x the speed limit)."""

    name = "gamepad"

    def __init__(self, events: Callable[[], list[tuple[str, float]]], steering_max_rad: float,
                 speed_max_mps: float, clock: Callable[[], float] = time.monotonic) -> None:
        self.events, self.clock = events, clock
        self.steering_max_rad, self.speed_max_mps = steering_max_rad, speed_max_mps
        self.axes = {AXIS_STEER: 0.0, AXIS_THROTTLE: -1.0, AXIS_BRAKE: -1.0}
        self.t_input: float | None = None
        self.lost = False

    @classmethod
    def open(cls, limits=None, path: str | None = None) -> GamepadTeleop:
        try:
            import evdev
        except ImportError:
            raise TeleopError("--teleop gamepad needs the evdev package (Linux): "
                              "pip install evdev") from None
        paths = [path] if path else evdev.list_devices()
        pads = [evdev.InputDevice(p) for p in paths]
        pads = [d for d in pads if evdev.ecodes.EV_ABS in d.capabilities()]
        if not pads:
            raise TeleopError("--teleop gamepad: no joystick found under /dev/input "
                              "(plugged in? readable by this user: the 'input' group)")
        pad = pads[0]
        ranges = {evdev.ecodes.ABS[c] if isinstance(evdev.ecodes.ABS[c], str)
                  else evdev.ecodes.ABS[c][0]: (i.min, i.max)
                  for c, i in pad.capabilities()[evdev.ecodes.EV_ABS]}

        def events() -> list[tuple[str, float]]:
            out = []
            try:
                for e in pad.read():
                    name = evdev.ecodes.ABS.get(e.code) if e.type == evdev.ecodes.EV_ABS else None
                    name = name[0] if isinstance(name, list) else name
                    if name in ranges:
                        out.append((name, axis_norm(e.value, *ranges[name])))
            except BlockingIOError:
                pass
            return out

        steer = limits.steering_max_rad if limits else 0.45
        speed = limits.speed_max_mps if limits else 1.5
        return cls(events, steer, speed)

    def read(self, now: float, snap) -> TeleopInput:
        try:
            for name, value in self.events():
                self.axes[name] = value
                self.t_input = self.clock()
        except OSError:  # unplugged: hold the car
            self.lost = True
        a = self.axes
        steering = -a[AXIS_STEER] * self.steering_max_rad  # stick right: turn right
        speed = max(0.0, (a[AXIS_THROTTLE] - a[AXIS_BRAKE]) / 2.0) * self.speed_max_mps
        return TeleopInput(self.name, Command(steering, speed), self.t_input, dict(a),
                           lost=self.lost)

    def close(self) -> None:
        pass
