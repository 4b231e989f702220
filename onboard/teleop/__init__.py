"""Teleoperation: a person (or a script standing in for one) drives and the loop records.

``onboard drive --teleop {rc,keyboard,gamepad,scripted}`` puts a ``TeleopSource`` where the
agent's decision would be: each control tick ``ControlLoop.tick`` calls ``teleop_tick``, which
reads the source, lets the safety supervisor limit the command exactly as it limits the agent's
(its verdict is what goes to the bridge, which then applies its own limits and watchdog), and
returns a ``TickOutput`` of source ``"teleop"``, so the books, the recording and the bus path
are the agent's own. The recording adds ``/teleop`` (the source, its raw stick values, when the
input was read, and the command the person asked for before the supervisor); the executed
command on ``/agent/decision`` is the label ``offboard dataset --from-mcap`` learns from.

Sources (onboard/teleop/sources.py):
- ``rc``: ArduPilot only; the transmitter's sticks from RC_CHANNELS, mapped back through the
  profile's RC channel calibration (``[vehicle.mavlink]`` steering/throttle channel and
  RCn_MIN/TRIM/MAX, ``MavlinkConfig.sticks_command``).
- ``keyboard``: the bridge's keyboard teleop (``firmware_bridge.keyboard``: w/a/s/d, space,
  e = e-stop, q = quit) on the terminal.
- ``gamepad``: a joystick through evdev (optional: ``pip install evdev``).
- ``scripted``: the twin's privileged expert (``sim serve --link`` sends its command with the
  sensors); tests and the twin stand in for a person through the same bus path.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from onboard.types import NEUTRAL, Command

TELEOP_TOPIC = "/teleop"
SOURCES = ("rc", "keyboard", "gamepad", "scripted")


class TeleopError(ValueError):
    """A teleop source that cannot run here (no twin expert, no terminal, no gamepad...)."""


@dataclass(frozen=True)
class TeleopInput:
    """What the person asked for at one tick, with the raw values it came from."""

    source: str
    command: Command  # before the supervisor; neutral when the input is lost
    t_input: float | None  # when the input was read (the source's clock); None: never
    sticks: dict[str, float] = field(default_factory=dict)  # raw values (PWM, axes, keys)
    lost: bool = False  # no fresh input: the car is held at neutral
    quit: bool = False  # the person asked to stop driving


class TeleopSource(Protocol):
    """One small interface for every way a person drives (see onboard/teleop/sources.py)."""

    name: str

    def read(self, now: float, snap) -> TeleopInput:
        """The command for this tick; ``snap`` is the loop's ``Snapshot``."""

    def close(self) -> None: ...


def teleop_tick(agent, source: TeleopSource, now: float, snap):
    """One tick driven by ``source``: its command, limited by the agent's supervisor.

    Returns ``(TickOutput, TeleopInput)``; the agent itself does not decide (router and cloud
    stay off), so nothing is sent to a cloud and the books count a local-cost decision."""
    from onboard.loop.agent import TickOutput

    t0 = time.perf_counter()
    given = source.read(now, snap)
    cmd = NEUTRAL if given.lost else given.command
    timings = {"teleop": time.perf_counter() - t0}
    verdict = None
    if agent.supervisor is not None:
        t1 = time.perf_counter()
        verdict = agent.supervisor.check(cmd.steering_rad, cmd.speed_mps, snap.scan,
                                         snap.speed_mps)
        timings["safety"] = time.perf_counter() - t1
        agent.counters.interventions += verdict.intervened
    final = Command(verdict.steering_rad, verdict.speed_mps) if verdict else cmd
    agent.counters.ticks += 1
    out = TickOutput(final, cmd, "teleop", True, False, 0, sum(timings.values()), verdict,
                     np.zeros(2, np.float32), timings)
    return out, given


def record_teleop(recorder, t: float, given: TeleopInput) -> None:
    """``/teleop``: who drove, the raw input and the asked-for command (before the supervisor)."""
    recorder.scalars(TELEOP_TOPIC, t, {
        "source": given.source, "t_input": given.t_input, "lost": given.lost,
        "steering_rad": given.command.steering_rad, "speed_mps": given.command.speed_mps,
        **{f"stick_{k}": float(v) for k, v in given.sticks.items()}})


def make_source(name: str, vehicle=None, limits=None, clock=time.monotonic) -> TeleopSource:
    """The source ``--teleop NAME`` names; TeleopError when it cannot run with this car."""
    from onboard.teleop import sources

    if name == "scripted":
        return sources.ScriptedTeleop()
    if name == "keyboard":
        return sources.KeyboardTeleop.on_terminal(vehicle)
    if name == "gamepad":
        return sources.GamepadTeleop.open(limits)
    if name == "rc":
        return sources.RcTeleop.from_vehicle(vehicle, clock)
    raise TeleopError(f"unknown teleop source {name!r}; choose from {', '.join(SOURCES)}")
