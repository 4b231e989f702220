"""A mock ArduPilot Rover autopilot: the device side of MAVLink over UDP, with real pymavlink encoding.

It binds a UDP socket (``udpin`` semantics, like SITL's ``--out``-less serial port): every peer
that sends it a datagram is a ground station it replies to, so the bridge connects with
``udpout:HOST:PORT`` and MAVProxy with ``mavproxy.py --master=udpout:HOST:PORT`` at the same time.

What it reproduces from ArduPilot Rover 4.7 (checked against Rover SITL 4.7.0-dev,
shared/peers/ardupilot-sitl; sources in docs/bridge.md and shared/notes/bridge.md):

- HEARTBEAT at 1 Hz as MAV_TYPE_GROUND_ROVER / MAV_AUTOPILOT_ARDUPILOTMEGA, Rover custom modes
  (pymavlink ``mode_mapping_rover``), the SAFETY_ARMED flag in base_mode;
- mode changes (MAV_CMD_DO_SET_MODE, SET_MODE), arming (MAV_CMD_COMPONENT_ARM_DISARM; 21196 forces)
  with pre-arm refusals as STATUSTEXT "PreArm: ..." then COMMAND_ACK DENIED;
- MAV_CMD_SET_MESSAGE_INTERVAL / MAV_CMD_REQUEST_MESSAGE / REQUEST_DATA_STREAM for VFR_HUD,
  LOCAL_POSITION_NED, ATTITUDE, SYS_STATUS and BATTERY_STATUS, computed from the twin's state
  (SET_MESSAGE_INTERVAL also sets the HEARTBEAT rate, as SITL allows);
- PARAM_REQUEST_READ / PARAM_REQUEST_LIST / PARAM_SET for the parameters in ``DEFAULT_PARAMS``
  (4.7 names); a name Rover does not have gets no PARAM_VALUE at all, as on the firmware;
- the stick modes: RC_CHANNELS_OVERRIDE and MANUAL_CONTROL (only from MAV_GCS_SYSID, which also
  counts as the GCS being seen; lapsing after RC_OVERRIDE_TIME; RCn_DZ dead zones). MANUAL is
  open-loop throttle: the car's speed follows it with a lag and coasts at neutral
  (``RoverConfig.full_throttle_mps`` and ``throttle_tau_s``, fitted to SITL). ACRO and STEERING
  close the speed loop: the stick asks for stick x CRUISE_SPEED / CRUISE_THROTTLE (or
  SPEED_MAX), as SITL does (1.00 m/s at stick 0.255 with 2 m/s at 50 %);
- GUIDED closes the speed loop: SET_POSITION_TARGET_LOCAL_NED velocity (with yaw rate: turn rate
  and speed; alone: heading and speed; speed clamped to WP_SPEED) and SET_ATTITUDE_TARGET
  (thrust x WP_SPEED, body yaw rate or heading) are driven as given; a target expires after the
  fixed 3 s ("target not received last 3secs, stopping"), and the car then brakes at
  ATC_DECEL_MAX (0: ATC_ACCEL_MAX), as it does on entering GUIDED;
- HOLD and disarmed: throttle 0, no braking: the car coasts;
- the GCS failsafe (``Rover::gcs_failsafe_check`` + ``failsafe_trigger``): once MAV_GCS_SYSID has
  been heard, FS_GCS_TIMEOUT of silence raises it, FS_TIMEOUT later the action runs (RC overrides
  cleared, HOLD). Enabled by default here (FS_GCS_ENABLE=1; ArduPilot ships 0).

Two clocks: the firmware's timers (target and override expiry, failsafe) run on ``now_s``; the
car's dynamics (throttle lag, coasting, braking) run on the twin's clock (``VehicleState.t`` of the
published states), so that in lockstep the world moves the same whatever the wall-clock rate.

Garbage bytes, bad CRCs and truncated packets are dropped and counted in ``counters``.
Conventions: ArduPilot steers positive right and reports NED; ``sim.types`` is ENU with steering
positive left. The twin simulates MANUAL, ACRO and STEERING (the steering stick is the wheel
angle in all three), HOLD and GUIDED; other modes are refused.
"""

from __future__ import annotations

import contextlib
import math
import socket
from dataclasses import dataclass

from pymavlink.dialects.v20 import ardupilotmega as mavlink
from pymavlink.mavutil import mode_mapping_rover

from firmware_bridge.geometry import DEFAULT_GEOMETRY, DEFAULT_LIMITS, CarGeometry
from sim.devices.device import Every
from sim.types import NEUTRAL, Command, Pose2D, VehicleState

MODE_NAMES: dict[int, str] = dict(mode_mapping_rover)
MODES: dict[str, int] = {v: k for k, v in MODE_NAMES.items()}
F32_QUANTUM = 2e-5  # what a float32 field and its conversions can move a command by, at most
MANUAL_MODES = {MODES["MANUAL"], MODES["ACRO"], MODES["STEERING"]}  # driven by the sticks
SPEED_STICK_MODES = {MODES["ACRO"], MODES["STEERING"]}  # throttle stick -> a speed target
SIMULATED_MODES = MANUAL_MODES | {MODES["HOLD"], MODES["GUIDED"]}
ARMABLE_MODES = SIMULATED_MODES
POSITION_MODES = {MODES[m] for m in ("GUIDED", "AUTO", "RTL", "SMART_RTL", "LOITER", "FOLLOW",
                                     "CIRCLE", "DOCK")}
