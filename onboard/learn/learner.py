"""Online fine-tuning of the router with CrossQ, on the car, beside the control loop.

The loop never waits for learning: it hands each transition to ``Learner.offer`` (a queue put)
and reads the router's ONNX session by reference. Only the learner thread touches the torch
model (sb3-contrib CrossQ: a train-mode forward on a batch of one poisons BatchRenorm's
statistics, and a model shared across threads corrupts itself). The thread:

1. moves queued transitions into the replay buffer (``replay_buffer.add``);
2. runs ``train(gradient_steps, batch_size)`` once ``learning_starts`` transitions are in,
   at most ``updates_per_step`` updates per transition received (so it cannot overfit a
   stalled loop's data);
3. every ``swap_every`` updates snapshots the actor's weights and hands them to the snapshot
   worker (``onboard.learn.worker``, a spawned process), which exports the actor to ONNX
   (features -> mu, log_std) and checks it against torch on a replay batch; the finished ONNX
   comes back, is loaded into a session here, and the snapshot (session, weights, any fault:
   non-finite weights, outputs or losses, a parity miss) goes to ``on_swap``; the guard
   (``onboard.learn.swap_guard``) decides whether the car drives it, and may ``rollback`` the
   learner to the weights of the best router it kept;
4. every ``checkpoint_s`` seconds hands the worker a checkpoint (``onboard.learn.checkpoint``:
   the replay rows that arrived since the last one, the weights, one manifest written last;
   ``resume`` loads them) to write and fsync.

Every piece of work done here (an update, a weights copy, a session load) waits for the loop's
slack (``LoopSlack``) and starts only if it fits before the next tick (its running cost
estimate); when the wait times out the piece is not done (``slack_timeouts``), never done
anyway. A worker that fails a job or dies is one ``stats.error``; the loop goes on with the
router it has.

Sizes for a car: actor [64, 64], critic [256, 256], batch 64 (the default [256, 256] / [1024,
1024] at batch 256 manages ~6 updates/s on one core here; these ~70, enough for 20 Hz).
"""

from __future__ import annotations

import io
import os
import queue
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from onboard.learn.actor import SessionModel, _SpacesEnv
from onboard.learn.checkpoint import CheckpointError
from onboard.learn.worker import WORKER_NICE

NET_ARCH = {"pi": [64, 64], "qf": [256, 256]}
MODEL_FILE, BUFFER_FILE, MARK_FILE = "crossq.zip", "replay.pkl", "checkpoint.json"


@dataclass
class LearnerConfig:
    buffer_size: int = 50_000  # 40 min at 20 Hz; ~21 MB of observations for a 52-wide input
    batch_size: int = 64
    learning_starts: int = 256
    updates_per_step: float = 2.0  # at most this many updates per transition received
    swap_every: int = 500  # updates between router swaps
    checkpoint_s: float = 30.0
    # how long the run's end waits for the worker's jobs in flight and its last checkpoint
    # (the worker is niced: on a core shared with busy processes it gets a tenth of it)
    final_checkpoint_s: float = 60.0
    learning_rate: float = 1e-3
    gamma: float = 0.99
    # torch's intra-op pool is the process's: more than one thread here takes the cores the
    # control loop (and, on the twin, the simulator) needs; measured on 2 cores: loop p99 jitter
    # 10.5 ms with torch's default of 2
    torch_threads: int = 1
    # the learner thread's niceness: the scheduler then gives a shared core to the control loop
    # (and, on the twin, the simulator) first, and the learner the rest
    nice: int = 10
    # export, parity and checkpoint writes in a spawned process (``onboard.learn.worker``);
    # False: in this thread, each piece in the slack (tests that call ``_swap`` directly)
    worker: bool = True
    worker_nice: int = WORKER_NICE  # the snapshot worker's, for the same reason as ``nice``
    # how long a piece of work waits for room in the loop's slack before it is put off
    slack_wait_s: float = 0.25


