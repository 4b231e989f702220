"""What a car with the base install runs (tests/base_install/test_base_install.py): the
``onboard drive`` parser, then one control tick of the shipped bundle's local head against a
fake vehicle and sensors. Exits non-zero if the twin's or the trainers' packages were imported.

    python tests/base_install/one_tick.py MODELS_DIR
"""

from __future__ import annotations

import contextlib
import io
import sys

import numpy as np

from onboard.loop.control import DirectVehicle

HEAVY = ("torch", "pybullet", "gymnasium", "stable_baselines3", "sb3_contrib", "tensorboard",
         "matplotlib")


class FakeSensors:
    """A fresh frame, an empty 360-beam scan, standing still, the goal 2 m ahead."""

    def read(self, now: float):
        from onboard.loop.control import Snapshot
        from onboard.types import Image, LaserScan

        frame = np.full((96, 96, 3), 128, np.uint8)
        scan = LaserScan(now, -np.pi, 2 * np.pi / 360, 0.1, 8.0, np.full(360, 8.0, np.float32))
        return Snapshot(Image(now, frame), scan, 0.0, now, np.array([2.0, 0.0], np.float32))


class FakeVehicle(DirectVehicle):
    """No bridge between: it keeps the commands it is given."""

    def __init__(self) -> None:
        self.commands: list[tuple[float, float]] = []

    def command(self, steering: float, speed: float) -> None:
        self.commands.append((steering, speed))


def drive_help() -> str:
    from onboard.cli import main

    out = io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.suppress(SystemExit):
        main(["drive", "--help"])
    return out.getvalue()


def one_tick(models: str) -> tuple[str, list[tuple[float, float]]]:
    from onboard.bundle import load_bundle
    from onboard.loop.agent import Agent, AgentConfig
    from onboard.loop.control import ControlLoop
    from onboard.loop.routers import LocalRouter

    agent = Agent(load_bundle(models), LocalRouter(), None, None, AgentConfig())
    vehicle = FakeVehicle()
    loop = ControlLoop(agent, FakeSensors(), vehicle)
    out = loop.tick(0, 0.0)
    return ("none" if out is None else out.source), vehicle.commands


def main(argv: list[str]) -> int:
    if "usage: python -m onboard drive" not in drive_help():
        print("onboard drive --help printed no usage", file=sys.stderr)
        return 1
    source, commands = one_tick(argv[0])
    heavy = sorted(m for m in HEAVY if m in sys.modules)
    print(f"tick: {source}, commands {commands}, heavy modules imported: {heavy or 'none'}")
    return 0 if source == "local" and len(commands) == 1 and not heavy else 1


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
