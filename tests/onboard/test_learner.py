"""The learner thread and the car-side CrossQ router: never blocking the loop, swaps that match
the trained actor, checkpoints that resume."""

from __future__ import annotations

import os
import sys
import threading
import time

import numpy as np
import pytest

from onboard.learn.actor import SessionModel, actor_module, export_actor
from onboard.learn.learner import Learner, LearnerConfig, make_crossq
from onboard.loop.routers import GaussianRouter, Hysteresis, ObservationLayout, RouterInput

LAYOUT = ObservationLayout(6, history=1)
WIDTH = LAYOUT.width


def test_hysteresis_holds_its_decision_inside_the_band():
    h = Hysteresis(0.1)
    assert [h(a) for a in (0.05, 0.2, 0.05, -0.05, -0.2, 0.0)] == [False, True, True, True,
                                                                   False, False]
    with pytest.raises(ValueError):
        Hysteresis(1.0)


def feed(learner, n, rng):
    obs = rng.normal(size=WIDTH).astype(np.float32)
    for _ in range(n):
        nxt = rng.normal(size=WIDTH).astype(np.float32)
        a = float(np.tanh(rng.normal()))
        learner.offer(obs, a, float(a > 0) - 0.5 * obs[0], nxt, False, False)
        obs = nxt


def test_the_learner_trains_swaps_checkpoints_and_resumes(tmp_path):
    swaps = []
    model = make_crossq(WIDTH, 0, LearnerConfig(learning_starts=64))
    # not niced (the niceness has its own test): beside busy processes a niced learner and
    # worker get a few per cent of a core
    cfg = LearnerConfig(learning_starts=64, swap_every=40, checkpoint_s=0.5, nice=0,
                        worker_nice=0)
    learner = Learner(model, WIDTH, tmp_path / "learner", lambda m, n: swaps.append(m), cfg)
    learner.start()
    rng = np.random.default_rng(0)
    feed(learner, 400, rng)
    # the learner is paced by the CPU it gets (a niced thread, a worker process): wait for what
    # is asserted, with a bound that holds on a loaded 2-core machine
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline and (len(swaps) < 2 or learner.stats.checkpoints < 1
                                           or learner.stats.updates < 80):
        time.sleep(0.05)
    learner.stop()
    st = learner.stats
    assert st.error is None and st.transitions == 400 and st.updates >= 80
    assert st.updates <= 2 * st.transitions  # never more updates than the data allows
    assert len(swaps) >= 2 and st.last_swap_parity <= 1e-5
    assert not model.policy.training  # BatchRenorm never left in training mode
    # an exported actor is the trained one: tanh(mu) is the model's greedy action
    x = rng.normal(size=(5, WIDTH)).astype(np.float32)
    data, worst = export_actor(model, WIDTH, x)
    mu = SessionModel(data).run({"features": x})["mu"][:, 0]
    import torch

    with torch.no_grad():
        greedy = model.actor(torch.as_tensor(x), deterministic=True).numpy()[:, 0]
    assert worst <= 1e-5 and np.allclose(np.tanh(mu), greedy, atol=1e-6)
    resumed = Learner.resume(tmp_path / "learner", WIDTH)
    assert resumed.replay_buffer.size() == 400


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="per-thread niceness is Linux's")
def test_the_learner_thread_alone_yields_the_cpu(tmp_path):
    me = threading.get_native_id()
    mine = os.getpriority(os.PRIO_PROCESS, me)
    learner = Learner(make_crossq(WIDTH), WIDTH, tmp_path, lambda m, n: None,
                      LearnerConfig(nice=7))
    learner.start()
    deadline = time.monotonic() + 10
    while learner.native_id is None and time.monotonic() < deadline:
        time.sleep(0.01)
    time.sleep(0.2)
    theirs = os.getpriority(os.PRIO_PROCESS, learner.native_id)
    learner.stop()
    assert theirs == min(mine + 7, 19)  # the scheduler serves the loop's thread first
    assert os.getpriority(os.PRIO_PROCESS, me) == mine  # and the loop's own is untouched


