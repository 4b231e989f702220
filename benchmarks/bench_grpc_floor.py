"""What gRPC in Python costs on this machine, before any model runs (issue 5's one-car target).

    python benchmarks/bench_grpc_floor.py [--requests N] [--json]

A v2 servicer that answers a constant action (no batcher, no model) in its own process, and one
plain stub calling ``ModelInfer`` with a 1x24x24 FP16 embedding, at 20 Hz and back-to-back,
under each transport setting worth trying:
- default: what the server and the onboard client use;
- latency: the ``grpc.optimization_target=latency`` channel argument on both sides;
- poll: ``GRPC_POLL_STRATEGY=poll`` instead of epoll;
- one-core: server and client pinned to CPU 0 (no cross-core wake-ups at all).
If the 20 Hz p50 of every row is above 1.5 ms, no Python gRPC server meets that target here.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

VARIANTS = {  # name -> (channel/server options, environment, pin to CPU 0)
    "default": ((), {}, False),
    "latency": ((("grpc.optimization_target", "latency"),), {}, False),
    "poll": ((), {"GRPC_POLL_STRATEGY": "poll"}, False),
    "one-core": ((), {}, True),
}


def serve_floor(options=()) -> int:
    """Serve the constant-answer servicer on a free port; print its address as JSON."""
    import grpc

    from onboard.cloud.oip import open_inference_grpc_pb2 as pb
    from onboard.cloud.oip import open_inference_grpc_pb2_grpc as pb_grpc

    action = np.zeros((1, 2), "<f4").tobytes()

    class Floor(pb_grpc.GRPCInferenceServiceServicer):
        def ModelMetadata(self, request, context):
            t = pb.ModelMetadataResponse.TensorMetadata
            return pb.ModelMetadataResponse(name=request.name, inputs=[
                t(name="embedding", datatype="FP32", shape=[-1, 1, 24, 24]),
                t(name="goal", datatype="FP32", shape=[-1, 2])])

        def ModelInfer(self, request, context):
            r = pb.ModelInferResponse(model_name=request.model_name, id=request.id)
            r.outputs.add(name="action", datatype="FP32", shape=[1, 2])
            r.raw_output_contents.append(action)
            return r

    server = grpc.server(ThreadPoolExecutor(16), options=list(options))
    pb_grpc.add_GRPCInferenceServiceServicer_to_server(Floor(), server)
    port = server.add_insecure_port("127.0.0.1:0")
    server.start()
    print(json.dumps({"event": "serving", "address": f"127.0.0.1:{port}"}), flush=True)
    while True:
        time.sleep(3600)


def _command(variant: str, *args: str) -> list[str]:
    """This script in a fresh interpreter under ``variant``'s CPU pinning (a process's gRPC core
    reads GRPC_* once, so each side of each variant needs its own process)."""
    cmd = [sys.executable, __file__, *args]
    return ["taskset", "-c", "0", *cmd] if VARIANTS[variant][2] else cmd


def _env(variant: str) -> dict[str, str]:
    return dict(os.environ, **VARIANTS[variant][1])


class FloorServer:
    """The floor servicer in a subprocess (its own GIL); ``with FloorServer() as address``."""

    def __init__(self, variant: str = "default") -> None:
        self.variant = variant

    def __enter__(self) -> str:
        self.proc = subprocess.Popen(_command(self.variant, "--serve", self.variant),
                                     stdout=subprocess.PIPE, text=True, env=_env(self.variant))
        return json.loads(self.proc.stdout.readline())["address"]

    def __exit__(self, *exc) -> None:
        self.proc.terminate()
        self.proc.wait(10)


def round_trips(address: str, options, rate_hz: float, n: int, warmup: int = 50) -> np.ndarray:
    """``n`` timed ModelInfer calls (ms) on one channel, paced at ``rate_hz`` (0: back-to-back)."""
    import grpc

    from onboard.cloud.oip import open_inference_grpc_pb2 as pb
    from onboard.cloud.oip import open_inference_grpc_pb2_grpc as pb_grpc

    with grpc.insecure_channel(address, options=list(options)) as channel:
        stub = pb_grpc.GRPCInferenceServiceStub(channel)
        request = pb.ModelInferRequest(model_name="cloud_head")
        request.inputs.add(name="embedding", datatype="FP16", shape=[1, 1, 24, 24])
        request.raw_input_contents.append(np.zeros(576, np.float16).tobytes())
        out = []
        for i in range(n + warmup):
            t0 = time.perf_counter()
            stub.ModelInfer(request, timeout=1.0)
            dt = time.perf_counter() - t0
            if i >= warmup:
                out.append(dt * 1e3)
            if rate_hz:
                time.sleep(max(0.0, 1.0 / rate_hz - dt))
    return np.asarray(out)


def measure_client(variant: str, address: str, requests: int) -> dict:
    """One variant's client side (run in its own process by ``measure``)."""
    options = VARIANTS[variant][0]
    paced = round_trips(address, options, 20.0, requests)
    closed = round_trips(address, options, 0.0, requests * 5)

    def pct(a: np.ndarray, q: float) -> float:
        return round(float(np.percentile(a, q)), 3)

    return {"variant": variant, "p50_ms_20hz": pct(paced, 50), "p99_ms_20hz": pct(paced, 99),
            "p50_ms_back_to_back": pct(closed, 50), "p99_ms_back_to_back": pct(closed, 99),
            "loadavg_1min": round(os.getloadavg()[0], 2)}


def measure(variant: str, requests: int) -> dict:
    """Server and client of one variant, each in a fresh process with its settings."""
    with FloorServer(variant) as address:
        out = subprocess.run(
            _command(variant, "--client", variant, "--address", address,
                     "--requests", str(requests)),
            env=_env(variant), capture_output=True, text=True, check=True)
    return json.loads(out.stdout)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--requests", type=int, default=300, help="timed requests at 20 Hz per variant "
                   "(5x as many back-to-back)")
    p.add_argument("--variants", default=",".join(VARIANTS),
                   help=f"comma-separated subset of {', '.join(VARIANTS)}")
    p.add_argument("--json", action="store_true", help="print one JSON document at the end")
    p.add_argument("--serve", default=None, help=argparse.SUPPRESS)
    p.add_argument("--client", default=None, help=argparse.SUPPRESS)
    p.add_argument("--address", default=None, help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.serve:
        return serve_floor(VARIANTS[args.serve][0])
    if args.client:
        print(json.dumps(measure_client(args.client, args.address, args.requests)))
        return 0
    rows = []
    for variant in args.variants.split(","):
        if variant not in VARIANTS:
            p.error(f"unknown variant {variant!r}; choose from {', '.join(VARIANTS)}")
        r = measure(variant, args.requests)
        rows.append(r)
        print(f"{variant:<9} 20 Hz p50 {r['p50_ms_20hz']:>6} / p99 {r['p99_ms_20hz']:>6} ms   "
              f"back-to-back p50 {r['p50_ms_back_to_back']:>6} / p99 "
              f"{r['p99_ms_back_to_back']:>6} ms   (load {r['loadavg_1min']})", flush=True)
    if args.json:
        print(json.dumps(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
