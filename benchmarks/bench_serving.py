"""Cloud serving figures for BENCHMARKS.md: loopback round trips and the value of batching.

    python benchmarks/bench_serving.py [--seconds S] [--models DIR] [--synthetic-head small|regnet]

Runs `python -m offboard bench` scenarios (each starts its own server subprocess, FP16 1x24x24
embeddings, no emulated latency) and prints one line per figure plus a JSON summary:
- one car at 20 Hz                  target: p50 <= 1.5 ms, p99 <= 3 ms
- 16 cars at 20 Hz                  target: p99 <= 15 ms, 0 errors
- 64 closed-loop clients, max batch 1 vs max batch 64: target: batching >= 3x throughput
plus two figures for context: one car back-to-back (the server's own round trip, no idle time in
between) and, with --floor, one car at 20 Hz against a minimal v2 servicer that computes nothing
(what gRPC in Python costs on this machine, the floor under any Python server; its transport
settings are compared by benchmarks/bench_grpc_floor.py).
The machine is shared: rerun a figure that looks off (each line shows the 1-minute load average).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.bench_grpc_floor import FloorServer  # noqa: E402
from offboard.serving.bench import BenchConfig, run_bench  # noqa: E402


def scenario(name: str, cars: int, rate: float, seconds: float, args, server_args=(),
             address: str | None = None) -> dict:
    cfg = BenchConfig(cars=cars, rate_hz=rate, seconds=seconds, models_dir=args.models,
                      synthetic_head=args.synthetic_head, warmup_s=2.0, address=address,
                      server_args=["--threads", str(args.threads), *server_args])
    load_before = os.getloadavg()[0]
    result = run_bench(cfg)
    info = result.pop("info")
    load = round(max(load_before, os.getloadavg()[0]), 2)
    print(f"{name:<38} p50 {result['p50_ms']:>7} ms  p99 {result['p99_ms']:>7} ms  "
          f"{result['throughput_rps']:>8} req/s  errors {result['errors']}  "
          f"rejected {result['rejected']}  mean batch {result['mean_batch']}  (load {load})",
          flush=True)
    return {"name": name, **result, "replies": info["replies"], "loadavg_1min": load}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=20.0, help="measured seconds per scenario")
    p.add_argument("--models", default=None, help="bundle (default models/default or synthetic)")
    p.add_argument("--synthetic-head", default="small", choices=["small", "regnet"])
    p.add_argument("--threads", type=int, default=1, help="server ONNX Runtime threads")
    p.add_argument("--only", choices=["one", "sixteen", "batching"], default=None)
    p.add_argument("--floor", action="store_true",
                   help="also measure a minimal servicer that computes nothing")
    args = p.parse_args()
    s = args.seconds
    rows = []
    if args.only in (None, "one"):
        rows.append(scenario("1 car @ 20 Hz", 1, 20, max(s, 30), args))
        rows.append(scenario("1 car back-to-back", 1, 0, s, args))
        if args.floor:
            with FloorServer() as address:
                rows.append(scenario("1 car @ 20 Hz, do-nothing servicer", 1, 20, max(s, 30),
                                     args, address=address))
    if args.only in (None, "sixteen"):
        rows.append(scenario("16 cars @ 20 Hz", 16, 20, s, args))
    if args.only in (None, "batching"):
        b1 = scenario("64 clients closed loop, max-batch 1", 64, 0, s, args,
                      ["--max-batch", "1", "--max-queue", "256"])
        b64 = scenario("64 clients closed loop, max-batch 64", 64, 0, s, args,
                       ["--max-batch", "64", "--max-queue", "256"])
        rows += [b1, b64]
        ratio = b64["throughput_rps"] / b1["throughput_rps"] if b1["throughput_rps"] else None
        print(f"batching speed-up: {ratio:.2f}x" if ratio else "batching speed-up: n/a")
    print(json.dumps(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
