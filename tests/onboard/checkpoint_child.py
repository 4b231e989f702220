"""A learner that checkpoints as fast as it can, forever, resuming its folder's checkpoint
first (tests/onboard/test_checkpoint.py SIGKILLs it at random moments). Row k's observation is
k; round r sets the first policy tensor to r and the update counter to r. ``--worker``: each
checkpoint is written by the snapshot worker process, as in a run (the kill then lands on the
loop's process while its worker writes, and the kernel kills the worker with it)."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import torch

from onboard.learn.learner import CheckpointError, Learner, LearnerConfig, make_crossq

WIDTH, SIZE, ROWS = 5, 40, 7


def main(folder: Path, worker: bool = False) -> None:
    try:
        model = Learner.resume(folder, WIDTH)
        done = int(Learner.read_mark(folder)["round"])
    except CheckpointError:
        model, done = make_crossq(WIDTH, 0, LearnerConfig(buffer_size=SIZE)), 0
    state = {"round": done}
    learner = Learner(model, WIDTH, folder, lambda s, f: None,
                      counters=lambda: {"round": state["round"]})
    if worker:  # ready once the worker has booted and taken its Init
        learner.start_worker()
        while not learner.ready.is_set():
            learner._collect(0.05)
    print("ready", flush=True)
    while True:
        state["round"] += 1
        for _ in range(ROWS):
            x = np.full(WIDTH, learner._arrived, np.float32)
            learner.offer(x, 0.0, 0.0, x, False, False)
            learner._drain()
        with torch.no_grad():
            next(learner.model.policy.parameters()).fill_(state["round"])
        learner.stats.updates = state["round"]
        if not worker:
            learner.checkpoint()
            continue
        learner._send_checkpoint()  # the job now, written by the worker while this goes on
        while learner._outbox or "checkpoint" in learner.worker.busy:
            learner._collect(0.05)
            if learner.stats.worker_dead:
                raise SystemExit("the snapshot worker died")


if __name__ == "__main__":
    main(Path(sys.argv[1]), "--worker" in sys.argv[2:])