FORCE_MAGIC = 21196
UINT16_MAX = 65535
INT16_MAX = 32767

GUIDED_TIMEOUT_S = 3.0  # Rover/mode_guided.cpp: fixed (GUID_TIMEOUT is Copter's parameter)
GUIDED_TIMEOUT_TEXT = "target not received last 3secs, stopping"

#: The parameters the twin models (PARAM_* protocol and ``MavlinkRover.set_param``), with Rover
#: 4.7's names and defaults (checked against the SITL's parameter list) unless said otherwise.
DEFAULT_PARAMS: dict[str, float] = {
    "MAV_SYSID": 1.0,  # this vehicle (4.7's name for SYSID_THISMAV; RoverConfig.sysid answers)
    "MAV_GCS_SYSID": 255.0,  # 4.7's SYSID_MYGCS: RC overrides / failsafe heartbeats from it only
    "INITIAL_MODE": 0.0,  # MANUAL, like Rover
    "RC_OVERRIDE_TIME": 3.0,  # s; RC overrides expire; < 0 never
    "FS_GCS_ENABLE": 1.0,  # ArduPilot default 0 (disabled); the twin enables it
    "FS_GCS_TIMEOUT": 5.0,  # s of GCS silence before the failsafe condition
    "FS_TIMEOUT": 1.5,  # s the condition must persist before FS_ACTION
    "FS_ACTION": 2.0,  # 0 nothing, else Hold (the twin has no RTL/SmartRTL)
    "WP_SPEED": 2.0,  # m/s; GUIDED speed limit, SET_ATTITUDE_TARGET thrust 1.0 (rover.parm: 5)
    "CRUISE_SPEED": 2.0,  # m/s at CRUISE_THROTTLE: ACRO/STEERING's full stick (rover.parm: 5)
    "CRUISE_THROTTLE": 50.0,  # % (rover.parm: 30)
    "SPEED_MAX": 0.0,  # m/s; ACRO/STEERING's full stick when > 0
    "ATC_ACCEL_MAX": 1.0,  # m/s/s; GUIDED's braking to a stop when ATC_DECEL_MAX is 0
    "ATC_DECEL_MAX": 0.0,  # m/s/s; 0: ATC_ACCEL_MAX (both 0: no limit)
    "ARMING_CHECK": 1.0,  # 0 skips the pre-arm checks
    "BATT_ARM_VOLT": 0.0,  # V; refuse to arm below it (0 = off)
    "RCMAP_ROLL": 1.0,  # steering channel
    "RCMAP_THROTTLE": 3.0,
    **{f"RC{n}_{k}": v for n in (1, 2, 3, 4) for k, v in (("MIN", 1100.0), ("TRIM", 1500.0),
                                                           ("MAX", 1900.0))},
    # dead zone around trim, us (Rover's defaults: 30 on steering, throttle and yaw channels)
    **{f"RC{n}_DZ": dz for n, dz in ((1, 30.0), (2, 0.0), (3, 30.0), (4, 30.0))},
}

TARGET_FRAMES = {mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_LOCAL_OFFSET_NED,
                 mavlink.MAV_FRAME_BODY_NED, mavlink.MAV_FRAME_BODY_OFFSET_NED}
BODY_FRAMES = {mavlink.MAV_FRAME_BODY_NED, mavlink.MAV_FRAME_BODY_OFFSET_NED}
POS_TARGET_IGNORE = (  # SET_POSITION_TARGET_LOCAL_NED type_mask groups: pos, vel, acc, yaw, rate
    0b111, 0b111 << 3, 0b111 << 6, mavlink.POSITION_TARGET_TYPEMASK_YAW_IGNORE,
    mavlink.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE)

STREAMS = {  # message id -> name, the telemetry the twin can stream
    mavlink.MAVLINK_MSG_ID_VFR_HUD: "VFR_HUD",
    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: "LOCAL_POSITION_NED",
    mavlink.MAVLINK_MSG_ID_ATTITUDE: "ATTITUDE",
    mavlink.MAVLINK_MSG_ID_SYS_STATUS: "SYS_STATUS",
    mavlink.MAVLINK_MSG_ID_BATTERY_STATUS: "BATTERY_STATUS",
}
DATA_STREAM_GROUPS = {  # REQUEST_DATA_STREAM (what MAVProxy sends) -> messages
    mavlink.MAV_DATA_STREAM_EXTENDED_STATUS: (mavlink.MAVLINK_MSG_ID_SYS_STATUS,),
    mavlink.MAV_DATA_STREAM_POSITION: (mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED,),
    mavlink.MAV_DATA_STREAM_EXTRA1: (mavlink.MAVLINK_MSG_ID_ATTITUDE,),
    mavlink.MAV_DATA_STREAM_EXTRA2: (mavlink.MAVLINK_MSG_ID_VFR_HUD,),
    mavlink.MAV_DATA_STREAM_EXTRA3: (mavlink.MAVLINK_MSG_ID_BATTERY_STATUS,),
}
DATA_STREAM_GROUPS[mavlink.MAV_DATA_STREAM_ALL] = tuple(STREAMS)


