"""The twin's side of the sensor link (the protocol: onboard/twin/protocol.py).

``LinkedWorld`` is a ``sim.serve.TwinPort`` over ``TwinWorld`` that keeps the whole observation
(camera, LiDAR, goal), not only the car's state; ``TwinLinkServer`` answers one agent at a time:

- lockstep (default): ``Reset`` starts an episode; ``Step(command)`` first waits (up to
  ``BARRIER_S`` on the wall clock) until the vehicle device outputs the agent's command, i.e.
  until what the agent put on the bus has arrived, then advances the twin one control period and
  returns the new sensors. Twin and agent therefore share one simulated clock, and a run through
  the buses matches ``sim run``. A step whose command never arrived still advances; it is
  counted in every later ``Sensors.barrier_timeouts`` of the session.
- real time (``sim serve --realtime``): the serve loop advances the twin on the wall clock
  (restarting episodes on the next route as they end); ``Latest`` returns the newest sensors.
"""

from __future__ import annotations

import contextlib
import socket
import threading
import time

from onboard.twin.protocol import (
    PROTOCOL,
    Bye,
    Error,
    Hello,
    Latest,
    LinkError,
    Reset,
    Sensors,
    Step,
    Welcome,
    recv,
    send,
)
from sim import scenarios
from sim.config import TwinConfig
from sim.expert import Expert
from sim.routes import Route
from sim.types import Command, VehicleState
from sim.world import StepResult, TwinWorld
from sim.world_ports import world_sensors

# how long a lockstep step waits for the agent's command to reach the device: it ends as soon as
# the command is there, so the bound only has to outlast a starved sender on a loaded machine
# (at 0.25 s, demos beside training runs at load 9 timed out about once an episode)
BARRIER_S = 1.0


class LinkedWorld:
    """TwinWorld behind ``TwinPort``, keeping the newest full observation for the link."""

    def __init__(self, routes: list[Route], config: TwinConfig | None = None,
                 pedestrians: int = 0, route_set: str = "", seed: int = 0,
                 restart: bool = False) -> None:
        self.world = TwinWorld(config or TwinConfig())
        self.routes = {r.name: r for r in routes}
        self.route_set = route_set
        self.pedestrians = pedestrians
        self.period_s = self.world.cfg.dt
        self.restart = restart  # real time: a finished episode is followed by the next route
        self.lock = threading.Lock()
        self.result: StepResult | None = None
        self.scenario = None  # what a Reset's scenario runs before each step
        self._seed, self._episodes = seed, 0
        self.expert = Expert()  # privileged: its command rides along for scripted teleop
        self.expert_cmd: Command | None = None
        self.reset(seed, next(iter(self.routes)), pedestrians)

    def reset(self, seed: int, route: str, pedestrians: int | None = None,
              scenario: str | None = None) -> StepResult:
        if route not in self.routes:
            raise ValueError(f"unknown route {route!r}; have {', '.join(self.routes)}")
        with self.lock:
            n = self.pedestrians if pedestrians is None else pedestrians
            staged = []
            obs = self.world.reset(seed, self.routes[route], n, setup=lambda w: staged.append(
                scenarios.start(w, scenario, seed)))
            self.scenario = staged[0] if staged else None
            self.result = StepResult(obs, False, None, None)
            self.state = obs.truth
            self.expert.reset(self.world)
            self.expert_cmd = self.expert.act(obs).command
            return self.result

    def start_over(self) -> StepResult:
        """The first route's start, the car at rest: where a lockstep session begins (a car
        frozen mid-drive by an agent that died would otherwise still read its old speed)."""
        return self.reset(self._seed, next(iter(self.routes)))

    def step(self, cmd: Command) -> VehicleState:
        if self.restart and self.result is not None and self.result.done:
            self._episodes += 1
            names = list(self.routes)
            self.reset(self._seed + self._episodes, names[self._episodes % len(names)])
        with self.lock:
            if self.result is not None and self.result.done:
                return self.state  # the episode is over: hold still until the next reset
            if self.scenario is not None:
                self.scenario.step(self.world, self.state.speed_mps)
            self.result = self.world.step(cmd)
            self.state = self.result.obs.truth
            self.expert_cmd = self.expert.act(self.result.obs).command
            return self.state

    def sensors(self, barrier_timeouts: int = 0) -> Sensors:
        with self.lock:
            return world_sensors(self.world, self.result, barrier_timeouts, self.expert_cmd)

    def welcome(self, lockstep: bool) -> Welcome:
        waypoints = {n: tuple(map(tuple, r.line.points.round(4).tolist()))
                     for n, r in self.routes.items()}
        return Welcome(PROTOCOL, lockstep, self.period_s, tuple(self.routes), self.route_set,
                       self.pedestrians, waypoints)

    def close(self) -> None:
        self.world.close()


