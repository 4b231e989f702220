"""``python -m sim serve``: run the twin as the car's own low-level controller on a real bus.

``--vehicle mavlink --address 127.0.0.1:14550`` plays an ArduPilot Rover on UDP (connect with
``udpout:127.0.0.1:14550``; MAVProxy: ``mavproxy.py --master=udpout:127.0.0.1:14550``);
``--vehicle vesc --address udp_multicast:239.74.163.2`` plays a VESC on a python-can bus (connect
with ``can:udp_multicast:239.74.163.2``; any python-can URL works, ``virtual:NAME`` in-process).

Each control tick (20 Hz, the twin's period): ``device.poll(now)``, ``cmd = device.output(now)``,
``state = twin.step(cmd)``, ``device.publish(now, state)``. In ``--realtime`` the loop is paced
on the wall clock with drift-free deadlines (a late tick is counted in ``overruns`` and the
schedule skips ahead rather than bursting, while the world moves through the skipped periods
under the command the device held, so it keeps the wall clock's time), and between ticks the
device is polled and publishes at ``io_rate_hz`` (100 Hz) so that its telemetry keeps its own
rates (VESC STATUS at 50 Hz).
Without ``--realtime`` the twin runs in lockstep: ``Server.tick()`` advances one period of
simulated time per call, driven by the onboard agent over the sensor link (``--link``, see
sim/twin_link.py); between the agent's steps the device keeps talking on the wall clock.
"""

from __future__ import annotations

import argparse
import math
import signal
import sys
import threading
import time
from collections.abc import Callable
from typing import Protocol

from firmware_bridge.errors import BridgeError
from firmware_bridge.geometry import DEFAULT_GEOMETRY, DEFAULT_LIMITS
from firmware_bridge.geometry import yaw_rate as bicycle_yaw_rate
from firmware_bridge.schedule import Deadlines
from sim.devices.device import Device
from sim.types import NEUTRAL, Command, Pose2D, VehicleState


class TwinPort(Protocol):
    """What the server needs from the twin: one control period per ``step``."""

    period_s: float
    state: VehicleState  # the state before the next step (telemetry before the first tick)

    def step(self, cmd: Command) -> VehicleState: ...


MAX_HOLD_S = 0.5  # the longest stall the real-time world moves through under a held command
BUS_TWIN_REVERSE_MPS = 1.5  # the bus twin can reverse, unlike the racecar: kept as it was


class KinematicTwin:
    """A bicycle model with slew-limited actuators: a light stand-in for ``TwinWorld``.

    Use it where PyBullet is not wanted (bus tests, quick HIL checks); its limits are the car's
    (``DEFAULT_LIMITS``, as the twin's ``CarConfig``) except reverse.
    """

    def __init__(self, period_s: float = 0.05, wheelbase_m: float = DEFAULT_GEOMETRY.wheelbase_m,
                 max_speed_mps: float = DEFAULT_LIMITS.speed_max_mps,
                 max_reverse_mps: float = BUS_TWIN_REVERSE_MPS,
                 max_steering_rad: float = DEFAULT_LIMITS.steering_max_rad,
                 steering_rate_rad_s: float = DEFAULT_LIMITS.steering_rate_rad_s,
                 accel_mps2: float = DEFAULT_LIMITS.accel_mps2,
                 decel_mps2: float = DEFAULT_LIMITS.decel_mps2, battery_V: float = 8.0) -> None:
        self.period_s = period_s
        self.wheelbase_m, self.battery_V = wheelbase_m, battery_V
        self.max_speed, self.max_reverse, self.max_steer = max_speed_mps, max_reverse_mps, \
            max_steering_rad
        self.steer_rate, self.accel, self.decel = steering_rate_rad_s, accel_mps2, decel_mps2
        self.t = 0.0
        self.state = VehicleState(0.0, Pose2D(0.0, 0.0, 0.0, 0.0), 0.0, 0.0, battery_V)

    def step(self, cmd: Command) -> VehicleState:
        dt, s = self.period_s, self.state
        steer_t = max(-self.max_steer, min(self.max_steer, cmd.steering_rad))
        speed_t = max(-self.max_reverse, min(self.max_speed, cmd.speed_mps))
        steer = s.steering_rad + max(-self.steer_rate * dt, min(self.steer_rate * dt,
                                                                 steer_t - s.steering_rad))
        rate = self.accel if abs(speed_t) > abs(s.speed_mps) else self.decel
        speed = s.speed_mps + max(-rate * dt, min(rate * dt, speed_t - s.speed_mps))
        yaw_rate = bicycle_yaw_rate(speed, steer, self.wheelbase_m)
        yaw_mid = s.pose.yaw + 0.5 * yaw_rate * dt
        self.t += dt
        x = s.pose.x + speed * math.cos(yaw_mid) * dt
        y = s.pose.y + speed * math.sin(yaw_mid) * dt
        yaw = math.atan2(math.sin(s.pose.yaw + yaw_rate * dt), math.cos(s.pose.yaw + yaw_rate * dt))
        self.state = VehicleState(self.t, Pose2D(self.t, x, y, yaw), speed, steer, self.battery_V)
        return self.state


