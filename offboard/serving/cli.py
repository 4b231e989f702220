"""The serving commands: ``serve``, ``bench`` and ``metrics`` (registered by offboard/cli.py)."""

from __future__ import annotations

import argparse
import json
import logging
import signal
import sys
import threading

from offboard.errors import CommandError
from onboard.argtypes import non_negative_float, positive_int

DEFAULT_ADDRESS = "127.0.0.1:8001"


def register(subparsers: argparse._SubParsersAction) -> None:
    _register_serve(subparsers)
    _register_bench(subparsers)
    _register_metrics(subparsers)


def _port(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a port number") from None
    if not 0 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"port {value} is not in 0..65535")
    return value


def _token(path: str | None) -> str | None:
    from onboard.cloud.tokens import read_tokens

    return read_tokens(path)[0] if path else None


def _add_client_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--token-file", metavar="F", help="file holding the bearer token")
    p.add_argument("--tls-ca", metavar="F",
                   help="use TLS, trusting this CA (or self-signed server) certificate")
    p.add_argument("--tls-server-name", metavar="NAME",
                   help="expected name in the server certificate, if not the address's host")


# -- serve ----------------------------------------------------------------------------------

def _register_serve(subparsers) -> None:
    p = subparsers.add_parser(
        "serve", help="serve the bundle's cloud models over the Open Inference Protocol (gRPC)",
        description="Serve cloud_head (and cloud_raw) of a model bundle over the Open Inference "
                    "Protocol v2 (KServe v2 / Triton gRPC). Prints one JSON line "
                    '{"event": "serving", "address": ...} on stdout once ready; logs go to '
                    "stderr. See docs/serving.md.")
    p.add_argument("--models", default=None, metavar="DIR",
                   help="model bundle folder (default: models/default)")
    p.add_argument("--host", default="127.0.0.1",
                   help="address to bind (default 127.0.0.1; 0.0.0.0 exposes the server)")
    p.add_argument("--port", type=_port, default=8001, help="port (default 8001; 0: any free)")
    p.add_argument("--token-file", metavar="F",
                   help="require 'authorization: Bearer <token>'; one accepted token per line")
    p.add_argument("--tls-cert", metavar="F", help="PEM certificate (enables TLS, with --tls-key)")
    p.add_argument("--tls-key", metavar="F", help="PEM private key")
    p.add_argument("--max-batch", type=positive_int, default=8,
                   help="rows per model run (default 8; 1 disables batching)")
    p.add_argument("--max-delay-ms", type=non_negative_float, default=0.0,
                   help="wait up to this long to fill a batch (default 0: run at once with what "
                        "queued while the previous batch ran)")
    p.add_argument("--max-queue", type=positive_int, default=128,
                   help="rows waiting per model before shedding with RESOURCE_EXHAUSTED "
                        "(default 128)")
    p.add_argument("--instances", type=positive_int, default=1,
                   help="batches that may run at once per model (default 1)")
    p.add_argument("--providers", default="cpu",
                   help="ONNX Runtime providers in order of preference: tensorrt,cuda,cpu "
                        "(default cpu; unavailable ones are skipped)")
    p.add_argument("--threads", type=positive_int, default=1,
                   help="ONNX Runtime intra-op threads per model (default 1)")
    p.add_argument("--workers", type=positive_int, default=None,
                   help="RPC threads = max concurrent RPCs (default: max-queue + max-batch x "
                        "instances + 8, at most 512)")
    p.add_argument("--max-message-bytes", type=positive_int, default=None,
                   help="largest request accepted (default: the largest valid request + 64 KiB)")
    p.add_argument("--log-every", type=non_negative_float, default=60.0, metavar="S",
                   help="log a counters line every S seconds (default 60; 0: never)")
    p.add_argument("--reject-log-every", type=non_negative_float, default=5.0, metavar="S",
                   help="log rejected requests at most once per cause every S seconds, with "
                        "counts (default 5)")
    p.add_argument("--log-level", default="info", choices=["debug", "info", "warning", "error"])
    p.set_defaults(func=_serve)