def command_reached(device_cmd: Command, sent: Command, quantum: Command) -> bool:
    """Does the device hold the agent's command? Exactly: within half the wire's resolution
    (``Device.command_quantum``; the bridge's encoders round to nearest), so a device still
    holding the previous, nearly equal command is not taken for it (a tolerance of a whole
    quantum let slew timing into lockstep runs). Steering is unobservable at standstill on
    some command styles (a yaw rate means nothing at zero speed), so it is compared only when
    moving; an infinite quantum (an output that is the car's dynamics) is not compared."""
    def near(got: float, want: float, q: float) -> bool:
        return abs(got - want) <= 0.5 * q + 1e-9

    if not near(device_cmd.speed_mps, sent.speed_mps, quantum.speed_mps):
        return False
    return abs(sent.speed_mps) < 1e-3 or near(device_cmd.steering_rad, sent.steering_rad,
                                              quantum.steering_rad)


class TwinLinkServer:
    """TCP server for the sensor link; ``serve_forever`` in lockstep, ``start`` beside a
    real-time serve loop."""

    def __init__(self, world: LinkedWorld, server, address: str = "127.0.0.1:0",
                 lockstep: bool = True, barrier_s: float | None = BARRIER_S) -> None:
        host, _, port = address.rpartition(":")
        self.world, self.server, self.lockstep = world, server, lockstep
        self.barrier_s = BARRIER_S if barrier_s is None else barrier_s
        self.sock = socket.create_server((host or "127.0.0.1", int(port)))
        bound_host, bound_port = self.sock.getsockname()[:2]
        self.address = f"{bound_host}:{bound_port}"
        self.barrier_timeouts = 0  # in the current session
        self._stop = threading.Event()
        self._lock = threading.Lock()  # the device is shared with the idle pump
        self._last_step = time.monotonic()

    def stop(self) -> None:
        self._stop.set()
        with contextlib.suppress(OSError):
            self.sock.close()

    def _idle_pump(self) -> None:
        """While no agent is stepping, keep the device talking (its clock is the wall's)."""
        while not self._stop.wait(0.01):
            with self._lock:
                if time.monotonic() - self._last_step > 0.05:
                    self.server.idle()

    def start(self) -> threading.Thread:
        t = threading.Thread(target=self.serve_forever, name="twin-link", daemon=True)
        t.start()
        return t

    def serve_forever(self) -> None:
        if self.lockstep:
            threading.Thread(target=self._idle_pump, name="twin-idle", daemon=True).start()
        self.sock.settimeout(0.2)
        while not self._stop.is_set():
            try:
                conn, _ = self.sock.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            with conn:
                conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                self.barrier_timeouts = 0
                self._session(conn)

    def _session(self, conn: socket.socket) -> None:
        while not self._stop.is_set():
            try:
                msg = recv(conn)
            except LinkError as e:
                if "closed by the other side" in str(e):
                    return
                reply = Error(str(e))  # a malformed message: say so, keep the session
            except OSError:
                return
            else:
                if isinstance(msg, Bye):
                    return
                reply = self._answer(msg)
            try:
                send(conn, reply)
            except OSError:
                return

    def _answer(self, msg) -> Welcome | Sensors | Error:
        try:
            # a reset (a crowd's bodies: seconds on a busy machine) holds the world's own lock,
            # not the device's: the idle pump keeps the device's heartbeats going meanwhile (a
            # silent device was a lost link to the bridge, which then wanted a re-arm)
            if isinstance(msg, Hello):
                if self.lockstep:  # a new agent finds the car at rest, whatever the last left
                    self.world.start_over()
                return self.world.welcome(self.lockstep)
            if isinstance(msg, Reset):
                self.world.reset(msg.seed, msg.route, msg.pedestrians, msg.scenario)
                with self._lock:
                    self._last_step = time.monotonic()
            elif isinstance(msg, Step):
                if not self.lockstep:
                    return Error("this twin runs in real time: ask for Latest, not Step")
                self._step(msg.command)
            elif not isinstance(msg, Latest):
                return Error(f"the twin does not take {type(msg).__name__} messages")
            return self.world.sensors(self.barrier_timeouts)
        except ValueError as e:
            return Error(str(e))

    def _step(self, sent: Command) -> None:
        """Wait for the agent's command to arrive on the bus, then advance one period."""
        deadline = time.monotonic() + self.barrier_s
        with self._lock:
            dev, srv = self.server.device, self.server
            while True:
                srv.idle()  # the device keeps talking while it waits (heartbeats: a starved
                # agent's late command must not also cost the bridge its link)
                if command_reached(dev.output(srv.device_t), sent, dev.command_quantum()):
                    break
                if time.monotonic() > deadline:
                    self.barrier_timeouts += 1
                    break
                time.sleep(0.0002)
            srv.tick()
            self._last_step = time.monotonic()
