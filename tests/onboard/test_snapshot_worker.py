"""The learner's snapshot worker (export, parity, checkpoint writes in a spawned process): its
exports are the trained actor, a failed job is one clear error and the learner goes on, a dead
worker is detected and the run's last rows are still checkpointed, and it dies with the loop's
process."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from onboard.learn.learner import Learner, LearnerConfig, make_crossq
from onboard.learn.worker import ExportJob

WIDTH = 6


def learner_with_worker(tmp_path, rows: int = 80):
    swaps = []
    # not niced: these tests are about the jobs, and a niced worker beside busy processes gets
    # a few per cent of a core (the loop-first niceness has its own test, test_learner.py)
    cfg = LearnerConfig(learning_starts=16, worker_nice=0)
    learner = Learner(make_crossq(WIDTH, 0, cfg), WIDTH, tmp_path / "learner",
                      lambda s, f: swaps.append((s, f)), cfg)
    rng = np.random.default_rng(0)
    for _ in range(rows):
        x = rng.normal(size=WIDTH).astype(np.float32)
        learner.offer(x, 0.1, 0.0, x, False, False)
    learner._drain()
    learner.start_worker()
    learner._flush()  # its Init goes first (the learner thread's first pass does this)
    return learner, swaps


def collect_until(learner, done, seconds: float = 120.0) -> None:
    deadline = time.monotonic() + seconds
    while not done() and time.monotonic() < deadline:
        learner._collect(0.1)
    assert done(), "the worker did not answer in time"


def test_the_worker_exports_the_trained_actor_and_writes_the_checkpoint(tmp_path):
    import torch

    learner, swaps = learner_with_worker(tmp_path)
    try:
        learner._update()
        learner._swap()
        assert swaps == []  # the export is the worker's: nothing handed over yet
        collect_until(learner, lambda: swaps)
        (snap, fault), = swaps
        assert fault is None and learner.stats.last_swap_parity <= 1e-5
        x = np.random.default_rng(1).normal(size=(5, WIDTH)).astype(np.float32)
        mu = snap.model.run({"features": x})["mu"][:, 0]
        with torch.no_grad():
            greedy = learner.model.actor(torch.as_tensor(x), deterministic=True).numpy()[:, 0]
        assert np.allclose(np.tanh(mu), greedy, atol=1e-5)
        learner._send_checkpoint()
        collect_until(learner, lambda: learner.stats.checkpoints == 1)
        assert Learner.resume(tmp_path / "learner", WIDTH).replay_buffer.size() == 80
    finally:
        learner.worker.close()


def test_the_learner_is_ready_once_its_worker_has_booted(tmp_path):
    """A run's training time counts from ``ready``: set by the worker's first reply, and by
    its death (nothing left to wait for), never before either."""
    learner, _ = learner_with_worker(tmp_path)
    try:
        assert not learner.ready.is_set()  # Init sent, the worker still loading torch
        collect_until(learner, learner.ready.is_set)
    finally:
        learner.worker.close()
    learner, _ = learner_with_worker(tmp_path / "dead")
    learner.worker.proc.kill()
    learner.worker.proc.join(10)
    collect_until(learner, learner.ready.is_set)
    assert learner.stats.worker_dead


def test_a_failed_job_is_one_error_and_the_learner_goes_on(tmp_path):
    learner, swaps = learner_with_worker(tmp_path)
    try:
        learner._exporting = {"id": 7, "weights": {}, "fault": None, "generation": 0}
        learner.worker.submit(ExportJob(7, b"not a state dict", np.zeros((4, WIDTH),
                                                                        np.float32)))
        collect_until(learner, lambda: learner.stats.worker_failures == 1)
        assert learner.stats.error.startswith("snapshot worker: the export job failed: ")
        assert swaps == [] and learner._exporting is None  # the next swap may go
        learner._swap()
        collect_until(learner, lambda: swaps)  # the worker took the next job
        assert swaps[0][1] is None and not learner.stats.worker_dead
    finally:
        learner.worker.close()


def test_a_dead_worker_is_detected_and_the_last_checkpoint_still_written(tmp_path):
    learner, swaps = learner_with_worker(tmp_path)
    os.kill(learner.worker.proc.pid, signal.SIGKILL)
    learner.worker.proc.join(10)
    learner._collect(0.1)
    assert learner.stats.worker_dead
    assert "snapshot worker (export, parity, checkpoints) died (exit code -9)" in \
        learner.stats.error
    learner.run_once()  # the thread's loop goes on (it raised at 929bccb's kind of fault)
    assert learner.stats.worker_dead
    learner.final_checkpoint()  # by the learner itself: the run's rows are kept
    assert Learner.resume(tmp_path / "learner", WIDTH).replay_buffer.size() == 80
    learner.worker.close()


def alive(pid: int) -> bool:
    """Running (a zombie waiting for its reaper is dead)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except FileNotFoundError:
        return False


