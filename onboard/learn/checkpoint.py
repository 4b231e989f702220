"""Learner checkpoints that a SIGKILL at any moment cannot tear, and that never rewrite the
replay buffer (the pickle of the whole 50k-row buffer took 150-320 ms every 30 s).

A folder holds::

    base-<n>.zip      the CrossQ model (hyperparameters, spaces) as the series began: written
                      by the first checkpoint of a series, named by every later manifest
    weights-<n>.pt    checkpoint n's weights (``learner.model_weights``: policy with BatchRenorm
                      statistics, optimizers, entropy coefficient)
    replay-<n>.npy    the rows that arrived since checkpoint n - 1, in arrival order
    manifest.json     written last: which weights, which segments (first row, rows, crc32), the
                      counters (updates, steps, episode, ...)

Every file is written under a temporary name, fsynced and renamed; the manifest goes last, then
the folder is fsynced, and only then are files the new manifest no longer names removed. So the
manifest on disk always names files that are whole, and the model, the buffer and the counters
a resume loads come from one checkpoint. Files written by a checkpoint that died before its
manifest are ignored (and removed by the next writer).

Rows are kept by arrival index k (the k-th transition the buffer ever took); in the buffer, row k
sits at k % size, as sb3's circular ``ReplayBuffer`` puts it. A resume keeps the last ``size``. A learner whose buffer was not loaded from this folder's last
checkpoint starts a new series (its first checkpoint writes its whole buffer and a new base).
"""

from __future__ import annotations

import io
import json
import os
import zlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

MANIFEST = "manifest.json"
FORMAT = "unilcd-learner-checkpoint/1"


class CheckpointError(ValueError):
    """A CrossQ model or learner checkpoint that cannot be used (named, with why)."""


class Files:
    """The filesystem operations of a checkpoint (a test swaps in one that crashes at each)."""

    def write(self, path: Path, data: bytes) -> None:
        """``data`` at ``path``, whole or not at all: a temporary file, fsynced, renamed."""
        tmp = path.with_name(path.name + ".tmp")
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)

    def sync_dir(self, folder: Path) -> None:
        """Make the renames in ``folder`` durable."""
        fd = os.open(folder, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)

    def remove(self, path: Path) -> None:
        path.unlink(missing_ok=True)


@dataclass(frozen=True)
class Rows:
    """Transitions in arrival order from index ``first``: observations, next observations,
    actions (n, 1), rewards, dones, timeouts."""

    first: int
    obs: np.ndarray
    next_obs: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    dones: np.ndarray
    timeouts: np.ndarray

    def __len__(self) -> int:
        return len(self.obs)

    def pack(self) -> np.ndarray:
        return np.concatenate([self.obs, self.next_obs, self.actions.reshape(-1, 1),
                               self.rewards.reshape(-1, 1), self.dones.reshape(-1, 1),
                               self.timeouts.reshape(-1, 1)], axis=1).astype(np.float32)

    @classmethod
    def unpack(cls, first: int, a: np.ndarray, width: int) -> Rows:
        w = width
        return cls(first, a[:, :w], a[:, w:2 * w], a[:, 2 * w:2 * w + 1], a[:, 2 * w + 1],
                   a[:, 2 * w + 2], a[:, 2 * w + 3])


def arrived(rb) -> int:
    """How many rows a buffer has taken, as far as its position tells (a full one: at least
    one lap): the arrival index of its next row, modulo its size."""
    return int(rb.pos + (rb.buffer_size if rb.full else 0))


def rows_since(rb, first: int, total: int) -> Rows:
    """Rows ``first`` .. ``total`` - 1 of buffer ``rb`` (those still in it: the last size)."""
    first = max(first, total - rb.buffer_size)
    idx = np.arange(first, total) % rb.buffer_size
    return Rows(first, rb.observations[idx, 0], rb.next_observations[idx, 0],
                rb.actions[idx, 0], rb.rewards[idx, 0], rb.dones[idx, 0],
                rb.timeouts[idx, 0])


def put_rows(rb, rows: list[Rows], total: int) -> None:
    """Refill ``rb`` so that row k sits at k % size and the next goes at ``total`` % size."""
    size = rb.buffer_size
    for r in rows:
        keep = np.arange(len(r)) + r.first >= total - size
        idx = (np.arange(len(r)) + r.first)[keep] % size
        rb.observations[idx, 0] = r.obs[keep]
        rb.next_observations[idx, 0] = r.next_obs[keep]
        rb.actions[idx, 0] = r.actions[keep]
        rb.rewards[idx, 0] = r.rewards[keep]
        rb.dones[idx, 0] = r.dones[keep]
        rb.timeouts[idx, 0] = r.timeouts[keep]
    rb.pos, rb.full = total % size, total >= size


def read_manifest(folder: Path) -> dict | None:
    """The manifest in ``folder``, or None when there is none; a ``CheckpointError`` when it
    is unreadable."""
    path = folder / MANIFEST
    try:
        doc = json.loads(path.read_text())
    except FileNotFoundError:
        return None
    except (OSError, ValueError) as e:
        raise CheckpointError(f"{path} is unreadable: {e}") from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise CheckpointError(f"{path} is not a learner checkpoint manifest ({FORMAT})")
    return doc