@dataclass(frozen=True)
class RoverConfig:
    """Twin-only settings (the car behind the autopilot), not ArduPilot parameters."""

    sysid: int = 1
    compid: int = 1
    steering_max_rad: float = DEFAULT_LIMITS.steering_max_rad  # wheel angle at full stick
    # Open-loop throttle (MANUAL, HOLD, disarmed): the speed relaxes toward throttle x
    # full_throttle_mps with time constant throttle_tau_s, so neutral throttle coasts. Fitted to
    # Rover SITL 4.7 (its SIM_Rover: max_speed 20 m/s, max_accel 10 m/s/s): throttle outputs of
    # 25 % and 57 % settled at 4.99 and 11.37 m/s, and coasting from 11.0 m/s fell to 2.45 m/s in
    # 3.0 s and to 0.24 m/s in 7.8 s (tau 2.0 s). 0 s: the speed follows the throttle at once.
    full_throttle_mps: float = 20.0
    throttle_tau_s: float = 2.0
    geometry: CarGeometry = DEFAULT_GEOMETRY  # bicycle model for GUIDED turn rates
    heading_kp: float = 2.0  # wheel angle per radian of heading error (GUIDED heading target)
    has_position: bool = True  # EKF position estimate: GUIDED needs it
    peer_timeout_s: float = 10.0  # forget a ground station silent for this long


@dataclass
class Counters:
    """What arrived, including what was rejected; exposed for tests and operators."""

    datagrams: int = 0
    packets: int = 0
    bad_packets: int = 0  # garbage, bad CRC, truncated
    bad_bytes: int = 0
    not_for_us: int = 0  # addressed to another system
    foreign_sysid: int = 0  # RC_CHANNELS_OVERRIDE / MANUAL_CONTROL not from MAV_GCS_SYSID
    wrong_mode: int = 0  # SET_ATTITUDE_TARGET / SET_POSITION_TARGET_LOCAL_NED outside GUIDED
    unsupported: int = 0  # commands, frames and type masks Rover ignores


@dataclass
class _Peer:
    parser: mavlink.MAVLink
    last_seen: float
    v2: bool = False


@dataclass
class _Guided:
    speed: float
    t: float
    yaw_rate: float | None = None  # ENU rad/s
    yaw: float | None = None  # ENU rad (heading target)


@dataclass
class _Failsafe:
    on: bool = False
    start: float = 0.0
    triggered: bool = False