CHILD = """
import sys, time
import numpy as np
from onboard.learn.learner import Learner, LearnerConfig, make_crossq
learner = Learner(make_crossq(6), 6, sys.argv[1], lambda s, f: None, LearnerConfig())
learner.start_worker()
print(learner.worker.proc.pid, flush=True)
time.sleep(600)
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux's")
def test_the_worker_dies_with_the_loops_process(tmp_path):
    """A SIGKILLed run must not leave its worker writing into the folder a --resume reads."""
    proc = subprocess.Popen([sys.executable, "-c", CHILD, str(tmp_path / "learner")],
                            stdout=subprocess.PIPE, text=True,
                            env={**os.environ, "PYTHONPATH": os.getcwd()})
    try:
        worker = int(proc.stdout.readline())
        proc.send_signal(signal.SIGKILL)
        proc.wait(30)
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and alive(worker):
            time.sleep(0.05)
        if alive(worker):
            os.kill(worker, signal.SIGKILL)
            pytest.fail("the worker outlived its parent")
    finally:
        if proc.poll() is None:
            proc.kill()


def test_the_last_checkpoint_is_not_held_up_by_an_export_in_flight(tmp_path):
    """At the run's end the loop no longer ticks (its slack is stale): an export finishing
    then drives nothing, and must not keep the last checkpoint waiting for room to load its
    session (it waited out its 60 s timeout and said the checkpoint had not finished)."""
    from onboard.loop.schedule import LoopSlack

    learner, swaps = learner_with_worker(tmp_path)
    learner.slack = LoopSlack()  # no tick will end again: no room, ever
    try:
        learner._update()
        learner._swap()  # an export in flight
        learner.halt()
        learner.final_checkpoint(300)  # a bound only: the worker is niced, the machine may be busy
        assert learner.stats.checkpoints == 1 and learner.stats.error is None
        assert swaps == []  # the run is over: nothing handed over
        assert Learner.resume(tmp_path / "learner", WIDTH).replay_buffer.size() == 80
    finally:
        learner.worker.close()


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="per-process niceness")
@pytest.mark.parametrize("nice", [0, 6])
def test_the_worker_runs_at_the_configured_niceness(tmp_path, nice):
    """``LearnerConfig.worker_nice`` reaches the spawned worker (it renices itself on boot)."""
    cfg = LearnerConfig(worker_nice=nice)
    learner = Learner(make_crossq(WIDTH, 0, cfg), WIDTH, tmp_path, lambda s, f: None, cfg)
    learner.start_worker()
    try:
        mine, pid = os.getpriority(os.PRIO_PROCESS, 0), learner.worker.proc.pid
        want = min(mine + nice, 19)
        deadline = time.monotonic() + 60
        while os.getpriority(os.PRIO_PROCESS, pid) != want and time.monotonic() < deadline:
            time.sleep(0.01)
        assert os.getpriority(os.PRIO_PROCESS, pid) == want
    finally:
        learner.worker.close()


def test_the_last_checkpoints_wait_is_the_configured_one(tmp_path):
    """``LearnerConfig.final_checkpoint_s`` bounds the run end's wait, and says so when hit."""
    cfg = LearnerConfig(learning_starts=16, worker_nice=0, final_checkpoint_s=0.0)
    learner = Learner(make_crossq(WIDTH, 0, cfg), WIDTH, tmp_path / "learner",
                      lambda s, f: None, cfg)
    x = np.zeros(WIDTH, np.float32)
    learner.offer(x, 0.1, 0.0, x, False, False)
    learner._drain()
    learner.start_worker()
    try:
        learner._flush()
        learner.final_checkpoint()
        assert learner.stats.error == "the last checkpoint did not finish within 0 s"
    finally:
        learner.worker.close()
