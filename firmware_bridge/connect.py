"""Build the safety-wrapped vehicle for a link name and URL: the one entry point for agents.

>>> vehicle = open_vehicle("mavlink", "udpout:127.0.0.1:14550")   # doctest: +SKIP
>>> with vehicle:                                                 # connect ... close
...     vehicle.arm(); vehicle.command(0.1, 0.5)
"""

from __future__ import annotations

from firmware_bridge.backend import Link
from firmware_bridge.config import BridgeConfig
from firmware_bridge.geometry import DEFAULT_GEOMETRY, CarGeometry
from firmware_bridge.safety import SafeVehicle

LINKS = ("mavlink", "can")


def make_link(config: BridgeConfig, geometry: CarGeometry = DEFAULT_GEOMETRY) -> Link:
    """The backend for ``config.link`` (imports only the protocol library it needs); MAVLink
    turns steering into a yaw rate with the car's wheelbase."""
    if config.link == "mavlink":
        from firmware_bridge.mavlink_backend import MavlinkLink

        return MavlinkLink(config.mavlink, config.limits, geometry=geometry)
    from firmware_bridge.can_backend import VescCanLink

    return VescCanLink(config.vesc)


def open_vehicle(link: str | None = None, url: str | None = None,
                 config: BridgeConfig | None = None,
                 geometry: CarGeometry = DEFAULT_GEOMETRY) -> SafeVehicle:
    """A ``SafeVehicle`` (not yet connected) for ``link`` in ``LINKS`` and its URL."""
    cfg = config or BridgeConfig()
    if link is not None or url is not None:
        cfg = cfg.with_url(link or cfg.link, url)
    return SafeVehicle(make_link(cfg, geometry), cfg)
