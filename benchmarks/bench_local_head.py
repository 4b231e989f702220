"""Local head latency: onnxruntime, CPU, 1 thread, batch 1, 96x96 (issue 4: p50 <= 1 ms).

    python benchmarks/bench_local_head.py [--models models/default] [--iters 2000] [--json]

Times OnnxModel.run on preprocessed frames (preprocessing is timed separately), after a warm-up.
Without a bundle folder it exports freshly initialised models to a temporary folder first (the
latency does not depend on the weights).
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from onboard.bundle import load_bundle, preprocess  # noqa: E402
from onboard.inference import OnnxModel  # noqa: E402


def _untrained_bundle(folder: Path) -> Path:
    import torch

    from offboard.checkpoints import save_checkpoint
    from offboard.export import export_bundle
    from offboard.models import CloudPolicy, CloudRawPolicy, LocalPolicy, ModelConfig
    from onboard.bundle import Preprocessing

    torch.manual_seed(0)
    cfg, pre = ModelConfig(), Preprocessing()
    cloud = CloudPolicy(cfg).eval()
    ck = folder / "checkpoints"
    save_checkpoint(ck / "cloud.pt", "cloud", cloud, cfg, pre)
    save_checkpoint(ck / "local.pt", "local", LocalPolicy(cfg, cloud.extractor), cfg, pre)
    save_checkpoint(ck / "cloud_raw.pt", "cloud_raw", CloudRawPolicy(cfg), cfg, pre)
    export_bundle(ck, folder, name="untrained")
    return folder


def bench(models: Path, iters: int, warmup: int = 200) -> dict:
    bundle = load_bundle(models)
    spec = bundle.model("local_head")
    model = OnnxModel.load(spec, ("cpu",), threads=1)
    h, w = bundle.preprocessing.image_size
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, (16, h, w, 3), dtype=np.uint8)
    goal = np.array([[2.0, 0.3]], np.float32)
    pre_s, run_s = [], []
    for i in range(warmup + iters):
        f = frames[i % len(frames)]
        t0 = time.perf_counter()
        x = preprocess(f, bundle.preprocessing)
        t1 = time.perf_counter()
        model.run({"image": x, "goal": goal})
        t2 = time.perf_counter()
        if i >= warmup:
            pre_s.append(t1 - t0)
            run_s.append(t2 - t1)
    ms = np.array(run_s) * 1e3
    return {"bundle": str(models), "image": [h, w], "threads": 1, "iters": iters,
            "p50_ms": round(float(np.percentile(ms, 50)), 4),
            "p90_ms": round(float(np.percentile(ms, 90)), 4),
            "p99_ms": round(float(np.percentile(ms, 99)), 4),
            "mean_ms": round(float(ms.mean()), 4),
            "preprocess_p50_ms": round(float(np.percentile(np.array(pre_s) * 1e3, 50)), 4),
            "cpu": platform.processor() or platform.machine()}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--models", default=None, help="bundle folder (default: untrained export)")
    ap.add_argument("--iters", type=int, default=2000)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        models = Path(args.models) if args.models else _untrained_bundle(Path(tmp))
        r = bench(models, args.iters)
    if args.json:
        print(json.dumps(r))
    else:
        print(f"local head ({r['bundle']}, {r['image'][0]}x{r['image'][1]}, onnxruntime CPU "
              f"1 thread): p50 {r['p50_ms']} ms, p90 {r['p90_ms']} ms, p99 {r['p99_ms']} ms; "
              f"preprocess p50 {r['preprocess_p50_ms']} ms")
    return 0 if r["p50_ms"] <= 1.0 else 1


if __name__ == "__main__":
    sys.exit(main())
