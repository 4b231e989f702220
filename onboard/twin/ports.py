"""The twin as the control loop's ports: sensors over the twin link, and in lockstep its clock.

A car's loop reads camera, LiDAR and odometry from their drivers (``onboard.loop.control.CarPorts``) and
runs on the wall clock. Against ``sim serve`` the same ``ControlLoop`` reads them from the twin
link (``onboard.twin.protocol``) while its commands go over the real bus, and:
- in lockstep, time is the twin's simulated time: ``now`` is the stamp of the newest sensors,
  and ``advance(command)`` asks the twin for the next period once that command is on the bus
  (or ``request`` now and ``receive`` later, so the twin steps while the car's process works);
- in real time the twin paces itself; a reading is stamped with the local time at which its
  tick was first seen, so a twin that stops ticking goes stale like a dead sensor.
"""

from __future__ import annotations

import contextlib
import socket
import time
from collections.abc import Callable

from onboard.loop.control import Snapshot
from onboard.twin.protocol import (
    PROTOCOL,
    Bye,
    Error,
    Hello,
    Latest,
    LinkError,
    Message,
    Reset,
    Sensors,
    Step,
    Welcome,
    recv,
    send,
)
from onboard.types import Command, Image, LaserScan


class TwinLink:
    """The agent's end of the link: one TCP connection to ``sim serve --link``."""

    def __init__(self, address: str, timeout_s: float = 10.0) -> None:
        host, _, port = address.rpartition(":")
        try:
            self.sock = socket.create_connection((host or "127.0.0.1", int(port)), timeout_s)
        except (OSError, ValueError) as e:
            raise LinkError(f"cannot reach the twin's sensor link at {address}: {e} (start it "
                            "with `python -m sim serve --link HOST:PORT ...`)") from None
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.address = address
        self._awaiting = False  # a request is out and its answer not yet read
        welcome = self._call(Hello())
        if not isinstance(welcome, Welcome) or welcome.protocol != PROTOCOL:
            self.sock.close()
            raise LinkError(f"the twin at {address} speaks {getattr(welcome, 'protocol', '?')}, "
                            f"not {PROTOCOL}: update sim and onboard together")
        self.welcome = welcome

    def _call(self, msg: Message) -> Message:
        self._send(msg)
        return self._reply()

    def _send(self, msg: Message) -> None:
        if self._awaiting:
            raise LinkError(f"{type(msg).__name__} sent before the twin's answer to the last "
                            "step was collected")
        send(self.sock, msg)
        self._awaiting = True

    def _reply(self) -> Message:
        if not self._awaiting:
            raise LinkError("nothing was asked of the twin: no answer to collect")
        reply = recv(self.sock)
        self._awaiting = False
        if isinstance(reply, Error):
            raise LinkError(f"twin: {reply.message}")
        return reply

    def _sensors(self, msg: Message | None = None) -> Sensors:
        reply = self._call(msg) if msg is not None else self._reply()
        if not isinstance(reply, Sensors):
            raise LinkError(f"twin answered {type(reply).__name__} where sensors were due")
        return reply

    def reset(self, seed: int, route: str, pedestrians: int | None = None,
              scenario: str | None = None) -> Sensors:
        return self._sensors(Reset(seed, route, pedestrians, scenario))

    def step(self, command: Command) -> Sensors:
        return self._sensors(Step(command))

    def step_request(self, command: Command) -> None:
        """Ask for the next period without waiting: the twin steps while the caller works."""
        self._send(Step(command))

    def step_reply(self) -> Sensors:
        """The answer to the last ``step_request``."""
        return self._sensors()

    def latest(self) -> Sensors:
        return self._sensors(Latest())

    def close(self) -> None:
        with contextlib.suppress(OSError):
            send(self.sock, Bye())
        self.sock.close()


def snapshot(s: Sensors, t: float) -> Snapshot:
    """Sensors as the loop's snapshot, every value stamped ``t``."""
    scan = s.scan if s.scan.t == t else LaserScan(t, s.scan.angle_min, s.scan.angle_increment,
                                                  s.scan.range_min, s.scan.range_max,
                                                  s.scan.ranges)
    image = s.image if s.image.t == t else Image(t, s.image.rgb)
    return Snapshot(image, scan, s.odom.speed_mps, t, s.goal, pose=s.odom.pose, truth=s.truth,
                    progress=s.progress, done=s.done, reason=s.reason,
                    barrier_timeouts=s.barrier_timeouts, expert=s.expert)


class TwinPorts:
    """``ControlLoop`` ports over a ``TwinLink``; in lockstep also the loop's clock."""

    def __init__(self, link: TwinLink, clock: Callable[[], float] = time.monotonic) -> None:
        self.link = link
        self.lockstep = link.welcome.lockstep
        self._clock = clock
        self.sensors: Sensors | None = None
        self._seen: tuple[int, float] | None = None  # real time: (twin tick, local time seen)

    @property
    def now(self) -> float:
        """Lockstep: the simulated time of the newest sensors; real time: the local clock."""
        if self.lockstep:
            return self.sensors.t if self.sensors is not None else 0.0
        return self._clock()

    def reset(self, seed: int, route: str, pedestrians: int | None = None,
              scenario: str | None = None) -> Sensors:
        self.sensors = self.link.reset(seed, route, pedestrians, scenario)
        return self.sensors

    def advance(self, command: Command) -> Sensors:
        """Lockstep: one period, once the twin's device holds ``command``."""
        self.sensors = self.link.step(command)
        return self.sensors

    def request(self, command: Command) -> None:
        """``advance`` in two halves: the twin simulates the period while this process works
        (a real world does not wait for the car's computer), and ``receive`` collects it."""
        self.link.step_request(command)

    def receive(self) -> Sensors:
        self.sensors = self.link.step_reply()
        return self.sensors

    def read(self, now: float) -> Snapshot:
        if self.lockstep:
            if self.sensors is None:
                raise LinkError("lockstep twin: reset an episode before reading sensors")
            return snapshot(self.sensors, self.sensors.t)
        s = self.sensors = self.link.latest()
        if self._seen is None or s.k != self._seen[0]:
            self._seen = (s.k, now)
        return snapshot(s, self._seen[1])

    def close(self) -> None:
        self.link.close()
