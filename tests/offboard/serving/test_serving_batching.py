"""The leader/follower batcher on its own, with a fake model."""

from __future__ import annotations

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
        self.gate = threading.Event()
        self.gate.set()
        self.entered = threading.Event()

    def __call__(self, feeds):
        self.entered.set()
        self.gate.wait(5)
        if self.sleep_s:
            time.sleep(self.sleep_s)
        x = feeds["x"]
        self.batches.append(len(x))
        return {"y": x * 2}


def feeds(value: float, rows: int = 1):
    return {"x": np.full((rows, 3), value, dtype=np.float32)}


def run_threads(batcher: Batcher, n: int, rows: int = 1, deadline_s=None):
    results: dict[int, object] = {}

    def work(i: int) -> None:
        deadline = None if deadline_s is None else time.monotonic() + deadline_s
        try:
            results[i] = batcher.infer(feeds(i, rows), rows, deadline)["y"]
        except Exception as e:
            results[i] = e

    threads = [threading.Thread(target=work, args=(i,)) for i in range(n)]
    for t in threads:
        t.start()
    return threads, results


def test_lone_request_runs_in_the_callers_thread_and_returns_its_own_rows():
    model = FakeModel()
    seen = []
    b = Batcher(lambda f: (seen.append(threading.current_thread()), model(f))[1], max_batch=4)
    out = b.infer(feeds(3.0, rows=2), 2)
    assert seen == [threading.current_thread()]
    np.testing.assert_array_equal(out["y"], np.full((2, 3), 6.0))


def test_concurrent_requests_are_batched_and_each_gets_its_own_result():
    model = FakeModel()
    model.gate.clear()  # hold the first batch so the others queue behind it
    b = Batcher(model, max_batch=8, max_queue=64)
    threads, results = run_threads(b, 17)
    assert model.entered.wait(5)
    deadline = time.monotonic() + 5
    while b.queued_rows < 16 and time.monotonic() < deadline:
        time.sleep(0.005)
    model.gate.set()
    for t in threads:
        t.join(5)
    assert all(isinstance(r, np.ndarray) for r in results.values()), results
    for i, r in results.items():
        np.testing.assert_array_equal(r, np.full((1, 3), 2.0 * i))
    assert sum(model.batches) == 17
    assert model.batches[0] == 1 and max(model.batches) == 8 and len(model.batches) == 3


def test_max_delay_waits_to_fill_a_batch():
    model = FakeModel()
    b = Batcher(model, max_batch=4, max_delay_s=0.5)
    threads, results = run_threads(b, 4)
    for t in threads:
        t.join(5)
    assert model.batches == [4]


def test_queue_full_is_refused_immediately():
    model = FakeModel()
    model.gate.clear()
    b = Batcher(model, max_batch=1, max_queue=2)
    threads, results = run_threads(b, 1)  # the running one
    assert model.entered.wait(5)
    queued = [b.submit(feeds(1.0), 1), b.submit(feeds(2.0), 1)]
    with pytest.raises(QueueFull):
        b.submit(feeds(3.0), 1)
    model.gate.set()
    for item in queued:
        b.result(item)
    for t in threads:
        t.join(5)
    assert model.batches == [1, 1, 1]


def test_expired_items_are_dropped_not_computed():
    drops = []
    model = FakeModel()
    model.gate.clear()
    b = Batcher(model, max_batch=1, stats=BatchStats(on_drop=drops.append))
    first, _ = run_threads(b, 1)
    assert model.entered.wait(5)
    late = b.submit(feeds(9.0), 1, deadline=time.monotonic() + 0.05)
    with pytest.raises(Expired):
        b.result(late)  # times out while the first batch is held
    model.gate.set()
    for t in first:
        t.join(5)
    assert model.batches == [1]  # the expired request never ran
    assert drops == ["expired"]


def test_cancelled_item_is_not_computed():
    model = FakeModel()
    model.gate.clear()
    b = Batcher(model, max_batch=1, stats=BatchStats(on_drop=lambda why: None))
    first, _ = run_threads(b, 1)
    assert model.entered.wait(5)
    item = b.submit(feeds(5.0), 1)
    assert b.cancel(item)
    with pytest.raises(Cancelled):
        b.result(item)
    model.gate.set()
    for t in first:
        t.join(5)
    assert model.batches == [1]


def test_close_fails_queued_work_and_refuses_new():
    model = FakeModel()
    model.gate.clear()
    b = Batcher(model, max_batch=1)
    first, _ = run_threads(b, 1)
    assert model.entered.wait(5)
    item = b.submit(feeds(1.0), 1)
    b.close()
    with pytest.raises(Closed):
        b.result(item)
    with pytest.raises(Closed):
        b.submit(feeds(1.0), 1)
    model.gate.set()
    for t in first:
        t.join(5)


def test_model_failure_fails_the_batch_and_the_batcher_keeps_working():
    calls = []

    def flaky(f):
        calls.append(1)
        if len(calls) == 1:
            raise RuntimeError("boom")
        return {"y": f["x"]}

    b = Batcher(flaky, max_batch=2)
    with pytest.raises(Exception, match="boom"):
        b.infer(feeds(1.0), 1)
    assert b.infer(feeds(4.0), 1)["y"][0, 0] == 4.0


def test_two_instances_run_batches_at_once():
    running, peak = [0], [0]
    lock = threading.Lock()

    def run(f):
        with lock:
            running[0] += 1
            peak[0] = max(peak[0], running[0])
        time.sleep(0.05)
        with lock:
            running[0] -= 1
        return {"y": f["x"]}

    b = Batcher(run, max_batch=1, instances=2)
    threads, results = run_threads(b, 6)
    for t in threads:
        t.join(5)
    assert peak[0] == 2
    assert all(isinstance(r, np.ndarray) for r in results.values())


def test_many_threads_stress_every_result_is_right():
    b = Batcher(lambda f: {"y": f["x"] * 2}, max_batch=8, max_queue=1000)
    threads, results = run_threads(b, 200)
    for t in threads:
        t.join(10)
    assert len(results) == 200
    for i, r in results.items():
        assert isinstance(r, np.ndarray), r
        assert r[0, 0] == 2.0 * i
