"""The real-time loop: newest timestamped sensor values -> agent -> vehicle, at a fixed rate.

ARCHITECTURE.md, one control tick: read the newest camera frame, LiDAR scan and odometry (a value
older than its ``stale_after_s`` stops the car: it is an error, never silently reused), run the
agent, send the command through the bridge, record. The same ``ControlLoop`` drives a car (ports
from the profile: OpenCV camera, X2 LiDAR, the bridge's telemetry) and the real-time twin
(ports from ``sim serve --realtime --link``), so a hardware-in-the-loop run tests the car's code.
"""

from __future__ import annotations

import json
import logging
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from onboard.agent import Agent
from onboard.loop import Profiler, RateLoop
from onboard.route import Polyline, RouteTracker
from onboard.types import Image, LaserScan

log = logging.getLogger("onboard.car")


@dataclass(frozen=True)
class Snapshot:
    """The newest value of every input, each with its own timestamp (None: never received)."""

    image: Image | None
    scan: LaserScan | None
    speed_mps: float | None
    speed_t: float | None
    goal: np.ndarray | None
    extra: dict = field(default_factory=dict)


@dataclass(frozen=True)
class Staleness:
    camera_s: float = 0.25
    lidar_s: float = 0.5
    odometry_s: float = 0.25

    def check(self, snap: Snapshot, now: float) -> list[str]:
        """Names of the inputs that are missing or too old."""
        bad = []
        if snap.image is None or now - snap.image.t > self.camera_s:
            bad.append("camera")
        if snap.scan is None or now - snap.scan.t > self.lidar_s:
            bad.append("lidar")
        if snap.speed_t is None or now - snap.speed_t > self.odometry_s:
            bad.append("odometry")
        if snap.goal is None:
            bad.append("goal")
        return bad


class CarPorts:
    """Camera, LiDAR and the bridge's telemetry; the goal from the route and the car's pose."""

    def __init__(self, camera, lidar, vehicle, tracker: RouteTracker) -> None:
        self.camera, self.lidar, self.vehicle, self.tracker = camera, lidar, vehicle, tracker
        self._dead_reckoned = np.zeros(3)
        self._last_t: float | None = None

    def read(self, now: float) -> Snapshot:
        tel = self.vehicle.telemetry()
        pose = self._pose(tel, now)
        goal = None
        if pose is not None:
            self.tracker.update(pose[0], pose[1])
            goal = self.tracker.goal(*pose)
        return Snapshot(self.camera.read(), self.lidar.read(), tel.speed_mps, tel.speed_t, goal)

    def _pose(self, tel, now: float):
        """The autopilot's pose if it has one, else dead reckoning from speed and steering."""
        if tel.pose is not None:
            return tel.pose.x, tel.pose.y, tel.pose.yaw
        if tel.speed_mps is None:
            return None
        dt = 0.0 if self._last_t is None else now - self._last_t
        self._last_t = now
        x, y, yaw = self._dead_reckoned
        yaw += tel.speed_mps * math.tan(tel.command.steering_rad) / 0.325 * dt
        self._dead_reckoned = np.array([x + tel.speed_mps * math.cos(yaw) * dt,
                                        y + tel.speed_mps * math.sin(yaw) * dt, yaw])
        return tuple(self._dead_reckoned)

    def close(self) -> None:
        for port in (self.camera, self.lidar):
            port.close()


class TwinRealtimePorts:
    """The real-time twin's sensor link; values are stamped when the twin produced them."""

    def __init__(self, link) -> None:
        self.link = link
        self._seen: tuple[int, float] | None = None  # (twin tick, local time first seen)
        self.last = None

    def read(self, now: float) -> Snapshot:
        s = self.link.latest()
        self.last = s
        if self._seen is None or s.k != self._seen[0]:
            self._seen = (s.k, now)
        t = self._seen[1]  # a twin that stopped ticking goes stale, like a dead sensor
        return Snapshot(Image(t, s.image.rgb), LaserScan(t, s.scan.angle_min,
                        s.scan.angle_increment, s.scan.range_min, s.scan.range_max,
                        s.scan.ranges), s.odom_speed_mps, t, s.goal,
                        {"done": s.done, "reason": s.reason})

    def close(self) -> None:
        self.link.close()


