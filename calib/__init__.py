"""Calibration of a real car into its profile: camera, actuators, network and energy.

A real car differs from the twin in exactly these four ways; each is measured, never guessed,
and written into the car's profile (``onboard init`` makes one) by ``python -m calib COMMAND``.
See docs/calibration.md for the order a new car goes through them.
"""
