"""What one learner checkpoint costs the learner thread, at the car's sizes: the 929bccb layout
(the whole model zip and the whole replay buffer pickled every time) against the checkpoint
series of ``onboard.learn.checkpoint`` (the rows since the last checkpoint, the weights, a manifest).

    .venv/bin/python benchmarks/bench_checkpoint.py [--rows 50000] [--width 52]
        [--new-rows 600] [--repeats 5]

A full buffer of ``--rows`` rows, ``--new-rows`` arriving between checkpoints (30 s at 20 Hz).
Prints one JSON line: milliseconds per checkpoint (median, max) of each layout, the part of a
new checkpoint left in the loop's process (one piece in its slack; the writes are the snapshot
worker's, ``onboard.learn.worker``), and the bytes written per checkpoint.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def fill(learner, n: int, width: int, rng) -> None:
    for _ in range(n):
        x = rng.normal(size=width).astype(np.float32)
        learner.offer(x, 0.1, 0.0, x, False, False)
        if learner.inbox.qsize() > 4000:
            learner._drain()
    learner._drain()


def written_bytes(folder: Path) -> int:
    """What the last checkpoint wrote: its segment, its weights, its manifest."""
    from onboard.learn.checkpoint import MANIFEST, read_manifest

    m = read_manifest(folder)
    names = [MANIFEST, m["weights"], m["segments"][-1]["file"]]
    return sum((folder / n).stat().st_size for n in names)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rows", type=int, default=50_000)
    ap.add_argument("--width", type=int, default=52)
    ap.add_argument("--new-rows", type=int, default=600)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    import torch

    from onboard.learn.learner import Learner, LearnerConfig, make_crossq

    torch.set_num_threads(1)
    rng = np.random.default_rng(0)
    out = Path(tempfile.mkdtemp(prefix="bench-checkpoint-"))
    cfg = LearnerConfig(buffer_size=args.rows)
    learner = Learner(make_crossq(args.width, 0, cfg), args.width, out / "new",
                      lambda s, f: None, cfg, queue_size=5000)
    print(f"filling {args.rows} rows ...", file=sys.stderr, flush=True)
    fill(learner, args.rows, args.width, rng)
    learner.checkpoint()  # the series' first: the whole buffer once
    new_ms, written, split = [], [], []
    for i in range(args.repeats):
        fill(learner, args.new_rows, args.width, rng)
        t0 = time.perf_counter()
        job = learner.checkpoint_job()  # the loop's process: one piece in the slack
        t1 = time.perf_counter()
        learner.writer.commit(lambda: b"", job.weights, job.rows, job.total, job.counters,
                              job.size)  # the snapshot worker's part
        t2 = time.perf_counter()
        split.append([round((t1 - t0) * 1e3, 1), round((t2 - t1) * 1e3, 1)])
        new_ms.append((t2 - t0) * 1e3)
        written.append(written_bytes(out / "new"))
        print(f"new checkpoint {i + 1}/{args.repeats}: {new_ms[-1]:.1f} ms", file=sys.stderr,
              flush=True)
    old_ms = []
    model = learner.model
    for i in range(args.repeats):
        t0 = time.perf_counter()
        model.save(str(out / "crossq.zip"))
        model.save_replay_buffer(str(out / "replay.pkl"))
        old_ms.append((time.perf_counter() - t0) * 1e3)
        print(f"929bccb checkpoint {i + 1}/{args.repeats}: {old_ms[-1]:.1f} ms",
              file=sys.stderr, flush=True)
    old_bytes = (out / "crossq.zip").stat().st_size + (out / "replay.pkl").stat().st_size
    print(json.dumps({
        "rows": args.rows, "width": args.width, "new_rows": args.new_rows,
        "old_ms": {"median": round(float(np.median(old_ms)), 1), "max": round(max(old_ms), 1)},
        "old_bytes": old_bytes,
        "new_ms": {"median": round(float(np.median(new_ms)), 1), "max": round(max(new_ms), 1)},
        # the loop's process's part of a checkpoint (serialise the weights, take the rows): the
        # one piece in its slack; the writes are the snapshot worker's
        "new_longest_piece_ms": max(p[0] for p in split),
        # per checkpoint: [the loop's process's piece, the worker's writes and fsyncs]
        "new_pieces_ms": split,
        "new_bytes": int(np.median(written))}))


if __name__ == "__main__":
    main()
