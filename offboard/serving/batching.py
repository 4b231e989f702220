"""Dynamic batching across requests, with a bounded queue and per-request deadlines.

Leader/follower design: there is no batching thread. The request thread that finds the model idle
becomes the leader and runs batches itself (its own item plus whatever is queued), so a lone car
pays no thread hand-off; when its own item is done it hands leadership to the oldest queued
request's thread and returns. The others (followers) sleep on their own event until their item is
done, their deadline passes, or they are promoted to leader.

Knobs (the same meaning as Triton's dynamic_batching):
- ``max_batch``: rows per model run.
- ``max_delay_s``: how long a leader holding a partial batch waits for more rows (0: run at once
  with whatever has queued while the previous batch ran - "greedy" batching, no added latency).
- ``max_queue``: rows waiting (not yet running); a submit beyond it raises QueueFull, which the
  server maps to RESOURCE_EXHAUSTED: load is shed instead of latency growing.
- ``instances``: batches that may run at once (ONNX Runtime sessions are thread-safe).

An item whose deadline has passed before its batch starts is dropped, never computed.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

log = logging.getLogger("offboard.serving")

RunFn = Callable[[dict[str, np.ndarray]], dict[str, np.ndarray]]

QUEUED, RUNNING, DONE = "queued", "running", "done"
_WATCHDOG_S = 0.5  # a follower re-checks this often that someone is leading
_CLOCK_SLACK_S = 0.005  # gRPC's deadline and ours are measured on different clocks


class BatchError(Exception):
    """Base of the ways an item can fail without being computed."""


class QueueFull(BatchError):
    pass


class Expired(BatchError):
    pass


class Cancelled(BatchError):
    pass


class Closed(BatchError):
    pass


class RunFailed(BatchError):
    pass


@dataclass(eq=False)
class Item:
    feeds: dict[str, np.ndarray]
    rows: int
    deadline: float | None  # time.monotonic() after which the result is useless
    enqueued: float = field(default_factory=time.monotonic)
    event: threading.Event = field(default_factory=threading.Event)
    state: str = QUEUED
    promoted: bool = False
    outputs: dict[str, np.ndarray] | None = None
    error: BatchError | None = None


@dataclass
class BatchStats:
    """Callbacks the batcher reports to (the server's metrics); all optional."""

    on_batch: Callable[[int, int, float], None] | None = None  # rows, items, compute seconds
    on_drop: Callable[[str], None] | None = None  # "expired" | "cancelled" | "closed"


class Batcher:
    def __init__(self, run: RunFn, *, max_batch: int = 8, max_delay_s: float = 0.0,
                 max_queue: int = 128, instances: int = 1, name: str = "model",
                 stats: BatchStats | None = None) -> None:
        if max_batch < 1 or max_queue < 1 or instances < 1 or max_delay_s < 0:
            raise ValueError("max_batch, max_queue and instances must be >= 1, max_delay_s >= 0")
        self._run = run
        self.max_batch = max_batch
        self.max_delay_s = max_delay_s
        self.max_queue = max_queue
        self.instances = instances
        self.name = name
        self._stats = stats or BatchStats()
        self._lock = threading.Lock()
        self._arrived = threading.Condition(self._lock)
        self._queue: deque[Item] = deque()
        self._queued_rows = 0
        self._leaders = 0
        self._waiting_leaders = 0
        self._closed = False

    # -- public -----------------------------------------------------------------------------

    def infer(self, feeds: dict[str, np.ndarray], rows: int, deadline: float | None = None,
              on_item: Callable[[Item], None] | None = None) -> dict[str, np.ndarray]:
        """Queue one request and block until its outputs (raises a BatchError otherwise).

        ``on_item`` is called with the queued item before waiting (the server uses it to cancel the
        item when the RPC is cancelled).
        """
        item = self.submit(feeds, rows, deadline)
        if on_item is not None:
            on_item(item)
        return self.result(item)

    def submit(self, feeds: dict[str, np.ndarray], rows: int, deadline: float | None = None
               ) -> Item:
        if rows < 1 or rows > self.max_batch:
            raise ValueError(f"rows must be 1..{self.max_batch}, got {rows}")
        item = Item(feeds, rows, deadline)
        with self._lock:
            if self._closed:
                raise Closed(f"model '{self.name}' is shutting down")
            if self._queued_rows + rows > self.max_queue:
                raise QueueFull(f"model '{self.name}' queue is full ({self._queued_rows} rows "
                                f"waiting, limit {self.max_queue}); retry later")
            self._queue.append(item)
            self._queued_rows += rows
            if self._waiting_leaders:
                self._arrived.notify()
        return item

    def result(self, item: Item) -> dict[str, np.ndarray]:
        with self._lock:
            lead = self._leaders < self.instances
            if lead:
                self._leaders += 1
        while True:
            if lead:
                self._lead(item)
                lead = False
            with self._lock:
                if item.promoted:
                    item.promoted = False
                    lead = True
                    continue
                if item.state == DONE:
                    break
                item.event.clear()
                timeout = _WATCHDOG_S
                if item.state == QUEUED and item.deadline is not None:
                    timeout = min(timeout, max(0.0, item.deadline - time.monotonic()))
            if not item.event.wait(timeout):
                with self._lock:
                    if item.state != QUEUED:
                        continue
                    if item.deadline is not None and item.deadline <= time.monotonic():
                        self._drop_locked(item, Expired("deadline passed while queued"), "expired")
                    elif self._leaders < self.instances:  # nobody is leading: never strand work
                        self._leaders += 1
                        lead = True
        if item.error is not None:
            raise item.error
        assert item.outputs is not None
        return item.outputs

    def cancel(self, item: Item) -> bool:
        """Drop a queued item (its client went away); False if it is running or done.

        An RPC that ends because its deadline passed counts as expired, not cancelled.
        """
        with self._lock:
            if item.state != QUEUED:
                return False
            if item.deadline is not None and item.deadline <= time.monotonic() + _CLOCK_SLACK_S:
                self._drop_locked(item, Expired("deadline passed while queued"), "expired")
            else:
                self._drop_locked(item, Cancelled("request cancelled"), "cancelled")
            return True

    def close(self) -> None:
        """Refuse new work and fail everything still queued."""
        with self._lock:
            self._closed = True
            while self._queue:
                self._drop_locked(self._queue[0], Closed("server shutting down"), "closed")
            self._arrived.notify_all()

    @property
    def queued_rows(self) -> int:
        return self._queued_rows

    # -- internals (hold self._lock where the name says so) ------------------------------------

    def _drop_locked(self, item: Item, error: BatchError, why: str) -> None:
        self._queue.remove(item)
        self._queued_rows -= item.rows
        self._finish_locked(item, None, error)
        if item.promoted:  # it was about to lead: pass that on
            item.promoted = False
            self._pass_leadership_locked()
        if self._stats.on_drop:
            self._stats.on_drop(why)

    @staticmethod
    def _finish_locked(item: Item, outputs, error) -> None:
        item.outputs = outputs
        item.error = error
        item.state = DONE
        item.event.set()

    def _pass_leadership_locked(self) -> None:
        if self._queue and not self._closed:
            head = self._queue[0]
            head.promoted = True
            head.event.set()
        else:
            self._leaders -= 1

    def _lead(self, own: Item) -> None:
        while True:
            with self._lock:
                if own.state != QUEUED:  # done, or running in another instance's batch
                    self._pass_leadership_locked()
                    return
                batch = self._collect_locked()
            if batch:
                self._run_batch(batch)

    def _take_locked(self, batch: list[Item], rows: int) -> int:
        now = time.monotonic()
        while self._queue and rows < self.max_batch:
            head = self._queue[0]
            if head.deadline is not None and head.deadline <= now:
                self._drop_locked(head, Expired("deadline passed while queued"), "expired")
                continue
            if rows + head.rows > self.max_batch:
                break
            self._queue.popleft()
            self._queued_rows -= head.rows
            head.state = RUNNING
            batch.append(head)
            rows += head.rows
        return rows

    def _collect_locked(self) -> list[Item]:
        batch: list[Item] = []
        rows = self._take_locked(batch, 0)
        if not batch or rows >= self.max_batch or self.max_delay_s <= 0:
            return batch
        flush_at = batch[0].enqueued + self.max_delay_s
        deadlines = [it.deadline for it in batch if it.deadline is not None]
        if deadlines:
            flush_at = min(flush_at, min(deadlines))
        while rows < self.max_batch and not self._closed:
            left = flush_at - time.monotonic()
            if left <= 0:
                break
            self._waiting_leaders += 1
            self._arrived.wait(left)
            self._waiting_leaders -= 1
            rows = self._take_locked(batch, rows)
        # anything that expired while we waited is dropped, not computed
        now = time.monotonic()
        for it in [it for it in batch if it.deadline is not None and it.deadline <= now]:
            batch.remove(it)
            self._finish_locked(it, None, Expired("deadline passed while batching"))
            if self._stats.on_drop:
                self._stats.on_drop("expired")
        return batch

    def _run_batch(self, batch: list[Item]) -> None:
        rows = sum(it.rows for it in batch)
        if len(batch) == 1:
            feeds = batch[0].feeds
        else:
            feeds = {k: np.concatenate([it.feeds[k] for it in batch]) for k in batch[0].feeds}
        t0 = time.perf_counter()
        try:
            outputs = self._run(feeds)
        except Exception as e:  # a model failure must fail this batch, not the server
            log.exception("model '%s' failed on a batch of %d rows", self.name, rows)
            with self._lock:
                for it in batch:
                    self._finish_locked(it, None, RunFailed(f"model '{self.name}' failed: {e}"))
            return
        elapsed = time.perf_counter() - t0
        with self._lock:
            start = 0
            for it in batch:
                end = start + it.rows
                self._finish_locked(it, {k: v[start:end] for k, v in outputs.items()}, None)
                start = end
        if self._stats.on_batch:
            self._stats.on_batch(rows, len(batch), elapsed)
