"""Typed bridge configuration (pydantic v2), loaded from a TOML file or a plain dict.

Every field has a default that drives the twin out of the box; a car profile overrides what its
hardware needs. A value that cannot work is rejected at load time with the field's name.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from firmware_bridge.errors import BridgeError
from firmware_bridge.geometry import DEFAULT_LIMITS

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - exercised on 3.10 only
    import tomli as tomllib

CommandStyle = Literal["velocity", "attitude", "rc_override", "manual_control"]
#: the styles in which the firmware closes the speed loop (GUIDED); the others are open-loop throttle
CLOSED_LOOP_STYLES = ("velocity", "attitude")
MotorMode = Literal["rpm", "duty", "current"]


class ConfigError(BridgeError):
    """A bridge setting that is missing, malformed or inconsistent; the message names it."""


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class Limits(_Model):
    """What the bridge lets through, whatever the agent asks: the last software line of safety.
    The range defaults to the car's own (``geometry.DEFAULT_LIMITS``); the slew, acceleration and
    braking limits are the bridge's, gentler than what the car can do."""

    steering_max_rad: float = Field(DEFAULT_LIMITS.steering_max_rad, gt=0, le=1.0,
                                    description="largest wheel angle, rad")
    speed_max_mps: float = Field(DEFAULT_LIMITS.speed_max_mps, gt=0, le=20.0,
                                 description="highest forward speed, m/s")
    speed_min_mps: float = Field(
        0.0, le=0.0,
        description="most negative speed, m/s; 0 = no reverse")
    steering_slew_rad_s: float = Field(3.2, gt=0, description="servo slew limit, rad/s")
    accel_mps2: float = Field(2.5, gt=0, description="speed magnitude may grow this fast, m/s^2")
    decel_mps2: float = Field(
        4.0, gt=0,
        description="speed magnitude may shrink this fast (braking), m/s^2")


