"""The safety layer shared by both backends: the last software line between an agent and a motor.

Layered dead-man timers, each shorter than the one below it (docs/bridge.md):
the bridge's command watchdog (``watchdog_s``, 0.25 s) stops the car when the agent hangs; when
the bridge process dies, the deadman script on the autopilot (0.5 s), the firmware's own timeouts
(Rover's fixed 3 s GUIDED target timeout, RC_OVERRIDE_TIME, the VESC app timeout) and the GCS
failsafe stop it. On top: clamps and slew limits, an overspeed guard on the measured speed, a
latched e-stop, neutral-then-disarm on close / SIGTERM / exception / link loss, and no motion
after any of those without an explicit ``arm()`` followed by a fresh command.
"""

from __future__ import annotations

import atexit
import json
import logging
import math
import os
import signal
import threading
import time
from collections import deque
from collections.abc import Callable
from pathlib import Path

from firmware_bridge.backend import Link
from firmware_bridge.config import BridgeConfig, Limits, OverspeedGuard
from firmware_bridge.errors import ArmRefusedError, NotReadyError
from firmware_bridge.schedule import Deadlines
from firmware_bridge.vehicle import NEUTRAL, Setpoint, Telemetry

log = logging.getLogger(__name__)
STOPPED_MPS = 0.05  # a car measured this slow is at rest: it may be disarmed
STOP_POLL_S = 0.02


def _toward(value: float, target: float, max_step: float) -> float:
    return target if abs(target - value) <= max_step else value + math.copysign(max_step, target - value)


class SlewLimiter:
    """Clamp to the limits, then rate-limit steering and speed (asymmetric accel/decel).

    A sign change of speed brakes to zero at ``decel_mps2`` before accelerating the other way.
    """

    def __init__(self, limits: Limits) -> None:
        self.limits = limits
        self.output = NEUTRAL

    def clamp(self, sp: Setpoint) -> Setpoint:
        lim = self.limits
        steer = min(max(sp.steering_rad, -lim.steering_max_rad), lim.steering_max_rad)
        speed = min(max(sp.speed_mps, lim.speed_min_mps), lim.speed_max_mps)
        return Setpoint(steer, speed)

    def reset(self, sp: Setpoint = NEUTRAL) -> None:
        self.output = sp

    def step(self, target: Setpoint, dt: float) -> Setpoint:
        lim, out = self.limits, self.output
        target = self.clamp(target)
        dt = max(dt, 0.0)
        steer = _toward(out.steering_rad, target.steering_rad, lim.steering_slew_rad_s * dt)
        v, u = out.speed_mps, target.speed_mps
        if v * u < 0:  # reversing direction: brake to zero first
            speed = _toward(v, 0.0, lim.decel_mps2 * dt)
        elif abs(u) > abs(v):
            speed = _toward(v, u, lim.accel_mps2 * dt)
        else:
            speed = _toward(v, u, lim.decel_mps2 * dt)
        self.output = Setpoint(steer, speed)
        return self.output


class OverspeedMonitor:
    """Decides, from timestamped speed readings and the commands sent, when a car runs away.

    Pure and clock-free (times are passed in), so sequences of readings can be tested. The bound
    is the lower of the speed limit and the highest command of the last ``window_s``, plus the
    margin: braking or coasting down from a recent command is not a runaway, open-loop throttle
    that overshoots every command is.
    """

    def __init__(self, guard: OverspeedGuard, limits: Limits) -> None:
        self.guard = guard
        self.limit_mps = max(limits.speed_max_mps, -limits.speed_min_mps)
        self._commands: deque[tuple[float, float]] = deque()
        self._over_since: float | None = None

    def bound(self, now: float) -> float:
        while self._commands and now - self._commands[0][0] > self.guard.window_s:
            self._commands.popleft()
        recent = max((v for _, v in self._commands), default=0.0)
        return min(self.limit_mps, recent) + self.guard.margin_mps

    def fresh(self, now: float, speed_mps: float | None, speed_t: float | None) -> bool:
        """A reading young enough to judge (``stale_s``)."""
        return speed_mps is not None and speed_t is not None and now - speed_t <= self.guard.stale_s

    def update(self, now: float, command_mps: float, speed_mps: float | None,
               speed_t: float | None) -> str | None:
        """Feed one sender tick; returns the reason to trip, or None."""
        self._commands.append((now, abs(command_mps)))
        bound = self.bound(now)
        if not self.guard.enabled or not self.fresh(now, speed_mps, speed_t) or \
                abs(speed_mps) <= bound:
            self._over_since = None
            return None
        if self._over_since is None:
            self._over_since = now
        held = now - self._over_since
        if held < self.guard.time_s:
            return None
        what = "the limit" if bound == self.limit_mps + self.guard.margin_mps else "the commands"
        return (f"overspeed: measured {abs(speed_mps):.2f} m/s for {held:.2f} s, above "
                f"{what} + margin ({bound:.2f} m/s)")

    def reset(self, now: float | None = None, speed_mps: float | None = None,
              speed_t: float | None = None) -> None:
        """Forget the past; with a fresh ``speed_mps`` (the car's speed when armed), that speed
        counts as a command of ``now``: a car still rolling when armed (pushed, or coasting after
        its last driver died) may slow down over the window without tripping."""
        self._commands.clear()
        self._over_since = None
        if now is not None and self.fresh(now, speed_mps, speed_t):
            self._commands.append((now, abs(speed_mps)))


