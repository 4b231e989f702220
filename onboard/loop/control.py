"""The control loop: newest timestamped sensor values -> agent -> vehicle, once per tick.

docs/architecture.md, one control tick: read the newest camera frame, LiDAR scan and odometry (a
value older than its ``stale_after_s`` stops the car: it is an error, never silently reused), run
the agent, send the command through the bridge, book and record the tick. ``ControlLoop.tick`` is
the only control tick there is: a car runs it on the wall clock with its drivers
(``CarPorts``), the twin runs it through its buses with ``onboard.twin.ports.TwinPorts`` (in
lockstep on the twin's clock), and ``sim run`` runs it in-process. What is learned or measured in
the twin is therefore what the car runs.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np

from firmware_bridge.geometry import DEFAULT_GEOMETRY, CarGeometry
from onboard.loop.agent import Agent, TickOutput
from onboard.loop.route import RouteTracker
from onboard.loop.schedule import Profiler, RateLoop
from onboard.score.energy import EnergyModel
from onboard.score.metrics import DecisionBook
from onboard.types import NEUTRAL, Command, Image, LaserScan, Pose2D

log = logging.getLogger("onboard.loop.control")


@dataclass(frozen=True)
class Snapshot:
    """The newest value of every input, each with its own timestamp (None: never received).

    ``truth`` and ``progress`` come only from the twin (privileged: metrics and plots, never
    the agent); ``done``/``reason`` end an episode (the twin's verdict, or the car's route end).
    """

    image: Image | None
    scan: LaserScan | None
    speed_mps: float | None
    speed_t: float | None
    goal: np.ndarray | None
    pose: Pose2D | None = None  # where the car believes it is (odometry / autopilot)
    truth: object | None = None  # onboard.twin.protocol.Truth
    progress: object | None = None  # onboard.twin.protocol.Progress
    done: bool = False
    reason: str | None = None
    barrier_timeouts: int = 0
    extra: dict = field(default_factory=dict)
    expert: Command | None = None  # the twin's privileged expert (scripted teleop only)


@runtime_checkable
class Ports(Protocol):
    """Where a tick's inputs come from: ``CarPorts`` on a car, ``onboard.twin.ports.TwinPorts``
    over the twin link, ``sim.world_ports.WorldPorts`` in-process."""

    def read(self, now: float) -> Snapshot: ...


@runtime_checkable
class LoopVehicle(Protocol):
    """What the loop drives: ``firmware_bridge.safety.SafeVehicle`` on a car and on the twin's
    buses, ``DirectVehicle`` where no bridge sits between (in-process, tests)."""

    def command(self, steering_rad: float, speed_mps: float) -> None: ...

    def limited(self, steering_rad: float, speed_mps: float):
        """What the bridge lets through of a command (``.steering_rad``, ``.speed_mps``)."""

    def wait_sent(self, timeout_s: float) -> bool:
        """Block until the last command is on the bus (lockstep: before the twin steps)."""


class DirectVehicle:
    """A ``LoopVehicle`` with nothing between the loop and the actuators: every command goes
    through as it is and is 'sent' at once. Subclasses implement ``command``."""

    def command(self, steering_rad: float, speed_mps: float) -> None:
        raise NotImplementedError

    def limited(self, steering_rad: float, speed_mps: float) -> Command:
        return Command(steering_rad, speed_mps)

    def wait_sent(self, timeout_s: float) -> bool:
        return True


@dataclass(frozen=True)
class Staleness:
    camera_s: float = 0.25
    lidar_s: float = 0.5
    odometry_s: float = 0.25

    def check(self, snap: Snapshot, now: float) -> list[str]:
        """Names of the inputs that are missing, too old or faulty."""
        return list(self.problems(snap, now))

    def problems(self, snap: Snapshot, now: float) -> dict[str, str]:
        """Each input that stops the car, with why: missing, older than its limit (it stopped
        publishing), or a fault its driver's port found (``extra["faults"]``)."""
        bad = {}
        image_t = snap.image.t if snap.image is not None else None
        scan_t = snap.scan.t if snap.scan is not None else None
        for name, t, limit in (("camera", image_t, self.camera_s),
                               ("lidar", scan_t, self.lidar_s),
                               ("odometry", snap.speed_t, self.odometry_s)):
            if t is None:
                bad[name] = "nothing received yet"
            elif now - t > limit:
                bad[name] = f"last value {now - t:.2f} s old (limit {limit:g} s)"
        if snap.goal is None:
            bad["goal"] = "no goal (no pose yet)"
        for name, why in snap.extra.get("faults", {}).items():
            bad.setdefault(name, why)
        return bad