@dataclass
class LearnerStats:
    transitions: int = 0
    updates: int = 0
    swaps: int = 0
    dropped: int = 0  # transitions the queue could not take (the loop never blocks)
    nonfinite: int = 0  # transitions refused for NaN or Inf
    checkpoints: int = 0
    rollbacks: int = 0  # times the guard sent the learner back to kept weights
    faults: int = 0  # snapshots handed over with a fault (non-finite, parity)
    last_swap_parity: float | None = None
    losses: dict[str, float] = field(default_factory=dict)
    error: str | None = None
    slack_timeouts: int = 0  # pieces put off: no room in the loop's slack before the timeout
    worker_failures: int = 0  # export or checkpoint jobs the worker failed (each said)
    worker_dead: bool = False

    def rate(self, seconds: float) -> float:
        return self.updates / seconds if seconds > 0 else 0.0


def make_crossq(width: int, seed: int = 0, config: LearnerConfig | None = None, env=None,
                tensorboard_log: str | None = None):
    """A CrossQ model sized for a car, over ``env`` or over bare spaces."""
    from sb3_contrib import CrossQ

    cfg = config or LearnerConfig()
    return CrossQ("MlpPolicy", env if env is not None else _SpacesEnv(width),
                  learning_rate=cfg.learning_rate, batch_size=cfg.batch_size,
                  buffer_size=cfg.buffer_size,
                  learning_starts=cfg.learning_starts, gamma=cfg.gamma, seed=seed, device="cpu",
                  policy_kwargs={"net_arch": NET_ARCH}, tensorboard_log=tensorboard_log)


def load_crossq(path: str | Path, width: int):
    """A CrossQ model saved by stable-baselines3 for a ``width``-wide router input; one
    ``CheckpointError`` naming the file when it is not one."""
    import zipfile

    from sb3_contrib import CrossQ

    path = Path(path)
    if not zipfile.is_zipfile(path):
        raise CheckpointError(f"{path} is not a CrossQ model (not a zip file saved by "
                              "stable-baselines3: truncated, or another kind of file)")
    try:
        return CrossQ.load(str(path), env=_SpacesEnv(width), device="cpu")
    except Exception as e:  # sb3 raises anything from KeyError to pickle errors
        raise CheckpointError(f"{path}: cannot load it as a CrossQ router for a {width}-wide "
                              f"input: {type(e).__name__}: {e}") from None


def lower_thread_priority(nice: int) -> None:
    """Raise the calling thread's niceness by ``nice`` (Linux schedules threads one by one;
    elsewhere this is a no-op, as is 0)."""
    if nice > 0 and sys.platform.startswith("linux"):
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(),
                       min(os.getpriority(os.PRIO_PROCESS, threading.get_native_id()) + nice, 19))


def model_weights(model, copy: bool = True) -> dict:
    """Everything training changes (policy with BatchRenorm statistics, the optimizers, the
    entropy coefficient): what a rollback restores. ``copy=False``: the live tensors, to be
    serialised at once by the thread that trains (a third of the time)."""
    import copy as copying

    keep = copying.deepcopy if copy else (lambda x: x)
    w = {"policy": keep(model.policy.state_dict()),
         "actor_opt": keep(model.actor.optimizer.state_dict()),
         "critic_opt": keep(model.critic.optimizer.state_dict())}
    if getattr(model, "log_ent_coef", None) is not None:
        w["log_ent_coef"] = model.log_ent_coef.detach().clone()
        w["ent_opt"] = keep(model.ent_coef_optimizer.state_dict())
    return w


def load_checkpoint(ck, width: int):
    """The model of an ``onboard.learn.checkpoint.Checkpoint``: base, weights, replay rows."""
    import torch

    from onboard.learn.checkpoint import put_rows

    model = load_crossq(ck.base, width)
    try:
        load_weights(model, torch.load(io.BytesIO(ck.weights), weights_only=True))
    except Exception as e:
        raise CheckpointError(f"{ck.base.parent}: its weights are not those of this model "
                              f"({type(e).__name__}: {e})") from None
    put_rows(model.replay_buffer, ck.rows, ck.total)
    # a learner writing into this folder again goes on with its series (``CheckpointWriter``)
    model.replay_buffer.checkpoint_origin = ck.origin
    return model