def trip_log_path() -> Path:
    """Where e-stop trips are appended (one JSON line each), for ``probe`` to report."""
    base = os.environ.get("UNILCD_STATE_DIR") or os.path.join(
        os.environ.get("XDG_STATE_HOME") or os.path.expanduser("~/.local/state"), "unilcd-rc")
    return Path(base) / "bridge-trips.jsonl"


def record_trip(reason: str, url: str, path: Path | None = None) -> None:
    """Append a trip; a failed write is logged, never raised (the stop has already happened)."""
    path = path or trip_log_path()
    line = json.dumps({"time": time.time(), "url": url, "reason": reason})
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(path, "a") as f:
            f.write(line + "\n")
            f.flush()
            os.fsync(f.fileno())
    except OSError as e:
        log.warning("could not record the trip in %s: %s", path, e)


def last_trip(path: Path | None = None) -> dict | None:
    """The newest recorded trip, or None (a torn last line is skipped)."""
    path = path or trip_log_path()
    try:
        lines = path.read_text().splitlines()
    except OSError:
        return None
    for line in reversed(lines):
        try:
            return json.loads(line)
        except ValueError:
            continue
    return None


class SafeVehicle:
    """``vehicle.Vehicle`` over any ``backend.Link``; owns a sender thread at ``rate_hz``.

    The thread re-sends the limited command every period (firmware timeouts need a steady stream),
    sends a new command at once (``command()`` wakes it: no up-to-a-period delay on the bus), and
    switches to neutral the moment the newest command is older than ``watchdog_s``.
    """

    def __init__(self, link: Link, config: BridgeConfig | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.link = link
        self.cfg = config or BridgeConfig()
        self._clock = clock
        self._limiter = SlewLimiter(self.cfg.limits)
        self._overspeed = OverspeedMonitor(self.cfg.overspeed, self.cfg.limits)
        self.estop_reason: str | None = None
        self._lock = threading.RLock()
        self._target: Setpoint | None = None
        self._target_t: float | None = None
        self._needs_arm = True
        self._estop = False
        self._watchdog_tripped = False
        self._connected = False
        self._closed = False
        self._link_was_ok = False
        self._outages_seen = 0
        self._disarm_pending = False
        self._disarm_sent_t = -1e9
        self._stop = threading.Event()
        self._wake = threading.Event()  # a new command, or stop: send now
        self._sent = threading.Condition(self._lock)
        self._target_seq = 0  # commands accepted so far
        self._sent_seq = 0  # the newest command that has gone out on the link
        self._thread: threading.Thread | None = None
        self.watchdog_trips = 0
        self.faults = 0
        self.last_fault: str | None = None

    # --- the Vehicle interface -----------------------------------------------------------------

    def connect(self) -> None:
        if self._closed:
            raise NotReadyError("this bridge was closed; make a new one")
        self.link.connect()
        st = self.link.state()
        if st.armed:  # never inherit an armed vehicle: neutral, disarm, wait for our own arm()
            log.warning("vehicle was armed at connect: sending neutral and disarming")
            self.link.send(NEUTRAL)
            self.link.disarm(wait=True)
        self._connected = True
        self._link_was_ok = True
        self._outages_seen = st.outages
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="bridge-sender", daemon=True)
        self._thread.start()
        atexit.register(self.close)

    def arm(self) -> None:
        with self._lock:
            if self._estop:
                raise ArmRefusedError("e-stop is latched: call clear_estop() before arm()")
            if not self._connected or self._closed:
                raise ArmRefusedError("not connected: call connect() before arm()")
            if not self.link.state().link_ok:
                raise ArmRefusedError(f"link to {self.link.url} is down: cannot arm")
            self._target = self._target_t = None  # only commands sent after arming count
            self._limiter.reset()
        self.link.arm()  # raises ArmRefusedError with the vehicle's reason
        st = self.link.state()
        with self._lock:
            self._needs_arm = False
            self._disarm_pending = False
            self._watchdog_tripped = False
            self._overspeed.reset(self._clock(), st.speed_mps, st.speed_t)

    def disarm(self) -> None:
        with self._lock:
            self._needs_arm = True
            self._target = self._target_t = None
            self._limiter.reset()
        self._brake_to_rest()
        self.link.send(NEUTRAL)
        self.link.disarm(wait=True)

    def _brake_to_rest(self) -> None:
        """With the target already cleared, let the sender stream neutral until a speed
        reading taken since now is at rest, for at most ``stop_before_disarm_s``: Rover
        disarmed drives its motors nothing and the car coasts, while a zero-speed target
        brakes it at ATC_DECEL_MAX. No wait after an e-stop, without a running sender, or
        once the link is down, the car disarmed or its speed unmeasured."""
        limit = self.cfg.stop_before_disarm_s
        if limit <= 0 or self._thread is None or not self._thread.is_alive() or self._estop:
            return
        self._wake.set()
        start = self._clock()
        for _ in range(int(limit / STOP_POLL_S) + 1):  # bounded even if the clock stands still
            st, now = self.link.state(), self._clock()
            if not (st.link_ok and st.armed) or st.speed_mps is None or now - start >= limit:
                return
            if st.speed_t is not None and st.speed_t >= start and \
                    abs(st.speed_mps) <= STOPPED_MPS:
                return
            time.sleep(STOP_POLL_S)

    def command(self, steering_rad: float, speed_mps: float) -> None:
        if not (math.isfinite(steering_rad) and math.isfinite(speed_mps)):
            raise ValueError(f"command must be finite, got ({steering_rad}, {speed_mps})")
        with self._lock:
            self._target = Setpoint(float(steering_rad), float(speed_mps))
            self._target_t = self._clock()
            self._target_seq += 1
            reason = self._not_ready()
        if reason:
            raise NotReadyError(reason)
        self._wake.set()

    def wait_sent(self, timeout_s: float) -> bool:
        """Block until the newest command has gone out on the link (or ``timeout_s``): a
        lockstep twin can then be told to advance knowing the frame is on the bus."""
        with self._sent:
            return self._sent.wait_for(lambda: self._sent_seq >= self._target_seq, timeout_s)

    def limited(self, steering_rad: float, speed_mps: float) -> Setpoint:
        """What the clamps let through of a command (before slew limiting)."""
        return self._limiter.clamp(Setpoint(float(steering_rad), float(speed_mps)))

    def telemetry(self) -> Telemetry:
        st = self.link.state()
        with self._lock:
            return Telemetry(
                t=self._clock(), vehicle_type=st.vehicle_type, link_ok=st.link_ok,
                last_heartbeat_age=st.last_rx_age, armed=st.armed, mode=st.mode,
                speed_mps=st.speed_mps, speed_t=st.speed_t, pose=st.pose,
                battery_V=st.battery_V, battery_t=st.battery_t, estop=self._estop,
                estop_reason=self.estop_reason if self._estop else None,
                watchdog_tripped=self._watchdog_tripped, needs_arm=self._needs_arm,
                command=self._limiter.output, command_t=self._target_t,
                status_text=st.status_text, status_text_t=st.status_text_t)

    def estop(self, reason: str = "operator") -> None:
        """Never raises: latch first, then try to stop the car through whatever link is left."""
        with self._lock:
            self._estop = True
            self.estop_reason = reason
            self._needs_arm = True
            self._disarm_pending = True
            self._disarm_sent_t = self._clock()
            self._target = self._target_t = None
            self._limiter.reset()
        self._best_effort(lambda: self.link.send(NEUTRAL), "estop neutral")
        self._best_effort(lambda: self.link.disarm(force=True, wait=False), "estop disarm")
        log.warning("E-STOP latched (%s)", reason)

    def clear_estop(self) -> None:
        with self._lock:
            self._estop = False  # _needs_arm stays set: arm() and a fresh command are required
            self._overspeed.reset()

    def close(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
            self._needs_arm = True
            self._target = self._target_t = None
            self._limiter.reset()
        if self._connected:
            self._best_effort(self._brake_to_rest, "close brake")
        self._stop.set()
        self._wake.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=1.0)
        if self._connected:
            self._best_effort(lambda: self.link.send(NEUTRAL), "close neutral")
            self._best_effort(lambda: self.link.disarm(wait=True), "close disarm")
        self._best_effort(self.link.close, "close link")
        atexit.unregister(self.close)

    def __enter__(self) -> SafeVehicle:
        if not self._connected:
            self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- internals -----------------------------------------------------------------------------

    def _note_outage(self, st) -> None:
        """An outage seen now, or one the sampling missed (silence longer than the timeout,
        then back between two looks: the backend counts them as they end), needs a re-arm.
        Called with the lock held, by the sender's tick and by every command, so a command
        that arrives just after the link returns cannot slip in before the tick notices."""
        outage = not st.link_ok or st.outages != self._outages_seen
        self._outages_seen = st.outages
        if outage and self._link_was_ok:
            log.warning("link to %s lost: neutral, and re-arm required", self.link.url)
            self._needs_arm = True
            self._target = self._target_t = None
            self._link_was_ok = False

    def _not_ready(self) -> str | None:
        if self._closed:
            return "the bridge is closed"
        self._note_outage(self.link.state())
        if self._estop:
            return "e-stop is latched: call clear_estop(), then arm()"
        if self._needs_arm:
            return ("not armed by the bridge: call arm() (required after connect, disarm, "
                    "link loss, e-stop or the vehicle leaving the commanded state)")
        return self.link.ready()

    def _best_effort(self, fn: Callable[[], object], what: str) -> None:
        try:
            fn()
        except Exception as e:  # the safety path must not raise; record and go on
            self.faults += 1
            self.last_fault = f"{what}: {type(e).__name__}: {e}"
            log.warning("%s", self.last_fault)

    def _run(self) -> None:
        due = Deadlines(1.0 / self.cfg.rate_hz, self._clock())
        last = due.next_t
        while not self._stop.is_set():
            now = self._clock()
            try:
                self._tick(now, now - last)
            except Exception as e:  # keep the neutral stream alive whatever happened
                self.faults += 1
                self.last_fault = f"sender: {type(e).__name__}: {e}"
                log.exception("bridge sender tick failed; forcing neutral and re-arm")
                with self._lock:
                    self._needs_arm = True
                    self._limiter.reset()
                self._best_effort(lambda: self.link.send(NEUTRAL), "fault neutral")
            last = now
            due.advance(self._clock())  # overran: skip the missed ticks instead of bursting
            wake = due.next_t
            with self._lock:  # wake exactly when the watchdog expires, not a tick later
                if self._target_t is not None and not self._watchdog_tripped:
                    wake = min(wake, self._target_t + self.cfg.watchdog_s + 1e-4)
            if self._wake.wait(max(0.0, wake - self._clock())):
                self._wake.clear()  # a fresh command goes out now; the stream restarts from it
                due.restart(self._clock())

    def _tick(self, now: float, dt: float) -> None:
        st = self.link.state()
        disarm = False
        with self._lock:
            self._note_outage(st)
            if st.link_ok and not self._link_was_ok:
                self._link_was_ok = True
                if st.armed:
                    log.warning("link regained with the vehicle armed: disarming")
                    self._disarm_pending = True
            if self._disarm_pending:
                if not st.armed:
                    self._disarm_pending = False
                elif now - self._disarm_sent_t >= 0.5:  # fire and forget, retried until it took
                    self._disarm_sent_t = now
                    disarm = True
            if not self._needs_arm and self.link.ready() is not None:
                log.warning("vehicle left the commanded state (%s): re-arm required",
                            self.link.ready())
                self._needs_arm = True
            stale = self._target_t is None or now - self._target_t > self.cfg.watchdog_s
            if self._estop or self._needs_arm or self._target is None or stale:
                if self._target is not None and stale and not self._watchdog_tripped:
                    self.watchdog_trips += 1
                    log.warning("watchdog: no command for %.0f ms, sending neutral",
                                1e3 * self.cfg.watchdog_s)
                self._watchdog_tripped = self._target is not None and stale
                self._limiter.reset()
                sp = NEUTRAL
            else:
                self._watchdog_tripped = False
                sp = self._limiter.step(self._target, dt)
            seq = self._target_seq
            driving = st.armed or not self._needs_arm  # not a car carried about disarmed
            trip = None if self._estop or not driving else self._overspeed.update(
                now, sp.speed_mps, st.speed_mps, st.speed_t)
        if trip is not None:
            log.error("OVERSPEED on %s: %s: e-stop latched", self.link.url, trip)
            self.estop(trip)
            record_trip(trip, self.link.url)
            return
        self.link.send(sp)
        with self._sent:
            self._sent_seq = seq
            self._sent.notify_all()
        if disarm:
            self.link.disarm(force=self._estop, wait=False)


def sigterm_to_exit() -> None:
    """Turn SIGTERM into SystemExit in the main thread, so ``finally``/``with`` run ``close()``."""

    def _handler(signum: int, frame: object) -> None:
        raise SystemExit(128 + signum)

    signal.signal(signal.SIGTERM, _handler)
