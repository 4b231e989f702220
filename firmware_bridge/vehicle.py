"""The one vehicle interface the agent drives, whatever the low-level controller is.

Physical units only: steering is the front-wheel (bicycle-model) angle in radians, positive to the
left (counter-clockwise yaw, like ``sim.types``); speed is m/s along the car's heading, negative in
reverse. Poses are planar ENU (x east, y north, yaw counter-clockwise from east) in the
autopilot's local frame. Every telemetry value carries the bridge's monotonic time at which it was
received, so a consumer can reject stale values instead of reusing them.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable


@dataclass(frozen=True)
class Setpoint:
    """A motion command in physical units (what the safety layer hands to a backend)."""

    steering_rad: float
    speed_mps: float


NEUTRAL = Setpoint(0.0, 0.0)


@dataclass(frozen=True)
class Pose:
    """Planar pose (ENU, metres/radians) with the time it was received."""

    t: float
    x: float
    y: float
    yaw: float


@dataclass(frozen=True)
class Telemetry:
    """A snapshot of what the bridge knows; ``t`` is when it was taken (``time.monotonic``).

    ``*_t`` fields are the receive times of the value beside them (None: never received).
    """

    t: float
    vehicle_type: str  # "rover" (ArduPilot) or "vesc"
    link_ok: bool
    last_heartbeat_age: float | None  # seconds since the vehicle last spoke (HEARTBEAT / STATUS)
    armed: bool  # the vehicle's own arming state (VESC: the bridge's gate)
    mode: str  # ArduPilot mode name (MANUAL, HOLD, GUIDED, ...) or the VESC motor mode
    speed_mps: float | None
    speed_t: float | None
    pose: Pose | None
    battery_V: float | None
    battery_t: float | None
    estop: bool  # latched e-stop, cleared only by clear_estop()
    watchdog_tripped: bool  # no fresh command within watchdog_s: neutral is being sent
    needs_arm: bool  # the bridge will not move until an explicit arm() (after connect/loss/estop)
    command: Setpoint  # what the bridge is sending now (after clamps and slew limits)
    command_t: float | None  # when the agent's last command arrived
    status_text: str | None = None  # the vehicle's last STATUSTEXT, if any
    status_text_t: float | None = None
    estop_reason: str | None = None  # why the latched e-stop fired ("operator", "overspeed: ...")


@runtime_checkable
class Vehicle(Protocol):
    """What the agent uses. ``SafeVehicle`` implements it over a MAVLink or CAN backend."""

    def connect(self) -> None:
        """Open the link and wait until the vehicle speaks; the vehicle is left disarmed."""

    def arm(self) -> None:
        """Arm explicitly (selecting the mode the command style needs); raises ArmRefusedError."""

    def disarm(self) -> None:
        """Send neutral, then disarm."""

    def command(self, steering_rad: float, speed_mps: float) -> None:
        """Set the target; it must be refreshed within the watchdog period or neutral is sent."""

    def telemetry(self) -> Telemetry:
        """The latest timestamped state; never blocks on the link."""

    def estop(self, reason: str = "operator") -> None:
        """Latched emergency stop: neutral and disarm now; only clear_estop() releases it."""

    def clear_estop(self) -> None:
        """Release the latch; the car still needs arm() and a fresh command to move."""

    def close(self) -> None:
        """Neutral, disarm, stop the threads and close the link; safe to call twice."""
