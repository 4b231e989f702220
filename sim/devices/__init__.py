"""The device side of the car's buses, so an unmodified bridge drives the twin.

``MavlinkRover`` plays an ArduPilot Rover autopilot over MAVLink/UDP; ``MockVesc`` plays a VESC on
a python-can bus. Both follow ``device.Device``: ``poll`` / ``output`` / ``publish``.
"""
