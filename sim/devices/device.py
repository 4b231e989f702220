"""The tiny interface between a mock device and the twin's loop (``sim.serve``).

Each control tick the loop calls, with one clock (wall or simulated seconds):

1. ``device.poll(now_s)``: read what arrived on the bus and update the firmware state;
2. ``cmd = device.output(now_s)``: what the firmware drives now, after its own mode, arming,
   timeouts and failsafes (neutral when disarmed, in HOLD or timed out);
3. ``state = twin.step(cmd)``; ``device.publish(now_s, state)``: telemetry out at its own rates.

Devices never sleep and never read the wall clock themselves, so the same code runs in real time
(hardware in the loop) and in lockstep (training) and their timeouts follow whichever clock runs.
Dynamics a device models for the car behind it (a motor's lag, coasting, braking) run on the
twin's clock, the ``t`` of the states passed to ``publish``, so that in lockstep (the devices on
the wall clock, the world faster) the car moves as it would in real time.
"""

from __future__ import annotations

from typing import Protocol

from firmware_bridge.schedule import Deadlines
from sim.types import Command, VehicleState


class Device(Protocol):
    def poll(self, now_s: float) -> None:
        """Process received bytes / frames (non-blocking)."""

    def output(self, now_s: float) -> Command:
        """The steering angle and target speed the firmware is driving now."""

    def publish(self, now_s: float, state: VehicleState) -> None:
        """Send whatever telemetry is due, computed from the twin's ground truth."""

    def command_quantum(self) -> Command:
        """The resolution of the command the device holds now, as its wire carries it (what
        one step of the encoded steering and speed is worth): the lockstep barrier's exactness.
        ``inf`` where the output is not the command (the car's own dynamics: not compared);
        0 where only the exact value will do."""

    def close(self) -> None:
        """Release the socket or bus."""


class Every:
    """Drift-free periodic schedule (``firmware_bridge.schedule.Deadlines``): ``due(now)`` is true
    once per period, never in bursts; rate 0 is never due."""

    def __init__(self, rate_hz: float, start_s: float | None = None) -> None:
        self._rate, self._start = rate_hz, start_s
        self._deadlines: Deadlines | None = None

    @property
    def period(self) -> float:
        return 0.0 if self._rate <= 0 else 1.0 / self._rate

    def set_rate(self, rate_hz: float, now_s: float) -> None:
        self._rate, self._start, self._deadlines = rate_hz, now_s, None

    def due(self, now_s: float) -> bool:
        if self._rate <= 0:
            return False
        if self._deadlines is None:
            start = now_s if self._start is None else self._start
            self._deadlines = Deadlines(self.period, start)
        return self._deadlines.take(now_s)