def test_a_stopped_learner_keeps_what_was_queued_before_the_stop(tmp_path):
    import json

    learner = Learner(make_crossq(WIDTH), WIDTH, tmp_path, lambda m, n: None,
                      LearnerConfig(final_checkpoint_s=300, worker_nice=0))  # a loaded machine
    feed(learner, 7, np.random.default_rng(2))  # queued, nothing drained yet
    learner._halt.set()  # stopped before its loop runs once: only the final drain is left
    learner.start()
    learner.join(300)  # a bound only: the worker boots (imports torch) on a loaded machine
    assert not learner.is_alive()
    assert learner.stats.error is None and learner.stats.transitions == 7
    assert json.loads((tmp_path / "manifest.json").read_text())["counters"]["transitions"] == 7
    assert Learner.resume(tmp_path, WIDTH).replay_buffer.size() == 7


def test_offer_never_blocks_the_loop(tmp_path):
    learner = Learner(make_crossq(WIDTH), WIDTH, tmp_path, lambda m, n: None,
                      queue_size=10)  # not started: nobody drains it
    t0 = time.perf_counter()
    feed(learner, 50, np.random.default_rng(1))
    assert time.perf_counter() - t0 < 0.5 and learner.stats.dropped == 40


def test_the_gaussian_router_explores_on_the_car_and_decides_greedily_otherwise():
    model = make_crossq(WIDTH)
    data, worst = export_actor(model, WIDTH, np.zeros((3, WIDTH), np.float32))
    assert worst <= 1e-5
    r = GaussianRouter(SessionModel(data), LAYOUT, band=0.0, explore=False)
    x = RouterInput(0.0, np.ones(6, np.float32), np.zeros((1, 3), np.float32), None)
    import torch

    with torch.no_grad():
        mu, _ = actor_module(model)(torch.as_tensor(LAYOUT.vector(x)[None]))
    decision = r.decide(x)
    assert r.last_action == pytest.approx(float(np.tanh(mu.item())), abs=1e-6)
    assert decision == (r.last_action > 0)
    r.explore = True
    drawn = set()
    for _ in range(50):
        r.decide(x)
        drawn.add(round(r.last_action, 6))
    assert len(drawn) > 40  # each tick draws its own exploring action
    before = r.version
    r.swap(SessionModel(data))
    assert r.version == before + 1


def drained_learner(tmp_path, n=128):
    """A learner (thread not started) with ``n`` transitions in its buffer: its steps are
    called one by one, so nothing races the test."""
    snaps = []
    learner = Learner(make_crossq(WIDTH, 0, LearnerConfig(learning_starts=64)), WIDTH, tmp_path,
                      lambda snap, fault: snaps.append((snap, fault)),
                      LearnerConfig(learning_starts=64, swap_every=1000))
    feed(learner, n, np.random.default_rng(3))
    learner._drain()
    return learner, snaps


def test_nan_weights_reject_the_snapshot_and_a_rollback_restores_the_kept_weights(tmp_path):
    import torch

    from onboard.learn.learner import model_weights

    learner, snaps = drained_learner(tmp_path)
    kept = model_weights(learner.model)
    learner._update()
    assert snaps == [] and learner._fault is None
    with torch.no_grad():
        learner.model.actor.mu.weight[0, 0] = float("nan")
    learner._swap()
    (snap, fault), = snaps
    assert fault == "non-finite weights (actor.mu.weight)" and learner._fault == fault
    assert "non-finite" in learner.stats.error and learner.stats.faults == 1
    learner.rollback(kept, generation=1)
    learner._apply_rollback()
    assert learner._fault is None and learner.generation == 1 and learner.stats.rollbacks == 1
    now = learner.model.policy.state_dict()
    assert all(torch.equal(now[k], kept["policy"][k]) for k in kept["policy"])
    learner._swap()
    assert snaps[-1][1] is None and snaps[-1][0].generation == 1


