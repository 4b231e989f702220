"""The twin for the actuator tests: a car whose parameters differ from the profile's guesses.

- ``LockstepVesc``: the bridge's own VESC frames (``VescCanLink.servo_position`` and
  ``motor_frame``, after the bridge's ``SlewLimiter``) on a virtual CAN bus to a ``MockVesc``
  driving a ``KinematicTwin``, one control period per ``step``, in simulated time: fast and
  deterministic, for recorded drives and route tracking.
- ``realtime_vesc`` / ``realtime_rover``: the mock device and twin in a ``sim.serve.Server``
  thread on the wall clock (tests/firmware_bridge/bridge_rig.py), for the live step tests that
  go through the bridge's full safety layer.
- ``pure_pursuit``: a route follower that commands a wheel angle and a speed; its cross-track
  error is how well a profile makes the car track a route.
"""

from __future__ import annotations

import json
import math
import socket
import threading
import time
import uuid
from dataclasses import dataclass

import can
import numpy as np

from firmware_bridge import vesc_codec as codec
from firmware_bridge.can_backend import VescCanLink
from firmware_bridge.config import BridgeConfig
from firmware_bridge.safety import SlewLimiter
from firmware_bridge.vehicle import Setpoint
from sim.devices.vesc import MockVesc, VescDeviceConfig
from sim.serve import KinematicTwin
from tests.firmware_bridge.bridge_rig import Rig

PERIOD_S = 0.01
# the car as it really is (the profile's defaults: gain -0.75, offset 0.5, 4614 ERPM per m/s,
# 0.45 rad, accel 2.5, decel 4.0)
TRUE_VESC = VescDeviceConfig(servo_gain=-0.85, servo_offset=0.53, erpm_per_mps=5200.0,
                             steering_max_rad=0.38)
TRUE_TWIN = {"accel_mps2": 2.0, "decel_mps2": 3.5, "steering_rate_rad_s": 6.0,
             "max_speed_mps": 3.0}
TRUE_SERVO_RANGE = (TRUE_VESC.servo_offset + TRUE_VESC.servo_gain * TRUE_VESC.steering_max_rad,
                    TRUE_VESC.servo_offset - TRUE_VESC.servo_gain * TRUE_VESC.steering_max_rad)


def true_vesc_config(base: BridgeConfig) -> BridgeConfig:
    """The bridge configuration a perfect calibration would give for ``TRUE_VESC``."""
    data = base.model_dump()
    data["vesc"].update(servo_gain=TRUE_VESC.servo_gain, servo_offset=TRUE_VESC.servo_offset,
                        servo_min=TRUE_SERVO_RANGE[0], servo_max=TRUE_SERVO_RANGE[1],
                        erpm_per_mps=TRUE_VESC.erpm_per_mps)
    data["limits"].update(steering_max_rad=TRUE_VESC.steering_max_rad,
                          accel_mps2=TRUE_TWIN["accel_mps2"], decel_mps2=TRUE_TWIN["decel_mps2"])
    return BridgeConfig.model_validate(data)


class LockstepVesc:
    def __init__(self, bridge: BridgeConfig, device: VescDeviceConfig = TRUE_VESC,
                 twin: dict | None = None) -> None:
        ch = uuid.uuid4().hex
        self.host = can.Bus(interface="virtual", channel=ch)
        self._dev_bus = can.Bus(interface="virtual", channel=ch)
        self.device = MockVesc(self._dev_bus, device)
        self.cfg = bridge
        self.link = VescCanLink(bridge.vesc)  # its mapping only; never connected
        self.limiter = SlewLimiter(bridge.limits)
        self.twin = KinematicTwin(period_s=PERIOD_S, **(twin if twin is not None else TRUE_TWIN))
        self.t = 0.0
        self.erpm = 0.0

    def step(self, steering: float, speed: float):
        sp = self.limiter.step(Setpoint(steering, speed), PERIOD_S)
        vid = self.cfg.vesc.vesc_id
        for f in (self.link.motor_frame(sp.speed_mps),
                  codec.set_servo(vid, self.link.servo_position(sp.steering_rad),
                                  self.cfg.vesc.sender_id)):
            self.host.send(can.Message(arbitration_id=f.arbitration_id, data=f.data,
                                       is_extended_id=True))
        self.device.poll(self.t)
        state = self.twin.step(self.device.output(self.t))
        self.device.publish(self.t, state)
        while (msg := self.host.recv(timeout=0)) is not None:
            packet, _ = codec.split_id(msg.arbitration_id)
            if packet == codec.CanPacket.STATUS:
                self.erpm = codec.decode_status(msg.arbitration_id, msg.data).erpm
        self.t += PERIOD_S
        return state

    def close(self) -> None:
        self.host.shutdown()
        self._dev_bus.shutdown()


