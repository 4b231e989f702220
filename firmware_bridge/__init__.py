"""firmware_bridge: the car's low-level link (ArduPilot Rover over MAVLink, or a VESC over CAN).

One vehicle interface (``vehicle.Vehicle``: command steering + speed, timestamped telemetry,
arm/disarm, e-stop) and two backends behind one safety layer (``safety.SafeVehicle``): clamps,
slew limits, a command watchdog, a latched e-stop, neutral-then-disarm on exit. Start with
``connect.open_vehicle(link, url)``; see docs/bridge.md.
"""