class RcChannel(_Model):
    """An ArduPilot RCn_MIN/TRIM/MAX triple and RCn_DZ in microseconds; must match the
    autopilot's values (the bridge checks the dead zone at arm)."""

    min: int = Field(1100, ge=800, le=2200, description="RCn_MIN, microseconds")
    trim: int = Field(1500, ge=800, le=2200, description="RCn_TRIM, microseconds")
    max: int = Field(1900, ge=800, le=2200, description="RCn_MAX, microseconds")
    dead_zone: int = Field(
        30, ge=0, le=200,
        description="RCn_DZ, microseconds: the autopilot reads a pulse this close to trim as "
                    "centre, so the bridge sends past it (Rover's default is 30 on steering "
                    "and throttle)")

    @model_validator(mode="after")
    def _ordered(self) -> RcChannel:
        if not self.min < self.trim < self.max:
            raise ValueError(f"need min < trim < max, got {self.min}/{self.trim}/{self.max}")
        if self.dead_zone >= min(self.max - self.trim, self.trim - self.min):
            raise ValueError(f"dead_zone {self.dead_zone} leaves no travel around trim "
                             f"{self.min}/{self.trim}/{self.max}")
        return self

    def pulse(self, norm: float, steps: int = 0) -> int:
        """-1..1 to PWM around trim, past the dead zone: the inverse of ArduPilot's
        RC_Channel::pwm_to_angle_dz, so that a small command is not read as centre. With
        ``steps`` (the autopilot reads the channel in whole 1/steps, truncated toward 0: Rover's
        throttle in percent), the command is rounded to a step and sent at that step's middle,
        so the autopilot reads exactly that step."""
        n = min(max(norm, -1.0), 1.0)
        if steps:
            k = round(abs(n) * steps)
            n = 0.0 if k == 0 else math.copysign(min((k + 0.5) / steps, 1.0), n)
        if n == 0.0:
            return self.trim
        dz = self.dead_zone
        if n > 0:
            return int(round(self.trim + dz + n * (self.max - self.trim - dz)))
        return int(round(self.trim - dz + n * (self.trim - self.min - dz)))

    def norm(self, pwm: float, trim: float | None = None, steps: int = 0) -> float:
        """PWM to -1..1 as the autopilot reads it (pwm_to_angle_dz; a transmitter's stick):
        the inverse of ``pulse``. ``trim`` replaces RCn_TRIM (a calibration's search);
        ``steps``: read in whole 1/steps, truncated toward 0, in the autopilot's integers."""
        trim = self.trim if trim is None else trim
        dz = self.dead_zone
        if abs(pwm - trim) <= dz:
            return 0.0
        hi, lo = trim + dz, trim - dz
        p = min(max(pwm, self.min), self.max)
        if steps:
            if p > hi:
                return (steps * int(round(p - hi)) // int(round(self.max - hi))) / steps
            return -(steps * int(round(lo - p)) // int(round(lo - self.min))) / steps
        n = (p - hi) / (self.max - hi) if p > hi else (p - lo) / (lo - self.min)
        return min(max(n, -1.0), 1.0)


class Failsafes(_Model):
    """What the autopilot does by itself when the bridge goes silent: set at connect, read back.

    Rover's GCS failsafe fires FS_GCS_TIMEOUT after the last heartbeat from MAV_GCS_SYSID, waits
    FS_TIMEOUT more, then runs FS_ACTION (Hold) and clears RC overrides. Both timeouts have
    firmware minimums (2 s and 1 s), so this is the slow floor under the bridge's own watchdog
    and under the deadman script (``firmware_bridge install-deadman``). Hold only coasts, so the
    default 3 + 1 s lets GUIDED's own 3 s target timeout brake the car first (measured on SITL:
    2 + 1 s switched to Hold in the middle of that braking).
    """

    configure: bool = Field(
        True,
        description="set FS_GCS_ENABLE/FS_GCS_TIMEOUT/FS_TIMEOUT/FS_ACTION at connect and refuse "
                    "to drive unless the vehicle echoes them")
    gcs_timeout_s: float = Field(
        3.0, ge=2.0, le=120.0,
        description="FS_GCS_TIMEOUT: heartbeat silence before the GCS failsafe condition, s")
    timeout_s: float = Field(
        1.0, ge=1.0, le=100.0,
        description="FS_TIMEOUT: how long the condition must last before FS_ACTION, s")


class MavlinkConfig(_Model):
    """ArduPilot Rover over MAVLink: the bridge is a GCS (sysid 255 = Rover's MAV_GCS_SYSID)."""

    url: str = "udpout:127.0.0.1:14550"
    command_style: CommandStyle = Field(
        "velocity",
        description='"velocity" (GUIDED, SET_POSITION_TARGET_LOCAL_NED: the firmware holds the '
                    'speed), "attitude" (GUIDED, SET_ATTITUDE_TARGET), or the open-loop MANUAL '
                    'styles "rc_override" and "manual_control"')
    source_system: int = Field(
        255, ge=1, le=255,
        description="our MAVLink system id (Rover's MAV_GCS_SYSID, usually 255)")
    source_component: int = Field(
        190, ge=0, le=255,
        description="our MAVLink component id (190 = mission planner)")
    wp_speed_mps: float = Field(
        2.0, gt=0,
        description="Rover WP_SPEED, m/s: the GUIDED speed ceiling (attitude: thrust 1)")
    read_wp_speed: bool = Field(True, description="read WP_SPEED from the vehicle when connecting")
    steering_channel: int = Field(
        1, ge=1, le=8,
        description="RC channel of the steering (RCMAP_ROLL)")
    throttle_channel: int = Field(
        3, ge=1, le=8,
        description="RC channel of the throttle (RCMAP_THROTTLE)")
    rc_steering: RcChannel = Field(
        RcChannel(),
        description="steering channel's RCn_MIN/TRIM/MAX/DZ, microseconds")
    rc_throttle: RcChannel = Field(
        RcChannel(),
        description="throttle channel's RCn_MIN/TRIM/MAX/DZ, microseconds")
    rc_full_steering_rad: float = Field(
        0.45, gt=0,
        description="wheel angle at full steering stick, rad")
    rc_full_throttle_mps: float | None = Field(
        None, gt=0,
        description="speed at full throttle stick, m/s, as measured by `calib actuators`; "
                    "none = uncalibrated: throttle is capped at uncalibrated_throttle_max")
    throttle_steps: int = Field(
        100, ge=0,
        description="the autopilot reads the throttle in whole 1/throttle_steps of the stick, "
                    "truncated toward 0 (Rover: percent; measured on SITL 4.7): the bridge "
                    "rounds to a step and sends its middle; 0 = continuous")
    uncalibrated_throttle_max: float = Field(
        0.08, gt=0, le=0.5,
        description="open-loop styles before calibration: the throttle stick fraction (past "
                    "RCn_DZ) that the speed limit maps to (MANUAL is open loop: on Rover SITL "
                    "4.7, 6 % held 0.95 m/s, 8 % 1.55 m/s, 10 % 1.95 m/s, 15 % 2.75 m/s)")
    connect_timeout_s: float = Field(
        5.0, gt=0,
        description="wait this long for the first HEARTBEAT, s")
    heartbeat_hz: float = Field(
        10.0, ge=1.0, le=50.0,
        description="our HEARTBEAT rate, Hz: the deadman script watches it (silence 0.5 s)")
    heartbeat_timeout_s: float = Field(
        3.0, gt=0,
        description="HEARTBEAT silence that means the link is lost, s")
    ack_timeout_s: float = Field(1.5, gt=0, description="wait this long for a COMMAND_ACK, s")
    rc_override_time_s: float | None = Field(
        0.5, gt=0,
        description="RC_OVERRIDE_TIME pushed for the rc_override/manual_control styles, s (must "
                    "exceed watchdog_s); none leaves the autopilot's value")
    failsafes: Failsafes = Field(Failsafes(), description="the autopilot's GCS failsafe")
    set_firmware_decel: bool = Field(
        True,
        description="GUIDED styles: write ATC_DECEL_MAX = limits.decel_mps2 at connect, so the "
                    "firmware brakes a stopped or expired target as hard as the limits allow "
                    "(ArduPilot's 0 means ATC_ACCEL_MAX, 1 m/s^2: 4 s to stop after a SIGKILL)")
    telemetry_hz: float = Field(
        10.0, gt=0, le=50,
        description="telemetry stream rate asked of the autopilot, Hz")
    battery_hz: float = Field(
        2.0, gt=0, le=50,
        description="battery status rate asked of the autopilot, Hz")

    @model_validator(mode="after")
    def _channels(self) -> MavlinkConfig:
        if self.steering_channel == self.throttle_channel:
            raise ValueError("steering_channel and throttle_channel must differ")
        return self

    @property
    def closed_loop(self) -> bool:
        return self.command_style in CLOSED_LOOP_STYLES

    def throttle_stick(self, speed_mps: float, speed_max_mps: float) -> float:
        """-1..1 throttle stick for a speed in the open-loop styles: linear in the calibrated
        full-stick speed, or, uncalibrated, the speed limit at ``uncalibrated_throttle_max``."""
        if self.rc_full_throttle_mps is not None:
            n = speed_mps / self.rc_full_throttle_mps
        else:
            n = speed_mps / speed_max_mps * self.uncalibrated_throttle_max
        return min(max(n, -1.0), 1.0)

    def stick_speed(self, stick: float, speed_max_mps: float) -> float:
        """The speed a -1..1 throttle stick asks for: the inverse of ``throttle_stick``."""
        if self.rc_full_throttle_mps is not None:
            return stick * self.rc_full_throttle_mps
        return stick / self.uncalibrated_throttle_max * speed_max_mps

    def sticks_command(self, steer_pwm: int, throttle_pwm: int, speed_max_mps: float
                       ) -> tuple[float, float]:
        """(steering_rad, speed_mps) of the transmitter's two sticks, through the profile's RC
        calibration: the inverse of what the rc_override style sends (right stick = right turn,
        a negative ``steering_rad``)."""
        steering = -self.rc_steering.norm(steer_pwm) * self.rc_full_steering_rad
        stick = self.rc_throttle.norm(throttle_pwm, steps=self.throttle_steps)
        return steering, self.stick_speed(stick, speed_max_mps)


class VescConfig(_Model):
    """One VESC on a CAN bus driving the motor and the steering servo (servo output enabled)."""

    url: str = "can:virtual:vesc0"
    vesc_id: int = Field(0, ge=0, le=254, description="the VESC's CAN id")
    sender_id: int = Field(254, ge=0, le=255, description="our id in PROCESS_SHORT_BUFFER frames")
    motor_mode: MotorMode = Field("rpm", description='"rpm", "duty" or "current" motor control')
    erpm_per_mps: float = Field(
        4614.0,
        description="electrical RPM per m/s (pole pairs, gearing, wheel size)")
    speed_at_full_duty_mps: float = Field(1.5, gt=0, description="speed at duty 1.0, m/s")
    servo_gain: float = Field(-0.75, description="servo position per radian of wheel angle")
    servo_offset: float = Field(
        0.5, ge=0, le=1,
        description="servo position for straight ahead (0..1)")
    servo_min: float = Field(0.15, ge=0, le=1, description="lowest servo position (0..1)")
    servo_max: float = Field(0.85, ge=0, le=1, description="highest servo position (0..1)")
    current_kp_a_per_mps: float = Field(
        10.0, gt=0,
        description="current-mode speed loop gain, A per m/s")
    current_max_a: float = Field(20.0, gt=0, description="largest motor current, A")
    brake_current_a: float = Field(
        10.0, ge=0,
        description="brake current used as neutral in current mode, A")
    bitrate: int | None = Field(
        500000,
        description="CAN bitrate for interfaces that take one, bit/s")
    connect_timeout_s: float = Field(
        2.0, gt=0,
        description="wait this long for the first STATUS frame, s")
    status_timeout_s: float = Field(
        0.5, gt=0,
        description="STATUS silence that means the link is lost, s")
    arm_min_battery_V: float | None = Field(
        None, gt=0,
        description="refuse to arm below this battery voltage, V")

    @model_validator(mode="after")
    def _servo(self) -> VescConfig:
        if not self.servo_min < self.servo_max:
            raise ValueError("need servo_min < servo_max")
        if not self.servo_min <= self.servo_offset <= self.servo_max:
            raise ValueError("servo_offset must lie within [servo_min, servo_max]")
        if self.servo_gain == 0 or self.erpm_per_mps == 0:
            raise ValueError("servo_gain and erpm_per_mps must be non-zero")
        return self


class OverspeedGuard(_Model):
    """Trip the e-stop when the measured speed runs away from what the bridge allows or asked.

    Open-loop throttle, a wrong calibration or a failing speed loop all show as the same thing:
    the telemetry speed above the limit, or above every command of the last ``window_s``
    (braking from a higher command is not a runaway), by ``margin_mps`` for ``time_s``.
    """

    enabled: bool = Field(True, description="watch the measured speed")
    margin_mps: float = Field(
        0.5, gt=0,
        description="allowed excess over the limit and over the recent commands, m/s")
    time_s: float = Field(0.2, gt=0, le=2.0, description="how long the excess must last, s")
    window_s: float = Field(
        3.0, gt=0,
        description="the commands of this past window bound the speed (coasting/braking), s")
    stale_s: float = Field(
        0.5, gt=0,
        description="a speed reading older than this is not judged, s")


class BridgeConfig(_Model):
    """The whole bridge: which link, the limits and watchdog shared by both backends."""

    link: Literal["mavlink", "can"] = "mavlink"
    limits: Limits = Field(
        Limits(),
        description="what the bridge lets through, whatever the agent asks")
    watchdog_s: float = Field(
        0.25, gt=0, le=2.0,
        description="no fresh command for this long -> the bridge sends neutral, s")
    rate_hz: float = Field(
        50.0, ge=5, le=200,
        description="command send rate to the vehicle, Hz (a VESC wants ~50)")
    stop_before_disarm_s: float = Field(
        3.0, ge=0, le=10,
        description="disarm and close first stream neutral until the car is measured at rest, "
                    "for at most this long: disarmed, a moving car coasts (0: disarm at once), s")
    overspeed: OverspeedGuard = Field(
        OverspeedGuard(),
        description="e-stop on a measured speed above the limit or the commands")
    mavlink: MavlinkConfig = Field(
        MavlinkConfig(),
        description='ArduPilot Rover settings (used when backend = "mavlink")')
    vesc: VescConfig = Field(VescConfig(), description='VESC settings (used when backend = "can")')

    @model_validator(mode="after")
    def _layered(self) -> BridgeConfig:
        fw = self.mavlink.rc_override_time_s
        if fw is not None and fw <= self.watchdog_s:
            raise ValueError(f"mavlink.rc_override_time_s ({fw}) must exceed watchdog_s "
                             f"({self.watchdog_s}): the bridge must stop the car first")
        return self

    def with_url(self, link: str, url: str | None) -> BridgeConfig:
        """A copy that uses ``link`` and, when given, ``url`` for it (the CLI's --link/--url)."""
        data = self.model_dump()
        data["link"] = link
        if url is not None:
            data["mavlink" if link == "mavlink" else "vesc"]["url"] = url
        return BridgeConfig.model_validate(data)


def config_from_dict(data: dict[str, Any]) -> BridgeConfig:
    """Validate a plain dict; errors name the field, e.g. ``limits.speed_max_mps``."""
    try:
        return BridgeConfig.model_validate(data)
    except ValidationError as e:
        first = e.errors()[0]
        where = ".".join(str(p) for p in first["loc"]) or "config"
        raise ConfigError(f"bridge config: {where}: {first['msg']}") from None


def load_config(path: str | Path | None = None) -> BridgeConfig:
    """Defaults, or a TOML file whose tables mirror the models ([limits], [mavlink], [vesc])."""
    if path is None:
        return BridgeConfig()
    p = Path(path)
    try:
        data = tomllib.loads(p.read_text())
    except FileNotFoundError:
        raise ConfigError(f"bridge config {p} not found") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"bridge config {p} is not valid TOML: {e}") from None
    return config_from_dict(data.get("bridge", data))
