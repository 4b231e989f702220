"""The one fixed-rate scheduler: absolute deadlines (no drift), overruns counted, missed periods
skipped rather than burst. Donkey Car's vehicle loop sleeps the rest of each period and logs
"jitter violations"; this one also records each tick's lateness against the schedule (its start
minus its deadline) and, where the caller times a tick's phases (``TickPhases``) and a
background worker marks its work (``LoopSlack.working``), puts every overrun down to a cause.
It sits at the bottom of the stack so the bridge's sender, the drive command, the twin's
real-time server, the camera's file playback and the onboard loop share it. ``RemoteClock``
puts a peer's timestamps (an autopilot's, a CAN frame's) on the same clock.
"""

from __future__ import annotations

import contextlib
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

import numpy as np


@dataclass
class LoopStats:
    ticks: int = 0
    overruns: int = 0
    skipped_periods: int = 0
    longest_tick_s: float = 0.0


class LoopSlack:
    """The time between a loop's ticks, for a background thread (the learner) that must not
    delay one: it waits until the tick in progress has ended and only starts work that fits
    before the next is due. A Python thread holding the interpreter costs a tick a switch
    interval at every hand-off (each socket call, each bus frame), so sharing the ticks' time
    showed as the loop's jitter; sharing only the slack does not."""

    def __init__(self, clock: Callable[[], float] = time.monotonic,
                 block: Callable[[threading.Condition, float], object] | None = None,
                 keep: int = 4096) -> None:
        self.clock = clock
        self._cv = threading.Condition()  # an RLock: ``block`` may end or begin ticks itself
        # how a waiter sleeps on the condition for at most s seconds (a test's fake clock
        # advances itself here instead)
        self._block = block or (lambda cv, s: cv.wait(s))
        self._busy = False
        self._next_at = 0.0
        # (start, end, what) of each piece of work, on clock
        self._work: deque[tuple[float, float, str]] = deque(maxlen=keep)
        self._work_since: tuple[float, str] | None = None

    def begin_tick(self) -> None:
        with self._cv:
            self._busy = True

    def end_tick(self, next_at: float) -> None:
        with self._cv:
            self._busy, self._next_at = False, next_at
            self._cv.notify_all()

    def fits(self, need_s: float) -> bool:
        """Does ``need_s`` of work fit now, before the next tick, with no tick running?"""
        return not self._busy and self.clock() + need_s <= self._next_at

    def wait(self, need_s: float, timeout: float) -> bool:
        """Block until ``need_s`` fits before the next tick; False once ``timeout`` s have
        passed without room. The caller must then not do the work: it would run into a tick
        (929bccb's learner updated anyway after the timeout)."""
        give_up = self.clock() + timeout
        with self._cv:
            while True:
                now = self.clock()
                if not self._busy and now + need_s <= self._next_at:
                    return True
                if now >= give_up:
                    return False
                wake = self._next_at if not self._busy and now < self._next_at else give_up
                # at least 0.5 ms (no spinning), never past the timeout (it was, by up to that)
                self._block(self._cv, min(max(min(wake, give_up) - now, 0.0005), give_up - now))

    @contextlib.contextmanager
    def working(self, what: str = "work") -> Iterator[None]:
        """Mark a piece of background work (from its start to its end, on ``clock``), so that
        a tick it overlapped can be put down to it (``busy_between``)."""
        t0 = self.clock()
        self._work_since = (t0, what)
        try:
            yield
        finally:
            self._work.append((t0, self.clock(), what))
            self._work_since = None

    def busy_between(self, a: float, b: float) -> dict[str, float]:
        """Seconds of background work inside [a, b], by piece (one still running counts up to
        b); empty when there was none."""
        pieces = list(self._work)
        if self._work_since is not None:
            pieces.append((*self._work_since[:1], b, self._work_since[1]))
        busy: dict[str, float] = {}
        for s, e, what in pieces:
            if min(e, b) > max(s, a):
                busy[what] = busy.get(what, 0.0) + min(e, b) - max(s, a)
        return busy


