"""A mock VESC on a python-can bus: the device side of ``firmware_bridge.can_backend``.

Behaviour copied from the firmware (vedderb/bldc ``comm/comm_can.c``, ``comm/commands.c``,
``appconf/appconf_default.h``; see docs/bridge.md):

- acts on extended frames addressed to its id or to 255 (broadcast); everything else is foreign;
- SET_DUTY / SET_CURRENT / SET_CURRENT_BRAKE / SET_RPM reset the app timeout; the servo command
  (PROCESS_SHORT_BUFFER + COMM_SET_SERVO_POS) does not, and the timeout does not re-centre it;
- app timeout (APPCONF_TIMEOUT_MSEC, 1000 ms): the motor is released (target speed 0 here: the
  twin's ``Command`` has no coasting);
- STATUS (ERPM, current, duty), STATUS_4 and STATUS_5 (tachometer, V_in) at their configured
  rates (50 / 10 / 10 Hz by default) from the twin's state; STATUS_5 is tachometer int32, V_in
  int16 x10, 2 reserved bytes.

Mapping to the twin: speed = ERPM / erpm_per_mps (SET_RPM), duty x speed_at_full_duty_mps
(SET_DUTY), integrated acceleration = current x accel_per_amp (SET_CURRENT, brake towards 0);
steering = (servo position - servo_offset) / servo_gain, clamped to steering_max_rad.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import can

from firmware_bridge import vesc_codec as codec
from firmware_bridge.can_backend import open_bus
from firmware_bridge.geometry import DEFAULT_LIMITS
from sim.devices.device import Every
from sim.types import Command, VehicleState

P = codec.CanPacket


@dataclass(frozen=True)
class VescDeviceConfig:
    """The VESC's own configuration (VESC Tool) plus the car it drives; defaults match the
    bridge's ``VescConfig`` defaults so that an unconfigured bridge drives an unconfigured twin."""

    vesc_id: int = 0
    app_timeout_s: float = 1.0  # APPCONF_TIMEOUT_MSEC
    erpm_per_mps: float = 4614.0
    speed_at_full_duty_mps: float = 1.5
    servo_gain: float = -0.75
    servo_offset: float = 0.5
    steering_max_rad: float = DEFAULT_LIMITS.steering_max_rad  # mechanical limit of the steering
    speed_max_mps: float = DEFAULT_LIMITS.speed_max_mps  # current mode: the speed the integrator saturates at
    accel_per_amp_mps2: float = 0.3  # current mode: torque -> acceleration of the car
    status_rates_hz: dict[int, float] = field(default_factory=lambda: {
        P.STATUS: 50.0, P.STATUS_4: 10.0, P.STATUS_5: 10.0})
    temp_c: float = 25.0


@dataclass
class VescCounters:
    frames: int = 0
    commands: int = 0
    servo: int = 0
    foreign: int = 0  # standard ids, other VESC ids
    malformed: int = 0  # addressed to us but wrong length / unknown payload
    echoed: int = 0  # status frames (our own, looped back by udp_multicast)
    unsupported: int = 0  # valid commands the twin does not model (SET_POS)
    timeouts: int = 0  # app timeouts that released the motor


