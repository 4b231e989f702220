"""The twin's side of the sensor link (onboard/twin_link.py has the protocol and the client).

``LinkedWorld`` is a ``sim.serve.TwinPort`` over ``TwinWorld`` that keeps the whole observation
(camera, LiDAR, goal), not only the car's state; ``TwinLinkServer`` answers one agent at a time:

- lockstep (default): ``reset`` starts an episode; ``step`` first waits (briefly, on the wall
  clock) until the vehicle device has received the command the agent says it just sent, then
  advances the twin one control period and returns the new sensors. Twin and agent therefore
  share one simulated clock, and a run through the buses matches ``sim run``.
- real time (``sim serve --realtime``): the serve loop advances the twin on the wall clock;
  ``latest`` returns the newest sensors.
"""

from __future__ import annotations

import contextlib
import socket
import threading
import time

from onboard.twin_link import LinkError, encode_sensors, recv_message, send_message
from sim.config import TwinConfig
from sim.routes import Route
from sim.types import Command, VehicleState
from sim.world import StepResult, TwinWorld

BARRIER_S = 0.25  # how long a lockstep step waits for the agent's command to reach the device


class LinkedWorld:
    """TwinWorld behind ``TwinPort``, keeping the newest full observation for the link."""

    def __init__(self, routes: list[Route], config: TwinConfig | None = None) -> None:
        self.world = TwinWorld(config or TwinConfig())
        self.routes = {r.name: r for r in routes}
        self.period_s = self.world.cfg.dt
        self.lock = threading.Lock()
        self.result: StepResult | None = None
        self.reset(0, next(iter(self.routes)), 0)

    def reset(self, seed: int, route: str, pedestrians: int) -> StepResult:
        if route not in self.routes:
            raise ValueError(f"unknown route {route!r}; have {', '.join(self.routes)}")
        with self.lock:
            obs = self.world.reset(seed, self.routes[route], pedestrians)
            self.result = StepResult(obs, False, None, None)
            self.state = obs.truth
            return self.result

    def step(self, cmd: Command) -> VehicleState:
        with self.lock:
            if self.result is not None and self.result.done:
                return self.state  # the episode is over: hold still until the next reset
            self.result = self.world.step(cmd)
            self.state = self.result.obs.truth
            return self.state

    def message(self) -> tuple[dict, tuple[bytes, bytes]]:
        with self.lock:
            r, w = self.result, self.world
            o = r.obs
            pr = w.progress
            truth = {"x": o.truth.pose.x, "y": o.truth.pose.y, "yaw": o.truth.pose.yaw,
                     "speed": o.truth.speed_mps}
            progress = {"route": w.route.name, "route_length_m": w.line.length,
                        "progress_m": pr.progress_m, "distance_m": pr.distance_m,
                        "max_deviation_m": pr.max_deviation_m, "collisions": pr.collisions}
            return encode_sensors(w.k, o.t, r.done, r.reason, o.goal, o.odom.speed_mps,
                                  o.image.rgb, o.scan, truth, progress)

    def close(self) -> None:
        self.world.close()


def command_reached(device_cmd: Command, sent: list[float] | None, tol: float = 0.02) -> bool:
    """Has the device picked up the agent's command? Steering is unobservable at standstill on
    some command styles (a yaw rate means nothing at zero speed), so it is compared only when
    moving; tolerances cover the wire's quantisation (PWM microseconds, float16 servo)."""
    if sent is None:
        return True
    steer, speed = sent
    if abs(device_cmd.speed_mps - speed) > max(tol * 1.5, 0.03):
        return False
    return speed < 0.05 or abs(device_cmd.steering_rad - steer) <= max(tol, 0.01)


class TwinLinkServer:
    """TCP server for the sensor link; ``serve_forever`` in lockstep, ``start`` beside a
    real-time serve loop."""

    def __init__(self, world: LinkedWorld, server, address: str = "127.0.0.1:0",
                 lockstep: bool = True) -> None:
        host, _, port = address.rpartition(":")
        self.world, self.server, self.lockstep = world, server, lockstep
        self.sock = socket.create_server((host or "127.0.0.1", int(port)))
        bound_host, bound_port = self.sock.getsockname()[:2]
        self.address = f"{bound_host}:{bound_port}"
        self.barrier_timeouts = 0
        self._stop = threading.Event()
        self._lock = threading.Lock()  # the device is shared with the idle pump
        self._last_step = time.monotonic()

    def stop(self) -> None:
        self._stop.set()
        with contextlib.suppress(OSError):
            self.sock.close()

    def _idle_pump(self) -> None:
        """While no agent is stepping, keep the device talking on the wall clock."""
        last = time.monotonic()
        while not self._stop.wait(0.01):
            now = time.monotonic()
            with self._lock:
                if now - self._last_step > 0.05:
                    self.server.idle(now - last)
            last = now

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
                self._session(conn)

    def _session(self, conn: socket.socket) -> None:
        while not self._stop.is_set():
            try:
                header, _ = recv_message(conn)
            except (LinkError, OSError):
                return
            op = header.get("op")
            try:
                if op == "bye":
                    return
                if op == "reset":
                    with self._lock:
                        self.world.reset(int(header["seed"]), str(header["route"]),
                                         int(header["pedestrians"]))
                        self._last_step = time.monotonic()
                elif op == "step":
                    if not self.lockstep:
                        raise ValueError("this twin runs in real time: use 'latest'")
                    self._step(header.get("command"))
                elif op != "latest":
                    raise ValueError(f"unknown op {op!r}")
                send_message(conn, *self.world.message())
            except (KeyError, TypeError, ValueError) as e:
                send_message(conn, {"op": "error", "message": str(e)})
            except OSError:
                return

    def _step(self, sent: list[float] | None) -> None:
        """Wait for the agent's command to arrive on the bus, then advance one period."""
        deadline = time.monotonic() + BARRIER_S
        with self._lock:
            dev, srv = self.server.device, self.server
            while True:
                dev.poll(srv.device_t)
                if command_reached(dev.output(srv.device_t), sent):
                    break
                if time.monotonic() > deadline:
                    self.barrier_timeouts += 1
                    break
                time.sleep(0.0002)
            srv.tick()
            self._last_step = time.monotonic()
