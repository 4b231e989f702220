"""What one reply costs a Python gRPC server in CPU, before any model runs (issue 27's floor).

    python benchmarks/bench_grpc_cpu_floor.py [--clients 64] [--seconds 6] [--rounds 2] [--json]

A v2 servicer that answers a constant action (no batcher, no model), as a synchronous
``grpc.server`` (a thread pool) and as a ``grpc.aio`` server (one event loop), each in its own
process, driven by ``offboard bench``'s closed-loop clients (the car's CloudClient); the server
process's CPU time (/proc) over the measured window, per reply. ``offboard serve`` cannot spend
less per reply than this plus its model; compare with Triton's whole CPU per reply from
``benchmarks/bench_vs_triton.sh``.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import statistics
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

KINDS = ("sync", "aio")


def _servicer(base, asynchronous: bool):
    from onboard.cloud.oip import open_inference_grpc_pb2 as pb

    action = np.zeros((1, 2), "<f4").tobytes()
    spec = pb.ModelMetadataResponse.TensorMetadata

    def metadata(request):
        return pb.ModelMetadataResponse(name=request.name, inputs=[
            spec(name="embedding", datatype="FP32", shape=[-1, 1, 24, 24]),
            spec(name="goal", datatype="FP32", shape=[-1, 2])])

    def infer(request):
        response = pb.ModelInferResponse(model_name=request.model_name, id=request.id)
        response.outputs.add(name="action", datatype="FP32", shape=[1, 2])
        response.raw_output_contents.append(action)
        return response

    if asynchronous:
        class Floor(base):
            async def ModelMetadata(self, request, context):
                return metadata(request)

            async def ModelInfer(self, request, context):
                return infer(request)
    else:
        class Floor(base):
            def ModelMetadata(self, request, context):
                return metadata(request)

            def ModelInfer(self, request, context):
                return infer(request)
    return Floor()


def serve(kind: str) -> None:
    """Serve the constant servicer on a free port; print its address as one JSON line."""
    import grpc

    from onboard.cloud.oip import open_inference_grpc_pb2_grpc as pb_grpc

    base = pb_grpc.GRPCInferenceServiceServicer
    if kind == "sync":
        server = grpc.server(ThreadPoolExecutor(80))
        pb_grpc.add_GRPCInferenceServiceServicer_to_server(_servicer(base, False), server)
        port = server.add_insecure_port("127.0.0.1:0")
        server.start()
        print(json.dumps({"address": f"127.0.0.1:{port}"}), flush=True)
        server.wait_for_termination()
        return

    async def main() -> None:
        server = grpc.aio.server()
        pb_grpc.add_GRPCInferenceServiceServicer_to_server(_servicer(base, True), server)
        port = server.add_insecure_port("127.0.0.1:0")
        await server.start()
        print(json.dumps({"address": f"127.0.0.1:{port}"}), flush=True)
        await server.wait_for_termination()

    asyncio.run(main())


def measure(kind: str, clients: int, seconds: float) -> dict:
    from offboard.serving.bench import BenchConfig, _run

    proc = subprocess.Popen([sys.executable, __file__, "--serve", kind], stdout=subprocess.PIPE,
                            text=True)
    try:
        address = json.loads(proc.stdout.readline())["address"]
        cfg = BenchConfig(cars=clients, rate_hz=0, seconds=seconds, warmup_s=1, address=address)
        result = _run(cfg, address, None, server_pid=proc.pid)
    finally:
        proc.terminate()
        proc.wait(10)
    return {"kind": kind, "throughput_rps": result["throughput_rps"],
            "p50_ms": result["p50_ms"], "cpu_ms_per_reply": result["server_cpu_ms_per_reply"],
            "load": float(Path("/proc/loadavg").read_text().split()[0])}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--clients", type=int, default=64)
    p.add_argument("--seconds", type=float, default=6.0)
    p.add_argument("--rounds", type=int, default=2, help="sync and aio alternate, per round")
    p.add_argument("--json", action="store_true")
    p.add_argument("--serve", choices=KINDS, help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.serve:
        serve(args.serve)
        return 0
    rows = []
    for r in range(args.rounds):
        for kind in KINDS if r % 2 == 0 else KINDS[::-1]:
            row = measure(kind, args.clients, args.seconds)
            rows.append(row)
            if not args.json:
                print(f"round {r} {kind:<4} {row['throughput_rps']:8.1f} req/s  p50 "
                      f"{row['p50_ms']:7.2f} ms  CPU {row['cpu_ms_per_reply']} ms/reply  "
                      f"load {row['load']:.1f}", flush=True)
    summary = {kind: statistics.median(r["cpu_ms_per_reply"] for r in rows
                                       if r["kind"] == kind and r["cpu_ms_per_reply"])
               for kind in KINDS}
    if args.json:
        print(json.dumps({"runs": rows, "median_cpu_ms_per_reply": summary}))
    else:
        print("median CPU per reply: " + ", ".join(f"{k} {v:.3f} ms" for k, v in summary.items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
