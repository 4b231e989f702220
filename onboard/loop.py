"""Fixed-rate scheduling with overrun accounting, and a per-stage timing profiler.

Donkey Car's vehicle loop sleeps the rest of each period and logs "jitter violations"; this one
schedules on absolute deadlines (no drift), counts overruns (a tick that ends after its period)
and skips the periods it missed instead of bursting to catch up, and records the period actually
achieved so jitter can be reported.
"""

from __future__ import annotations

import time
from collections import defaultdict, deque
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np


@dataclass
class LoopStats:
    ticks: int = 0
    overruns: int = 0
    skipped_periods: int = 0
    longest_tick_s: float = 0.0


class RateLoop:
    """Call ``tick(k, t)`` every ``1 / rate_hz`` seconds on ``clock`` until it returns False."""

    def __init__(self, rate_hz: float, clock: Callable[[], float] = time.monotonic,
                 sleep: Callable[[float], None] = time.sleep, keep: int = 100_000) -> None:
        if rate_hz <= 0:
            raise ValueError(f"control rate must be > 0 Hz, got {rate_hz}")
        self.period = 1.0 / rate_hz
        self.clock, self.sleep = clock, sleep
        self.stats = LoopStats()
        self.starts: deque[float] = deque(maxlen=keep)
        self._stop = False

    def stop(self) -> None:
        self._stop = True

    def run(self, tick: Callable[[int, float], bool | None], max_ticks: int | None = None) -> None:
        next_t = self.clock()
        k = 0
        while not self._stop and (max_ticks is None or k < max_ticks):
            now = self.clock()
            if now < next_t:
                self.sleep(next_t - now)
                now = self.clock()
            self.starts.append(now)
            keep_going = tick(k, now)
            took = self.clock() - now
            self.stats.ticks += 1
            self.stats.longest_tick_s = max(self.stats.longest_tick_s, took)
            k += 1
            next_t += self.period
            late = self.clock() - next_t
            if late > 0:
                self.stats.overruns += 1
                missed = int(late // self.period)  # whole periods lost: skip, don't burst
                self.stats.skipped_periods += missed
                next_t += missed * self.period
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


class Profiler:
    """Per-stage durations; ``summary()`` gives p50/p99 in ms per stage."""

    def __init__(self, keep: int = 100_000) -> None:
        self._samples: dict[str, deque[float]] = defaultdict(lambda: deque(maxlen=keep))

    def add(self, stage: str, seconds: float) -> None:
        self._samples[stage].append(seconds)

    def add_all(self, timings: dict[str, float]) -> None:
        for k, v in timings.items():
            self.add(k, v)

    def summary(self) -> dict[str, dict[str, float]]:
        out = {}
        for stage, values in self._samples.items():
            a = np.asarray(values) * 1e3
            out[stage] = {"p50_ms": round(float(np.percentile(a, 50)), 4),
                          "p99_ms": round(float(np.percentile(a, 99)), 4), "n": len(a)}
        return out
