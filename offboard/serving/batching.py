"""Dynamic batching across requests, with a bounded queue and per-request deadlines, for asyncio.

All of it runs on the server's one event loop: a request handler ``await``s ``infer``, which
queues an item with a future; ``instances`` batching tasks per model take up to ``max_batch``
rows at a time and run them, then answer every future of the batch at once. No lock, no thread
per request, no wake-up per request: the only thread hop is the model run itself, which goes to an
executor thread (ONNX Runtime releases the GIL, so the loop keeps receiving, decoding and
queueing requests meanwhile: that is where batches form).

Knobs (the same meaning as Triton's dynamic_batching):
- ``max_batch``: rows per model run.
- ``max_delay_s``: how long a partial batch waits for more rows (0: run at once with whatever has
  queued while the previous batch ran - "greedy" batching, no added latency).
- ``max_queue``: rows waiting (not yet running); a submit beyond it raises QueueFull, which the
  server maps to RESOURCE_EXHAUSTED: load is shed instead of latency growing.
- ``instances``: batches that may run at once (ONNX Runtime sessions are thread-safe).

An item whose deadline passes while it is queued is dropped (a timer on the loop), never computed.
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections import deque
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np

log = logging.getLogger("offboard.serving")

RunFn = Callable[[dict[str, np.ndarray]], dict[str, np.ndarray]]

QUEUED, RUNNING, DONE = "queued", "running", "done"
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
    future: asyncio.Future
    enqueued: float = field(default_factory=time.monotonic)
    state: str = QUEUED
    timer: asyncio.TimerHandle | None = None  # drops the item at its deadline while queued


@dataclass
class BatchStats:
    """Callbacks the batcher reports to (the server's metrics); all optional."""

    on_batch: Callable[[int, int, float], None] | None = None  # rows, items, compute seconds
    on_drop: Callable[[str], None] | None = None  # "expired" | "cancelled" | "closed"


class Batcher:
    """One model's queue and batching tasks; every method must be called on one event loop
    (the batching tasks start with the first request)."""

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
        self._queue: deque[Item] = deque()
        self._queued_rows = 0
        self._arrived: asyncio.Event | None = None  # set when the queue gains an item
        self._tasks: list[asyncio.Task] = []
        self._executor: ThreadPoolExecutor | None = None
        self._closed = False

    # -- public -----------------------------------------------------------------------------

    async def infer(self, feeds: dict[str, np.ndarray], rows: int,
                    deadline: float | None = None) -> dict[str, np.ndarray]:
        """Queue one request and wait for its outputs (raises a BatchError otherwise). If the
        waiting task is cancelled (its RPC ended), a still-queued item is dropped."""
        item = self.submit(feeds, rows, deadline)
        try:
            return await item.future
        except asyncio.CancelledError:
            self.cancel(item)
            raise

    def submit(self, feeds: dict[str, np.ndarray], rows: int, deadline: float | None = None
               ) -> Item:
        if rows < 1 or rows > self.max_batch:
            raise ValueError(f"rows must be 1..{self.max_batch}, got {rows}")
        if self._closed:
            raise Closed(f"model '{self.name}' is shutting down")
        if self._queued_rows + rows > self.max_queue:
            raise QueueFull(f"model '{self.name}' queue is full ({self._queued_rows} rows "
                            f"waiting, limit {self.max_queue}); retry later")
        loop = asyncio.get_running_loop()
        if not self._tasks:
            self._start(loop)
        item = Item(feeds, rows, deadline, loop.create_future())
        if deadline is not None:
            item.timer = loop.call_later(max(0.0, deadline - time.monotonic()), self._expire, item)
        self._queue.append(item)
        self._queued_rows += rows
        assert self._arrived is not None
        self._arrived.set()
        return item

    def cancel(self, item: Item) -> bool:
        """Drop a queued item (its client went away); False if it is running or done.

        An RPC that ends because its deadline passed counts as expired, not cancelled.
        """
        if item.state != QUEUED:
            return False
        if item.deadline is not None and item.deadline <= time.monotonic() + _CLOCK_SLACK_S:
            self._drop(item, Expired("deadline passed while queued"), "expired")
        else:
            self._drop(item, Cancelled("request cancelled"), "cancelled")
        return True

    def close(self) -> None:
        """Refuse new work, fail everything still queued and stop the batching tasks."""
        self._closed = True
        while self._queue:
            self._drop(self._queue[0], Closed("server shutting down"), "closed")
        for task in self._tasks:
            task.cancel()
        if self._executor is not None:
            self._executor.shutdown(wait=False)

    @property
    def queued_rows(self) -> int:
        return self._queued_rows

    # -- internals ------------------------------------------------------------------------------

    def _start(self, loop: asyncio.AbstractEventLoop) -> None:
        self._arrived = asyncio.Event()
        self._executor = ThreadPoolExecutor(self.instances, thread_name_prefix=f"run-{self.name}")
        self._tasks = [loop.create_task(self._batches(), name=f"batch-{self.name}-{i}")
                       for i in range(self.instances)]

    def _expire(self, item: Item) -> None:
        if item.state == QUEUED:
            self._drop(item, Expired("deadline passed while queued"), "expired")

    def _drop(self, item: Item, error: BatchError, why: str) -> None:
        self._queue.remove(item)
        self._queued_rows -= item.rows
        self._finish(item, None, error)
        if self._stats.on_drop:
            self._stats.on_drop(why)

    @staticmethod
    def _finish(item: Item, outputs, error) -> None:
        item.state = DONE
        if item.timer is not None:
            item.timer.cancel()
        if item.future.done():  # its waiter was cancelled
            return
        if error is not None:
            item.future.set_exception(error)
        else:
            item.future.set_result(outputs)

    async def _batches(self) -> None:
        """One batching task: take a batch, run it, answer it; until closed."""
        assert self._arrived is not None
        while not self._closed:
            if not self._queue:
                self._arrived.clear()
                await self._arrived.wait()
                continue
            batch, rows = self._take([], 0)
            if self.max_delay_s > 0 and rows < self.max_batch:
                batch, rows = await self._fill(batch, rows)
            if batch:
                await self._run_batch(batch, rows)

    def _take(self, batch: list[Item], rows: int) -> tuple[list[Item], int]:
        now = time.monotonic()
        while self._queue and rows + self._queue[0].rows <= self.max_batch:
            if self._queue[0].deadline is not None and self._queue[0].deadline <= now:
                self._drop(self._queue[0], Expired("deadline passed while queued"), "expired")
                continue  # its timer had not fired yet (the loop was busy)
            head = self._queue.popleft()
            self._queued_rows -= head.rows
            head.state = RUNNING
            if head.timer is not None:
                head.timer.cancel()
            batch.append(head)
            rows += head.rows
        return batch, rows

    async def _fill(self, batch: list[Item], rows: int) -> tuple[list[Item], int]:
        """Wait up to max_delay (and never past a deadline in the batch) for more rows; drop what
        expired meanwhile."""
        assert self._arrived is not None
        flush_at = min([batch[0].enqueued + self.max_delay_s,
                        *(it.deadline for it in batch if it.deadline is not None)])
        while rows < self.max_batch and not self._closed:
            left = flush_at - time.monotonic()
            if left <= 0:
                break
            self._arrived.clear()
            try:
                await asyncio.wait_for(self._arrived.wait(), left)
            except TimeoutError:
                break
            batch, rows = self._take(batch, rows)
        now = time.monotonic()
        for it in [it for it in batch if it.deadline is not None and it.deadline <= now]:
            batch.remove(it)
            rows -= it.rows
            self._finish(it, None, Expired("deadline passed while batching"))
            if self._stats.on_drop:
                self._stats.on_drop("expired")
        return batch, rows

    async def _run_batch(self, batch: list[Item], rows: int) -> None:
        if len(batch) == 1:
            feeds = batch[0].feeds
        else:
            feeds = {k: np.concatenate([it.feeds[k] for it in batch]) for k in batch[0].feeds}
        t0 = time.perf_counter()
        try:
            outputs = await asyncio.get_running_loop().run_in_executor(
                self._executor, self._run, feeds)
        except asyncio.CancelledError:  # closing: the batch's waiters are failed by close
            for it in batch:
                self._finish(it, None, Closed("server shutting down"))
            raise
        except Exception as e:  # a model failure must fail this batch, not the server
            log.exception("model '%s' failed on a batch of %d rows", self.name, rows)
            for it in batch:
                self._finish(it, None, RunFailed(f"model '{self.name}' failed: {e}"))
            return
        elapsed = time.perf_counter() - t0
        start = 0
        for it in batch:
            end = start + it.rows
            self._finish(it, {k: v[start:end] for k, v in outputs.items()}, None)
            start = end
        if self._stats.on_batch:
            self._stats.on_batch(rows, len(batch), elapsed)