class MockVesc:
    """One VESC. ``bus`` is an open python-can bus (kept open by its owner) or a CAN URL."""

    def __init__(self, bus: can.BusABC | str, config: VescDeviceConfig | None = None) -> None:
        self.cfg = config or VescDeviceConfig()
        self._owns_bus = isinstance(bus, str)
        self.bus = open_bus(bus) if isinstance(bus, str) else bus
        self.counters = VescCounters()
        self.servo = self.cfg.servo_offset  # where the servo output sits until commanded
        self._motor: codec.MotorCommand | None = None
        self._last_cmd_t: float | None = None
        self._timed_out = True
        self._v_current = 0.0  # current-mode integrator
        self._last_out_t: float | None = None
        self._tach = 0.0
        self._last_pub_t: float | None = None
        self._status = {p: Every(r) for p, r in self.cfg.status_rates_hz.items()}
        self.last_output = Command(0.0, 0.0)

    # --- Device interface ----------------------------------------------------------------------

    def poll(self, now_s: float) -> None:
        while True:
            msg = self.bus.recv(timeout=0)
            if msg is None:
                return
            self._frame(msg, now_s)

    def output(self, now_s: float) -> Command:
        cfg = self.cfg
        dt = 0.0 if self._last_out_t is None else max(now_s - self._last_out_t, 0.0)
        self._last_out_t = now_s
        steer = (self.servo - cfg.servo_offset) / cfg.servo_gain
        steer = max(-cfg.steering_max_rad, min(cfg.steering_max_rad, steer))
        timed_out = self._last_cmd_t is None or now_s - self._last_cmd_t > cfg.app_timeout_s
        if timed_out and not self._timed_out:
            self.counters.timeouts += 1
        self._timed_out = timed_out
        m = self._motor
        if timed_out or m is None:
            self._v_current = 0.0
            speed = 0.0
        elif m.packet == P.SET_RPM:
            speed = m.value / cfg.erpm_per_mps
        elif m.packet == P.SET_DUTY:
            speed = max(-1.0, min(1.0, m.value)) * cfg.speed_at_full_duty_mps
        elif m.packet == P.SET_CURRENT:
            self._v_current += cfg.accel_per_amp_mps2 * m.value * dt
            self._v_current = max(-cfg.speed_max_mps, min(cfg.speed_max_mps, self._v_current))
            speed = self._v_current
        else:  # SET_CURRENT_BRAKE: decelerate towards standstill
            step = cfg.accel_per_amp_mps2 * abs(m.value) * dt
            v = self._v_current
            self._v_current = 0.0 if abs(v) <= step else v - step * (1 if v > 0 else -1)
            speed = self._v_current
        self.last_output = Command(steer, speed)
        return self.last_output

    def command_quantum(self) -> Command:
        """A servo position is sent in thousandths; SET_RPM in whole ERPM, SET_DUTY in units
        of 1e-5 (``firmware_bridge.vesc_codec.SCALES``). SET_CURRENT drives an acceleration:
        the speed is the car's dynamics, not comparable (inf), so only the servo is waited for."""
        cfg, m = self.cfg, self._motor
        steer = 1e-3 / abs(cfg.servo_gain)
        if m is not None and m.packet == P.SET_RPM:
            return Command(steer, 1.0 / (codec.SCALES[P.SET_RPM] * cfg.erpm_per_mps))
        if m is not None and m.packet == P.SET_DUTY:
            return Command(steer, cfg.speed_at_full_duty_mps / codec.SCALES[P.SET_DUTY])
        if m is not None and m.packet in (P.SET_CURRENT, P.SET_CURRENT_BRAKE):
            return Command(steer, math.inf)
        return Command(steer, 0.0)

    def publish(self, now_s: float, state: VehicleState) -> None:
        cfg, vid = self.cfg, self.cfg.vesc_id
        erpm = state.speed_mps * cfg.erpm_per_mps
        if self._last_pub_t is not None:  # 6 tachometer steps per electrical revolution
            self._tach += 6.0 * erpm / 60.0 * max(now_s - self._last_pub_t, 0.0)
        self._last_pub_t = now_s
        duty = max(-1.0, min(1.0, state.speed_mps / cfg.speed_at_full_duty_mps))
        amps = self._motor.value if (self._motor and self._motor.packet == P.SET_CURRENT
                                     and not self._timed_out) else 0.0
        frames = {
            P.STATUS: lambda: codec.encode_status1(vid, erpm, amps, duty),
            P.STATUS_4: lambda: codec.encode_status4(vid, cfg.temp_c, cfg.temp_c,
                                                     amps * abs(duty), 0.0),
            P.STATUS_5: lambda: codec.encode_status5(vid, int(self._tach), state.battery_V),
        }
        for packet, sched in self._status.items():
            if sched.due(now_s) and packet in frames:
                f = frames[packet]()
                self.bus.send(can.Message(arbitration_id=f.arbitration_id, data=f.data,
                                          is_extended_id=True))

    def close(self) -> None:
        if self._owns_bus:
            self.bus.shutdown()

    # --- receive -------------------------------------------------------------------------------

    def _frame(self, msg: can.Message, now: float) -> None:
        self.counters.frames += 1
        if msg.is_error_frame or msg.is_remote_frame or not msg.is_extended_id:
            self.counters.foreign += 1
            return
        packet, vid = codec.split_id(msg.arbitration_id)
        if vid not in (self.cfg.vesc_id, codec.BROADCAST_ID):
            self.counters.foreign += 1
            return
        if packet in codec.STATUS_PACKETS:
            self.counters.echoed += 1
            return
        try:
            cmd = codec.decode_command(msg.arbitration_id, msg.data)
        except codec.CodecError:
            self.counters.malformed += 1
            return
        if isinstance(cmd, codec.ServoCommand):
            self.servo = min(max(cmd.position, 0.0), 1.0)  # servo_simple_set_output truncates
            self.counters.servo += 1
            return
        if cmd.packet == P.SET_POS:
            self.counters.unsupported += 1  # position control: not modelled
            return
        if cmd.packet == P.SET_CURRENT and (self._motor is None
                                            or self._motor.packet != P.SET_CURRENT):
            self._v_current = self.last_output.speed_mps  # torque acts from now on
            self._last_out_t = now
        self._motor = cmd
        self._last_cmd_t = now  # timeout_reset()
        self.counters.commands += 1