class CarPorts:
    """Camera, LiDAR and the bridge's telemetry; the goal from the route and the car's pose
    (the autopilot's, or dead reckoning from speed and steering with the car's wheelbase)."""

    def __init__(self, camera, lidar, vehicle, tracker: RouteTracker,
                 geometry: CarGeometry = DEFAULT_GEOMETRY, goal_tolerance_m: float = 0.75,
                 frozen_after_s: float = 0.25) -> None:
        from onboard.sensors.health import FrozenFrame

        self.camera, self.lidar, self.vehicle, self.tracker = camera, lidar, vehicle, tracker
        self.geometry = geometry
        self.frozen = FrozenFrame()
        self.frozen_after_s = frozen_after_s  # identical frames for longer: a frozen camera
        self.goal_tolerance_m = goal_tolerance_m
        self._dead_reckoned = np.zeros(3)
        self._last_t: float | None = None

    def read(self, now: float) -> Snapshot:
        tel = self.vehicle.telemetry()
        pose = self._pose(tel, now)
        goal, done = None, False
        if pose is not None:
            goal, done = self.tracker.follow(pose, self.goal_tolerance_m)
        from onboard.sensors.health import sensor_faults

        image, scan = self.camera.read(), self.lidar.read()
        faults = sensor_faults(self.frozen, image, scan, self.frozen_after_s)
        return Snapshot(image, scan, tel.speed_mps, tel.speed_t, goal, pose=pose, done=done,
                        reason="goal" if done else None, extra={"faults": faults})

    def _pose(self, tel, now: float) -> Pose2D | None:
        if tel.pose is not None:
            return Pose2D(tel.pose.t, tel.pose.x, tel.pose.y, tel.pose.yaw)
        if tel.speed_mps is None:
            return None
        dt = 0.0 if self._last_t is None else now - self._last_t
        self._last_t = now
        x, y, yaw = self._dead_reckoned
        yaw += self.geometry.yaw_rate(tel.speed_mps, tel.command.steering_rad) * dt
        self._dead_reckoned = np.array([x + tel.speed_mps * math.cos(yaw) * dt,
                                        y + tel.speed_mps * math.sin(yaw) * dt, yaw])
        return Pose2D(now, *self._dead_reckoned)

    def close(self) -> None:
        for port in (self.camera, self.lidar):
            port.close()


class ControlLoop:
    """One tick: read, check staleness, decide, command, book, record. Never raises into the
    loop: a failing stage stops the car for that tick and is counted."""

    def __init__(self, agent: Agent, ports: Ports, vehicle: LoopVehicle,
                 staleness: Staleness | None = None,
                 recorder=None, energy: EnergyModel | None = None,
                 clock: Callable[[], float] = time.monotonic, teleop=None) -> None:
        self.agent, self.ports, self.vehicle = agent, ports, vehicle
        self.teleop = teleop  # an onboard.teleop.TeleopSource drives instead of the agent
        self.teleop_input = None  # its newest TeleopInput
        self.shadow = False  # with teleop: the agent decides too, recorded, never executed
        self.staleness = staleness or Staleness()
        self.recorder = recorder
        self.energy = energy or EnergyModel()
        self.clock = clock
        self.profiler = Profiler()
        self.counts = {"ticks": 0, "stale": 0, "errors": 0, "refused": 0, "cloud": 0,
                       "fallback": 0}
        self.last_error: str | None = None
        self.sources: list[str] = []
        self.snapshot: Snapshot | None = None
        self.output: TickOutput | None = None
        self.energy_J = 0.0  # what the last tick cost
        self.sent: Command = NEUTRAL  # what went on the bus last, as the bridge lets it through
        self._estop_seen: str | None = None  # the e-stop reason already recorded
        self._stale_inputs: set[str] = set()  # the inputs stopping the car, as last said
        self.reset_episode()

    def reset_episode(self) -> None:
        """Fresh books and trajectory (the agent's own state is reset by its owner)."""
        self.book = DecisionBook(self.energy)
        self.trajectory: list[tuple[float, float, float, float]] = []

    def tick(self, k: int, now: float) -> TickOutput | None:
        """One control period; the agent's output, or None when the car was stopped."""
        t0 = self.clock()
        self.counts["ticks"] += 1
        self.output = None
        self.energy_J = 0.0
        try:
            snap = self.snapshot = self.ports.read(now)
            t1 = self.clock()
            self.profiler.add("read", t1 - t0)
            problems = self.staleness.problems(snap, now)
            if problems:
                self.counts["stale"] += 1
                self._command(NEUTRAL)
                self._say_stale(problems)
                self._event(now, "stale", {"inputs": list(problems),
                                           "why": "; ".join(f"{k}: {v}"
                                                            for k, v in problems.items())})
                self.sources.append("stale")
                return None
            self._say_stale({})
            out = self._decide(now, snap)
            self.profiler.add_all(out.timings)
            t2 = self.clock()
            self._command(out.command)
            self.profiler.add("bridge", self.clock() - t2)
            self.output = out
            self.sources.append(out.source)
            if out.source in ("cloud", "fallback"):
                self.counts[out.source] += 1
            joules = self.energy_J = self.book.add(out.decision())
            self._trace(now, snap, out)
            if self.recorder is not None:
                record_tick(self.recorder, now, snap, out, joules)
                if self.teleop_input is not None:
                    from onboard.teleop import record_teleop

                    record_teleop(self.recorder, now, self.teleop_input)
            return out
        except Exception as e:  # the loop must survive anything a stage throws
            self.counts["errors"] += 1
            self.last_error = f"{type(e).__name__}: {e}"
            log.warning("tick %d failed, stopping the car for this tick: %s", k, self.last_error)
            self._command(NEUTRAL)
            self._event(now, "error", {"error": self.last_error})
            return None
        finally:
            self.profiler.add("tick", self.clock() - t0)

    def _decide(self, now: float, snap: Snapshot) -> TickOutput:
        """The agent's decision, or with ``teleop`` the person's command (supervised)."""
        if self.teleop is None:
            return self.agent.tick(now, snap.image.rgb, snap.goal, snap.scan, snap.speed_mps)
        from onboard.teleop import teleop_tick

        out, self.teleop_input = teleop_tick(self.agent, self.teleop, now, snap)
        if self.shadow:
            agent = self.agent.tick(now, snap.image.rgb, snap.goal, snap.scan, snap.speed_mps)
            if self.recorder is not None:
                self.recorder.scalars("/agent/shadow", now, {
                    "source": agent.source, "steering_rad": agent.command.steering_rad,
                    "speed_mps": agent.command.speed_mps})
        return out

    def _say_stale(self, problems: dict[str, str]) -> None:
        """One log line when the set of inputs that stop the car changes (not one a tick)."""
        if set(problems) == self._stale_inputs:
            return
        if problems:
            log.warning("car stopped: %s", "; ".join(f"{k}: {v}" for k, v in problems.items()))
        elif self._stale_inputs:
            log.warning("inputs fresh again (%s): driving", ", ".join(sorted(self._stale_inputs)))
        self._stale_inputs = set(problems)

    def _command(self, cmd: Command) -> None:
        from firmware_bridge.errors import BridgeError

        sp = self.vehicle.limited(cmd.steering_rad, cmd.speed_mps)
        self.sent = Command(sp.steering_rad, sp.speed_mps)
        try:
            self.vehicle.command(cmd.steering_rad, cmd.speed_mps)
        except BridgeError as e:  # not armed, e-stop, link lost: the bridge holds neutral
            self.counts["refused"] += 1
            self.last_error = str(e)
            self._report_estop()

    def _report_estop(self) -> None:
        """A latched e-stop (the operator's, the bridge's overspeed guard's) goes into the
        recording once per latch, with its reason: /events/estop."""
        tel = self.vehicle.telemetry()
        reason = tel.estop_reason if tel.estop else None
        if reason is not None and reason != self._estop_seen:
            log.error("e-stop latched: %s", reason)
            self._event(self.clock(), "estop", {"reason": reason})
        self._estop_seen = reason

    def _trace(self, now: float, snap: Snapshot, out: TickOutput) -> None:
        """Where the car was and who decided (plots): the twin's truth, else its own pose."""
        where = snap.truth if snap.truth is not None else snap.pose
        if where is not None:
            self.trajectory.append((now, where.x, where.y, float(out.source in ("cloud", "hold"))))

    def _event(self, t: float, kind: str, data: dict) -> None:
        if self.recorder is not None:
            self.recorder.scalars(f"/events/{kind}", t, data)