# -- route tracking -------------------------------------------------------------------------

def s_route(n: int = 400) -> np.ndarray:
    """A 9 m route: straight, a left bend of radius 1.5 m, a right bend, straight."""
    pts = [np.array([0.0, 0.0])]
    heading = 0.0

    def go(length: float, curvature: float) -> None:
        nonlocal heading
        steps = max(int(length / 0.02), 1)
        for _ in range(steps):
            heading += curvature * length / steps
            pts.append(pts[-1] + length / steps * np.array([math.cos(heading),
                                                             math.sin(heading)]))

    go(2.0, 0.0)
    go(math.pi / 2 * 1.5, 1 / 1.5)
    go(1.0, 0.0)
    go(math.pi / 2 * 1.5, -1 / 1.5)
    go(1.5, 0.0)
    return np.array(pts)


def cross_track(route: np.ndarray, x: float, y: float) -> float:
    d = np.hypot(route[:, 0] - x, route[:, 1] - y)
    return float(d.min())


@dataclass
class Tracking:
    mean_error_m: float
    max_error_m: float
    seconds: float  # time to reach the end
    done: bool


def pure_pursuit(drive, route: np.ndarray, speed: float = 0.8, lookahead_m: float = 0.6,
                 wheelbase_m: float = 0.325, limit_s: float = 30.0) -> Tracking:
    """Follow ``route`` with ``drive(steering, speed) -> VehicleState`` at PERIOD_S per call."""
    errors, t, k = [], 0.0, 0
    state = drive(0.0, 0.0)
    while t < limit_s:
        p = state.pose
        d = np.hypot(route[:, 0] - p.x, route[:, 1] - p.y)
        k = max(k, int(np.argmin(d[max(k - 5, 0):k + 60])) + max(k - 5, 0))
        if k >= len(route) - 2 and d[-1] < 0.15:
            return Tracking(float(np.mean(errors)), float(np.max(errors)), t, True)
        ahead = k
        while ahead < len(route) - 1 and np.hypot(*(route[ahead] - [p.x, p.y])) < lookahead_m:
            ahead += 1
        gx, gy = route[ahead] - [p.x, p.y]
        alpha = math.atan2(gy, gx) - p.yaw
        ld = max(math.hypot(gx, gy), 1e-3)
        steer = math.atan2(2.0 * wheelbase_m * math.sin(alpha), ld)
        state = drive(steer, speed)
        errors.append(float(d.min()))
        t += PERIOD_S
    return Tracking(float(np.mean(errors)), float(np.max(errors)), t, False)


# -- real time ------------------------------------------------------------------------------

def realtime_vesc(channel: str) -> Rig:
    """The true VESC on ``can:virtual:<channel>``, served at 100 Hz on a thread."""
    bus = can.Bus(interface="virtual", channel=channel)
    dev = MockVesc(bus, TRUE_VESC)
    rig = Rig(dev, twin=KinematicTwin(period_s=PERIOD_S, **TRUE_TWIN), period_s=PERIOD_S)
    rig.bus = bus
    return rig.start()


class TruthSender:
    """Sends the twin's true pose as UDP JSON datagrams (a motion-capture tracker) at 100 Hz."""

    def __init__(self, rig: Rig, port: int) -> None:
        self.rig, self.port = rig, port
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        last = None
        while not self._stop.wait(0.005):
            s = self.rig.truth
            if s.t == last:
                continue
            last = s.t
            msg = {"t": s.t, "x": s.pose.x, "y": s.pose.y, "yaw": s.pose.yaw}
            self.sock.sendto(json.dumps(msg).encode(), ("127.0.0.1", self.port))

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=1.0)
        self.sock.close()


def free_udp_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def wait(seconds: float) -> None:
    time.sleep(seconds)