class WorldTwin:
    """``sim.world.TwinWorld`` behind ``TwinPort``: one route episode, restarted when it ends
    (collision, deviation, goal); the step limit is lifted so that serving can run for hours."""

    def __init__(self, route, seed: int = 0, pedestrians: int = 0, config=None) -> None:
        from dataclasses import replace

        from sim.config import TwinConfig
        from sim.world import TwinWorld

        cfg = replace(config or TwinConfig(), render=False, max_steps=10**9)
        self.world = TwinWorld(cfg)
        self.route, self.seed, self.pedestrians = route, seed, pedestrians
        self.period_s = cfg.dt
        self.episodes = 0
        self.state = self.world.reset(seed, route, pedestrians).truth

    def step(self, cmd: Command) -> VehicleState:
        r = self.world.step(cmd)
        self.state = r.obs.truth
        if r.done:
            print(f"twin: episode ended ({r.reason}); restarting the route", flush=True)
            self.episodes += 1
            self.state = self.world.reset(self.seed + self.episodes, self.route,
                                          self.pedestrians).truth
        return self.state

    def close(self) -> None:
        self.world.close()


class Server:
    """Drives one device against one twin, in real time (``run``) or lockstep (``tick``)."""

    def __init__(self, twin: TwinPort, device: Device, io_rate_hz: float = 100.0,
                 clock: Callable[[], float] = time.monotonic,
                 on_tick: Callable[[float, Command, VehicleState], None] | None = None) -> None:
        self.twin, self.device = twin, device
        self.io_period = 1.0 / io_rate_hz
        self._clock = clock
        self.on_tick = on_tick
        self.state = twin.state
        self.last_command: Command = NEUTRAL
        self.sim_t = 0.0
        self._t0: float | None = None  # wall-clock origin, kept across run() calls
        self._lockstep_t0 = clock()
        self.ticks = 0
        self.overruns = 0
        self._hold_limit = max(1, int(MAX_HOLD_S / twin.period_s))  # in periods
        self.held_periods = 0  # periods the world moved through a stall under the held command
        self.frozen_s = 0.0  # world time lost to stalls longer than MAX_HOLD_S

    def _control(self, now: float) -> VehicleState:
        self.device.poll(now)
        self.last_command = self.device.output(now)
        self.state = self.twin.step(self.last_command)
        self.ticks += 1
        self.device.publish(now, self.state)
        if self.on_tick is not None:
            self.on_tick(now, self.last_command, self.state)
        return self.state

    def _hold_through(self, missed: int | None) -> None:
        """After a stall the world moves through the periods the loop skipped, under the
        command the device held: a car does not stop in time when its controller's CPU is
        busy, and a world that froze would make every rate measured against the wall clock
        (braking, acceleration) come out wrong by the stall. More than ``MAX_HOLD_S`` is a
        hang, not a stall: that much is moved and the rest is counted in ``frozen_s``."""
        if not missed:
            return
        n = min(missed, self._hold_limit)
        for _ in range(n):
            self.state = self.twin.step(self.last_command)
        self.held_periods += n
        self.frozen_s += (missed - n) * self.twin.period_s

    def tick(self) -> VehicleState:
        """Lockstep: one control period of simulated time for the world."""
        state = self._control(self.device_t)
        self.sim_t += self.twin.period_s
        return state

    @property
    def device_t(self) -> float:
        """The devices' clock in lockstep: the wall clock. The world moves in simulated time,
        but the bus peers' timers (the bridge's heartbeats, resends and watchdog, the firmware's
        fixed 3 s GUIDED target timeout, GCS failsafe and VESC app timeout) all run on the wall
        clock: a device on simulated time would see a twin running 5x faster than real time
        miss heartbeats."""
        return self._clock() - self._lockstep_t0

    def idle(self) -> None:
        """Lockstep with no agent stepping: keep the device talking (heartbeats, acks) without
        moving the world, so connecting and arming work and a hung agent trips the firmware's
        own timeouts."""
        self.device.poll(self.device_t)
        self.device.publish(self.device_t, self.state)

    def run(self, stop: threading.Event | None = None, duration_s: float | None = None) -> None:
        """Real time until ``stop`` is set or ``duration_s`` has passed; the devices see seconds
        since the first ``run`` (so a paused and resumed server keeps one time base)."""
        stop = stop or threading.Event()
        period = self.twin.period_s
        start = self._clock()
        if self._t0 is None:
            self._t0 = start
        t0 = self._t0
        due = Deadlines(period, start)
        missed: int | None = None
        while not stop.is_set():
            now = self._clock()
            if duration_s is not None and now - start >= duration_s:
                return
            if now >= due.next_t:
                self._hold_through(missed)
                self._control(now - t0)
                missed = due.advance(self._clock())  # skip ahead, never burst
                if missed is not None:
                    self.overruns += 1
            else:
                self.device.poll(now - t0)
                self.device.publish(now - t0, self.state)
            wake = min(due.next_t, self._clock() + self.io_period)
            stop.wait(max(0.0, wake - self._clock()))


