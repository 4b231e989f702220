"""The contract between the safety layer and a low-level backend (MAVLink or CAN).

A backend only translates: physical setpoints into its protocol, its protocol into a
``LinkState``. Clamping, slew limiting, the watchdog, e-stop and arming policy live above it, in
``safety.SafeVehicle``, so that both backends get exactly the same protections.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

from firmware_bridge.vehicle import Pose, Setpoint


@dataclass(frozen=True)
class LinkState:
    """What the backend has heard from the vehicle, with receive times (``time.monotonic``)."""

    vehicle_type: str
    link_ok: bool
    last_rx_age: float | None
    armed: bool
    mode: str
    speed_mps: float | None = None
    speed_t: float | None = None
    pose: Pose | None = None
    battery_V: float | None = None
    battery_t: float | None = None
    status_text: str | None = None
    status_text_t: float | None = None
    outages: int = 0  # silences longer than the link timeout that have ended (edge counter)


class Link(Protocol):
    """One low-level backend. Methods may block for at most their configured timeouts."""

    url: str
    warnings: list[str]  # what connect() found worth telling the operator (one line each)

    def connect(self) -> None:
        """Open the link and wait for the vehicle to speak; raise UrlError/SilentVehicleError."""

    def arm(self) -> None:
        """Put the vehicle in the state the command style needs and arm it; ArmRefusedError."""

    def disarm(self, *, force: bool = False, wait: bool = True) -> None:
        """Disarm; ``force`` overrides the vehicle's checks (e-stop); ``wait`` reads the ACK."""

    def send(self, setpoint: Setpoint) -> None:
        """Send one (already limited) setpoint; NEUTRAL means stop and centre the steering."""

    def ready(self) -> str | None:
        """None when a setpoint will take effect now, else why not (one line, with the fix)."""

    def state(self) -> LinkState:
        """The latest state; never blocks."""

    def close(self) -> None:
        """Release the link (threads, sockets, bus)."""
