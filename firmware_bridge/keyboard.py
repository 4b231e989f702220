"""Keyboard teleoperation for ``drive --keyboard``: single keys, no Enter, terminal restored on exit.

Keys: w/s speed up/down, a/d steer left/right, space = straight and stop, e = e-stop (latched),
r = clear the e-stop and re-arm, q = quit. Holding no key keeps the last command; the bridge's
watchdog still applies because the loop re-sends it every tick.
"""

from __future__ import annotations

import contextlib
import os
import select
import sys
from collections.abc import Iterator
from dataclasses import dataclass

SPEED_STEP = 0.1
STEER_STEP = 0.05


@dataclass
class Teleop:
    steering_rad: float = 0.0
    speed_mps: float = 0.0

    def apply(self, key: str) -> str | None:
        """Update from one key; returns an action ('estop', 'rearm', 'quit') or None."""
        if key == "w":
            self.speed_mps += SPEED_STEP
        elif key == "s":
            self.speed_mps -= SPEED_STEP
        elif key == "a":
            self.steering_rad += STEER_STEP
        elif key == "d":
            self.steering_rad -= STEER_STEP
        elif key == " ":
            self.steering_rad = self.speed_mps = 0.0
        elif key == "e":
            self.steering_rad = self.speed_mps = 0.0
            return "estop"
        elif key == "r":
            return "rearm"
        elif key in ("q", "\x03"):
            return "quit"
        return None


@contextlib.contextmanager
def raw_terminal() -> Iterator[None]:
    """cbreak mode on stdin for the duration; raises OSError when stdin is not a terminal."""
    import termios
    import tty

    fd = sys.stdin.fileno()
    if not os.isatty(fd):
        raise OSError("--keyboard needs an interactive terminal on stdin")
    old = termios.tcgetattr(fd)
    try:
        tty.setcbreak(fd)
        yield
    finally:
        termios.tcsetattr(fd, termios.TCSADRAIN, old)


def read_keys(timeout_s: float) -> list[str]:
    """Keys typed within ``timeout_s`` (non-blocking after that)."""
    keys = []
    fd = sys.stdin.fileno()
    ready, _, _ = select.select([fd], [], [], timeout_s)
    while ready:
        keys.append(os.read(fd, 1).decode(errors="ignore"))
        ready, _, _ = select.select([fd], [], [], 0)
    return keys
