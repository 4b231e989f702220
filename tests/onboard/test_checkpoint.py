"""Learner checkpoints interrupted at every filesystem step (a write cut short, before or after
each rename, fsync and removal) across several checkpoints with the replay buffer wrapping:
every resume loads one committed checkpoint whole, its model, buffer and counters together, or
says there is none; and a SIGKILLed process resumes the same way."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from onboard.learn.checkpoint import Files, put_rows, rows_since
from onboard.learn.learner import CheckpointError, Learner, LearnerConfig, make_crossq

WIDTH = 5
SIZE = 40  # the buffer wraps in the second round
ROUNDS = [25, 30, 0, 45]  # rows added before each checkpoint (0: weights only)


class Crash(Exception):
    pass


class CrashingFiles(Files):
    """Real file operations that die at operation ``at`` (a write dies half-written)."""

    def __init__(self, at: int | None) -> None:
        self.at, self.ops = at, 0

    def _step(self) -> bool:
        self.ops += 1
        return self.at is not None and self.ops == self.at

    def write(self, path, data):
        if self._step():  # torn: half the bytes under the temporary name, no rename
            path.with_name(path.name + ".tmp").write_bytes(data[: len(data) // 2])
            raise Crash(f"write {path.name}")
        if self._step():  # whole under its temporary name, not yet renamed
            path.with_name(path.name + ".tmp").write_bytes(data)
            raise Crash(f"rename {path.name}")
        super().write(path, data)

    def sync_dir(self, folder):
        if self._step():
            raise Crash("sync_dir")
        super().sync_dir(folder)

    def remove(self, path):
        if self._step():
            raise Crash(f"remove {path.name}")
        super().remove(path)


def state_of(learner) -> dict:
    """What a resume must give back: weights, buffer contents in place, counters."""
    rb = learner.model.replay_buffer
    n = rb.size()
    return {"policy": {k: v.clone() for k, v in learner.model.policy.state_dict().items()},
            "obs": rb.observations[:n].copy(), "rewards": rb.rewards[:n].copy(),
            "pos": rb.pos, "full": rb.full, "updates": learner.stats.updates}


def same(model, counters, want) -> bool:
    rb = model.replay_buffer
    n = rb.size()
    now = model.policy.state_dict()
    return (all(torch.equal(now[k], want["policy"][k]) for k in want["policy"])
            and (rb.pos, rb.full) == (want["pos"], want["full"])
            and np.array_equal(rb.observations[:n], want["obs"])
            and np.array_equal(rb.rewards[:n], want["rewards"])
            and counters["updates"] == want["updates"])


def play(folder, files) -> list[dict]:
    """The rounds: rows in, weights changed, a checkpoint; the state each committed."""
    learner = Learner(make_crossq(WIDTH, 0, LearnerConfig(buffer_size=SIZE)), WIDTH, folder,
                      lambda s, f: None)
    learner.writer.files = files
    rng = np.random.default_rng(0)
    states = []
    for r, n in enumerate(ROUNDS):
        for _ in range(n):
            x = rng.normal(size=WIDTH).astype(np.float32)
            learner.offer(x, float(rng.uniform(-1, 1)), float(rng.normal()), x + 1, False,
                          bool(rng.random() < 0.1))
        learner._drain()
        with torch.no_grad():
            next(learner.model.policy.parameters()).add_(0.5 + r)
        learner.stats.updates = 100 * (r + 1)
        states.append(state_of(learner))
        learner.checkpoint()
    return states


def test_every_interruption_leaves_one_whole_checkpoint(tmp_path):
    counting = CrashingFiles(None)
    states = play(tmp_path / "full", counting)
    total_ops = counting.ops
    assert total_ops > 30
    resumed = Learner.resume(tmp_path / "full", WIDTH)
    assert same(resumed, Learner.read_mark(tmp_path / "full"), states[-1])
    outcomes = []
    for at in range(1, total_ops + 1):
        folder = tmp_path / f"at{at}"
        with pytest.raises(Crash):
            play(folder, CrashingFiles(at))
        try:
            model = Learner.resume(folder, WIDTH)
        except CheckpointError as e:  # nothing committed yet: said so
            assert "holds no learner checkpoint" in str(e)
            outcomes.append(None)
            continue
        counters = Learner.read_mark(folder)
        r = counters["updates"] // 100 - 1
        assert same(model, counters, states[r]), f"crash at op {at}: a torn checkpoint"
        outcomes.append(r)
        # and the next writer goes on from it: it clears the debris, commits, resumes whole
        again = Learner(model, WIDTH, folder, lambda s, f: None)
        assert not [p for p in folder.iterdir() if p.suffix == ".tmp"]
        again.stats.updates = 999
        again.checkpoint()
        assert Learner.read_mark(folder)["updates"] == 999
        assert Learner.resume(folder, WIDTH).replay_buffer.size() == model.replay_buffer.size()
    committed = [r for r in outcomes if r is not None]
    assert outcomes[0] is None and set(committed) == set(range(len(ROUNDS)))  # all reached
    assert committed == sorted(committed)  # a later crash never loses a committed checkpoint


def test_rows_go_back_where_the_buffer_had_them_across_the_wrap():
    rng = np.random.default_rng(4)
    for _ in range(30):
        a = make_crossq(WIDTH, 0, LearnerConfig(buffer_size=SIZE)).replay_buffer
        total = int(rng.integers(1, 3 * SIZE))
        for k in range(total):
            x = np.full((1, WIDTH), k, np.float32)
            a.add(x, x + 1, np.array([[0.1]], np.float32), np.array([k]), np.array([False]),
                  [{}])
        cut = int(rng.integers(0, total + 1))
        parts = [rows_since(a, 0, cut), rows_since(a, cut, total)]
        b = make_crossq(WIDTH, 1, LearnerConfig(buffer_size=SIZE)).replay_buffer
        put_rows(b, [p for p in parts if len(p)], total)
        n = a.size()
        assert (a.pos, a.full) == (b.pos, b.full)
        assert np.array_equal(a.observations[:n], b.observations[:n])
        assert np.array_equal(a.rewards[:n], b.rewards[:n])


KILLS = int(__import__("os").environ.get("UNILCD_KILLS", "0"))  # `make test-kills`: 100


@pytest.mark.optin
@pytest.mark.skipif(KILLS == 0, reason="opt-in (each kill restarts a torch process): "
                    "make test-kills, or UNILCD_KILLS=N")
@pytest.mark.timeout(max(300, 30 * KILLS))  # a torch process restarted per kill (~3-6 s)
@pytest.mark.parametrize("writer", ["in-process", "worker"])
def test_sigkill_at_random_moments_always_resumes_one_whole_checkpoint(tmp_path, writer):
    """A process checkpointing back to back, SIGKILLed at random moments ``KILLS`` times and
    restarted on its folder each time: every resume holds the rows, weights and counters of
    one round, and the rounds only go forward. ``worker``: the checkpoints are written by the
    snapshot worker process, as in a run."""
    import signal
    import subprocess
    import sys
    import time

    from onboard.learn.checkpoint import read_manifest
    from tests.onboard.checkpoint_child import ROWS, SIZE
    from tests.onboard.checkpoint_child import WIDTH as W

    rng = np.random.default_rng(7)
    folder, rounds = tmp_path / "learner", [0]
    for _ in range(KILLS):
        child = subprocess.Popen([sys.executable, "-m", "tests.onboard.checkpoint_child",
                                  str(folder)] + (["--worker"] if writer == "worker" else []),
                                 stdout=subprocess.PIPE, text=True)
        assert child.stdout.readline().strip() == "ready"
        time.sleep(float(rng.uniform(0.0, 0.6)))
        child.send_signal(signal.SIGKILL)
        child.wait(30)
        try:
            model = Learner.resume(folder, W)
        except CheckpointError as e:
            assert "holds no learner checkpoint" in str(e) and rounds[-1] == 0
            continue
        c, total = Learner.read_mark(folder), read_manifest(folder)["total"]
        r = int(c["round"])
        assert r >= rounds[-1] and total == ROWS * r and c["updates"] == r
        assert bool((next(model.policy.parameters()) == r).all()), "weights of another round"
        rb = model.replay_buffer
        assert rb.size() == c["transitions"] == min(total, SIZE)
        k = np.arange(max(0, total - SIZE), total)
        assert np.array_equal(rb.observations[k % SIZE, 0, 0], k.astype(np.float32))
        rounds.append(r)
    assert rounds[-1] > 0  # it did commit