class Deadlines:
    """Absolute deadlines ``period`` apart from ``start``: the next is the last plus one period,
    never "now plus one period", so the schedule does not drift. A tick that ends after its
    deadline skips the whole periods it missed instead of bursting to catch up, and keeps the
    phase: the late tick runs at once, the ones after it on the old grid."""

    def __init__(self, period_s: float, start: float) -> None:
        if period_s <= 0:
            raise ValueError(f"a schedule's period must be > 0 s, got {period_s}")
        self.period = period_s
        self.next_t = start

    def advance(self, now: float) -> int | None:
        """Step to the next deadline after a tick that ended at ``now``: None when it is still
        ahead, else how many whole periods were skipped (0: only late, the next runs at once)."""
        self.next_t += self.period
        late = now - self.next_t
        if late <= 0:
            return None
        missed = int(late // self.period)
        self.next_t += missed * self.period
        return missed

    def take(self, now: float) -> bool:
        """The polling form, for a loop that asks at ``now`` whether a tick is due: True once
        per deadline reached; the tick taken now is the late one, so a stall of many periods
        gives one tick, not a burst."""
        if now + 1e-9 < self.next_t:
            return False
        self.advance(now)
        while self.next_t <= now + 1e-9:  # this tick was the late one: the next is ahead
            self.next_t += self.period
        return True

    def restart(self, now: float) -> None:
        """Put the next deadline at ``now`` (an event asked for a tick out of turn)."""
        self.next_t = now


CAUSES = ("learner", "twin", "reset", "cloud", "other")


class TickPhases:
    """Where a tick's time goes, on the loop's clock: ``with phases("twin"): ...`` around each
    named part (``add`` for a duration measured elsewhere); ``RateLoop`` takes them after each
    tick to put an overrun down to its largest part."""

    def __init__(self, clock: Callable[[], float] = time.monotonic) -> None:
        self.clock = clock
        self._now: dict[str, float] = {}

    @contextlib.contextmanager
    def __call__(self, name: str) -> Iterator[None]:
        t0 = self.clock()
        try:
            yield
        finally:
            self.add(name, self.clock() - t0)

    def add(self, name: str, seconds: float) -> None:
        self._now[name] = self._now.get(name, 0.0) + max(seconds, 0.0)

    def take(self) -> dict[str, float]:
        got, self._now = self._now, {}
        return got


def overrun_cause(scheduled: float, end: float, phases: dict[str, float],
                  learner_s: float) -> str:
    """Why a tick due at ``scheduled`` ended at ``end``, past its period: the learner if any
    of its work overlapped the tick or the wait for it (the gate promises none does), else the
    largest of the timed phases and the rest ("other": the start's own delay, untimed parts)."""
    if learner_s > 0:
        return "learner"
    parts = {k: v for k, v in phases.items() if k in CAUSES}
    parts["other"] = parts.get("other", 0.0) + max(end - scheduled - sum(parts.values()), 0.0)
    return max(parts, key=parts.get)


@dataclass
class Lateness:
    """Each tick's start minus its deadline (the schedule's, not the last tick's), and the
    overruns by cause."""

    keep: int = 100_000
    late_s: deque = field(default_factory=deque)
    overruns_by_cause: dict[str, int] = field(default_factory=lambda: dict.fromkeys(CAUSES, 0))
    learner_pieces: dict[str, int] = field(default_factory=dict)  # its overruns, by piece

    def __post_init__(self) -> None:
        self.late_s = deque(maxlen=self.keep)

    def ms(self) -> dict[str, float]:
        """p50, p99 and max lateness in ms (zeros before any tick)."""
        a = np.asarray(self.late_s) * 1e3
        if not len(a):
            return {"p50": 0.0, "p99": 0.0, "max": 0.0}
        return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)),
                "max": float(a.max())}