def model_bytes(model) -> bytes:
    """The whole model as sb3 saves it (a zip), in memory."""
    buf = io.BytesIO()
    model.save(buf)
    return buf.getvalue()


def load_weights(model, w: dict) -> None:
    """Put ``model_weights`` back (the learner thread only)."""
    import torch

    model.policy.load_state_dict(w["policy"])
    model.actor.optimizer.load_state_dict(w["actor_opt"])
    model.critic.optimizer.load_state_dict(w["critic_opt"])
    if "log_ent_coef" in w:
        with torch.no_grad():
            model.log_ent_coef.copy_(w["log_ent_coef"])
        model.ent_coef_optimizer.load_state_dict(w["ent_opt"])
    model.policy.set_training_mode(False)


def nonfinite_weights(w: dict) -> str | None:
    """The first policy tensor holding NaN or Inf, or None."""
    for name, t in w["policy"].items():
        if t.is_floating_point() and not bool(t.isfinite().all()):
            return f"non-finite weights ({name})"
    if "log_ent_coef" in w and not bool(w["log_ent_coef"].isfinite().all()):
        return "non-finite entropy coefficient"
    return None


def nonfinite_losses(losses: dict[str, float]) -> str | None:
    bad = [f"{k}={v}" for k, v in losses.items() if not np.isfinite(v)]
    return f"non-finite losses ({', '.join(bad)})" if bad else None


