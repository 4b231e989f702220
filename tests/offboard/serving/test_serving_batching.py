"""The asyncio batcher on its own, with a fake model (run in the batcher's executor thread)."""

from __future__ import annotations

import asyncio
import threading
import time

import numpy as np
import pytest

from offboard.serving.batching import Batcher, BatchStats, Cancelled, Closed, Expired, QueueFull


class FakeModel:
    """Doubles its input; records batch sizes; can be held (blocked) to build a queue."""

    def __init__(self, sleep_s: float = 0.0) -> None:
        self.sleep_s = sleep_s
        self.batches: list[int] = []
        self.threads: list[threading.Thread] = []
        self.gate = threading.Event()
        self.gate.set()
        self.entered = threading.Event()

    def __call__(self, feeds):
        self.threads.append(threading.current_thread())
        self.entered.set()
        self.gate.wait(5)
        if self.sleep_s:
            time.sleep(self.sleep_s)
        x = feeds["x"]
        self.batches.append(len(x))
        return {"y": x * 2}


def feeds(value: float, rows: int = 1):
    return {"x": np.full((rows, 3), value, dtype=np.float32)}


def run(coro):
    return asyncio.run(asyncio.wait_for(coro, 10))


def requests(batcher: Batcher, n: int, rows: int = 1, deadline_s=None, first: int = 0
             ) -> list[asyncio.Task]:
    """``n`` concurrent requests (tasks) sending the values first, first + 1, ..."""

    async def one(i: int):
        deadline = None if deadline_s is None else time.monotonic() + deadline_s
        try:
            return (await batcher.infer(feeds(i, rows), rows, deadline))["y"]
        except Exception as e:
            return e

    return [asyncio.ensure_future(one(i)) for i in range(first, first + n)]


async def until(predicate, timeout_s: float = 5.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate() and time.monotonic() < deadline:
        await asyncio.sleep(0.005)
    assert predicate()


async def entered(model: FakeModel) -> None:
    await until(model.entered.is_set)


def test_lone_request_gets_its_own_rows_computed_off_the_event_loop():
    model = FakeModel()

    async def go():
        b = Batcher(model, max_batch=4)
        out = await b.infer(feeds(3.0, rows=2), 2)
        b.close()
        return out

    out = run(go())
    np.testing.assert_array_equal(out["y"], np.full((2, 3), 6.0))
    assert model.threads and model.threads[0] is not threading.main_thread()


def test_concurrent_requests_are_batched_and_each_gets_its_own_result():
    model = FakeModel()
    model.gate.clear()  # hold the first batch so the others queue behind it

    async def go():
        b = Batcher(model, max_batch=8, max_queue=64)
        first = requests(b, 1)
        await entered(model)
        rest = requests(b, 16, first=1)  # queued while the first batch is held
        await until(lambda: b.queued_rows == 16)
        model.gate.set()
        results = await asyncio.gather(*first, *rest)
        b.close()
        return results

    results = run(go())
    for i, r in enumerate(results):
        np.testing.assert_array_equal(r, np.full((1, 3), 2.0 * i))
    assert model.batches == [1, 8, 8]


def test_max_delay_waits_to_fill_a_batch():
    model = FakeModel()

    async def go():
        b = Batcher(model, max_batch=4, max_delay_s=0.5)
        tasks = requests(b, 4)
        await asyncio.gather(*tasks)
        b.close()

    run(go())
    assert model.batches == [4]


def test_queue_full_is_refused_immediately():
    model = FakeModel()
    model.gate.clear()

    async def go():
        b = Batcher(model, max_batch=1, max_queue=2)
        running = requests(b, 1)
        await entered(model)
        queued = [b.submit(feeds(1.0), 1), b.submit(feeds(2.0), 1)]
        with pytest.raises(QueueFull):
            b.submit(feeds(3.0), 1)
        model.gate.set()
        await asyncio.gather(*running, *(item.future for item in queued))
        b.close()

    run(go())
    assert model.batches == [1, 1, 1]


def test_expired_items_are_dropped_not_computed():
    drops = []
    model = FakeModel()
    model.gate.clear()

    async def go():
        b = Batcher(model, max_batch=1, stats=BatchStats(on_drop=drops.append))
        first = requests(b, 1)
        await entered(model)
        late = b.submit(feeds(9.0), 1, deadline=time.monotonic() + 0.05)
        with pytest.raises(Expired):
            await late.future  # fails at its deadline while the first batch is held
        model.gate.set()
        await asyncio.gather(*first)
        b.close()

    run(go())
    assert model.batches == [1]  # the expired request never ran
    assert drops == ["expired"]


def test_cancelled_item_is_not_computed():
    model = FakeModel()
    model.gate.clear()
    drops = []

    async def go():
        b = Batcher(model, max_batch=1, stats=BatchStats(on_drop=drops.append))
        first = requests(b, 1)
        await entered(model)
        item = b.submit(feeds(5.0), 1)
        assert b.cancel(item)
        with pytest.raises(Cancelled):
            await item.future
        waiter = requests(b, 1)[0]  # a waiting request whose task is cancelled (its RPC ended)
        await until(lambda: b.queued_rows == 1)
        waiter.cancel()
        with pytest.raises(asyncio.CancelledError):
            await waiter
        assert b.queued_rows == 0
        model.gate.set()
        await asyncio.gather(*first)
        b.close()

    run(go())
    assert model.batches == [1]
    assert drops == ["cancelled", "cancelled"]


def test_close_fails_queued_work_and_refuses_new():
    model = FakeModel()
    model.gate.clear()

    async def go():
        b = Batcher(model, max_batch=1)
        requests(b, 1)
        await entered(model)
        item = b.submit(feeds(1.0), 1)
        b.close()
        with pytest.raises(Closed):
            await item.future
        with pytest.raises(Closed):
            b.submit(feeds(1.0), 1)
        model.gate.set()

    run(go())


def test_model_failure_fails_the_batch_and_the_batcher_keeps_working():
    calls = []

    def flaky(f):
        calls.append(1)
        if len(calls) == 1:
            raise RuntimeError("boom")
        return {"y": f["x"]}

    async def go():
        b = Batcher(flaky, max_batch=2)
        with pytest.raises(Exception, match="boom"):
            await b.infer(feeds(1.0), 1)
        out = await b.infer(feeds(4.0), 1)
        b.close()
        return out

    assert run(go())["y"][0, 0] == 4.0


def test_two_instances_run_batches_at_once():
    running, peak = [0], [0]
    lock = threading.Lock()

    def model(f):
        with lock:
            running[0] += 1
            peak[0] = max(peak[0], running[0])
        time.sleep(0.05)
        with lock:
            running[0] -= 1
        return {"y": f["x"]}

    async def go():
        b = Batcher(model, max_batch=1, instances=2)
        results = await asyncio.gather(*requests(b, 6))
        b.close()
        return results

    results = run(go())
    assert peak[0] == 2
    assert all(isinstance(r, np.ndarray) for r in results)


def test_many_requests_stress_every_result_is_right():
    async def go():
        b = Batcher(lambda f: {"y": f["x"] * 2}, max_batch=8, max_queue=1000)
        results = await asyncio.gather(*requests(b, 200))
        b.close()
        return results

    results = run(go())
    assert len(results) == 200
    for i, r in enumerate(results):
        assert isinstance(r, np.ndarray), r
        assert r[0, 0] == 2.0 * i
