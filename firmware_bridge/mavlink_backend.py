"""MAVLink backend: the bridge as a ground station (sysid 255) of an ArduPilot Rover autopilot.

Protocol facts and their sources are in ``shared/notes/bridge.md`` and ``docs/bridge.md``:
pymavlink sends no heartbeats for you (we send 1 Hz HEARTBEAT ourselves, or Rover's GCS failsafe
fires); RC overrides count only from SYSID_MYGCS (255); mode changes are MAV_CMD_DO_SET_MODE with
CUSTOM_MODE_ENABLED; arming is MAV_CMD_COMPONENT_ARM_DISARM (400, 21196 forces); results come back
as COMMAND_ACK with pre-arm reasons as STATUSTEXT; telemetry rates are set per message with
MAV_CMD_SET_MESSAGE_INTERVAL (511).

Command styles (``MavlinkConfig.command_style``):
- ``velocity`` (default): SET_POSITION_TARGET_LOCAL_NED in GUIDED, body frame, forward speed and
  the bicycle model's yaw rate (yaw_rate = v tan(steer) / L): Rover's turn-rate-and-speed target,
  so the firmware closes the speed loop. Needs GUIDED (a position estimate) and armed; a target
  expires after Rover's fixed 3 s, then the firmware brakes to a stop.
- ``attitude``: SET_ATTITUDE_TARGET in GUIDED: thrust = speed / WP_SPEED, the same yaw rate.
- ``rc_override``: RC_CHANNELS_OVERRIDE in MANUAL: steering and throttle PWM from RCn_MIN/TRIM/MAX.
  Open-loop throttle (capped until ``calib actuators`` has measured it); expires after
  RC_OVERRIDE_TIME, after which MANUAL coasts.
- ``manual_control``: MANUAL_CONTROL in MANUAL: y = steering, z = throttle, -1000..1000 across the
  RC range (Rover ``handle_manual_control_axes``). Same needs and timeout as rc_override.
On connect the GCS failsafe is configured (FS_GCS_ENABLE, FS_GCS_TIMEOUT, FS_TIMEOUT, FS_ACTION
= Hold) and, for the RC styles, RC_OVERRIDE_TIME; each is read back, and only parameters the
firmware has are written. ArduPilot steers positive to the right (NED); the bridge's steering is
positive to the left.
"""

from __future__ import annotations

import contextlib
import math
import os
import re
import socket
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

os.environ.setdefault("MAVLINK20", "1")  # speak MAVLink 2 (ArduPilot's default on USB/UDP)

from pymavlink import mavutil  # noqa: E402

from firmware_bridge.backend import LinkState  # noqa: E402
from firmware_bridge.config import Limits, MavlinkConfig, RcChannel  # noqa: E402
from firmware_bridge.errors import (  # noqa: E402
    ArmRefusedError,
    BridgeError,
    CommandRefusedError,
    SilentVehicleError,
    UnsupportedVehicleError,
    UrlError,
)
from firmware_bridge.geometry import DEFAULT_GEOMETRY, CarGeometry  # noqa: E402
from firmware_bridge.schedule import RemoteClock  # noqa: E402
from firmware_bridge.vehicle import Pose, Setpoint  # noqa: E402

mavlink = mavutil.mavlink
MODE_NAMES: dict[int, str] = dict(mavutil.mode_mapping_rover)  # number -> name
ROVER_MODES: dict[str, int] = {v: k for k, v in MODE_NAMES.items()}
STYLE_MODE = {"velocity": "GUIDED", "attitude": "GUIDED", "rc_override": "MANUAL",
              "manual_control": "MANUAL"}
STYLE_MESSAGE = {"velocity": "SET_POSITION_TARGET_LOCAL_NED", "attitude": "SET_ATTITUDE_TARGET",
                 "rc_override": "RC_CHANNELS_OVERRIDE", "manual_control": "MANUAL_CONTROL"}
