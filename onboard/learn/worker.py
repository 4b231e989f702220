"""The learner's heavy, rare jobs in a process of their own: the actor's ONNX export with its
parity and finiteness checks (135-175 ms of interpreter time at 929bccb), and the checkpoint
writes (serialising, fsyncing). In the loop's process they held the GIL for whole periods; in
a spawned process they cannot delay a tick however long they take (a separate interpreter, and
niceness +10 so a shared core serves the loop first). The loop's process keeps what must be
there: the gradient steps (in the loop's slack), copying the weights, and loading the finished
ONNX into a session.

Protocol (one ``multiprocessing`` pipe, one job in flight of each kind):

- spawned before the car is armed; then ``Init(base, width, folder, fresh, manifest)``: the
  model as sb3 saves it (the worker's copy builds actors from it) and the checkpoint folder's
  writer state;
- ``ExportJob`` -> ``Exported(id, onnx, worst, fault)``;
- ``CheckpointJob`` -> ``Committed(total, manifest)``;
- a job that raises -> ``Failed(kind, id, message)``; the worker goes on with the next job.

A worker that dies (killed, out of memory) is seen by the learner as a closed pipe or a dead
process: one ``WorkerDied`` error naming its exit code.
"""

from __future__ import annotations

import contextlib
import io
import multiprocessing
import os
from dataclasses import dataclass

import numpy as np

from onboard.learn.checkpoint import Rows

WORKER_NICE = 10  # the worker's niceness: a core it shares serves the loop first


class WorkerDied(RuntimeError):
    """The snapshot worker process is gone: no more exports or checkpoints this run."""


@dataclass(frozen=True)
class Init:
    base: bytes
    width: int
    folder: str
    fresh: bool
    manifest: dict | None


@dataclass(frozen=True)
class ExportJob:
    id: int
    actor: bytes  # torch.save of the actor's state dict (BatchRenorm statistics included)
    batch: np.ndarray  # replay observations to check the export on


@dataclass(frozen=True)
class Exported:
    id: int
    onnx: bytes
    worst: float  # max |torch - onnxruntime| on the batch
    fault: str | None  # non-finite outputs, a parity miss


@dataclass(frozen=True)
class CheckpointJob:
    weights: bytes
    rows: Rows
    total: int
    counters: dict
    size: int


@dataclass(frozen=True)
class Committed:
    total: int
    manifest: dict


@dataclass(frozen=True)
class Ready:
    """The worker has its model copy (torch imported, the base loaded): exports can start."""


@dataclass(frozen=True)
class Failed:
    kind: str  # "export" | "checkpoint" | "init"
    id: int | None
    message: str


def check_export(model, width: int, batch: np.ndarray) -> Exported:
    """Export ``model``'s actor and check it: the parity against torch (asked as ``not worst
    <= tol``: ``nan > tol`` is False) and finite outputs on ``batch``."""
    from onboard.learn.actor import (
        PARITY_TOL,
        SessionModel,
        export_actor,
        nonfinite_outputs,
    )

    data, worst = export_actor(model, width, batch)
    fault = nonfinite_outputs(SessionModel(data), batch)
    if fault is None and not worst <= PARITY_TOL:
        fault = f"exported actor differs from the torch one by {worst:.2e}"
    return Exported(-1, data, worst, fault)


class _Jobs:
    """The worker's state: its model copy and the checkpoint writer."""

    def __init__(self, init: Init) -> None:
        import torch
        from sb3_contrib import CrossQ

        from onboard.learn.actor import _SpacesEnv
        from onboard.learn.checkpoint import CheckpointWriter

        torch.set_num_threads(1)
        self.width, self.base = init.width, init.base
        self.model = CrossQ.load(io.BytesIO(init.base), env=_SpacesEnv(init.width),
                                 device="cpu")
        self.writer = CheckpointWriter(init.folder)
        self.writer.manifest, self.writer.fresh = init.manifest, init.fresh

    def export(self, job: ExportJob) -> Exported:
        import torch

        self.model.actor.load_state_dict(torch.load(io.BytesIO(job.actor), weights_only=True))
        got = check_export(self.model, self.width, job.batch)
        return Exported(job.id, got.onnx, got.worst, got.fault)

    def checkpoint(self, job: CheckpointJob) -> Committed:
        self.writer.commit(lambda: self.base, job.weights, job.rows, job.total, job.counters,
                           job.size)
        return Committed(job.total, self.writer.manifest)