class RateLoop:
    """Call ``tick(k, t)`` every ``1 / rate_hz`` seconds on ``clock`` until it returns False;
    with ``slack``, tell it when each tick starts and ends; with ``phases``, take the tick's
    timed parts after each (the cause of an overrun)."""

    def __init__(self, rate_hz: float, clock: Callable[[], float] = time.monotonic,
                 sleep: Callable[[float], None] = time.sleep, keep: int = 100_000,
                 slack: LoopSlack | None = None, phases: TickPhases | None = None) -> None:
        if rate_hz <= 0:
            raise ValueError(f"control rate must be > 0 Hz, got {rate_hz}")
        self.period = 1.0 / rate_hz
        self.clock, self.sleep = clock, sleep
        self.stats = LoopStats()
        self.starts: deque[float] = deque(maxlen=keep)
        self.lateness = Lateness(keep)
        self.slack = slack
        self.phases = phases
        self._stop = False

    def stop(self) -> None:
        self._stop = True

    def run(self, tick: Callable[[int, float], bool | None], max_ticks: int | None = None) -> None:
        due = Deadlines(self.period, self.clock())
        k = 0
        while not self._stop and (max_ticks is None or k < max_ticks):
            now = self.clock()
            if now < due.next_t:
                self.sleep(due.next_t - now)
                now = self.clock()
            scheduled = due.next_t
            self.starts.append(now)
            self.lateness.late_s.append(max(now - scheduled, 0.0))
            if self.slack is not None:
                self.slack.begin_tick()
            try:
                keep_going = tick(k, now)
            finally:
                if self.slack is not None:
                    self.slack.end_tick(due.next_t + self.period)
            end = self.clock()
            took = end - now
            self.stats.ticks += 1
            self.stats.longest_tick_s = max(self.stats.longest_tick_s, took)
            k += 1
            skipped = due.advance(end)
            phases = self.phases.take() if self.phases is not None else {}
            if skipped is not None:
                self.stats.overruns += 1
                self.stats.skipped_periods += skipped
                busy = self.slack.busy_between(scheduled, end) if self.slack else {}
                cause = overrun_cause(scheduled, end, phases, sum(busy.values()))
                self.lateness.overruns_by_cause[cause] += 1
                for what in busy:
                    self.lateness.learner_pieces[what] = \
                        self.lateness.learner_pieces.get(what, 0) + 1
            if keep_going is False:
                break

    def jitter_ms(self) -> dict[str, float]:
        """Deviation of achieved periods from the nominal one (p50, p99, max), in ms."""
        starts = np.asarray(self.starts)
        if len(starts) < 3:
            return {"p50": 0.0, "p99": 0.0, "max": 0.0}
        dev = np.abs(np.diff(starts) - self.period) * 1e3
        return {"p50": float(np.percentile(dev, 50)), "p99": float(np.percentile(dev, 99)),
                "max": float(dev.max())}

    def lateness_ms(self) -> dict[str, float]:
        """Each tick's start against the schedule (its deadline), p50 / p99 / max in ms."""
        return self.lateness.ms()

    def report(self) -> dict:
        """What a run's JSON says of its schedule (one place, for every command)."""
        return {"jitter_ms": {k: round(v, 3) for k, v in self.jitter_ms().items()},
                "lateness_ms": {k: round(v, 3) for k, v in self.lateness_ms().items()},
                "overruns": self.stats.overruns,
                "overruns_by_cause": dict(self.lateness.overruns_by_cause),
                # the learner's overruns by the piece of its work that overlapped each
                "learner_overruns_by_piece": dict(self.lateness.learner_pieces)}


class RemoteClock:
    """Puts a peer's timestamps (an autopilot's ``time_boot_ms``) on this host's clock.

    A message stamped on arrival carries the link's queueing: a burst read after a stall gets
    one instant for samples taken 20 ms apart, and a rate fitted to them comes out steep. The
    peer's own stamp keeps the spacing. The offset ``arrival - remote`` of the fastest message
    seen in the last ``window_s`` is the link's best latency; each stamp is the remote time
    plus that offset, so it is never later than its arrival, and the window follows a peer
    clock that drifts or runs slow (SITL under load). A remote time more than ``reboot_s``
    behind the last (the peer rebooted, or its 32-bit milliseconds wrapped) starts afresh."""

    def __init__(self, window_s: float = 2.0, reboot_s: float = 1.0) -> None:
        self.window_s, self.reboot_s = window_s, reboot_s
        self._fastest: deque[tuple[float, float]] = deque()  # (arrival, offset), offset rising
        self._last_remote: float | None = None
        self.resyncs = 0

    def stamp(self, remote_s: float, arrival: float) -> float:
        """The host time at which the peer took a sample it stamped ``remote_s``."""
        if self._last_remote is not None and remote_s < self._last_remote - self.reboot_s:
            self._fastest.clear()
            self.resyncs += 1
        self._last_remote = remote_s
        offset = arrival - remote_s
        q = self._fastest
        while q and q[-1][1] >= offset:
            q.pop()
        q.append((arrival, offset))
        while q[0][0] < arrival - self.window_s:
            q.popleft()
        return remote_s + q[0][1]