def record_tick(recorder, t: float, snap: Snapshot, out: TickOutput, energy_J: float) -> None:
    """The tick's telemetry: the same topics and fields on a car and on the twin."""
    recorder.image(t, snap.image.rgb)
    recorder.scan(t, snap.scan)
    if snap.pose is not None:
        recorder.pose(t, snap.pose)
    recorder.scalars("/agent/decision", t, {
        "source": out.source, "cloud_request": out.cloud_request, "bytes_sent": out.bytes_sent,
        "steering_rad": out.command.steering_rad, "speed_mps": out.command.speed_mps,
        "policy_speed_mps": out.policy_command.speed_mps,
        "local_steering": float(out.local_action[0]), "local_speed": float(out.local_action[1]),
        "decision_s": out.decision_s, "wait_s": out.wait_s, "energy_J": energy_J})
    recorder.scalars("/agent/timing_ms", t, {k: v * 1e3 for k, v in out.timings.items()})
    recorder.scalars("/route", t, {"goal_x": float(snap.goal[0]), "goal_y": float(snap.goal[1])})
    if out.verdict is not None and out.verdict.intervened:
        recorder.scalars("/events/safety", t, {
            "reason": out.verdict.reason, "free_m": min(out.verdict.free_m, 1e3),
            "from_speed_mps": out.policy_command.speed_mps, "to_speed_mps": out.command.speed_mps})


def run_loop(loop: ControlLoop, rate_hz: float, seconds: float | None = None,
             stop=None, until_done: bool = False) -> RateLoop:
    """On the wall clock at ``rate_hz`` until ``stop`` is set, ``seconds`` pass or (with
    ``until_done``) the ports say the run is over; returns the scheduler."""
    sched = RateLoop(rate_hz)
    end = None if seconds is None else time.monotonic() + seconds

    def tick(k: int, now: float):
        loop.tick(k, now)
        if stop is not None and stop.is_set():
            return False
        if until_done and loop.snapshot is not None and loop.snapshot.done:
            return False
        return end is None or now < end

    sched.run(tick)
    return sched