class MavlinkRover:
    """The mock autopilot; see the module docstring. Not thread-safe: one loop drives it."""

    def __init__(self, address: tuple[str, int] | str = ("127.0.0.1", 0),
                 params: dict[str, float] | None = None, config: RoverConfig | None = None) -> None:
        self.cfg = config or RoverConfig()
        self.params = dict(DEFAULT_PARAMS, MAV_SYSID=float(self.cfg.sysid))
        for k, v in (params or {}).items():
            self.set_param(k, v)
        host, port = parse_address(address)
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.bind((host, port))
        self._sock.setblocking(False)
        self.address: tuple[str, int] = self._sock.getsockname()
        self._mav = mavlink.MAVLink(None, srcSystem=self.cfg.sysid, srcComponent=self.cfg.compid)
        self._peers: dict[tuple[str, int], _Peer] = {}
        self.counters = Counters()
        self.mode = int(self.params["INITIAL_MODE"])
        self.armed = False
        self._overrides: dict[int, tuple[int, float]] = {}  # channel -> (pwm, time)
        self._guided: _Guided | None = None
        self._gcs_seen_t: float | None = None  # MAV_GCS_SYSID's last heartbeat or override
        self._fs = _Failsafe()
        self._boot: float | None = None
        self._now = 0.0
        self._state: VehicleState | None = None
        self._prev_t: float | None = None  # twin time of the state before ``_state``
        self._heartbeat = Every(1.0)
        self._streams = {mid: Every(0.0) for mid in STREAMS}
        self.last_output: Command = NEUTRAL
        self.throttle = 0.0  # -1..1, the motor output (VFR_HUD.throttle); GUIDED: feed-forward
        self.texts: list[tuple[float, str]] = []  # every STATUSTEXT sent, for tests and logs
        self._text_id = 0  # the id of the last STATUSTEXT sent in chunks

    # --- parameters ----------------------------------------------------------------------------

    def set_param(self, name: str, value: float) -> None:
        if name not in self.params:
            raise KeyError(f"unknown twin parameter {name!r} (Rover 4.7 has no such parameter, "
                           f"or the twin does not model it); known: {', '.join(self.params)}")
        self.params[name] = float(value)

    @property
    def mode_name(self) -> str:
        return MODE_NAMES.get(self.mode, str(self.mode))

    # --- Device interface ----------------------------------------------------------------------

    def poll(self, now_s: float) -> None:
        self._clock(now_s)
        while True:
            try:
                data, addr = self._sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:  # e.g. ICMP port unreachable from a vanished peer
                continue
            self._datagram(data, addr, now_s)
        self._update_failsafe(now_s)

    def output(self, now_s: float) -> Command:
        self._clock(now_s)
        self._update_failsafe(now_s)
        self.last_output = self._output(now_s)
        return self.last_output

    def command_quantum(self) -> Command:
        """GUIDED targets are float32 (a speed and a yaw rate turned back into steering: a few
        parts in 1e7 of values under 10); in the stick modes the steering is one microsecond of
        its channel, and the speed follows the throttle (open loop or the speed controller),
        not a commanded value: not comparable (inf). A heading target steers by the car's
        own heading error: not comparable either."""
        if self.mode in MANUAL_MODES:
            ch = int(self.params["RCMAP_ROLL"])
            lo, trim, hi = self._rc(ch)
            dz = self.params.get(f"RC{ch}_DZ", 0.0)
            steer = self.cfg.steering_max_rad / max(min(hi - trim, trim - lo) - dz, 1.0)
            return Command(steer, math.inf)
        g = self._guided
        steer = F32_QUANTUM if g is None or g.yaw_rate is not None else math.inf
        return Command(steer, F32_QUANTUM)

    def publish(self, now_s: float, state: VehicleState) -> None:
        self._clock(now_s)
        if self._state is None or state.t != self._state.t:  # a new twin step, not a re-publish
            self._prev_t = None if self._state is None else self._state.t
        self._state = state
        stale = [a for a, p in self._peers.items() if now_s - p.last_seen > self.cfg.peer_timeout_s]
        for a in stale:
            del self._peers[a]
        if self._heartbeat.due(now_s):
            self._send(self._heartbeat_msg())
        for mid, sched in self._streams.items():
            if sched.due(now_s):
                self._send(self._telemetry(mid, now_s))

    def close(self) -> None:
        self._sock.close()

    # --- receive -------------------------------------------------------------------------------

    def _datagram(self, data: bytes, addr: tuple[str, int], now: float) -> None:
        self.counters.datagrams += 1
        peer = self._peers.get(addr)
        new = peer is None
        if peer is None:
            parser = mavlink.MAVLink(None, srcSystem=self.cfg.sysid, srcComponent=self.cfg.compid)
            parser.robust_parsing = True
            peer = self._peers[addr] = _Peer(parser, now)
        peer.last_seen = now
        try:
            msgs = peer.parser.parse_buffer(data) or []
        except mavlink.MAVError:
            msgs = []
            self.counters.bad_packets += 1
        left = peer.parser.buf_len()
        if left:  # a UDP datagram never continues in the next one: drop the partial packet
            self.counters.bad_packets += 1
            self.counters.bad_bytes += left
            peer.parser.buf = bytearray()
            peer.parser.buf_index = 0
            peer.parser.expected_length = mavlink.HEADER_LEN_V1 + 2
        good = False
        for m in msgs:
            if m.get_type() == "BAD_DATA":
                self.counters.bad_packets += 1
                self.counters.bad_bytes += len(m.data)
                continue
            good = True
            self.counters.packets += 1
            if data[:1] == bytes([mavlink.PROTOCOL_MARKER_V2]):
                peer.v2 = True
            self._handle(m, addr, now)
        if new and not good:
            del self._peers[addr]  # garbage alone does not make a ground station
        elif new:
            self._send(self._heartbeat_msg(), [addr])  # answer at once, not up to 1 s later

    def _for_us(self, target_system: int) -> bool:
        if target_system in (0, self.cfg.sysid):
            return True
        self.counters.not_for_us += 1
        return False

    def _is_gcs(self, m) -> bool:
        return m.get_srcSystem() == int(self.params["MAV_GCS_SYSID"])

    def _from_gcs(self, m, now: float) -> bool:
        """RC control is taken from MAV_GCS_SYSID only, and counts as the GCS being seen
        (``GCS::sysid_mygcs_seen`` in GCS_MAVLINK::handle_rc_channels_override)."""
        if self._is_gcs(m):
            self._gcs_seen_t = now
            return True
        self.counters.foreign_sysid += 1
        return False

    def _handle(self, m, addr: tuple[str, int], now: float) -> None:
        kind = m.get_type()
        if kind == "HEARTBEAT":
            if self._is_gcs(m):
                self._gcs_seen_t = now
            return
        handler = self._HANDLERS.get(kind)
        target = getattr(m, "target", None) if kind == "MANUAL_CONTROL" else \
            getattr(m, "target_system", None)
        if handler is not None and self._for_us(target):
            handler(self, m, addr, now)

    def _on_command_long(self, m, addr, now) -> None:
        result = self._command(m, addr, now)
        self._send(self._mav.command_ack_encode(m.command, result), [addr])

    def _on_set_mode(self, m, addr, now) -> None:
        ok = m.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        result = self._set_mode(m.custom_mode) if ok else mavlink.MAV_RESULT_DENIED
        self._send(self._mav.command_ack_encode(mavlink.MAVLINK_MSG_ID_SET_MODE, result), [addr])

    def _on_param_request_list(self, m, addr, now) -> None:
        for i, name in enumerate(self.params):
            self._send(self._param_value(name, i), [addr])

    def _on_param_set(self, m, addr, now) -> None:
        name = str(m.param_id).rstrip("\x00")
        if name in self.params:  # unknown names are ignored, as ArduPilot does
            self.params[name] = float(m.param_value)
            self._send(self._param_value(name, list(self.params).index(name)))

    def _on_request_data_stream(self, m, addr, now) -> None:
        rate = m.req_message_rate if m.start_stop else 0
        for mid in DATA_STREAM_GROUPS.get(m.req_stream_id, ()):
            self._streams[mid].set_rate(rate, now)

    def _on_rc_override(self, m, addr, now) -> None:
        if self._from_gcs(m, now):
            self._rc_override(m, now)

    def _on_manual_control(self, m, addr, now) -> None:
        if self._from_gcs(m, now):
            self._manual_control(m, now)

    def _on_attitude_target(self, m, addr, now) -> None:
        if self._in_guided():
            self._attitude_target(m, now)

    def _on_position_target(self, m, addr, now) -> None:
        if self._in_guided():
            self._position_target(m, now)

    def _in_guided(self) -> bool:
        if self.mode == MODES["GUIDED"]:
            return True
        self.counters.wrong_mode += 1
        return False

    def _command(self, m, addr: tuple[str, int], now: float) -> int:
        cmd = m.command
        if cmd == mavlink.MAV_CMD_DO_SET_MODE:
            if not int(m.param1) & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                return mavlink.MAV_RESULT_DENIED
            return self._set_mode(int(m.param2))
        if cmd == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            if m.param1 == 1:
                return self._arm(force=int(m.param2) == FORCE_MAGIC)
            self.armed = False
            return mavlink.MAV_RESULT_ACCEPTED
        if cmd == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            mid, interval_us = int(m.param1), m.param2
            if mid == mavlink.MAVLINK_MSG_ID_HEARTBEAT:  # SITL takes it (0: the default 1 Hz)
                rate = 1.0 if interval_us == 0 else 0.0 if interval_us < 0 else 1e6 / interval_us
                self._heartbeat.set_rate(rate, now)
                return mavlink.MAV_RESULT_ACCEPTED
            if mid not in STREAMS:
                return mavlink.MAV_RESULT_FAILED
            self._streams[mid].set_rate(0.0 if interval_us <= 0 else 1e6 / interval_us, now)
            return mavlink.MAV_RESULT_ACCEPTED
        if cmd == mavlink.MAV_CMD_REQUEST_MESSAGE:
            mid = int(m.param1)
            if mid == mavlink.MAVLINK_MSG_ID_HEARTBEAT:
                self._send(self._heartbeat_msg(), [addr])
                return mavlink.MAV_RESULT_ACCEPTED
            if mid not in STREAMS or self._state is None:
                return mavlink.MAV_RESULT_FAILED
            self._send(self._telemetry(mid, now), [addr])
            return mavlink.MAV_RESULT_ACCEPTED
        self.counters.unsupported += 1
        return mavlink.MAV_RESULT_UNSUPPORTED

    def _set_mode(self, number: int) -> int:
        name = MODE_NAMES.get(number)
        if number not in SIMULATED_MODES:
            self._text(mavlink.MAV_SEVERITY_WARNING,
                       f"Mode change to {name or number} failed: not simulated by the twin")
            return mavlink.MAV_RESULT_FAILED
        if number in POSITION_MODES and not self.cfg.has_position:
            self._text(mavlink.MAV_SEVERITY_WARNING, f"Mode change to {name} failed: requires position")
            return mavlink.MAV_RESULT_FAILED
        if number == MODES["GUIDED"]:
            self._guided = None  # Rover's ModeGuided::_enter starts stopped
        self.mode = number
        return mavlink.MAV_RESULT_ACCEPTED

    def _arm(self, force: bool) -> int:
        if self.armed:
            return mavlink.MAV_RESULT_ACCEPTED
        if not force and self.params["ARMING_CHECK"] != 0:
            reasons = []
            if self.mode not in ARMABLE_MODES:
                reasons.append("Mode not armable")
            if self.mode in POSITION_MODES and not self.cfg.has_position:
                reasons.append(f"{self.mode_name} requires position")
            volt, floor = (self._state.battery_V if self._state else None), self.params["BATT_ARM_VOLT"]
            if floor > 0 and (volt is None or volt < floor):
                reasons.append(f"Battery 1 below minimum arming voltage ({volt} < {floor:g} V)")
            if reasons:
                for r in reasons:
                    self._text(mavlink.MAV_SEVERITY_CRITICAL, f"PreArm: {r}")
                return mavlink.MAV_RESULT_DENIED
        self.armed = True
        return mavlink.MAV_RESULT_ACCEPTED

    def _on_param_read(self, m, addr, now) -> None:
        names = list(self.params)
        name = str(m.param_id).rstrip("\x00")
        if m.param_index >= 0:
            if m.param_index >= len(names):
                return
            name = names[m.param_index]
        if name in self.params:
            self._send(self._param_value(name, names.index(name)), [addr])

    def _rc_override(self, m, now: float) -> None:
        for ch in range(1, 19):
            v = getattr(m, f"chan{ch}_raw")
            if v == UINT16_MAX or (ch > 8 and v == 0):
                continue  # "ignore this field"
            if v == 0:
                self._overrides.pop(ch, None)  # hand the channel back to the radio
            else:
                self._overrides[ch] = (v, now)

    def _manual_control(self, m, now: float) -> None:
        for ch, value in ((int(self.params["RCMAP_ROLL"]), m.y),
                          (int(self.params["RCMAP_THROTTLE"]), m.z)):
            if value == INT16_MAX:
                self._overrides.pop(ch, None)
                continue
            lo, hi = self._rc(ch)[0], self._rc(ch)[2]  # GCS_MAVLINK::manual_override
            self._overrides[ch] = (int(lo + (hi - lo) * (value + 1000) / 2000), now)

    def _attitude_target(self, m, now: float) -> None:
        """GCS_MAVLINK_Rover::handle_set_attitude_target: thrust is a fraction of WP_SPEED."""
        mask = m.type_mask
        if mask & mavlink.ATTITUDE_TARGET_TYPEMASK_THROTTLE_IGNORE:
            self.counters.unsupported += 1
            return  # Rover needs the throttle
        speed = max(-1.0, min(1.0, m.thrust)) * self.params["WP_SPEED"]
        if not mask & mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE:
            self._guided = _Guided(speed, now, yaw_rate=-m.body_yaw_rate)
        elif not mask & mavlink.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE:
            w, x, y, z = m.q
            yaw_ned = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
            self._guided = _Guided(speed, now, yaw=enu_from_ned_yaw(yaw_ned))

    def _position_target(self, m, now: float) -> None:
        """GCS_MAVLINK_Rover::handle_set_position_target_local_ned: velocity gives the speed
        (its length, clamped to WP_SPEED) and, alone, the heading (its direction); with a yaw
        rate (NED, + right) it is turn rate and speed. Masks Rover has no branch for
        (velocity with position, yaw with yaw rate) are ignored without a word, as on the
        firmware, and acceleration with a STATUSTEXT; position targets need navigation, which
        the twin does not model."""
        if m.coordinate_frame not in TARGET_FRAMES:
            self.counters.unsupported += 1
            return
        pos_i, vel_i, acc_i, yaw_i, rate_i = (m.type_mask & bits == bits
                                              for bits in POS_TARGET_IGNORE)
        if not acc_i:  # said once per message, as Rover SITL 4.7 does
            self.counters.unsupported += 1
            self._text(mavlink.MAV_SEVERITY_WARNING,
                       "Ignoring SET_POSITION_TARGET_LOCAL_NED; set ACC_IGNORE in mask")
            return
        if not pos_i or (yaw_i and rate_i and vel_i) or not (yaw_i or rate_i):
            self.counters.unsupported += 1  # a position, nothing, or both yaw and yaw rate
            return
        own_yaw_ned = 0.0 if self._state is None else ned_from_enu_yaw(self._state.pose.yaw)
        offset = own_yaw_ned if m.coordinate_frame in BODY_FRAMES else 0.0
        speed_max = self.params["WP_SPEED"]
        speed = 0.0 if vel_i else max(-speed_max, min(speed_max, math.hypot(m.vx, m.vy)))
        if not (yaw_i and rate_i) and m.vx < 0:
            speed = -speed  # with a yaw or yaw rate, vx's sign says forward or reverse
        if not rate_i:  # turn rate and speed (speed 0 without velocity)
            self._guided = _Guided(speed, now, yaw_rate=-m.yaw_rate)
            return
        # heading and speed: the heading given, else velocity's direction (driving forward)
        heading = (m.yaw if not yaw_i else math.atan2(m.vy, m.vx)) + offset
        self._guided = _Guided(speed, now, yaw=enu_from_ned_yaw(heading))

    # --- firmware behaviour --------------------------------------------------------------------

    def _rc(self, ch: int) -> tuple[float, float, float]:
        p = self.params
        return (p.get(f"RC{ch}_MIN", 1100.0), p.get(f"RC{ch}_TRIM", 1500.0),
                p.get(f"RC{ch}_MAX", 1900.0))

    def channel_norm(self, ch: int, now: float, steps: int = 4500) -> float:
        """-1..1 of a channel from its live override (else trim: the twin has no radio), as
        RC_Channel::pwm_to_angle_dz_trim reads it: RCn_DZ's dead zone around trim, the pulse
        clamped to RCn_MIN..MAX, in whole 1/``steps`` truncated toward 0 (integer maths; Rover
        reads steering in centidegrees of 4500 and throttle in percent: SITL 4.7 turned 1545
        into a throttle of 3 %, 1600 into 14 %)."""
        ov = self._overrides.get(ch)
        timeout = self.params["RC_OVERRIDE_TIME"]
        if ov is None or (timeout >= 0 and now - ov[1] >= timeout):
            return 0.0
        lo, trim, hi = (int(v) for v in self._rc(ch))
        dz = int(self.params.get(f"RC{ch}_DZ", 0.0))
        pwm = min(max(int(ov[0]), lo), hi)
        if pwm > trim + dz and hi != trim + dz:
            return (steps * (pwm - trim - dz) // (hi - trim - dz)) / steps
        if pwm < trim - dz and lo != trim - dz:
            return -(steps * (trim - dz - pwm) // (trim - dz - lo)) / steps
        return 0.0

    def _output(self, now: float) -> Command:
        v, dt = self._motion()
        if self.armed and self.mode in MANUAL_MODES:
            stick = self.channel_norm(int(self.params["RCMAP_THROTTLE"]), now, steps=100)
            steer = -self.channel_norm(int(self.params["RCMAP_ROLL"]), now) * \
                self.cfg.steering_max_rad
            if self.mode in SPEED_STICK_MODES:  # closed loop: the stick asks for a speed
                speed = stick * self._stick_speed_max()
                self.throttle = self._feed_forward(speed)
                return Command(steer, speed)
            self.throttle = stick
            return Command(steer, self._open_loop(v, dt))
        if self.armed and self.mode == MODES["GUIDED"]:
            g = self._guided_target(now)
            if g is not None:
                self.throttle = self._feed_forward(g.speed)
                return Command(self._guided_steering(g), g.speed)
            speed = self._brake(v, dt)  # Mode::stop_vehicle
            self.throttle = self._feed_forward(speed)
            return Command(0.0, speed)
        self.throttle = 0.0  # HOLD (ModeHold::update) and disarmed: throttle 0, wheels straight
        return Command(0.0, self._open_loop(v, dt))

    def _motion(self) -> tuple[float, float]:
        """The car's speed now and the twin time its last step took (0 before two states, or
        when the twin restarted): the car's dynamics run on the twin's clock."""
        s = self._state
        if s is None:
            return 0.0, 0.0
        dt = 0.0 if self._prev_t is None else max(0.0, s.t - self._prev_t)
        return s.speed_mps, dt

    def _stick_speed_max(self) -> float:
        """Mode::calc_speed_max: the speed at full stick in ACRO and STEERING."""
        p = self.params
        cruise, throttle = p["CRUISE_SPEED"], p["CRUISE_THROTTLE"] / 100.0
        if not 0.05 <= throttle <= 1.0:
            top = cruise
        elif p["SPEED_MAX"] > 0:
            top = p["SPEED_MAX"]
        else:
            top = cruise / throttle
        return max(0.0, min(30.0, top))

    def _open_loop(self, v: float, dt: float) -> float:
        """The speed one step on under open-loop throttle (RoverConfig's fit to SITL): first
        order toward throttle x full_throttle_mps, so that neutral throttle coasts."""
        target = self.throttle * self.cfg.full_throttle_mps
        tau = self.cfg.throttle_tau_s
        if tau <= 0:
            return target
        return v + (target - v) * (1.0 - math.exp(-dt / tau))

    def _brake(self, v: float, dt: float) -> float:
        """Active braking to a stop at ATC_DECEL_MAX (0: ATC_ACCEL_MAX; both 0: at once)."""
        decel = self.params["ATC_DECEL_MAX"] or self.params["ATC_ACCEL_MAX"]
        if decel <= 0:
            return 0.0
        return math.copysign(max(0.0, abs(v) - decel * dt), v)

    def _feed_forward(self, speed: float) -> float:
        full = self.cfg.full_throttle_mps
        return 0.0 if full <= 0 else max(-1.0, min(1.0, speed / full))

    def _guided_target(self, now: float) -> _Guided | None:
        """The live GUIDED target; after the fixed 3 s without one, the firmware says so once
        and stops (ModeGuided::update)."""
        g = self._guided
        if g is not None and now - g.t > GUIDED_TIMEOUT_S:
            self._text(mavlink.MAV_SEVERITY_WARNING, GUIDED_TIMEOUT_TEXT)
            self._guided = g = None
        return g

    def _guided_steering(self, g: _Guided) -> float:
        cfg = self.cfg
        if g.yaw_rate is not None:
            steer = cfg.geometry.steering(g.yaw_rate, g.speed)
        else:
            yaw = self._state.pose.yaw if self._state else g.yaw
            err = math.atan2(math.sin(g.yaw - yaw), math.cos(g.yaw - yaw))
            steer = cfg.heading_kp * err * (1.0 if g.speed >= 0 else -1.0)
        lim = cfg.steering_max_rad
        return max(-lim, min(lim, steer))

    def _update_failsafe(self, now: float) -> None:
        p, fs = self.params, self._fs
        on = (p["FS_GCS_ENABLE"] != 0 and self._gcs_seen_t is not None
              and now - self._gcs_seen_t >= p["FS_GCS_TIMEOUT"])
        if on and not fs.on:  # started when the silence reached FS_GCS_TIMEOUT, not when seen
            fs.on, fs.start = True, self._gcs_seen_t + p["FS_GCS_TIMEOUT"]
        elif not on and fs.on:
            if fs.triggered:
                self._text(mavlink.MAV_SEVERITY_INFO, "GCS Failsafe Cleared")
            fs.on = fs.triggered = False
        if fs.on and not fs.triggered and now - fs.start > p["FS_TIMEOUT"] \
                and self.mode != MODES["HOLD"]:
            fs.triggered = True
            self._text(mavlink.MAV_SEVERITY_WARNING, "GCS Failsafe")
            self._overrides.clear()
            if p["FS_ACTION"] != 0:
                self.mode = MODES["HOLD"]

    # --- send ----------------------------------------------------------------------------------

    def _clock(self, now: float) -> None:
        self._now = now
        if self._boot is None:
            self._boot = now

    def _ms(self, now: float) -> int:
        return int(1e3 * (now - (self._boot or now))) & 0xFFFFFFFF

    def _send(self, msg, to: list[tuple[str, int]] | None = None) -> None:
        addrs = list(self._peers) if to is None else to
        for v2 in (True, False):
            group = [a for a in addrs if (self._peers[a].v2 if a in self._peers else True) == v2]
            if not group:
                continue
            buf = msg.pack(self._mav, force_mavlink1=not v2)
            for a in group:
                with contextlib.suppress(OSError):  # a peer that vanished
                    self._sock.sendto(buf, a)
        self._mav.seq = (self._mav.seq + 1) % 256

    def _text(self, severity: int, text: str) -> None:
        """STATUSTEXT; over 50 bytes in chunks sharing an id (MAVLink 2), as ArduPilot does."""
        self.texts.append((self._now, text))
        raw = text.encode()
        chunks = [raw[i:i + 50] for i in range(0, len(raw), 50)] or [b""]
        msg_id = 0
        if len(chunks) > 1:
            self._text_id = self._text_id % UINT16_MAX + 1
            msg_id = self._text_id
        for seq, chunk in enumerate(chunks):
            self._send(self._mav.statustext_encode(severity, chunk, msg_id, seq))

    def _heartbeat_msg(self):
        base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
        if self.mode == MODES["GUIDED"]:
            base |= mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
        if self.armed:
            base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        status = mavlink.MAV_STATE_ACTIVE if self.armed else mavlink.MAV_STATE_STANDBY
        return self._mav.heartbeat_encode(mavlink.MAV_TYPE_GROUND_ROVER,
                                          mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, base, self.mode,
                                          status)

    def _param_value(self, name: str, index: int):
        return self._mav.param_value_encode(name.encode(), self.params[name],
                                            mavlink.MAV_PARAM_TYPE_REAL32, len(self.params), index)

    def _telemetry(self, mid: int, now: float):
        s = self._state
        if s is None:
            s = VehicleState(now, Pose2D(now, 0.0, 0.0, 0.0), 0.0, 0.0)
        yaw_ned = math.atan2(math.cos(s.pose.yaw), math.sin(s.pose.yaw))  # pi/2 - yaw, wrapped
        v, ms = s.speed_mps, self._ms(now)
        mav = self._mav
        if mid == mavlink.MAVLINK_MSG_ID_VFR_HUD:
            return mav.vfr_hud_encode(abs(v), abs(v), int(math.degrees(yaw_ned)) % 360,
                                      int(round(100 * self.throttle)), 0.0, 0.0)
        if mid == mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            return mav.local_position_ned_encode(ms, s.pose.y, s.pose.x, 0.0,
                                                 v * math.cos(yaw_ned), v * math.sin(yaw_ned), 0.0)
        if mid == mavlink.MAVLINK_MSG_ID_ATTITUDE:
            yaw_rate = self.cfg.geometry.yaw_rate(v, s.steering_rad)
            return mav.attitude_encode(ms, 0.0, 0.0, yaw_ned, 0.0, 0.0, -yaw_rate)
        mv = int(round(s.battery_V * 1000))
        if mid == mavlink.MAVLINK_MSG_ID_SYS_STATUS:
            return mav.sys_status_encode(0, 0, 0, 0, mv, -1, -1, 0, 0, 0, 0, 0, 0)
        return mav.battery_status_encode(0, mavlink.MAV_BATTERY_FUNCTION_ALL,
                                         mavlink.MAV_BATTERY_TYPE_LIPO, INT16_MAX,
                                         [mv] + [UINT16_MAX] * 9, -1, -1, -1, -1)


    _HANDLERS = {  # message type -> handler, each after the target-system check
        "COMMAND_LONG": _on_command_long,
        "SET_MODE": _on_set_mode,
        "PARAM_REQUEST_READ": _on_param_read,
        "PARAM_REQUEST_LIST": _on_param_request_list,
        "PARAM_SET": _on_param_set,
        "REQUEST_DATA_STREAM": _on_request_data_stream,
        "RC_CHANNELS_OVERRIDE": _on_rc_override,
        "MANUAL_CONTROL": _on_manual_control,
        "SET_ATTITUDE_TARGET": _on_attitude_target,
        "SET_POSITION_TARGET_LOCAL_NED": _on_position_target,
    }


def enu_from_ned_yaw(yaw_ned: float) -> float:
    """Heading: NED (clockwise from north) -> ENU (counter-clockwise from east), wrapped."""
    return math.atan2(math.cos(yaw_ned), math.sin(yaw_ned))


ned_from_enu_yaw = enu_from_ned_yaw  # the same reflection about 45 degrees, both ways


def parse_address(address: tuple[str, int] | str) -> tuple[str, int]:
    """``"HOST:PORT"`` or ``(host, port)``; port 0 picks a free one."""
    if isinstance(address, tuple):
        return address[0], int(address[1])
    host, sep, port = str(address).rpartition(":")
    if not sep or not port.isdigit() or not 0 <= int(port) < 65536:
        raise ValueError(f"address {address!r} must be HOST:PORT, e.g. 127.0.0.1:14550")
    return host or "127.0.0.1", int(port)