def make_device(vehicle: str, address: str, params: dict[str, float] | None = None,
                vesc_id: int = 0) -> tuple[Device, str]:
    """The device for ``--vehicle`` and a line telling how to connect to it."""
    if vehicle == "mavlink":
        from sim.devices.mavlink_rover import MavlinkRover

        rover = MavlinkRover(address, params=params)
        host, port = rover.address
        return rover, (f"twin: ArduPilot Rover (sysid {rover.cfg.sysid}) on udp {host}:{port}; "
                       f"connect with udpout:{host}:{port}")
    from sim.devices.vesc import MockVesc, VescDeviceConfig

    if params:
        raise ValueError("--param applies to --vehicle mavlink only")
    url = address if address.startswith("can:") else f"can:{address}"
    vesc = MockVesc(url, VescDeviceConfig(vesc_id=vesc_id))
    return vesc, f"twin: VESC id {vesc_id} on {url}; connect with {url}"


def _param(text: str) -> tuple[str, float]:
    name, sep, value = text.partition("=")
    try:
        return name.strip(), float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--param needs NAME=NUMBER, got {text!r}") from None


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The serve flags; the scenario flags come from ``sim.args.add_world_args``."""
    from onboard.argtypes import positive_float
    from sim.args import add_appearance_arg

    p.add_argument("--vehicle", choices=("mavlink", "vesc"), default="mavlink",
                   help="which low-level controller to play (default mavlink)")
    p.add_argument("--address", default=None,
                   help="mavlink: HOST:PORT to bind (default 127.0.0.1:14550; port 0 picks one); "
                        "vesc: python-can URL INTERFACE:CHANNEL[?port=N] (default "
                        "udp_multicast:239.74.163.2)")
    p.add_argument("--realtime", action="store_true",
                   help="pace on the wall clock; default: lockstep, advanced by the agent over "
                        "the sensor link (--link)")
    p.add_argument("--link", default=None, metavar="HOST:PORT",
                   help="serve camera, LiDAR and goal to the onboard agent on this TCP address "
                        "(port 0 picks one; printed as 'twin-link: HOST:PORT'); required "
                        "without --realtime")
    p.add_argument("--twin", choices=("world", "kinematic"), default="world",
                   help="the PyBullet TwinWorld (default) or a light kinematic bicycle model")
    p.add_argument("--barrier-s", type=positive_float, default=None, metavar="S",
                   help="lockstep: how long (wall clock) a step waits for the agent's command "
                        "before it advances without it and counts a barrier timeout (default "
                        "sim.twin_link.BARRIER_S)")
    p.add_argument("--route-index", type=int, default=0, help="which route of --routes")
    p.add_argument("--param", type=_param, action="append", default=[], metavar="NAME=VALUE",
                   help="ArduPilot parameter of the mock Rover, e.g. FS_GCS_ENABLE=0 (repeat)")
    p.add_argument("--vesc-id", type=int, default=0, help="CAN id of the mock VESC (default 0)")
    p.add_argument("--seconds", type=float, default=None, help="stop after this long")
    add_appearance_arg(p)


def register(sub) -> None:
    """Add ``serve`` to ``python -m sim``."""
    from sim.args import add_world_args

    p = sub.add_parser("serve", help="serve the twin as an ArduPilot Rover (MAVLink/UDP) or a "
                                     "VESC (CAN) for firmware_bridge, MAVProxy, ...")
    add_arguments(p)
    add_world_args(p)
    p.set_defaults(func=run)


def _make_twin(args: argparse.Namespace) -> TwinPort:
    if args.twin == "kinematic":
        return KinematicTwin(max_speed_mps=args.max_speed)
    from sim.args import pedestrians_of, world_config
    from sim.routes import load_routes

    routes = load_routes(args.routes)
    if not 0 <= args.route_index < len(routes):
        raise IndexError(f"--route-index {args.route_index}: {args.routes} has {len(routes)} "
                         "routes")
    return WorldTwin(routes[args.route_index], args.seed, pedestrians_of(args),
                     world_config(args))


#: The flags that shape a TwinWorld's scene: the kinematic stand-in has none, so any of them
#: set away from its default is refused rather than ignored.
SCENE_FLAGS = ("density", "pedestrians", "routes", "route_index", "seed", "camera", "appearance")


def _scene_defaults() -> dict:
    """The scene flags' defaults, as ``serve``'s own parser has them."""
    from sim.args import add_world_args

    p = argparse.ArgumentParser()
    add_arguments(p)
    add_world_args(p)
    return {name: p.get_default(name) for name in SCENE_FLAGS}


def kinematic_refusal(args: argparse.Namespace) -> str | None:
    """Why ``--twin kinematic`` cannot serve these flags, or None when it can."""
    if args.twin != "kinematic":
        return None
    if args.link is not None:
        return ("--twin kinematic renders no camera or LiDAR, so it cannot serve --link; "
                "drop --link (and run --realtime) or use --twin world")
    scene = [f"--{name.replace('_', '-')}" for name, default in _scene_defaults().items()
             if getattr(args, name, default) != default]
    if scene:
        return (f"--twin kinematic has no scene: {', '.join(scene)} would be ignored; drop "
                f"{'it' if len(scene) == 1 else 'them'} or use --twin world")
    return None


def run(args: argparse.Namespace) -> int:
    refusal = kinematic_refusal(args)
    if refusal is not None:
        print(f"error: {refusal}", file=sys.stderr)
        return 2
    if not args.realtime and args.link is None:
        print("error: lockstep serving is driven by the agent over the sensor link: give "
              "--link HOST:PORT, or --realtime to pace the twin on the wall clock",
              file=sys.stderr)
        return 2
    address = args.address or ("127.0.0.1:14550" if args.vehicle == "mavlink"
                               else "udp_multicast:239.74.163.2")
    try:
        twin = _make_linked_twin(args) if args.link else _make_twin(args)
        device, banner = make_device(args.vehicle, address, dict(args.param), args.vesc_id)
    except (OSError, ValueError, KeyError, IndexError, BridgeError) as e:
        print(f"error: {type(e).__name__}: {e}", file=sys.stderr)
        return 1
    stop = threading.Event()
    server = Server(twin, device)
    link = None
    if args.link:
        from sim.twin_link import TwinLinkServer

        link = TwinLinkServer(twin, server, args.link, lockstep=not args.realtime,
                              barrier_s=args.barrier_s)

    def _stop(*_):
        stop.set()
        if link is not None:
            link.stop()

    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, _stop)
    print(banner, flush=True)
    if link is not None:
        print(f"twin-link: {link.address}", flush=True)
    try:
        if args.realtime:
            if link is not None:
                link.start()
            server.run(stop, args.seconds)
        else:
            link.serve_forever()
    finally:
        if link is not None:
            link.stop()
        device.close()
        if hasattr(twin, "close"):
            twin.close()
    return 0


def _make_linked_twin(args: argparse.Namespace):
    from sim.args import pedestrians_of, world_config
    from sim.routes import load_routes
    from sim.twin_link import LinkedWorld

    return LinkedWorld(load_routes(args.routes), world_config(args), pedestrians_of(args),
                       str(args.routes), args.seed, restart=args.realtime)


def main(argv: list[str] | None = None) -> int:
    from sim.args import add_world_args

    p = argparse.ArgumentParser(prog="python -m sim serve", description=__doc__.split("\n")[0])
    add_arguments(p)
    add_world_args(p)
    return run(p.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
