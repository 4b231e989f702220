"""CAN backend: a VESC motor controller (motor + steering servo) on any python-can interface.

URL form ``can:INTERFACE:CHANNEL[?key=value&...]`` (the ``can:`` prefix is optional), e.g.
``can:socketcan:can0`` on a Jetson, ``can:virtual:vesc0`` inside one process (tests),
``can:udp_multicast:239.74.163.2?port=43113`` between processes on one machine (the twin's
``python -m sim serve --vehicle vesc``). Query keys go to ``can.Bus`` (numbers become ints).

A VESC has no arming: the bridge gates it (disarmed = neutral frames only). It has an app timeout
(APPCONF_TIMEOUT_MSEC, 1000 ms default) that releases the motor when commands stop, but it does not
re-centre the servo, so every neutral this backend sends also centres the servo.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from urllib.parse import parse_qsl

import can

from firmware_bridge import vesc_codec as codec
from firmware_bridge.backend import LinkState
from firmware_bridge.config import VescConfig
from firmware_bridge.errors import ArmRefusedError, SilentVehicleError, UrlError
from firmware_bridge.schedule import RemoteClock
from firmware_bridge.vehicle import Setpoint

COMMAND_PACKETS = frozenset(codec.SCALES) | {codec.CanPacket.PROCESS_SHORT_BUFFER}


def parse_can_url(url: str) -> tuple[str, str, dict[str, object]]:
    """``can:INTERFACE:CHANNEL[?k=v]`` -> (interface, channel, extra ``can.Bus`` kwargs)."""
    body = url[4:] if url.startswith("can:") else url
    body, _, query = body.partition("?")
    interface, sep, channel = body.partition(":")
    valid = sorted(can.interfaces.VALID_INTERFACES)
    if not sep or not interface or not channel:
        raise UrlError(f"CAN URL {url!r} must be can:INTERFACE:CHANNEL, e.g. can:socketcan:can0, "
                       "can:virtual:vesc0 or can:udp_multicast:239.74.163.2")
    if interface not in valid:
        raise UrlError(f"CAN URL {url!r}: unknown python-can interface {interface!r}; "
                       f"use one of {', '.join(valid)}")
    extra: dict[str, object] = {}
    for k, v in parse_qsl(query, keep_blank_values=True):
        extra[k] = int(v) if v.lstrip("-").isdigit() else v
    return interface, channel, extra


def open_bus(url: str, bitrate: int | None = None) -> can.BusABC:
    """Open a python-can bus from a CAN URL, turning every failure into one UrlError line."""
    interface, channel, extra = parse_can_url(url)
    if bitrate and interface not in ("virtual", "udp_multicast", "socketcan"):
        extra.setdefault("bitrate", bitrate)
    try:
        return can.Bus(interface=interface, channel=channel, **extra)
    except Exception as e:  # interface-specific: OSError, CanError, ImportError, ValueError...
        raise UrlError(f"cannot open CAN bus {url!r}: {type(e).__name__}: {e}") from None


class VescCanLink:
    """``backend.Link`` for one VESC: commands at the safety layer's rate, STATUS 1/4/5 in."""

    vehicle_type = "vesc"

    def __init__(self, cfg: VescConfig | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.cfg = cfg or VescConfig()
        self.url = self.cfg.url
        self.warnings: list[str] = []
        self._clock = clock
        self._bus: can.BusABC | None = None
        self._notifier: can.Notifier | None = None
        self._lock = threading.Lock()
        self._status_event = threading.Event()
        self._armed = False
        self._rx_t: float | None = None
        self._status1: codec.Status1 | None = None
        self._status1_t: float | None = None
        self._rx_clock = RemoteClock()  # the frames' receive stamps (the kernel's, for SocketCAN)
        self._status4: codec.Status4 | None = None
        self._status5: codec.Status5 | None = None
        self._status5_t: float | None = None
        self.outages = 0
        self.counters = {"status": 0, "foreign": 0, "malformed": 0, "tx_errors": 0}

    # --- connection ----------------------------------------------------------------------------

    def connect(self) -> None:
        self._bus = open_bus(self.url, self.cfg.bitrate)
        self._notifier = can.Notifier(self._bus, [self._on_frame], timeout=0.1)
        if not self._status_event.wait(self.cfg.connect_timeout_s):
            self.close()
            raise SilentVehicleError(
                f"no STATUS frames from VESC id {self.cfg.vesc_id} on {self.url} within "
                f"{self.cfg.connect_timeout_s:g} s: check vesc_id, the bus (and bitrate), and that "
                "VESC Tool > App Settings > General > CAN Status Messages are enabled "
                "(or that `python -m sim serve --vehicle vesc` is running on that bus)")

    def close(self) -> None:
        if self._notifier is not None:
            self._notifier.stop()
            self._notifier = None
        if self._bus is not None:
            self._bus.shutdown()
            self._bus = None

    def _on_frame(self, msg: can.Message) -> None:
        if msg.is_error_frame or msg.is_remote_frame or not msg.is_extended_id:
            return
        packet, vid = codec.split_id(msg.arbitration_id)
        if packet in COMMAND_PACKETS:
            return  # our own commands echoed back (udp_multicast) or another master's
        if vid != self.cfg.vesc_id:
            self.counters["foreign"] += 1
            return
        if packet not in (codec.CanPacket.STATUS, codec.CanPacket.STATUS_4,
                          codec.CanPacket.STATUS_5):
            return  # STATUS_2/3/6 and others carry nothing we use
        try:
            status = codec.decode_status(msg.arbitration_id, msg.data)
        except codec.CodecError:
            self.counters["malformed"] += 1
            return
        now = self._clock()
        with self._lock:
            if self._rx_t is not None and now - self._rx_t > self.cfg.status_timeout_s:
                self.outages += 1
            self._rx_t = now
            self.counters["status"] += 1
            # a backlog read at once after a stall keeps the spacing the bus stamped it with
            taken = self._rx_clock.stamp(msg.timestamp, now) if msg.timestamp else now
            if isinstance(status, codec.Status1):
                self._status1, self._status1_t = status, taken
            elif isinstance(status, codec.Status4):
                self._status4 = status
            else:
                self._status5, self._status5_t = status, now
        self._status_event.set()

    # --- Link interface ------------------------------------------------------------------------

    def arm(self) -> None:
        st = self.state()
        if not st.link_ok:
            raise ArmRefusedError(f"VESC id {self.cfg.vesc_id} is silent on {self.url}: "
                                  "cannot arm without STATUS frames")
        floor = self.cfg.arm_min_battery_V
        if floor is not None and (st.battery_V is None or st.battery_V < floor):
            raise ArmRefusedError(f"battery {st.battery_V} V below arm_min_battery_V {floor} V "
                                  "(from STATUS_5)")
        with self._lock:
            self._armed = True

    def disarm(self, *, force: bool = False, wait: bool = True) -> None:
        with self._lock:
            self._armed = False
        self.send(Setpoint(0.0, 0.0))

    def servo_position(self, steering_rad: float) -> float:
        c = self.cfg
        return min(max(c.servo_gain * steering_rad + c.servo_offset, c.servo_min), c.servo_max)

    def motor_frame(self, speed_mps: float) -> codec.Frame:
        c, vid = self.cfg, self.cfg.vesc_id
        if c.motor_mode == "rpm":
            return codec.set_rpm(vid, speed_mps * c.erpm_per_mps)
        if c.motor_mode == "duty":
            return codec.set_duty(vid, min(max(speed_mps / c.speed_at_full_duty_mps, -1.0), 1.0))
        if speed_mps == 0.0:  # current mode: neutral brakes
            return codec.set_current_brake(vid, c.brake_current_a)
        measured = self.state().speed_mps or 0.0
        amps = c.current_kp_a_per_mps * (speed_mps - measured)
        return codec.set_current(vid, min(max(amps, -c.current_max_a), c.current_max_a))

    def send(self, sp: Setpoint) -> None:
        with self._lock:
            armed = self._armed
        if not armed:
            sp = Setpoint(0.0, 0.0)
        frames = (self.motor_frame(sp.speed_mps),
                  codec.set_servo(self.cfg.vesc_id, self.servo_position(sp.steering_rad),
                                  self.cfg.sender_id))
        bus = self._bus
        if bus is None:
            return
        for f in frames:
            try:
                bus.send(can.Message(arbitration_id=f.arbitration_id, data=f.data,
                                     is_extended_id=True))
            except can.CanError:  # bus off / buffer full: the STATUS timeout will say link lost
                self.counters["tx_errors"] += 1

    def ready(self) -> str | None:
        st = self.state()
        if not st.link_ok:
            age = "never" if st.last_rx_age is None else f"{st.last_rx_age:.1f} s ago"
            return f"link lost: last STATUS frame from VESC id {self.cfg.vesc_id} {age}"
        if not st.armed:
            return "the VESC is disarmed by the bridge: call arm()"
        return None

    def state(self) -> LinkState:
        now = self._clock()
        with self._lock:
            age = None if self._rx_t is None else now - self._rx_t
            s1, s5 = self._status1, self._status5
            return LinkState(
                vehicle_type=self.vehicle_type,
                link_ok=age is not None and age <= self.cfg.status_timeout_s,
                last_rx_age=age, armed=self._armed, mode=self.cfg.motor_mode,
                speed_mps=None if s1 is None else s1.erpm / self.cfg.erpm_per_mps,
                speed_t=self._status1_t,
                battery_V=None if s5 is None else s5.v_in, battery_t=self._status5_t,
                outages=self.outages)
