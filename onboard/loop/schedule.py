"""Fixed-rate scheduling (``firmware_bridge.schedule``, re-exported here for the loop) and a
per-stage timing profiler."""

from __future__ import annotations

from collections import defaultdict, deque

import numpy as np

from firmware_bridge.schedule import CAUSES, Deadlines, LoopSlack, LoopStats, RateLoop, TickPhases

__all__ = ["CAUSES", "Deadlines", "LoopSlack", "LoopStats", "Profiler", "RateLoop", "TickPhases"]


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