def die_with_parent(parent: int) -> None:
    """Linux: the kernel kills this process when the loop's process dies (a SIGKILLed run must
    not leave a writer in its checkpoint folder that a ``--resume`` would race); elsewhere the
    closed pipe ends it after its job."""
    import ctypes
    import signal
    import sys

    if sys.platform.startswith("linux"):
        pr_set_pdeathsig = 1
        ctypes.CDLL(None, use_errno=True).prctl(pr_set_pdeathsig, signal.SIGKILL)
    if parent and os.getppid() != parent:  # it died before the line above
        os._exit(1)


def serve(conn, parent: int, nice: int) -> None:
    """The worker's main: take its ``Init``, then answer jobs until the pipe closes or
    ``None`` comes."""
    die_with_parent(parent)
    if nice > 0 and hasattr(os, "nice"):
        os.nice(nice)
    try:
        init = conn.recv()
    except (EOFError, OSError):
        return
    if init is None:
        return
    try:
        jobs = _Jobs(init)
    except Exception as e:
        conn.send(Failed("init", None, f"{type(e).__name__}: {e}"))
        return
    conn.send(Ready())
    while True:
        try:
            job = conn.recv()
        except (EOFError, OSError):
            return
        if job is None:
            return
        kind = "export" if isinstance(job, ExportJob) else "checkpoint"
        try:
            reply = jobs.export(job) if kind == "export" else jobs.checkpoint(job)
        except Exception as e:  # one job failed: say so, take the next
            reply = Failed(kind, getattr(job, "id", None), f"{type(e).__name__}: {e}")
        conn.send(reply)


class SnapshotWorker:
    """The learner's handle on the worker process (spawned: a fresh interpreter that shares
    no lock or thread state with the loop's process). Starting one blocks the caller until
    the new interpreter has booted (a second or more on a loaded machine), so a run spawns it
    before the car is armed and hands it its ``Init`` later (``send_init``: the worker is then
    waiting for it, and a send returns at once)."""

    def __init__(self, init: Init | None = None, nice: int = WORKER_NICE) -> None:
        ctx = multiprocessing.get_context("spawn")
        self.conn, child = ctx.Pipe()
        self.proc = ctx.Process(target=serve, args=(child, os.getpid(), nice),
                                name="crossq-snapshots", daemon=True)
        self.proc.start()
        child.close()
        self.busy: set[str] = set()  # kinds of job in flight
        if init is not None:
            self.send_init(init)

    def send_init(self, init: Init) -> None:
        try:
            self.conn.send(init)
        except (OSError, ValueError) as e:
            raise self._died(e) from None

    def submit(self, job: ExportJob | CheckpointJob) -> None:
        kind = "export" if isinstance(job, ExportJob) else "checkpoint"
        try:
            self.conn.send(job)
        except (OSError, ValueError) as e:
            raise self._died(e) from None
        self.busy.add(kind)

    def poll(self, timeout: float = 0.0) -> Exported | Committed | Failed | Ready | None:
        """A reply if one is there (waiting at most ``timeout`` s), else None; ``WorkerDied``
        when the process is gone."""
        try:
            if not self.conn.poll(timeout):
                if not self.proc.is_alive():
                    raise self._died(None)
                return None
            reply = self.conn.recv()
        except (EOFError, OSError) as e:
            raise self._died(e) from None
        if isinstance(reply, Failed):
            self.busy.discard(reply.kind)
        elif not isinstance(reply, Ready):
            self.busy.discard("export" if isinstance(reply, Exported) else "checkpoint")
        return reply

    def _died(self, e: Exception | None) -> WorkerDied:
        self.proc.join(1.0)
        code = self.proc.exitcode
        why = f"exit code {code}" if code is not None else f"{type(e).__name__}: {e}"
        return WorkerDied(f"the snapshot worker (export, parity, checkpoints) died ({why}): "
                          "no more router swaps or checkpoints this run")

    def close(self, timeout: float = 10.0) -> None:
        with contextlib.suppress(OSError, ValueError):
            self.conn.send(None)
        self.proc.join(timeout)
        if self.proc.is_alive():
            self.proc.terminate()
            self.proc.join(2.0)
        self.conn.close()
