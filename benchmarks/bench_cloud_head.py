"""Cloud head compute per batch size: how much batching can save on this CPU (issue 5).

    python benchmarks/bench_cloud_head.py [--models DIR] [--threads 1] [--batches 1,8,32,64]

Runs the bundle's ``cloud_head.onnx`` in onnxruntime (CPU) on random embeddings and prints the
p50 time per run and per row for each batch size. If the per-row time barely falls with the batch,
the head is compute-bound at batch 1 and server-side batching can only amortise per-call overhead.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import onnxruntime as ort


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--models", default="models/default", help="model bundle folder")
    p.add_argument("--threads", type=int, default=1, help="onnxruntime intra-op threads")
    p.add_argument("--batches", default="1,8,32,64", help="comma-separated batch sizes")
    p.add_argument("--runs", type=int, default=100, help="timed runs per batch size")
    args = p.parse_args()
    so = ort.SessionOptions()
    so.intra_op_num_threads = args.threads
    so.inter_op_num_threads = 1
    sess = ort.InferenceSession(f"{args.models}/cloud_head.onnx", so,
                                providers=["CPUExecutionProvider"])
    rng = np.random.default_rng(0)
    rows = []
    for b in (int(x) for x in args.batches.split(",")):
        feeds = {i.name: rng.random((b, *i.shape[1:]), dtype=np.float32)
                 for i in sess.get_inputs()}
        for _ in range(10):
            sess.run(None, feeds)
        ts = []
        for _ in range(args.runs):
            t = time.perf_counter()
            sess.run(None, feeds)
            ts.append(time.perf_counter() - t)
        ms = float(np.median(ts)) * 1e3
        rows.append({"batch": b, "p50_ms": round(ms, 3), "per_row_ms": round(ms / b, 3)})
        print(f"batch {b:>3}: p50 {ms:8.3f} ms, per row {ms / b:6.3f} ms", flush=True)
    print(json.dumps({"threads": args.threads, "rows": rows}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