class CheckpointWriter:
    """Commits checkpoints into one folder (see the module docstring)."""

    def __init__(self, folder: str | Path, files: Files | None = None, rb=None) -> None:
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.files = files or Files()
        self.manifest = read_manifest(self.folder)
        named = self._named(self.manifest)
        for p in self.folder.iterdir():  # what a checkpoint that died before its manifest left
            if p.name not in named and (p.suffix in (".pt", ".npy", ".tmp")
                                        or p.name.startswith("base-")):
                self.files.remove(p)
        # go on with this folder's series only with the buffer its last checkpoint holds
        self.fresh = self.manifest is None or getattr(rb, "checkpoint_origin", None) != (
            str(self.folder.resolve()), int(self.manifest["total"]))

    @property
    def saved(self) -> int:
        """Rows on disk in this series: the arrival index the next segment starts at."""
        return 0 if self.fresh else int(self.manifest["total"])

    def commit(self, base: Callable[[], bytes], weights: bytes, rows: Rows, total: int,
               counters: dict, size: int, pause: Callable[[], None] = lambda: None) -> None:
        """Write checkpoint n + 1: (a new series: its base,) its segment, its weights, then its
        manifest. ``base`` makes the base model's bytes; ``rows`` are the rows up to arrival
        index ``total`` not yet saved; ``pause`` is called between the pieces (the learner waits
        for the loop's slack there)."""
        m = self.manifest
        n = (m["n"] if m else 0) + 1
        f = self.folder
        if self.fresh:
            base_name, segments = f"base-{n:06d}.zip", []
            self.files.write(f / base_name, base())
            pause()
        else:
            base_name, segments = m["base"], list(m["segments"])
        if len(rows):
            buf = io.BytesIO()
            np.save(buf, rows.pack())
            data = buf.getvalue()
            name = f"replay-{n:06d}.npy"
            self.files.write(f / name, data)
            segments.append({"file": name, "first": rows.first, "rows": len(rows),
                             "crc32": zlib.crc32(data)})
            pause()
        segments = [s for s in segments if s["first"] + s["rows"] > total - size]
        wname = f"weights-{n:06d}.pt"
        self.files.write(f / wname, weights)
        pause()
        new = {"format": FORMAT, "n": n, "base": base_name, "weights": wname,
               "weights_crc32": zlib.crc32(weights), "segments": segments, "total": total,
               "counters": counters}
        self.files.write(f / MANIFEST, json.dumps(new, indent=1).encode())
        self.files.sync_dir(f)
        old, self.manifest, self.fresh = self._named(self.manifest), new, False
        for name in old - self._named(new):  # the new manifest is durable: drop the old files
            self.files.remove(f / name)

    @staticmethod
    def _named(m: dict | None) -> set[str]:
        if not m:
            return {MANIFEST}
        return {MANIFEST, m["base"], m["weights"], *(s["file"] for s in m["segments"])}


def _read_checked(path: Path, crc: int) -> bytes:
    try:
        data = path.read_bytes()
    except OSError as e:
        raise CheckpointError(f"{path}: named by the checkpoint's manifest but unreadable "
                              f"({e}); the checkpoint is damaged") from None
    if zlib.crc32(data) != crc:
        raise CheckpointError(f"{path}: its checksum differs from the manifest's (truncated "
                              "or overwritten); the checkpoint is damaged")
    return data


@dataclass(frozen=True)
class Checkpoint:
    """What one manifest names, read and checked: the base model file, the weights' bytes,
    the replay rows, and the arrival index of the next row."""

    base: Path
    weights: bytes
    rows: list[Rows]
    total: int
    origin: tuple[str, int]  # (folder, total): lets a writer go on with this series


def read(folder: str | Path, width: int, manifest: dict | None = None) -> Checkpoint:
    """The files of the checkpoint ``manifest`` (default: the folder's), each checked against
    its crc32; one ``CheckpointError`` naming a missing or damaged file."""
    folder = Path(folder)
    m = manifest or read_manifest(folder)
    if m is None:
        raise CheckpointError(f"{folder} holds no learner checkpoint ({MANIFEST} is missing: "
                              "give the run's learner/ folder)")
    weights = _read_checked(folder / m["weights"], m["weights_crc32"])
    rows = []
    for s in m["segments"]:
        a = np.load(io.BytesIO(_read_checked(folder / s["file"], s["crc32"])))
        if a.shape != (s["rows"], 2 * width + 4):
            raise CheckpointError(f"{folder / s['file']}: {a.shape} rows, the manifest says "
                                  f"{s['rows']} of {2 * width + 4} values")
        rows.append(Rows.unpack(s["first"], a, width))
    total = int(m["total"])
    return Checkpoint(folder / m["base"], weights, rows, total,
                      (str(folder.resolve()), total))