def test_a_nan_loss_hands_over_a_faulty_snapshot_at_once(tmp_path):
    import torch

    learner, snaps = drained_learner(tmp_path)
    with torch.no_grad():  # the critic now answers NaN: its loss is NaN at the next update
        next(learner.model.critic.parameters()).fill_(float("nan"))
    learner._update()
    (snap, fault), = snaps
    assert fault.startswith("non-finite")
    assert learner._fault is not None  # and no update runs until the guard rolls it back


def test_the_parity_check_fails_a_nan_export(tmp_path, monkeypatch):
    """``nan > tol`` is False: the check must not let a NaN difference through."""
    import onboard.learn.actor as A

    learner, snaps = drained_learner(tmp_path)
    real = A.export_actor
    monkeypatch.setattr(A, "export_actor", lambda *a: (real(*a)[0], float("nan")))
    monkeypatch.setattr(A, "nonfinite_outputs", lambda *a: None)
    learner._swap()
    assert "differs from the torch one by nan" in snaps[-1][1]


def test_offer_refuses_a_nan_transition(tmp_path):
    learner = Learner(make_crossq(WIDTH), WIDTH, tmp_path, lambda s, f: None)
    x = np.zeros(WIDTH, np.float32)
    learner.offer(x, 0.1, float("nan"), x, False, False)
    learner.offer(x, float("inf"), 0.0, x, False, False)
    learner.offer(np.full(WIDTH, np.nan, np.float32), 0.1, 0.0, x, False, False)
    learner.offer(x, 0.1, 0.0, x, False, False)
    assert learner.stats.nonfinite == 3 and learner.inbox.qsize() == 1


def test_a_damaged_checkpoint_or_warm_start_is_one_clear_error(tmp_path):
    from onboard.learn.learner import CheckpointError, load_crossq

    learner, _ = drained_learner(tmp_path / "ck", 80)
    learner.checkpoint()
    assert Learner.resume(tmp_path / "ck", WIDTH).replay_buffer.size() == 80
    seg = tmp_path / "ck" / "replay-000001.npy"
    seg.write_bytes(seg.read_bytes()[: seg.stat().st_size // 2])  # truncated
    with pytest.raises(CheckpointError, match=r"replay-000001\.npy: its checksum differs"):
        Learner.resume(tmp_path / "ck", WIDTH)
    (tmp_path / "ck" / "manifest.json").write_text("{")
    with pytest.raises(CheckpointError, match=r"manifest\.json is unreadable"):
        Learner.resume(tmp_path / "ck", WIDTH)
    (tmp_path / "ck" / "manifest.json").unlink()
    with pytest.raises(CheckpointError, match="manifest.json is missing"):
        Learner.resume(tmp_path / "ck", WIDTH)
    bad = tmp_path / "not.zip"
    bad.write_text("hello")
    with pytest.raises(CheckpointError, match="not.zip is not a CrossQ model"):
        load_crossq(bad, WIDTH)
    with pytest.raises(CheckpointError, match="for a 9-wide input"):
        load_crossq(next((tmp_path / "ck").glob("base-*.zip")), 9)


def test_a_checkpoint_of_the_earlier_layout_resumes_and_a_truncated_one_is_named(tmp_path):
    """crossq.zip + replay.pkl + checkpoint.json, as runs before the manifest wrote them."""
    import json

    from onboard.learn.learner import CheckpointError

    learner, _ = drained_learner(tmp_path / "w", 90)
    old = tmp_path / "old"
    old.mkdir()
    learner.model.save(str(old / "crossq.zip"))
    learner.model.save_replay_buffer(str(old / "replay.pkl"))
    (old / "checkpoint.json").write_text(json.dumps({"transitions": 90, "updates": 3}))
    assert Learner.read_mark(old)["updates"] == 3
    assert Learner.resume(old, WIDTH).replay_buffer.size() == 90
    buf = old / "replay.pkl"
    buf.write_bytes(buf.read_bytes()[: buf.stat().st_size // 2])
    with pytest.raises(CheckpointError, match=r"replay\.pkl: the replay buffer is unreadable"):
        Learner.resume(old, WIDTH)
