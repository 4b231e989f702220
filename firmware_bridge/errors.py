"""The errors a user of the bridge can cause or meet, each with a message that names the fix.

The CLI prints ``str(error)`` as one line and exits non-zero; the agent catches ``BridgeError``.
"""

from __future__ import annotations


class BridgeError(Exception):
    """Base class: anything the bridge refuses or cannot do, explained in one line."""


class UrlError(BridgeError):
    """The link URL is malformed, names an unknown interface, or cannot be opened."""


class SilentVehicleError(BridgeError):
    """The link opened but the vehicle never spoke (no HEARTBEAT / no VESC STATUS frames)."""


class UnsupportedVehicleError(BridgeError):
    """Something answered, but it is not a vehicle this backend drives (e.g. not a rover)."""


class ArmRefusedError(BridgeError):
    """The vehicle (or the bridge) refused to arm; the message carries the vehicle's reason."""


class CommandRefusedError(BridgeError):
    """A COMMAND_LONG (mode change, message interval, parameter) was not accepted."""


class NotReadyError(BridgeError):
    """A motion command cannot take effect now: not armed, wrong mode, e-stop latched, link lost."""


class LinkLostError(BridgeError):
    """The vehicle stopped answering while connected."""