class Learner(threading.Thread):
    """The one thread that trains; see the module docstring."""

    def __init__(self, model, width: int, folder: str | Path, on_swap,
                 config: LearnerConfig | None = None, queue_size: int = 4096,
                 slack=None, counters=None, clock=time.monotonic) -> None:
        super().__init__(name="crossq-learner", daemon=True)
        from stable_baselines3.common.logger import Logger

        self.model, self.width = model, width
        self.cfg = config or LearnerConfig()
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.on_swap = on_swap
        self.stats = LearnerStats()
        self.inbox: queue.Queue = queue.Queue(queue_size)
        self._halt = threading.Event()
        self.slack = slack  # an onboard.loop.schedule.LoopSlack: work only between the ticks
        self.counters = counters  # () -> the loop's counters a checkpoint keeps (steps, ...)
        self.clock = clock  # the slack's clock: pieces are timed on it
        # running estimate of each piece's duration (s): it starts only if this fits
        self.cost = {"update": 0.005, "snapshot": 0.005, "session": 0.005,
                     "checkpoint": 0.005}
        self._since_swap = 0
        self._last_ckpt = clock()
        self.generation = 0  # of the kept weights the learner trains from (the guard's)
        self._rollback: tuple[dict, int] | None = None  # set by the loop, applied here
        self._rollback_lock = threading.Lock()
        self._fault: str | None = None  # training broke: no updates until a rollback
        self.worker = None  # onboard.learn.worker.SnapshotWorker while the thread runs
        # clear while a snapshot worker boots (until its first reply, or its death): a run's
        # training time counts from when snapshots can be exported (``finetune.TrainingClock``)
        self.ready = threading.Event()
        self.ready.set()
        self._exporting: dict | None = None  # the snapshot the worker is exporting
        self._exported = None  # its finished export, waiting for room to load its session
        # jobs made in a slack piece, sent after it: a send blocks (the GIL released) until
        # the worker reads, which is no work of the loop's process to mark on the slack
        self._outbox: list = []
        self._init = None  # the worker's Init, until sent
        from onboard.learn.checkpoint import CheckpointWriter, arrived

        self.writer = CheckpointWriter(self.folder, rb=model.replay_buffer)
        # the arrival index of the next row: as the folder's series counts, when it goes on
        self._arrived = self.writer.saved or arrived(model.replay_buffer)
        model.set_logger(Logger(folder=None, output_formats=[]))  # train() without learn()
        model.policy.set_training_mode(False)

    # -- the loop's side (never blocks) --------------------------------------------------------

    def offer(self, obs: np.ndarray, action: float, reward: float, next_obs: np.ndarray,
              terminated: bool, truncated: bool) -> None:
        if not (np.isfinite(reward) and np.isfinite(action) and np.isfinite(obs).all()
                and np.isfinite(next_obs).all()):
            self.stats.nonfinite += 1  # a NaN in the buffer would poison every update
            return
        try:
            self.inbox.put_nowait((obs, action, reward, next_obs, terminated, truncated))
        except queue.Full:
            self.stats.dropped += 1

    def rollback(self, weights: dict, generation: int) -> None:
        """The guard rejected a snapshot: train from ``weights`` (the best kept router's) from
        the next update on; snapshots made before then are of an older generation."""
        with self._rollback_lock:
            self._rollback = (weights, generation)

    def start(self) -> None:
        """Start the thread (and first, here on the caller's thread, before the loop runs, the
        snapshot worker: serialising the model holds the interpreter ~50 ms)."""
        if self.cfg.worker and self.worker is None:
            self.start_worker()
        super().start()

    def halt(self) -> None:
        """Ask the thread to finish (take what is queued, commit its last checkpoint) without
        waiting for it: the caller goes on driving; ``stop`` then waits."""
        self._halt.set()

    def stop(self, timeout: float = 90.0) -> None:
        self._halt.set()
        self.join(timeout)

    # -- the thread ------------------------------------------------------------------------------

    def run(self) -> None:
        import torch

        torch.set_num_threads(self.cfg.torch_threads)
        lower_thread_priority(self.cfg.nice)
        self._last_ckpt = self.clock()
        try:
            while not self._halt.is_set():
                if not self.run_once():
                    time.sleep(0.002)
            self._drain()  # what the loop handed over before the stop is kept too
            self.final_checkpoint()
        except Exception as e:  # the loop must go on with the router it has
            self._say(f"{type(e).__name__}: {e}")
        finally:
            if self.worker is not None:
                self.worker.close()

    def start_worker(self, spawned=None) -> None:
        """Give the snapshot worker (``spawned``, started earlier, or one spawned now) the
        model as it is now (hyperparameters, spaces: the base of a checkpoint series) and the
        checkpoint folder's state."""
        from onboard.learn.worker import Init, SnapshotWorker

        self.worker = spawned or SnapshotWorker(nice=self.cfg.worker_nice)
        self.ready.clear()
        # sent with the first job (``_flush``), by the learner thread: a worker still booting
        # reads it only once booted, and the send waits for that
        self._init = Init(model_bytes(self.model), self.width, str(self.folder),
                          self.writer.fresh, self.writer.manifest)

    def run_once(self) -> bool:
        """One pass of the thread: take transitions, apply a rollback, collect the worker's
        replies, then at most one update, a snapshot and a checkpoint, each only in the loop's
        slack. True if it did anything."""
        did = self._drain() > 0
        self._apply_rollback()
        did |= self._collect()
        budget = self.stats.transitions * self.cfg.updates_per_step - self.stats.updates
        if self._fault is None and budget >= 1 and \
                self.model.replay_buffer.size() >= self.cfg.learning_starts:
            did |= self._in_slack("update", self._update)
        if self._since_swap >= self.cfg.swap_every and self._exporting is None:
            did |= self._in_slack("snapshot", self._swap)
        if self.clock() - self._last_ckpt >= self.cfg.checkpoint_s and self._ckpt_idle():
            did |= self._in_slack("checkpoint", self._send_checkpoint)
        self._flush()
        return did

    def _flush(self) -> None:
        """Send the jobs the pieces made (outside the slack marks: see ``_outbox``)."""
        from onboard.learn.worker import WorkerDied

        if self.worker is None or self.stats.worker_dead:
            return
        try:
            if self._init is not None:
                self.worker.send_init(self._init)
                self._init = None
            while self._outbox:
                self.worker.submit(self._outbox.pop(0))
        except WorkerDied as e:
            self._worker_died(e)

    def _in_slack(self, piece: str, work) -> bool:
        """Do ``work`` if the loop's slack has room for it (its cost estimate, +20 %) within
        ``slack_wait_s``; else put it off (False). Marked on the slack, so a tick it
        overlapped is put down to the learner."""
        if self.slack is None:
            work()
            return True
        if not self.slack.wait(1.2 * self.cost[piece], self.cfg.slack_wait_s):
            self.stats.slack_timeouts += 1
            # a slow outlier must not shut a piece out for good: its estimate comes down a
            # little at each put-off (from 100 ms to fit a 40 ms slack: ~4 s of 0.25 s waits)
            self.cost[piece] *= 0.95
            return False
        with self.slack.working(piece):
            t0 = self.clock()
            work()
            took = self.clock() - t0
        # up at once to a longer piece, down slowly: one fast piece does not make room for a
        # slow one
        self.cost[piece] = max(0.95 * self.cost[piece], took)
        return True

    def _say(self, error: str) -> None:
        self.stats.error = error

    def _apply_rollback(self) -> None:
        with self._rollback_lock:
            pending, self._rollback = self._rollback, None
        if pending is None:
            return
        load_weights(self.model, pending[0])
        self.generation, self._fault, self._since_swap = pending[1], None, 0
        self.stats.rollbacks += 1

    def _drain(self) -> int:
        n = 0
        rb = self.model.replay_buffer
        while True:
            try:
                obs, a, r, nxt, term, trunc = self.inbox.get_nowait()
            except queue.Empty:
                return n
            rb.add(obs[None], nxt[None], np.array([[a]], np.float32), np.array([r]),
                   np.array([term]), [{"TimeLimit.truncated": trunc}])
            self._arrived += 1
            self.stats.transitions += 1
            n += 1

    def _update(self) -> None:
        self.model.train(gradient_steps=1, batch_size=self.cfg.batch_size)
        self.model.policy.set_training_mode(False)  # never leave BatchRenorm in train mode
        self.stats.updates += 1
        self._since_swap += 1
        values = self.model.logger.name_to_value
        self.stats.losses = {k.split("/")[-1]: float(v) for k, v in values.items()
                             if k.startswith("train/")}
        fault = nonfinite_losses(self.stats.losses)
        if fault is not None:  # at once: no more updates from these weights
            self._fault = fault
            if self._exporting is None:
                self._swap(fault)

    def _swap(self, fault: str | None = None) -> None:
        """Snapshot the actor (its weights for a rollback, a replay batch to check it on) and
        have it exported: by the worker, or here when there is none."""
        import torch

        from onboard.learn.worker import ExportJob

        weights = model_weights(self.model)
        fault = fault or nonfinite_weights(weights)
        batch = self.model.replay_buffer.sample(256).observations.cpu().numpy()
        self._since_swap = 0
        if fault is not None:
            self._fault = fault  # no more updates from these weights until a rollback
        self.stats.swaps += 1
        snap = {"id": self.stats.swaps, "weights": weights, "fault": fault,
                "generation": self.generation}
        if self.worker is None:
            from onboard.learn.worker import check_export

            self._hand_over(snap, check_export(self.model, self.width, batch))
            return
        buf = io.BytesIO()
        torch.save(self.model.actor.state_dict(), buf)
        self._exporting = snap
        self._outbox.append(ExportJob(snap["id"], buf.getvalue(), batch))

    def _hand_over(self, snap: dict, exported) -> None:
        """A finished export: its session (what the car runs), with the first fault found."""
        from onboard.learn.swap_guard import RouterSnapshot

        self.stats.last_swap_parity = exported.worst
        fault = snap["fault"] or exported.fault
        if fault is not None:
            self._fault = fault
            self.stats.faults += 1
            self.stats.error = f"snapshot {snap['id']}: {fault}"
        session = SessionModel(exported.onnx)
        self.on_swap(RouterSnapshot(snap["id"], session, snap["weights"], snap["generation"]),
                     fault)

    def _collect(self, timeout: float = 0.0) -> bool:
        """The worker's replies: an export's session is loaded in the slack, a commit
        advances the series, a failure is said (and the job is retried when next due)."""
        from onboard.learn.worker import Committed, Exported, Failed, Ready, WorkerDied

        self._flush()
        did = False
        if self._halt.is_set():  # the run is over: a snapshot finished now drives nothing
            self._exported = self._exporting = None
        if self._exported is not None:  # an export waiting for room to load its session
            if not self._in_slack("session", self._load_exported):
                return False
            did = True
        if self.worker is None or self.stats.worker_dead:
            return did
        try:
            reply = self.worker.poll(timeout)
        except WorkerDied as e:
            self._worker_died(e)
            return did
        if isinstance(reply, Exported):
            if self._halt.is_set():
                return True
            self._exported = reply
            did |= self._in_slack("session", self._load_exported)
        elif isinstance(reply, Committed):
            self._committed(reply)
        elif isinstance(reply, Ready):
            self.ready.set()
        elif isinstance(reply, Failed):
            if reply.kind == "init":
                self.ready.set()  # no exports will come: nothing to wait for
            self.stats.worker_failures += 1
            self._say(f"snapshot worker: the {reply.kind} job failed: {reply.message}")
            if reply.kind == "export":
                self._exporting = None
            did = True
        return did

    def _worker_died(self, e: Exception) -> None:
        self.stats.worker_dead = True
        self.ready.set()  # exports end here: nothing to wait for
        self._exporting, self._outbox = None, []
        self._say(str(e))

    def _load_exported(self) -> None:
        exported, self._exported = self._exported, None
        snap, self._exporting = self._exporting, None
        if snap is not None and snap["id"] == exported.id:
            self._hand_over(snap, exported)

    def _committed(self, reply) -> None:
        """The worker's checkpoint is durable: the series goes on from its manifest."""
        self.writer.manifest, self.writer.fresh = reply.manifest, False
        self.stats.checkpoints += 1

    def _ckpt_idle(self) -> bool:
        return self.worker is None or (not self.stats.worker_dead
                                       and "checkpoint" not in self.worker.busy
                                       and not self._outbox)

    def checkpoint_job(self):
        """What a checkpoint writes: the weights' bytes, the rows since the last committed
        one, the counters (a ``worker.CheckpointJob``)."""
        import torch

        from onboard.learn.checkpoint import rows_since
        from onboard.learn.worker import CheckpointJob

        buf = io.BytesIO()
        torch.save(model_weights(self.model, copy=False), buf)  # this thread trains: no copy
        rb = self.model.replay_buffer
        rows = rows_since(rb, self.writer.saved, self._arrived)
        counters = {**(self.counters() if self.counters else {}),
                    "transitions": int(rb.size()), "received": self.stats.transitions,
                    "updates": self.stats.updates, "swaps": self.stats.swaps,
                    "time": time.time()}
        return CheckpointJob(buf.getvalue(), rows, self._arrived, counters, rb.buffer_size)

    def _send_checkpoint(self) -> None:
        self._last_ckpt = self.clock()
        if self.worker is None:
            self.checkpoint()
        else:
            self._outbox.append(self.checkpoint_job())

    def checkpoint(self) -> None:
        """Commit a checkpoint here and now (``onboard.learn.checkpoint``): the rows that
        arrived since the last one, the weights, then the manifest with the counters; a SIGKILL
        at any moment leaves the last committed checkpoint whole. The running thread hands
        this to its worker instead (``_send_checkpoint``)."""
        job = self.checkpoint_job()
        self.writer.commit(lambda: model_bytes(self.model), job.weights, job.rows, job.total,
                           job.counters, job.size)
        self._last_ckpt = self.clock()
        self.stats.checkpoints += 1

    def final_checkpoint(self, timeout: float | None = None) -> None:
        """After the loop: wait out the worker's jobs in flight, then commit the last
        checkpoint (by the worker, or here if it is gone) and wait for it (``timeout``, by
        default the config's ``final_checkpoint_s``)."""
        timeout = self.cfg.final_checkpoint_s if timeout is None else timeout
        if self.worker is None or self.stats.worker_dead:
            self.checkpoint()
            return
        from onboard.learn.worker import ExportJob

        # the run is over: an export not yet sent drives nothing
        self._outbox = [j for j in self._outbox if not isinstance(j, ExportJob)]
        self._exporting = None
        self._flush()
        if self.stats.worker_dead:
            self.checkpoint()
            return
        give_up = time.monotonic() + timeout
        while self.worker.busy and time.monotonic() < give_up and not self.stats.worker_dead:
            self._collect(0.05)
        if not self.stats.worker_dead and not self.worker.busy:
            self.worker.submit(self.checkpoint_job())
            while "checkpoint" in self.worker.busy and time.monotonic() < give_up \
                    and not self.stats.worker_dead:
                self._collect(0.05)
        if self.stats.worker_dead:
            self.checkpoint()  # the worker is gone: the run's last rows are kept anyway
        elif "checkpoint" in self.worker.busy:  # never two writers in one folder
            self._say(f"the last checkpoint did not finish within {timeout:g} s")

    def restore_stats(self, mark: dict) -> None:
        """Counters of a resumed run, from its ``checkpoint.json`` (``read_mark``): the update
        budget goes on from them instead of from zero."""
        st = self.stats
        st.transitions = int(mark.get("received", mark.get("transitions", 0)))
        st.updates, st.swaps = int(mark.get("updates", 0)), int(mark.get("swaps", 0))

    @staticmethod
    def read_mark(folder: str | Path) -> dict:
        """The counters of the checkpoint in ``folder`` (its manifest's, or a 929bccb-era
        ``checkpoint.json``); a ``CheckpointError`` if there is none or it is unreadable."""
        import json

        from onboard.learn.checkpoint import MANIFEST, read_manifest

        manifest = read_manifest(Path(folder))
        if manifest is not None:
            return dict(manifest["counters"])
        path = Path(folder) / MARK_FILE
        try:
            mark = json.loads(path.read_text())
        except FileNotFoundError:
            raise CheckpointError(f"{folder} holds no learner checkpoint ({MANIFEST} is "
                                  "missing: give the run's learner/ folder)") from None
        except (OSError, ValueError) as e:
            raise CheckpointError(f"{path} is unreadable: {e}") from None
        if not isinstance(mark, dict):
            raise CheckpointError(f"{path} is not a checkpoint mark (a JSON object)")
        return mark

    @staticmethod
    def resume(folder: str | Path, width: int) -> Any:
        """The model saved in ``folder`` with its replay buffer, all from one checkpoint; one
        ``CheckpointError`` naming the file that is missing or damaged."""
        from onboard.learn import checkpoint

        folder = Path(folder)
        manifest = checkpoint.read_manifest(folder)
        if manifest is not None:
            return load_checkpoint(checkpoint.read(folder, width, manifest), width)
        Learner.read_mark(folder)  # a checkpoint of the earlier layout (crossq.zip, replay.pkl)
        model = load_crossq(folder / MODEL_FILE, width)
        buffer = folder / BUFFER_FILE
        try:
            model.load_replay_buffer(str(buffer))
        except Exception as e:  # truncated pickle: EOFError, UnpicklingError, ...
            raise CheckpointError(f"{buffer}: the replay buffer is unreadable "
                                  f"({type(e).__name__}: {e}); the checkpoint is damaged")  \
                from None
        return model