#: Rover's GUIDED target timeout: fixed in Rover/mode_guided.cpp (GUID_TIMEOUT is Copter's)
GUIDED_TARGET_TIMEOUT_S = 3.0
FS_ACTION_HOLD = 2.0
GCS_SYSID_PARAMS = ("MAV_GCS_SYSID", "SYSID_MYGCS")  # ArduPilot 4.7 name, then the older one
FAILSAFE_PARAMS = ("FS_GCS_ENABLE", "FS_GCS_TIMEOUT", "FS_TIMEOUT", "FS_ACTION", "RC_OVERRIDE_TIME",
                   "ATC_DECEL_MAX", "SCR_ENABLE")
#: NAMED_VALUE_FLOAT the deadman script sends at 1 Hz (firmware_bridge/deadman.lua)
DEADMAN_VALUE = "DEADMAN"
DEADMAN_STATES = {0.0: "disarmed", 1.0: "watching", 2.0: "tripped"}
ROVER_TYPES = {mavlink.MAV_TYPE_GROUND_ROVER: "rover", mavlink.MAV_TYPE_SURFACE_BOAT: "boat"}
FORCE_MAGIC = 21196
# roll rate, pitch rate and attitude ignored: body yaw rate and thrust are used (Rover reads
# bits 4/64/128; the wiki's 163 also sets THRUST_BODY_SET, which Rover ignores)
ATTITUDE_TYPE_MASK = (mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_ROLL_RATE_IGNORE
                      | mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_PITCH_RATE_IGNORE
                      | mavlink.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE)
#: SET_POSITION_TARGET_LOCAL_NED: position, acceleration and yaw ignored -> velocity and yaw
#: rate, which Rover reads as a turn-rate-and-speed target (acceleration must be ignored)
VELOCITY_TYPE_MASK = (mavlink.POSITION_TARGET_TYPEMASK_X_IGNORE
                      | mavlink.POSITION_TARGET_TYPEMASK_Y_IGNORE
                      | mavlink.POSITION_TARGET_TYPEMASK_Z_IGNORE
                      | mavlink.POSITION_TARGET_TYPEMASK_AX_IGNORE
                      | mavlink.POSITION_TARGET_TYPEMASK_AY_IGNORE
                      | mavlink.POSITION_TARGET_TYPEMASK_AZ_IGNORE
                      | mavlink.POSITION_TARGET_TYPEMASK_YAW_IGNORE)
UINT16_MAX = 65535
_URL = re.compile(r"^(udpin|udpout|udp|tcp|tcpin):([^:\s]+):(\d{1,5})$")
_SERIAL = re.compile(r"^(/dev/[^,\s]+|COM\d+)(,\d+)?$")


def result_name(result: int) -> str:
    e = mavlink.enums["MAV_RESULT"].get(result)
    return e.name.replace("MAV_RESULT_", "") if e else str(result)


def check_url(url: str) -> None:
    """Reject what pymavlink would misread (it takes any unknown string for a serial port)."""
    m = _URL.match(url)
    if m:
        scheme, host, port = m.groups()
        if not 0 < int(port) < 65536:
            raise UrlError(f"MAVLink URL {url!r}: port {port} is not 1..65535")
        try:
            socket.getaddrinfo(host, int(port), type=socket.SOCK_DGRAM)
        except OSError as e:
            raise UrlError(f"MAVLink URL {url!r}: cannot resolve host {host!r} ({e})") from None
        return
    if _SERIAL.match(url):
        return
    raise UrlError(f"MAVLink URL {url!r} not understood: use udpout:HOST:PORT (the vehicle "
                   "listens), udpin:HOST:PORT (we listen), tcp:HOST:PORT, or a serial device "
                   "like /dev/ttyACM0,115200")


def manual_control_value(pwm: int, ch: RcChannel) -> int:
    """PWM to MANUAL_CONTROL's -1000..1000 (inverse of GCS_MAVLINK::manual_override)."""
    v = (pwm - ch.min) * 2000.0 / (ch.max - ch.min) - 1000.0
    return int(round(min(max(v, -1000.0), 1000.0)))