class ControlLoop:
    """One tick: read, check staleness, decide, command, record. Never raises into the loop:
    a failing stage stops the car for that tick and is counted."""

    def __init__(self, agent: Agent, ports, vehicle, staleness: Staleness | None = None,
                 recorder=None, clock=time.monotonic) -> None:
        self.agent, self.ports, self.vehicle = agent, ports, vehicle
        self.staleness = staleness or Staleness()
        self.recorder = recorder
        self.clock = clock
        self.profiler = Profiler()
        self.counts = {"ticks": 0, "stale": 0, "errors": 0, "refused": 0, "cloud": 0,
                       "fallback": 0}
        self.last_error: str | None = None
        self.sources: list[str] = []

    def tick(self, k: int, now: float) -> None:
        t0 = self.clock()
        self.counts["ticks"] += 1
        try:
            snap = self.ports.read(now)
            t1 = self.clock()
            self.profiler.add("read", t1 - t0)
            stale = self.staleness.check(snap, now)
            if stale:
                self.counts["stale"] += 1
                self._command(0.0, 0.0)
                self._record_event(now, "stale", {"inputs": stale})
                self.sources.append("stale")
                return
            out = self.agent.tick(now, snap.image.rgb, snap.goal, snap.scan, snap.speed_mps)
            self.profiler.add_all(out.timings)
            self.sources.append(out.source)
            if out.source in ("cloud", "fallback"):
                self.counts[out.source] += 1
            t2 = self.clock()
            self._command(out.command.steering_rad, out.command.speed_mps)
            self.profiler.add("bridge", self.clock() - t2)
            if self.recorder is not None:
                self.recorder.image(now, snap.image.rgb)
                self.recorder.scan(now, snap.scan)
                self.recorder.scalars("/agent/decision", now, {
                    "source": out.source, "steering_rad": out.command.steering_rad,
                    "speed_mps": out.command.speed_mps, "bytes_sent": out.bytes_sent,
                    "policy_speed_mps": out.policy_command.speed_mps})
                if out.verdict is not None and out.verdict.intervened:
                    self._record_event(now, "safety", {"reason": out.verdict.reason,
                                                       "to_speed_mps": out.command.speed_mps})
        except Exception as e:  # the loop must survive anything a stage throws
            self.counts["errors"] += 1
            self.last_error = f"{type(e).__name__}: {e}"
            log.warning("tick %d failed, stopping the car for this tick: %s", k, self.last_error)
            self._command(0.0, 0.0)
        finally:
            self.profiler.add("tick", self.clock() - t0)

    def _command(self, steering: float, speed: float) -> None:
        from firmware_bridge.errors import BridgeError

        try:
            self.vehicle.command(steering, speed)
        except BridgeError as e:  # not armed, e-stop, link lost: the bridge holds neutral
            self.counts["refused"] += 1
            self.last_error = str(e)

    def _record_event(self, t: float, kind: str, data: dict) -> None:
        if self.recorder is not None:
            self.recorder.scalars(f"/events/{kind}", t, data)


def run_loop(loop: ControlLoop, rate_hz: float, seconds: float | None = None,
             stop=None) -> RateLoop:
    """Run at ``rate_hz`` until ``stop`` is set or ``seconds`` pass; returns the scheduler."""
    sched = RateLoop(rate_hz)
    end = None if seconds is None else time.monotonic() + seconds

    def tick(k: int, now: float):
        loop.tick(k, now)
        if stop is not None and stop.is_set():
            return False
        return end is None or now < end

    sched.run(tick)
    return sched


def load_route_line(route: str) -> Polyline:
    """The first route of a unilcd-routes/1 file (waypoints in the odometry frame)."""
    path = Path(route)
    try:
        doc = json.loads(path.read_text())
        return Polyline(np.asarray(doc["routes"][0]["waypoints"], dtype=np.float64))
    except FileNotFoundError:
        raise ValueError(f"route file {path} not found ([control] route in the profile)") from None
    except (KeyError, IndexError, TypeError, ValueError) as e:
        raise ValueError(f"route file {path} is not a unilcd-routes/1 file: {e}") from None


def run_car(args) -> int:
    """``onboard drive --profile FILE`` on a real car."""
    import signal
    import threading

    from firmware_bridge.connect import open_vehicle
    from onboard.camera import open_camera
    from onboard.drive import agent_from_profile
    from onboard.lidar_x2 import X2Lidar
    from onboard.profile import load_profile
    from onboard.telemetry import Recorder

    prof = load_profile(args.profile)
    if prof.is_twin:
        raise ValueError(f"{args.profile} takes its sensors from the twin: use "
                         "`onboard drive --twin --profile ...`")
    agent = agent_from_profile(prof)
    tracker = RouteTracker(load_route_line(prof.control.route))
    camera = open_camera(prof.camera)
    lidar = X2Lidar(prof.lidar.source, prof.lidar.baudrate, beams=prof.lidar.beams,
                    range_min_m=prof.lidar.range_min_m, range_max_m=prof.lidar.range_max_m)
    vehicle = open_vehicle(config=prof.vehicle.bridge_config())
    out = Path(prof.telemetry.dir) / time.strftime("%Y%m%d-%H%M%S")
    recorder = Recorder.from_profile(out / "run.mcap", prof)
    stop = threading.Event()
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, lambda *_: stop.set())
    ports = CarPorts(camera, lidar, vehicle, tracker)
    staleness = Staleness(prof.camera.stale_after_s, prof.lidar.stale_after_s,
                          prof.odometry.stale_after_s)
    try:
        vehicle.connect()
        vehicle.arm()
        loop = ControlLoop(agent, ports, vehicle, staleness, recorder)
        sched = run_loop(loop, prof.control.rate_hz, args.seconds, stop)
    finally:
        vehicle.close()
        recorder.close()
        ports.close()
    print(json.dumps({"ticks": loop.counts, "overruns": sched.stats.overruns,
                      "jitter_ms": sched.jitter_ms(), "stages": loop.profiler.summary(),
                      "recording": str(out / "run.mcap")}))
    return 0