def _serve(args: argparse.Namespace) -> int:
    from pathlib import Path

    from offboard.serving.bench import default_models_dir
    from offboard.serving.server import InferenceServer, ServerConfig, ServingError
    from onboard.cloud.tokens import read_tokens

    logging.basicConfig(level=args.log_level.upper(), stream=sys.stderr,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    config = ServerConfig(
        host=args.host, port=args.port, max_batch=args.max_batch, max_delay_ms=args.max_delay_ms,
        max_queue=args.max_queue, instances=args.instances,
        providers=tuple(x.strip() for x in args.providers.split(",") if x.strip()),
        threads=args.threads, tokens=tuple(read_tokens(args.token_file)) if args.token_file
        else (), tls_cert=Path(args.tls_cert) if args.tls_cert else None,
        tls_key=Path(args.tls_key) if args.tls_key else None,
        max_message_bytes=args.max_message_bytes, workers=args.workers,
        log_every_s=args.log_every, reject_log_every_s=args.reject_log_every)
    try:
        server = InferenceServer.from_bundle(args.models or default_models_dir(), config)
        server.start()
    except ServingError as e:
        raise CommandError(str(e)) from None
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    print(json.dumps({"event": "serving", "address": server.address,
                      "models": sorted(server.models), "tls": config.tls_cert is not None,
                      "auth": bool(config.tokens)}), flush=True)
    try:
        while not stop.wait(0.5):
            pass
    except KeyboardInterrupt:
        pass
    finally:
        server.stop(grace=1.0)
    return 0


# -- bench ----------------------------------------------------------------------------------

def _register_bench(subparsers) -> None:
    p = subparsers.add_parser(
        "bench", help="measure round trips and throughput with N simulated cars",
        description="Drive a cloud server with N cars (one connection each) at a rate, measuring "
                    "round-trip time at the client. Without --address it starts its own server "
                    "(models/default, or a synthetic bundle if there is none). --json prints "
                    '{"p50_ms", "p99_ms", "throughput_rps", "errors", "rejected", "mean_batch", '
                    '"server_cpu_ms_per_reply", "client_cpu_ms_per_reply"}: CPU per reply of the '
                    "server it started (its process tree) and of the cars (this process).")
    p.add_argument("--cars", "--clients", dest="cars", type=positive_int, default=1,
                   help="concurrent cars, one connection each (default 1)")
    p.add_argument("--rate", type=non_negative_float, default=20.0, metavar="HZ",
                   help="requests per second per car (default 20; 0: back-to-back)")
    p.add_argument("--closed-loop", action="store_true",
                   help="each car sends its next request when the reply comes (= --rate 0)")
    p.add_argument("--seconds", type=non_negative_float, default=10.0, help="measured seconds")
    p.add_argument("--warmup", type=non_negative_float, default=1.0, metavar="S",
                   help="unmeasured seconds first (default 1)")
    p.add_argument("--address", help="server to measure (default: start one)")
    p.add_argument("--server", default="offboard", metavar="KIND[:ADDRESS]",
                   help="offboard (default: starts `offboard serve`) or triton (starts a "
                        "tritonserver on an export of --models, docs/fleet.md); with :ADDRESS, "
                        "measure that running v2 server instead (= --address)")
    _add_client_options(p)
    p.add_argument("--model", default="cloud_head", choices=["cloud_head", "cloud_raw"])
    p.add_argument("--fp32", action="store_true", help="send FP32 instead of FP16")
    p.add_argument("--timeout-ms", type=non_negative_float, default=1000.0,
                   help="per-request deadline (default 1000)")
    g = p.add_argument_group("the local server (without --address)")
    g.add_argument("--models", metavar="DIR", help="bundle to serve (default: models/default)")
    g.add_argument("--synthetic-head", default="small", choices=["small", "regnet"],
                   help="cloud head of the synthetic bundle used when there is no models/default")
    g.add_argument("--max-batch", type=positive_int, help="server --max-batch (default 8)")
    g.add_argument("--max-delay-ms", type=non_negative_float, help="server --max-delay-ms")
    g.add_argument("--max-queue", type=positive_int, help="server --max-queue")
    g.add_argument("--threads", type=positive_int, help="server --threads")
    g.add_argument("--instances", type=positive_int,
                   help="server --instances (Triton: instance_group count)")
    p.add_argument("--json", action="store_true", help="print the result as one JSON object")
    p.add_argument("--progress", dest="progress", action="store_true", default=None,
                   help="show progress on stderr (default: when stderr is a terminal)")
    p.add_argument("--no-progress", dest="progress", action="store_false")
    p.set_defaults(func=_bench)


def _bench(args: argparse.Namespace) -> int:
    from offboard.serving.bench import RESULT_KEYS, BenchConfig, BenchError, run_bench

    if args.seconds <= 0:
        raise CommandError("--seconds must be > 0")
    kind, _, address = args.server.partition(":")
    if kind not in ("offboard", "triton"):
        raise CommandError(f"--server {args.server!r}: the kind is offboard or triton")
    if address:
        if args.address and args.address != address:
            raise CommandError("--server KIND:ADDRESS and --address name two servers")
        args.address = address
    if args.closed_loop:
        args.rate = 0.0
    server_args = []
    for flag in ("max_batch", "max_delay_ms", "max_queue", "threads", "instances"):
        value = getattr(args, flag)
        if value is not None:
            if args.address:
                raise CommandError(f"--{flag.replace('_', '-')} sets up bench's own server; it "
                                   "cannot be used with --address")
            server_args += [f"--{flag.replace('_', '-')}", str(value)]
    if args.address and args.models:
        raise CommandError("--models is for bench's own server; it cannot be used with --address")
    cfg = BenchConfig(cars=args.cars, rate_hz=args.rate, seconds=args.seconds,
                      address=args.address, token=_token(args.token_file), tls_ca=args.tls_ca,
                      tls_server_name=args.tls_server_name, model=args.model,
                      fp16=not args.fp32, timeout_s=args.timeout_ms / 1e3, warmup_s=args.warmup,
                      models_dir=args.models, synthetic_head=args.synthetic_head,
                      server_args=server_args, server=kind,
                      triton_options=_triton_options(args) if kind == "triton" else None)
    show = sys.stderr.isatty() if args.progress is None else args.progress
    try:
        result = run_bench(cfg, _progress_bar(args.warmup + args.seconds) if show else None)
    except BenchError as e:
        raise CommandError(str(e)) from None
    if show:
        print(file=sys.stderr)
    if args.json:
        print(json.dumps({k: result[k] for k in RESULT_KEYS}))
    else:
        info = result["info"]
        print(f"{info['cars']} car(s) at {info['rate_hz'] or 'max'} Hz for {info['seconds']} s "
              f"-> {info['address']} ({info['model']} {info['datatype']} "
              f"{info['input_shape']}): p50 {result['p50_ms']} ms, p99 {result['p99_ms']} ms, "
              f"{result['throughput_rps']} req/s, errors {result['errors']}, "
              f"rejected {result['rejected']}, mean batch {result['mean_batch']}")
        if info["last_error"]:
            print(f"last error: {info['last_error']}")
    return 0


def _triton_options(args: argparse.Namespace):
    """bench's server knobs as the Triton export's (the same meaning, docs/fleet.md)."""
    from offboard.serving.triton import TritonOptions

    if args.threads is not None:
        raise CommandError("--threads applies to `offboard serve`; Triton's python backend "
                           "reads UNILCD_ORT_THREADS")
    options = TritonOptions()
    return TritonOptions(
        max_batch=args.max_batch or options.max_batch,
        queue_delay_us=round(1000 * args.max_delay_ms) if args.max_delay_ms else 0,
        max_queue=args.max_queue or options.max_queue, instances=args.instances or 1)


def _progress_bar(total_s: float):
    def show(fraction: float, replies: int) -> None:
        width = 30
        filled = int(width * fraction)
        sys.stderr.write(f"\rbench [{'#' * filled}{'.' * (width - filled)}] "
                         f"{fraction * total_s:5.1f}/{total_s:.0f} s  {replies} replies")
        sys.stderr.flush()

    return show


# -- metrics --------------------------------------------------------------------------------

def _register_metrics(subparsers) -> None:
    p = subparsers.add_parser(
        "metrics", help="print a running server's counters",
        description="Fetch the counters of a running `serve` (requests, batches, batch sizes, "
                    "latency, rejects, errors) from its metrics service.")
    p.add_argument("--address", default=DEFAULT_ADDRESS, help=f"server (default {DEFAULT_ADDRESS})")
    _add_client_options(p)
    p.add_argument("--timeout", type=non_negative_float, default=5.0, metavar="S")
    p.add_argument("--json", action="store_true", help="one JSON object (default: readable)")
    p.set_defaults(func=_metrics)


def _metrics(args: argparse.Namespace) -> int:
    import grpc

    from offboard.serving.bench import fetch_metrics
    from onboard.cloud.client import CloudClient

    client = CloudClient(args.address, token=_token(args.token_file), tls_ca=args.tls_ca,
                         tls=args.tls_ca is not None, tls_server_name=args.tls_server_name)
    try:
        snap = fetch_metrics(client, timeout_s=args.timeout)
    except grpc.RpcError as e:
        raise CommandError(f"{args.address}: {e.code().name}: {e.details()}") from None
    finally:
        client.close()
    if args.json:
        print(json.dumps(snap))
        return 0
    lat = snap["latency"]
    print(f"{snap['server']['address']}  up {snap['uptime_s']:.0f} s  models "
          f"{','.join(snap['server']['models'])}")
    print(f"requests {snap['requests']}  ok {snap['ok']}  rejected {snap['rejected']} "
          f"{ {k: v for k, v in snap['rejects'].items() if v} }  errors {snap['errors']}")
    causes = snap.get("reject_causes") or {}
    if causes:
        print("rejected by cause: " + ", ".join(f"{k} {v}" for k, v in causes.items()))
    print(f"latency p50 {lat['p50_ms']} ms  p99 {lat['p99_ms']} ms  max {lat['max_ms']} ms")
    for name, m in snap["models"].items():
        print(f"{name}: {m['requests']} requests, {m['batches']} batches, mean batch "
              f"{m['mean_batch']}, sizes {m['batch_sizes']}, {m['compute_ms_per_batch']} ms/batch")
    return 0
