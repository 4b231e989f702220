"""The one fixed-rate scheduler: absolute deadlines (no drift), overruns counted, missed periods
skipped rather than burst. Donkey Car's vehicle loop sleeps the rest of each period and logs
"jitter violations"; this one also records the period actually achieved so jitter can be
reported. It sits at the bottom of the stack so the bridge's sender, the drive command, the
twin's real-time server, the camera's file playback and the onboard loop share it.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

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

    def __init__(self, clock: Callable[[], float] = time.monotonic) -> None:
        self.clock = clock
        self._cv = threading.Condition()
        self._busy = False
        self._next_at = 0.0

    def begin_tick(self) -> None:
        with self._cv:
            self._busy = True

    def end_tick(self, next_at: float) -> None:
        with self._cv:
            self._busy, self._next_at = False, next_at
            self._cv.notify_all()

    def wait(self, need_s: float, timeout: float) -> bool:
        """Block until ``need_s`` fits before the next tick; False after ``timeout`` s."""
        give_up = self.clock() + timeout
        with self._cv:
            while True:
                now = self.clock()
                if not self._busy and now + need_s <= self._next_at:
                    return True
                if now >= give_up:
                    return False
                wake = self._next_at if not self._busy and now < self._next_at else give_up
                self._cv.wait(max(min(wake, give_up) - now, 0.0005))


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


class RateLoop:
    """Call ``tick(k, t)`` every ``1 / rate_hz`` seconds on ``clock`` until it returns False;
    with ``slack``, tell it when each tick starts and ends."""

    def __init__(self, rate_hz: float, clock: Callable[[], float] = time.monotonic,
                 sleep: Callable[[float], None] = time.sleep, keep: int = 100_000,
                 slack: LoopSlack | None = None) -> None:
        if rate_hz <= 0:
            raise ValueError(f"control rate must be > 0 Hz, got {rate_hz}")
        self.period = 1.0 / rate_hz
        self.clock, self.sleep = clock, sleep
        self.stats = LoopStats()
        self.starts: deque[float] = deque(maxlen=keep)
        self.slack = slack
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
            self.starts.append(now)
            if self.slack is not None:
                self.slack.begin_tick()
            try:
                keep_going = tick(k, now)
            finally:
                if self.slack is not None:
                    self.slack.end_tick(due.next_t + self.period)
            took = self.clock() - now
            self.stats.ticks += 1
            self.stats.longest_tick_s = max(self.stats.longest_tick_s, took)
            k += 1
            skipped = due.advance(self.clock())
            if skipped is not None:
                self.stats.overruns += 1
                self.stats.skipped_periods += skipped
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
