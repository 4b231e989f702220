"""Serving counters: requests, batches and batch sizes, latency, rejects and errors.

One lock, plain ints and a fixed-bucket latency histogram: cheap enough for every request.
``snapshot()`` is what the GetMetrics RPC and ``python -m offboard metrics`` return.
"""

from __future__ import annotations

import bisect
import threading
import time
from collections import Counter, defaultdict
from typing import Any

# latency histogram bucket upper bounds, milliseconds
BUCKETS_MS = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0, 1.25, 1.5, 1.75, 2.0, 2.5, 3.0,
              4.0, 5.0, 6.0, 8.0, 10.0, 12.5, 15.0, 20.0, 25.0, 30.0, 40.0, 50.0, 75.0, 100.0,
              150.0, 200.0, 300.0, 500.0, 750.0, 1000.0, 2000.0, 5000.0, 10000.0, float("inf"))
REJECT_REASONS = ("invalid_argument", "unauthenticated", "queue_full", "expired", "cancelled",
                  "closed")


class Histogram:
    def __init__(self) -> None:
        self.counts = [0] * len(BUCKETS_MS)
        self.total = 0
        self.sum_ms = 0.0
        self.max_ms = 0.0

    def add(self, ms: float) -> None:
        self.counts[bisect.bisect_left(BUCKETS_MS, ms)] += 1
        self.total += 1
        self.sum_ms += ms
        self.max_ms = max(self.max_ms, ms)

    def quantile(self, q: float) -> float | None:
        """Estimate by linear interpolation inside the bucket that holds the q-quantile."""
        if not self.total:
            return None
        rank = q * self.total
        seen = 0
        for i, n in enumerate(self.counts):
            if n and seen + n >= rank:
                lo = BUCKETS_MS[i - 1] if i else 0.0
                hi = min(BUCKETS_MS[i], self.max_ms)
                return round(lo + (hi - lo) * max(0.0, rank - seen) / n, 4)
            seen += n
        return round(self.max_ms, 4)

    def to_json(self) -> dict[str, Any]:
        return {"count": self.total,
                "mean_ms": round(self.sum_ms / self.total, 4) if self.total else None,
                "p50_ms": self.quantile(0.5), "p90_ms": self.quantile(0.9),
                "p99_ms": self.quantile(0.99), "max_ms": round(self.max_ms, 4),
                "buckets_ms": {("+Inf" if b == float("inf") else str(b)): n
                               for b, n in zip(BUCKETS_MS, self.counts, strict=True) if n}}


class Metrics:
    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.started = time.time()
        self.requests = 0  # ModelInfer calls that reached the server's code
        self.ok = 0
        self.control_requests = 0  # health and metadata RPCs
        self.rejects: Counter[str] = Counter()
        self.reject_causes: Counter[str] = Counter()  # finer: what exactly was wrong
        self.errors = 0  # internal failures (a model that raised)
        self.latency = Histogram()  # ModelInfer handler time, successes only
        self.models: dict[str, dict[str, Any]] = defaultdict(
            lambda: {"requests": 0, "rows": 0, "batches": 0, "compute_s": 0.0,
                     "batch_sizes": Counter()})

    def request(self, model: str | None = None) -> None:
        with self._lock:
            self.requests += 1
            if model is not None:
                self.models[model]["requests"] += 1

    def control(self) -> None:
        with self._lock:
            self.control_requests += 1

    def success(self, seconds: float) -> None:
        with self._lock:
            self.ok += 1
            self.latency.add(seconds * 1e3)

    def reject(self, reason: str, cause: str | None = None) -> None:
        with self._lock:
            self.rejects[reason] += 1
            self.reject_causes[cause or reason] += 1

    def error(self) -> None:
        with self._lock:
            self.errors += 1

    def batch(self, model: str, rows: int, compute_s: float) -> None:
        with self._lock:
            m = self.models[model]
            m["rows"] += rows
            m["batches"] += 1
            m["compute_s"] += compute_s
            m["batch_sizes"][rows] += 1

    def snapshot(self, extra: dict[str, Any] | None = None) -> dict[str, Any]:
        with self._lock:
            rows = sum(m["rows"] for m in self.models.values())
            batches = sum(m["batches"] for m in self.models.values())
            snap = {
                "uptime_s": round(time.time() - self.started, 3),
                "requests": self.requests,
                "ok": self.ok,
                "control_requests": self.control_requests,
                "rejected": sum(self.rejects.values()),
                "rejects": {r: self.rejects.get(r, 0) for r in REJECT_REASONS},
                "reject_causes": dict(sorted(self.reject_causes.items())),
                "errors": self.errors,
                "batches": batches,
                "rows": rows,
                "mean_batch": round(rows / batches, 4) if batches else None,
                "latency": self.latency.to_json(),
                "models": {
                    name: {"requests": m["requests"], "rows": m["rows"], "batches": m["batches"],
                           "mean_batch": round(m["rows"] / m["batches"], 4) if m["batches"]
                           else None,
                           "compute_ms_per_batch": round(1e3 * m["compute_s"] / m["batches"], 4)
                           if m["batches"] else None,
                           "batch_sizes": {str(k): v for k, v in sorted(m["batch_sizes"].items())}}
                    for name, m in self.models.items()},
            }
        if extra:
            snap.update(extra)
        return snap

    def summary_line(self) -> str:
        s = self.snapshot()
        lat = s["latency"]
        return (f"requests={s['requests']} ok={s['ok']} rejected={s['rejected']} "
                f"errors={s['errors']} batches={s['batches']} mean_batch={s['mean_batch']} "
                f"p50_ms={lat['p50_ms']} p99_ms={lat['p99_ms']}")