@dataclass(frozen=True)
class RcSticks:
    """One RC_CHANNELS message: the transmitter's channels as the autopilot reads them."""

    t: float  # when it arrived (the link's clock)
    time_boot_ms: int
    pwm: tuple[int, ...]  # chan1_raw..chan18_raw; 0 or UINT16_MAX: channel unused
    chancount: int  # 0: no RC signal
    rssi: int  # 0..254, 255 = unknown

    def channel(self, n: int) -> int | None:
        """Channel ``n`` (1-based) in microseconds, or None if the receiver does not send it."""
        v = self.pwm[n - 1] if 1 <= n <= len(self.pwm) else 0
        return None if v in (0, UINT16_MAX) or n > self.chancount else v


def rc_sticks(msg, now: float) -> RcSticks:
    return RcSticks(now, int(msg.time_boot_ms),
                    tuple(int(getattr(msg, f"chan{i}_raw")) for i in range(1, 19)),
                    int(msg.chancount), int(msg.rssi))


def enu_yaw_from_ned(yaw_ned: float) -> float:
    return math.atan2(math.cos(yaw_ned), math.sin(yaw_ned))  # pi/2 - yaw, wrapped


class MavlinkLink:
    """``backend.Link`` for ArduPilot Rover. Threads: a reader and a 1 Hz GCS heartbeat."""

    vehicle_type = "rover"

    def __init__(self, cfg: MavlinkConfig | None = None, limits: Limits | None = None,
                 clock: Callable[[], float] = time.monotonic,
                 geometry: CarGeometry = DEFAULT_GEOMETRY) -> None:
        self.cfg = cfg or MavlinkConfig()
        self.limits = limits or Limits()
        self.geometry = geometry
        self.url = self.cfg.url
        self._clock = clock
        self._conn = None
        self._lock = threading.Lock()
        self._send_lock = threading.Lock()
        self._ack_cond = threading.Condition()
        self._acks: dict[int, int] = {}
        self._params: dict[str, float] = {}
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._t0 = clock()
        self.target_system = 0
        self.target_component = 0
        self.wp_speed = self.cfg.wp_speed_mps
        self.failsafes: dict[str, float] = {}  # what the vehicle confirmed at connect
        self.warnings: list[str] = []
        self.rx_bad = 0
        self.outages = 0
        self._hb_event = threading.Event()
        self._hb_t: float | None = None
        self._rx_t: float | None = None
        self._hb_type: int | None = None
        self._hb_autopilot: int | None = None
        self._mode: int | None = None
        self._armed = False
        self._yaw_ned: float | None = None
        self._speed: float | None = None
        self._speed_t: float | None = None
        self._lpn_speed_t: float | None = None
        self._pose: Pose | None = None
        self._battery: float | None = None
        self._battery_t: float | None = None
        self._texts: deque[tuple[float, str]] = deque(maxlen=64)
        self._deadman: tuple[float, float] | None = None  # (received, state) from the script
        self._rc: RcSticks | None = None  # the transmitter's newest RC_CHANNELS
        self._boot_clock = RemoteClock()  # the autopilot's time_boot_ms on the link's clock

    # --- connection ----------------------------------------------------------------------------

    def connect(self, configure: bool = True) -> None:
        """Open, wait for the vehicle, stream telemetry; ``configure`` (not for a passive
        probe) also writes and verifies the failsafe parameters."""
        check_url(self.url)
        try:
            self._conn = mavutil.mavlink_connection(
                self.url, source_system=self.cfg.source_system,
                source_component=self.cfg.source_component, dialect="ardupilotmega")
        except Exception as e:  # pymavlink raises socket/serial/ValueError variants
            raise UrlError(f"cannot open MAVLink URL {self.url!r}: {type(e).__name__}: {e}") from None
        self._conn.robust_parsing = True
        self._conn.mav.robust_parsing = True
        self._stop.clear()
        for fn, name in ((self._reader, "mavlink-reader"), (self._heartbeats, "mavlink-heartbeat")):
            t = threading.Thread(target=fn, name=name, daemon=True)
            t.start()
            self._threads.append(t)
        if not self._hb_event.wait(self.cfg.connect_timeout_s):
            self.close()
            raise SilentVehicleError(
                f"no HEARTBEAT from a vehicle on {self.url} within {self.cfg.connect_timeout_s:g} s:"
                " is the autopilot (or `python -m sim serve`) running on that address, and is the"
                " URL's direction right (udpout: to a vehicle that listens, udpin: to listen)?")
        kind = ROVER_TYPES.get(self._hb_type)
        if kind is None or self._hb_autopilot != mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA:
            t = mavlink.enums["MAV_TYPE"].get(self._hb_type)
            a = mavlink.enums["MAV_AUTOPILOT"].get(self._hb_autopilot)
            self.close()
            raise UnsupportedVehicleError(
                f"sysid {self.target_system} on {self.url} is {t.name if t else self._hb_type} "
                f"with {a.name if a else self._hb_autopilot}; this backend drives ArduPilot Rover")
        self.vehicle_type = kind
        self._request_streams()
        if not configure:
            return
        try:
            self._configure()
        except BridgeError:
            self.close()
            raise

    def _wanted(self) -> dict[str, float]:
        """The parameters this style needs on the autopilot, with their values."""
        cfg, wanted = self.cfg, {}
        if cfg.failsafes.configure:
            fs = cfg.failsafes
            wanted |= {"FS_GCS_ENABLE": 1.0, "FS_GCS_TIMEOUT": fs.gcs_timeout_s,
                       "FS_TIMEOUT": fs.timeout_s, "FS_ACTION": FS_ACTION_HOLD}
        if cfg.closed_loop and cfg.set_firmware_decel:
            wanted["ATC_DECEL_MAX"] = self.limits.decel_mps2
        if not cfg.closed_loop and cfg.rc_override_time_s is not None:
            wanted["RC_OVERRIDE_TIME"] = cfg.rc_override_time_s
        return wanted

    def _configure(self) -> None:
        """WP_SPEED, our GCS sysid, the failsafes: read what exists (one batch: a missing
        name costs one ack timeout), write what differs, and accept only what is echoed."""
        cfg, style, wanted = self.cfg, self.cfg.command_style, self._wanted()
        optional = {"WP_SPEED", "FS_GCS_TIMEOUT", *GCS_SYSID_PARAMS}  # FS_GCS_TIMEOUT: old Rover
        have = self.read_params(["WP_SPEED", *GCS_SYSID_PARAMS, *wanted], tries=1)
        have |= self.read_params([n for n, v in have.items() if v is None and n not in optional])
        if cfg.read_wp_speed and cfg.closed_loop and (have["WP_SPEED"] or 0) > 0:
            self.wp_speed = have["WP_SPEED"]
        if cfg.closed_loop and self.limits.speed_max_mps > self.wp_speed:
            raise BridgeError(
                f"limits.speed_max_mps {self.limits.speed_max_mps} exceeds WP_SPEED "
                f"{self.wp_speed}: GUIDED caps speed (and attitude thrust) at WP_SPEED; raise "
                "WP_SPEED on the autopilot or lower the limit")
        for name in GCS_SYSID_PARAMS:
            if have[name] is not None and int(have[name]) != cfg.source_system:
                raise CommandRefusedError(
                    f"{name} is {int(have[name])} but the bridge is sysid {cfg.source_system}: "
                    "the autopilot would ignore its RC overrides and its heartbeats would not "
                    f"keep the GCS failsafe quiet; set mavlink.source_system or {name}")
        for name, value in wanted.items():
            if have[name] is None:
                if name in optional:
                    self.warnings.append(f"{name} does not exist on this firmware: left alone")
                    continue
                raise CommandRefusedError(
                    f"the vehicle has no parameter {name} (no PARAM_VALUE): cannot configure "
                    "its failsafe; update the firmware, or turn the setting off in "
                    "[vehicle.mavlink] (failsafes.configure, set_firmware_decel, "
                    "rc_override_time_s) to drive without it")
            got = have[name] if abs(have[name] - value) <= 1e-3 else self.set_param(name, value)
            if got is None or abs(got - value) > 1e-3:
                raise CommandRefusedError(
                    f"vehicle did not confirm {name}={value:g} (got {got}); set it on the "
                    "autopilot, or turn the setting off in [vehicle.mavlink]")
            self.failsafes[name] = got
        if cfg.closed_loop:
            self.failsafes["guided_target_timeout_s"] = GUIDED_TARGET_TIMEOUT_S
        elif cfg.rc_full_throttle_mps is None:
            self.warnings.append(
                f"the {style} style is open-loop throttle and uncalibrated: throttle capped at "
                f"{cfg.uncalibrated_throttle_max:.0%}; run `calib actuators` to measure it")

    def _check_dead_zones(self) -> None:
        """Open-loop styles: refuse to arm when the profile's dead zone is not the autopilot's
        RCn_DZ (with a smaller one, small steering and throttle commands fall inside it and
        are lost; with a larger one, they jump). Checked at arm, not connect: Rover sets its
        30 us defaults about 1.5 s after boot (SITL reads 0 before)."""
        cfg = self.cfg
        if cfg.closed_loop:
            return
        fields = {f"RC{cfg.steering_channel}_DZ": ("rc_steering", cfg.rc_steering.dead_zone),
                  f"RC{cfg.throttle_channel}_DZ": ("rc_throttle", cfg.rc_throttle.dead_zone)}
        have = self.read_params(list(fields))
        for name, (field, ours) in fields.items():
            theirs = have[name]
            if theirs is None:
                self.warnings.append(f"{name} not read: assuming the profile's {field}."
                                     f"dead_zone = {ours}")
            elif int(round(theirs)) != ours:
                raise ArmRefusedError(
                    f"{name} is {int(round(theirs))} us on the autopilot but the profile's "
                    f"vehicle.mavlink.{field}.dead_zone is {ours}: small commands would be "
                    f"lost or jump; set {field}.dead_zone = {int(round(theirs))}")

    def close(self) -> None:
        self._stop.set()
        for t in self._threads:
            if t is not threading.current_thread():
                t.join(timeout=1.0)
        self._threads.clear()
        if self._conn is not None:
            with contextlib.suppress(OSError):
                self._conn.close()

    # --- threads -------------------------------------------------------------------------------

    def _heartbeats(self) -> None:
        while not self._stop.is_set():
            self._send(lambda mav: mav.heartbeat_send(
                mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, mavlink.MAV_STATE_ACTIVE))
            self._stop.wait(1.0 / self.cfg.heartbeat_hz)

    def _reader(self) -> None:
        while not self._stop.is_set():
            try:
                msg = self._conn.recv_match(blocking=True, timeout=0.1)
            except (OSError, ValueError):
                if self._stop.is_set():
                    return
                time.sleep(0.05)
                continue
            except Exception:  # a parser bug must not kill the link: count and go on
                self.rx_bad += 1
                continue
            if msg is not None:
                self._handle(msg)

    def _handle(self, msg) -> None:
        now = self._clock()
        kind = msg.get_type()
        if kind == "BAD_DATA":
            self.rx_bad += 1
            return
        src = msg.get_srcSystem()
        if kind == "HEARTBEAT":
            if msg.type == mavlink.MAV_TYPE_GCS or msg.autopilot == mavlink.MAV_AUTOPILOT_INVALID:
                return  # another ground station, not the vehicle
            with self._lock:
                if not self.target_system:
                    self.target_system, self.target_component = src, msg.get_srcComponent()
                if src != self.target_system:
                    return
                self._hb_t, self._hb_type, self._hb_autopilot = now, msg.type, msg.autopilot
                self._mode = msg.custom_mode
                self._armed = bool(msg.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
            self._alive(now)
            self._hb_event.set()
            return
        if self.target_system and src != self.target_system:
            return
        self._alive(now)
        if kind == "COMMAND_ACK":
            if msg.result == mavlink.MAV_RESULT_IN_PROGRESS:
                return
            with self._ack_cond:
                self._acks[msg.command] = msg.result
                self._ack_cond.notify_all()
        elif kind == "NAMED_VALUE_FLOAT":
            if str(msg.name).rstrip("\x00") == DEADMAN_VALUE:
                with self._lock:
                    self._deadman = (now, float(msg.value))
        elif kind == "RC_CHANNELS":
            with self._lock:
                self._rc = rc_sticks(msg, now)
        elif kind == "STATUSTEXT":
            with self._lock:
                self._texts.append((now, str(msg.text).rstrip("\x00").strip()))
        elif kind == "PARAM_VALUE":
            with self._ack_cond:
                self._params[str(msg.param_id).rstrip("\x00")] = float(msg.param_value)
                self._ack_cond.notify_all()
        elif kind == "ATTITUDE":
            with self._lock:
                self._yaw_ned = msg.yaw
        elif kind == "LOCAL_POSITION_NED":
            with self._lock:  # a pose needs a heading: wait for the first ATTITUDE
                yaw = self._yaw_ned
                taken = self._boot_clock.stamp(msg.time_boot_ms / 1e3, now)
                if yaw is not None:
                    self._pose = Pose(taken, msg.y, msg.x, enu_yaw_from_ned(yaw))
                    self._speed = msg.vx * math.cos(yaw) + msg.vy * math.sin(yaw)
                    self._speed_t = self._lpn_speed_t = taken
        elif kind == "VFR_HUD":
            with self._lock:  # groundspeed has no sign: used only without LOCAL_POSITION_NED
                if self._lpn_speed_t is None or now - self._lpn_speed_t > 0.5:
                    self._speed, self._speed_t = float(msg.groundspeed), now
        elif kind == "SYS_STATUS":
            if msg.voltage_battery not in (0, UINT16_MAX):
                with self._lock:
                    self._battery, self._battery_t = msg.voltage_battery / 1000.0, now
        elif kind == "BATTERY_STATUS":
            v = msg.voltages[0]
            if v != UINT16_MAX:
                total = v + (msg.voltages[1] if v == UINT16_MAX - 1 else 0)
                with self._lock:
                    self._battery, self._battery_t = total / 1000.0, now

    def _alive(self, now: float) -> None:
        """Any message from the vehicle shows the link is up; count the outage it ends."""
        with self._lock:
            if self._rx_t is not None and now - self._rx_t > self.cfg.heartbeat_timeout_s:
                self.outages += 1
            self._rx_t = now

    # --- commands with acknowledgement ---------------------------------------------------------

    def _send(self, fn) -> None:
        if self._conn is None:
            return
        with self._send_lock:
            fn(self._conn.mav)

    def command_long(self, command: int, *params: float, timeout: float | None = None) -> int:
        """Send COMMAND_LONG and return the MAV_RESULT of its COMMAND_ACK."""
        p = list(params) + [0.0] * (7 - len(params))
        with self._ack_cond:
            self._acks.pop(command, None)
        self._send(lambda mav: mav.command_long_send(
            self.target_system, self.target_component, command, 0, *p))
        deadline = self._clock() + (timeout or self.cfg.ack_timeout_s)
        with self._ack_cond:
            while command not in self._acks:
                left = deadline - self._clock()
                if left <= 0:
                    name = mavlink.enums["MAV_CMD"][command].name
                    raise CommandRefusedError(
                        f"no COMMAND_ACK for {name} from sysid {self.target_system} within "
                        f"{timeout or self.cfg.ack_timeout_s:g} s")
                self._ack_cond.wait(left)
            return self._acks.pop(command)

    def texts_since(self, t: float) -> list[str]:
        with self._lock:
            return [s for ts, s in self._texts if ts >= t]

    def set_mode(self, name: str) -> None:
        number = ROVER_MODES[name]
        with self._lock:
            if self._mode == number:
                return
        t0 = self._clock()
        result = self.command_long(mavlink.MAV_CMD_DO_SET_MODE,
                                   mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, number)
        if result != mavlink.MAV_RESULT_ACCEPTED:
            why = "; ".join(self.texts_since(t0)) or "no reason given"
            raise CommandRefusedError(f"vehicle refused mode {name} ({result_name(result)}): {why}")
        with self._lock:
            self._mode = number

    def get_param(self, name: str) -> float | None:
        return self.read_params([name])[name]

    def read_params(self, names: list[str], tries: int = 2) -> dict[str, float | None]:
        """Each name's value, or None when the vehicle has no such parameter: the firmware
        sends no PARAM_VALUE for an unknown name, so silence after ``tries`` asks means none."""
        got: dict[str, float | None] = dict.fromkeys(names)
        for _ in range(tries):
            missing = [n for n in names if got[n] is None]
            if not missing:
                break
            got |= self._param_exchange({n: lambda mav, n=n: mav.param_request_read_send(
                self.target_system, self.target_component, n.encode(), -1) for n in missing})
        return got

    def set_param(self, name: str, value: float) -> float | None:
        """PARAM_SET and return the value the vehicle echoes (None: no PARAM_VALUE came)."""
        return self._param_exchange({name: lambda mav: mav.param_set_send(
            self.target_system, self.target_component, name.encode(), float(value),
            mavlink.MAV_PARAM_TYPE_REAL32)})[name]

    def _param_exchange(self, sends: dict) -> dict[str, float | None]:
        """Send each name's request at once, then wait (one ack timeout in all) for their
        PARAM_VALUEs; a name that got none maps to None."""
        with self._ack_cond:
            for n in sends:
                self._params.pop(n, None)
        for send in sends.values():
            self._send(send)
        deadline = self._clock() + self.cfg.ack_timeout_s
        with self._ack_cond:
            while any(n not in self._params for n in sends):
                left = deadline - self._clock()
                if left <= 0:
                    break
                self._ack_cond.wait(left)
            return {n: self._params.get(n) for n in sends}

    def rc_sticks(self) -> RcSticks | None:
        """The transmitter's newest RC_CHANNELS (None: none received yet)."""
        with self._lock:
            return self._rc

    def request_rc_channels(self, rate_hz: float) -> None:
        """Ask the autopilot to stream RC_CHANNELS at ``rate_hz`` (teleop by transmitter)."""
        r = self.command_long(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL,
                              mavlink.MAVLINK_MSG_ID_RC_CHANNELS, 1e6 / rate_hz)
        if r != mavlink.MAV_RESULT_ACCEPTED:
            self.warnings.append(f"SET_MESSAGE_INTERVAL(RC_CHANNELS) {result_name(r)}")

    def _request_streams(self) -> None:
        fast, slow = 1e6 / self.cfg.telemetry_hz, 1e6 / self.cfg.battery_hz
        for msg_id, interval in ((mavlink.MAVLINK_MSG_ID_VFR_HUD, fast),
                                 (mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, fast),
                                 (mavlink.MAVLINK_MSG_ID_ATTITUDE, fast),
                                 (mavlink.MAVLINK_MSG_ID_SYS_STATUS, slow),
                                 (mavlink.MAVLINK_MSG_ID_BATTERY_STATUS, slow)):
            try:
                r = self.command_long(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, interval)
            except CommandRefusedError as e:
                self.warnings.append(str(e))
                continue
            if r != mavlink.MAV_RESULT_ACCEPTED:
                self.warnings.append(f"SET_MESSAGE_INTERVAL({msg_id}) {result_name(r)}")

    # --- Link interface ------------------------------------------------------------------------

    def arm(self) -> None:
        self._check_dead_zones()
        mode = STYLE_MODE[self.cfg.command_style]
        try:
            self.set_mode(mode)
        except CommandRefusedError as e:
            raise ArmRefusedError(f"cannot select {mode} for the {self.cfg.command_style} "
                                  f"style: {e}") from None
        t0 = self._clock()
        result = self.command_long(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        if result != mavlink.MAV_RESULT_ACCEPTED:
            why = "; ".join(self.texts_since(t0)) or "no STATUSTEXT reason given"
            raise ArmRefusedError(f"vehicle refused to arm ({result_name(result)}): {why}")
        with self._lock:
            self._armed = True

    def disarm(self, *, force: bool = False, wait: bool = True) -> None:
        p2 = FORCE_MAGIC if force else 0
        if not wait:
            self._send(lambda mav: mav.command_long_send(
                self.target_system, self.target_component,
                mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, p2, 0, 0, 0, 0, 0))
        else:
            t0 = self._clock()
            result = self.command_long(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, p2)
            if result != mavlink.MAV_RESULT_ACCEPTED:
                why = "; ".join(self.texts_since(t0)) or "no reason given"
                raise CommandRefusedError(f"vehicle refused to disarm ({result_name(result)}): "
                                          f"{why}; estop() forces it")
        with self._lock:
            self._armed = False

    def send(self, sp: Setpoint) -> None:
        style = self.cfg.command_style
        if style == "velocity":
            speed = min(max(sp.speed_mps, -self.wp_speed), self.wp_speed)
            yaw_rate_ned = -self.geometry.yaw_rate(speed, sp.steering_rad)
            ms = int(1e3 * (self._clock() - self._t0)) & 0xFFFFFFFF
            self._send(lambda mav: mav.set_position_target_local_ned_send(
                ms, self.target_system, self.target_component, mavlink.MAV_FRAME_BODY_NED,
                VELOCITY_TYPE_MASK, 0.0, 0.0, 0.0, speed, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0,
                yaw_rate_ned))
            return
        if style == "attitude":
            thrust = min(max(sp.speed_mps / self.wp_speed, -1.0), 1.0)
            speed = thrust * self.wp_speed
            yaw_rate_ned = -self.geometry.yaw_rate(speed, sp.steering_rad)
            ms = int(1e3 * (self._clock() - self._t0)) & 0xFFFFFFFF
            self._send(lambda mav: mav.set_attitude_target_send(
                ms, self.target_system, self.target_component, ATTITUDE_TYPE_MASK,
                [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, yaw_rate_ned, thrust))
            return
        c = self.cfg
        steer_pwm = c.rc_steering.pulse(-sp.steering_rad / c.rc_full_steering_rad)
        thr_pwm = c.rc_throttle.pulse(c.throttle_stick(sp.speed_mps, self.limits.speed_max_mps),
                                      c.throttle_steps)
        if style == "rc_override":
            chans = [UINT16_MAX] * 8
            chans[c.steering_channel - 1] = steer_pwm
            chans[c.throttle_channel - 1] = thr_pwm
            self._send(lambda mav: mav.rc_channels_override_send(
                self.target_system, self.target_component, *chans))
        else:
            y = manual_control_value(steer_pwm, c.rc_steering)
            z = manual_control_value(thr_pwm, c.rc_throttle)
            self._send(lambda mav: mav.manual_control_send(self.target_system, 0, y, z, 0, 0))

    def describe(self) -> dict:
        """What a passive probe reports beyond the link state: the failsafe parameters as the
        vehicle holds them, our GCS sysid as it knows it, and the deadman script if it runs."""
        params = self.read_params(list(FAILSAFE_PARAMS) + list(GCS_SYSID_PARAMS))
        with self._lock:
            dm = self._deadman
        fresh = dm is not None and self._clock() - dm[0] <= 2.5
        return {
            "failsafes": {k: params[k] for k in FAILSAFE_PARAMS},
            "gcs_sysid": next((int(params[k]) for k in GCS_SYSID_PARAMS if params[k] is not None),
                              None),
            "deadman": DEADMAN_STATES.get(dm[1], str(dm[1])) if fresh else None,
        }

    def ready(self) -> str | None:
        st = self.state()
        style, need = self.cfg.command_style, STYLE_MODE[self.cfg.command_style]
        if not st.link_ok:
            age = "never" if st.last_rx_age is None else f"{st.last_rx_age:.1f} s ago"
            return f"link lost: last message from sysid {self.target_system} {age}"
        if not st.armed or st.mode != need:
            return (f"the {style} style ({STYLE_MESSAGE[style]}) needs {need} mode and armed; "
                    f"the vehicle is {st.mode}, {'armed' if st.armed else 'disarmed'}: call arm()"
                    f" (it selects {need}); a failsafe or the pilot may have changed it")
        return None

    def state(self) -> LinkState:
        now = self._clock()
        with self._lock:
            age = None if self._rx_t is None or self._hb_t is None else now - self._rx_t
            text = self._texts[-1] if self._texts else (None, None)
            return LinkState(
                vehicle_type=self.vehicle_type,
                link_ok=age is not None and age <= self.cfg.heartbeat_timeout_s,
                last_rx_age=age, armed=self._armed,
                mode=MODE_NAMES.get(self._mode, str(self._mode)) if self._mode is not None
                else "UNKNOWN",
                speed_mps=self._speed, speed_t=self._speed_t, pose=self._pose,
                battery_V=self._battery, battery_t=self._battery_t,
                status_text=text[1], status_text_t=text[0], outages=self.outages)
