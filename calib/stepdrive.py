"""Driving the actuator step tests through the bridge, with its safety layer on.

Each phase connects a ``firmware_bridge`` vehicle with a *calibration configuration*: the car's
own, except that the command-to-actuator mapping is one whose raw values are known exactly (a
servo range, RC pulses across the full stick), the speed clamp is ``--max-speed``, and the slew
and acceleration limits are opened so that the car's own limits show. Everything else of the
safety layer stays: speed clamp, 250 ms watchdog, latched e-stop, neutral then disarm on exit.
On top, while driving, any of these e-stops the car and aborts (nothing is written):

- a key on the terminal (``e``, space or ``q``), or Ctrl-C;
- the measured speed above 1.3 x ``--max-speed`` (a badly wrong speed map);
- the car farther than ``--area-m`` from where it started;
- the pose source silent for 0.5 s (and nothing moves before its first pose).

A plan is a list of held commands (``Segment``). First the speed steps, on a gentle fixed curve
(30 % of the range to one side, so they stay on a circle of a few metres), from standstill to
each speed and back, which also gives acceleration and braking; then the steering sweep holds
each raw position for ``hold_s`` at a slow speed, in the order that keeps the car, by the
profile's current guess of its steering, closest to its start (``order_near_start``). On the
twin the default plan (34 s) stayed within 4.7 m of its start with the tests' mis-calibrated car
and 3.6 m with a car that matches the defaults; ``--area-m`` defaults to 6.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import select
import socket
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from calib.common import CalibError, progress
from calib.recording import Sample, Timeline
from firmware_bridge.config import BridgeConfig
from firmware_bridge.geometry import curvature

OPEN_SLEW = 50.0  # rad/s and m/s^2: the bridge's own slew limits out of the way
OVERSPEED = 1.3
STEPS_STEER = 0.3  # calibration steering of the speed steps: 30 % of the range, a gentle curve
GUIDED_STEER_RAD = 0.2  # GUIDED speed steps circle at this wheel angle (radius ~1.6 m)
WHEELBASE_M = 0.325  # for planning only: the nominal path needs no precision
POSE_SILENCE_S = 0.5  # a pose source silent this long while driving e-stops the car
TELEMETRY_HZ = 50.0  # the autopilot's pose and speed as often as the bridge may ask


@dataclass(frozen=True)
class Segment:
    steering: float  # rad, in the calibration mapping
    speed: float  # m/s
    seconds: float


@dataclass(frozen=True)
class PlanSettings:
    max_speed: float = 1.0
    sweep_speed: float = 0.4
    points: int = 11
    hold_s: float = 2.0
    brake_s: float = 1.5
    speed_fractions: tuple[float, ...] = (0.5, 0.75, 1.0)


# -- calibration configurations and plans ---------------------------------------------------

def _with(cfg: BridgeConfig, **changes: dict[str, Any]) -> BridgeConfig:
    data = cfg.model_dump()
    for table, values in changes.items():
        data[table].update(values)
    return BridgeConfig.model_validate(data)


def _open_limits(cfg: BridgeConfig, max_speed: float) -> dict[str, float]:
    return {"steering_max_rad": 1.0, "speed_max_mps": min(max_speed, cfg.limits.speed_max_mps),
            "steering_slew_rad_s": OPEN_SLEW, "accel_mps2": OPEN_SLEW, "decel_mps2": OPEN_SLEW}


def _speed_steps(steer: float, s: PlanSettings) -> list[Segment]:
    out = [Segment(steer, 0.0, s.brake_s)]
    for f in s.speed_fractions:
        out += [Segment(steer, f * s.max_speed, s.hold_s), Segment(steer, 0.0, s.brake_s)]
    return out


Pose = tuple[float, float, float]  # x, y, yaw of the car relative to where it started
START: Pose = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class Phase:
    name: str  # "vesc", "rc" or "guided"
    config: BridgeConfig  # the calibration configuration it drives with
    segments: list[Segment]
    end: Pose  # where the car should be after it, by the profile's current guesses


def vesc_plan(cfg: BridgeConfig, servo_range: tuple[float, float], s: PlanSettings,
              start: Pose = START) -> Phase:
    """Servo positions across ``servo_range`` and speed steps; steering 1 rad <-> range edge."""
    lo, hi = servo_range
    sign = -1.0 if cfg.vesc.servo_gain < 0 else 1.0
    gain, offset = sign * (hi - lo) / 2, (hi + lo) / 2
    cal = _with(cfg, limits=_open_limits(cfg, s.max_speed),
                vesc={"servo_gain": gain, "servo_offset": offset, "servo_min": lo,
                      "servo_max": hi})
    v = cfg.vesc

    def nominal(steering: float) -> float:  # the wheel angle the profile's guess expects
        servo = offset + gain * steering
        return _clip((servo - v.servo_offset) / v.servo_gain, cfg.limits.steering_max_rad)

    steer = [(p - offset) / gain for p in np.linspace(lo, hi, s.points)]
    return _phase("vesc", cal, steer, nominal, s, start)


def rc_plan(cfg: BridgeConfig, s: PlanSettings, start: Pose = START) -> Phase:
    """Steering pulses across RCn_MIN..MAX (1 rad = full stick) and throttle steps. An
    uncalibrated throttle keeps the profile's map (its speed limit at the uncalibrated cap):
    ``--max-speed`` below that limit then means a smaller stick, not the whole cap."""
    m = cfg.mavlink
    cap = m.uncalibrated_throttle_max * min(1.0, s.max_speed / cfg.limits.speed_max_mps)
    cal = _with(cfg, limits=_open_limits(cfg, s.max_speed),
                mavlink={"command_style": "rc_override", "rc_full_steering_rad": 1.0,
                         "telemetry_hz": TELEMETRY_HZ, "uncalibrated_throttle_max": cap})
    full = m.rc_full_steering_rad
    return _phase("rc", cal, list(np.linspace(-1.0, 1.0, s.points)), lambda st: st * full, s,
                  start)


def guided_plan(cfg: BridgeConfig, s: PlanSettings, start: Pose = START) -> Phase:
    """SET_ATTITUDE_TARGET speeds on a circle, thrust = speed / the profile's WP_SPEED (not
    re-read from the vehicle, so that the thrust sent is known)."""
    limits = _open_limits(cfg, min(s.max_speed, cfg.mavlink.wp_speed_mps))
    cal = _with(cfg, limits=limits, mavlink={"command_style": "attitude",
                                             "read_wp_speed": False,
                                             "telemetry_hz": TELEMETRY_HZ})
    top = limits["speed_max_mps"]
    segs = [Segment(GUIDED_STEER_RAD, f * top, s.hold_s) for f in s.speed_fractions[-2:]]
    segs.append(Segment(GUIDED_STEER_RAD, 0.0, s.brake_s))
    _, end = _sweep_path(segs, start, lambda st: st, WHEELBASE_M)
    return Phase("guided", cal, segs, end)


def _clip(value: float, limit: float) -> float:
    return max(-limit, min(limit, value))


def _phase(name: str, cal: BridgeConfig, steer: Sequence[float],
           nominal: Callable[[float], float], s: PlanSettings, start: Pose) -> Phase:
    """The speed steps (on their gentle circle), then the sweep's holds ordered to stay near
    the start."""
    speed = min(s.sweep_speed, s.max_speed)
    first = _speed_steps(STEPS_STEER, s)
    _, pose = _sweep_path(first, start, nominal, WHEELBASE_M)
    blocks = [[Segment(d, speed, s.hold_s)] for d in steer]
    ordered = order_near_start(blocks, nominal, WHEELBASE_M, pose)
    segments = first + [seg for block in ordered for seg in block]
    _, end = _sweep_path(segments, start, nominal, WHEELBASE_M)
    return Phase(name, cal, segments, end)


def order_near_start(blocks: list[list[Segment]], nominal: Callable[[float], float],
                     wheelbase_m: float, pose: Pose = START) -> list[list[Segment]]:
    """Greedy: next, the block whose path (bicycle model, the nominal wheel angles) keeps the
    car closest to where it started; the sweep then curls instead of wandering off."""
    left, out = list(blocks), []
    while left:
        scored = [(_sweep_path(b, pose, nominal, wheelbase_m), i) for i, b in enumerate(left)]
        (_, end), i = min(scored, key=lambda c: (c[0][0], math.hypot(*c[0][1][:2]), c[1]))
        pose = end
        out.append(left.pop(i))
    return out


def _sweep_path(block: Sequence[Segment], pose: Pose, nominal: Callable[[float], float],
                wheelbase_m: float) -> tuple[float, Pose]:
    """(farthest distance from the start along the block's path, the pose at its end)."""
    x, y, yaw = pose
    reach = math.hypot(x, y)
    for seg in block:
        kappa = float(curvature(nominal(seg.steering), wheelbase_m))
        n = 20
        step = seg.speed * seg.seconds / n
        for _ in range(n):
            yaw += kappa * step
            x, y = x + step * math.cos(yaw), y + step * math.sin(yaw)
            reach = max(reach, math.hypot(x, y))
    return reach, (x, y, yaw)


def phases_for(cfg: BridgeConfig, s: PlanSettings, servo_range: tuple[float, float]
               ) -> list[Phase]:
    """This car's phases, each planned from where the previous one should end: a VESC's one;
    a Rover's GUIDED speed circle (when it drives with the attitude style) then RC override."""
    if cfg.link == "can":
        return [vesc_plan(cfg, servo_range, s)]
    out = [guided_plan(cfg, s)] if cfg.mavlink.command_style == "attitude" else []
    out.append(rc_plan(cfg, s, out[-1].end if out else START))
    return out


def plan_seconds(plan: Sequence[Segment] | Phase) -> float:
    segments = plan.segments if isinstance(plan, Phase) else plan
    return sum(seg.seconds for seg in segments)


# -- pose sources ---------------------------------------------------------------------------

@dataclass(frozen=True)
class PoseReading:
    t: float
    x: float
    y: float
    yaw: float
    speed: float | None = None


class PoseSource(Protocol):
    def read(self) -> PoseReading | None: ...

    def close(self) -> None: ...


class TelemetryPoses:
    """The bridge's own pose and speed (an ArduPilot Rover's EKF; a VESC has none)."""

    def __init__(self, vehicle: Any) -> None:
        self.vehicle = vehicle

    def read(self) -> PoseReading | None:
        tel = self.vehicle.telemetry()
        p = tel.pose
        if p is None:
            return None
        return PoseReading(p.t, p.x, p.y, p.yaw, tel.speed_mps)

    def close(self) -> None:
        pass


class UdpPoses:
    """Poses from an external tracker: JSON datagrams ``{"x", "y", "yaw"[, "t"][, "speed"]}``
    (metres, radians ENU; ``t`` the tracker's seconds, else the receive time)."""

    def __init__(self, address: str) -> None:
        host, _, port = address.rpartition(":")
        try:
            self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            self.sock.bind((host or "0.0.0.0", int(port)))
        except (OSError, ValueError) as e:
            raise CalibError(f"--poses udp:{address}: cannot listen there ({e})") from None
        self.sock.settimeout(0.2)
        self.address = self.sock.getsockname()
        self._latest: PoseReading | None = None
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self.bad = 0
        threading.Thread(target=self._run, daemon=True).start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                data = self.sock.recv(4096)
            except TimeoutError:
                continue
            except OSError:
                return
            try:
                d = json.loads(data)
                r = PoseReading(float(d.get("t", time.monotonic())), float(d["x"]),
                                float(d["y"]), float(d["yaw"]),
                                None if d.get("speed") is None else float(d["speed"]))
            except (ValueError, KeyError, TypeError):
                self.bad += 1
                continue
            with self._lock:
                self._latest = r

    def read(self) -> PoseReading | None:
        with self._lock:
            return self._latest

    def close(self) -> None:
        self._stop.set()
        self.sock.close()


# -- guards ---------------------------------------------------------------------------------

class EstopKeys:
    """Watches the terminal for e, space or q (cbreak mode); absent without a terminal."""

    KEYS = ("e", " ", "q")

    def __init__(self) -> None:
        self._old = None
        self.active = False
        with contextlib.suppress(OSError, ValueError, ImportError):
            import termios
            import tty

            fd = sys.stdin.fileno()
            if os.isatty(fd):
                self._old = termios.tcgetattr(fd)
                tty.setcbreak(fd)
                self.active = True

    def pressed(self) -> bool:
        if not self.active:
            return False
        fd = sys.stdin.fileno()
        hit = False
        while select.select([fd], [], [], 0)[0]:
            hit |= os.read(fd, 1).decode(errors="ignore") in self.KEYS
        return hit

    def close(self) -> None:
        if self._old is not None:
            import termios

            termios.tcsetattr(sys.stdin.fileno(), termios.TCSADRAIN, self._old)
            self._old = None


@dataclass
class Guards:
    max_speed: float
    area_m: float | None
    keys: Any = None  # EstopKeys or None
    origin: tuple[float, float] | None = None
    _track: list[tuple[float, float, float]] = field(default_factory=list)

    def check(self, reading: PoseReading | None, speed: float | None) -> str | None:
        """Why the car must stop now, or None. Without a measured speed, the poses give one."""
        if self.keys is not None and self.keys.pressed():
            return "e-stop key pressed"
        if reading is not None and reading.speed is None:
            speed = self._pose_speed(reading, speed)
        if speed is not None and abs(speed) > OVERSPEED * self.max_speed:
            return (f"measured speed {abs(speed):.2f} m/s exceeds {OVERSPEED} x --max-speed: "
                    "the speed map is far off; lower --max-speed and retry")
        if reading is not None and self.area_m is not None:
            if self.origin is None:
                self.origin = (reading.x, reading.y)
            d = math.hypot(reading.x - self.origin[0], reading.y - self.origin[1])
            if d > self.area_m:
                return f"the car left the test area ({d:.1f} m > --area-m {self.area_m:g})"
        return None

    def _pose_speed(self, r: PoseReading, fallback: float | None) -> float | None:
        """Speed over the last >= 0.25 s of poses (the larger of it and ``fallback``)."""
        if not self._track or self._track[-1][0] != r.t:
            self._track.append((r.t, r.x, r.y))
        while len(self._track) > 2 and r.t - self._track[1][0] >= 0.25:
            self._track.pop(0)
        t0, x0, y0 = self._track[0]
        if r.t - t0 < 0.25:
            return fallback
        v = math.hypot(r.x - x0, r.y - y0) / (r.t - t0)
        return v if fallback is None else max(v, abs(fallback))


# -- driving --------------------------------------------------------------------------------

def drive(vehicle: Any, timeline: Timeline, plan: Sequence[Segment], poses: PoseSource,
          guards: Guards, rate_hz: float = 50.0, show: bool = False,
          clock: Callable[[], float] = time.monotonic, first_pose_s: float = 5.0) -> Timeline:
    """Wait for a first pose, arm, hold each segment's command at ``rate_hz`` recording a
    sample per new pose, then stop; on a guard's reason (or a pose source gone silent for
    ``POSE_SILENCE_S``): e-stop and CalibError."""
    _first_pose(poses, clock, first_pose_s)
    vehicle.arm()
    bar = progress(total=plan_seconds(plan), desc=f"step test ({timeline.phase})",
                   enabled=show, unit="s")
    last_t, heard = None, clock()
    try:
        for seg in plan:
            for _ in _ticks(seg.seconds, rate_hz, clock):
                vehicle.command(seg.steering, seg.speed)
                reading = poses.read()
                tel = vehicle.telemetry()
                speed = reading.speed if reading is not None and reading.speed is not None \
                    else tel.speed_mps
                if reading is not None and reading.t != last_t:
                    last_t, heard = reading.t, clock()
                    timeline.samples.append(Sample(reading.t, seg.steering, seg.speed,
                                                   reading.x, reading.y, reading.yaw,
                                                   reading.speed, tel.speed_mps))
                reason = guards.check(reading, speed)
                if reason is None and clock() - heard > POSE_SILENCE_S:
                    reason = f"no new pose for {POSE_SILENCE_S:g} s (the tracker went silent)"
                if reason:
                    vehicle.estop()
                    raise CalibError(f"e-stop: {reason}; nothing written")
            bar.update(seg.seconds)
        for _ in _ticks(0.3, rate_hz, clock):
            vehicle.command(0.0, 0.0)
    except KeyboardInterrupt:
        vehicle.estop()
        raise CalibError("e-stop: interrupted; nothing written") from None
    finally:
        bar.close()
    return timeline


def _first_pose(poses: PoseSource, clock: Callable[[], float], timeout_s: float = 5.0) -> None:
    """Nothing moves before the pose source speaks: the guards need it."""
    end = clock() + timeout_s
    while poses.read() is None:
        if clock() > end:
            raise CalibError(f"no pose from the pose source within {timeout_s:g} s, so the car "
                             "was not moved (a VESC reports no pose: give --poses "
                             "udp:HOST:PORT of a tracker that is sending)")
        time.sleep(0.02)


def _ticks(seconds: float, rate_hz: float, clock: Callable[[], float]) -> Iterator[int]:
    """Drift-free ticks for ``seconds`` at ``rate_hz`` (sleeping between them)."""
    start = clock()
    period = 1.0 / rate_hz
    k = 0
    while True:
        due = start + k * period
        if due - start >= seconds:
            return
        wait = due - clock()
        if wait > 0:
            time.sleep(wait)
        yield k
        k += 1
