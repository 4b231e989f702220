"""The cloud inference server: the Open Inference Protocol (KServe v2) over gRPC.

Serves the bundle's ``cloud_head`` (and ``cloud_raw`` if present) with ONNX Runtime, dynamic
batching across cars, a bounded queue that sheds load, per-request deadlines, bearer-token auth
and optional TLS. See docs/serving.md for the wire contract.

Concurrency: a synchronous ``grpc.server`` with a thread pool, one thread per in-flight RPC, and
the leader/follower batcher of offboard/serving/batching.py, so a lone request pays no thread hop
(``grpc.aio`` measured no better here: see docs/serving.md).
"""

from __future__ import annotations

import ipaddress
import json
import logging
import threading
import time
from collections.abc import Callable, Mapping
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import grpc
import numpy as np

from offboard.serving import batching
from offboard.serving.auth import TokenAuthInterceptor
from offboard.serving.metrics import Metrics
from offboard.serving.protocol import (
    MODEL_VERSION,
    InferError,
    Signature,
    decode_inputs,
    encode_response,
    invalid,
    requested_outputs,
    tensor_metadata,
)
from offboard.serving.reject_log import DEFAULT_EVERY_S, RejectLog
from offboard.serving.tls import read_pem
from onboard.bundle import BundleError, ModelSpec, load_bundle
from onboard.cloud.oip import open_inference_grpc_pb2 as pb
from onboard.cloud.oip import open_inference_grpc_pb2_grpc as pb_grpc
from onboard.cloud.oip import serving_metrics_pb2 as mpb
from onboard.cloud.oip import serving_metrics_pb2_grpc as mpb_grpc
from onboard.inference import OnnxModel

log = logging.getLogger("offboard.serving")

SERVER_NAME = "unilcd-offboard"
SERVED_KINDS = ("cloud_head", "cloud_raw")
_MESSAGE_SLACK = 64 * 1024  # protobuf framing and names around the tensors
_HARD_CAP_FACTOR = 4  # gRPC itself refuses (RESOURCE_EXHAUSTED) beyond this x the limit


class ServingError(RuntimeError):
    """The server cannot start as configured; the message says why and what to change."""


@dataclass
class ServerConfig:
    host: str = "127.0.0.1"
    port: int = 8001  # 0: any free port (see InferenceServer.port)
    max_batch: int = 8
    max_delay_ms: float = 0.0
    max_queue: int = 128  # rows waiting per model before RESOURCE_EXHAUSTED
    instances: int = 1  # batches running at once per model
    providers: tuple[str, ...] = ("cpu",)
    threads: int = 1  # ONNX Runtime intra-op threads per session
    tokens: tuple[str, ...] = ()  # accepted bearer tokens; empty: no auth
    tls_cert: Path | None = None
    tls_key: Path | None = None
    max_message_bytes: int | None = None  # None: the largest valid request + 64 KiB
    workers: int | None = None  # RPC threads (= max concurrent RPCs); None: from max_queue
    log_every_s: float = 60.0  # periodic summary log line; 0 disables
    reject_log_every_s: float = DEFAULT_EVERY_S  # one log line per rejection cause per interval

    def validate(self) -> None:
        if not 0 <= self.port <= 65535:
            raise ServingError(f"port {self.port} is not in 0..65535")
        for name in ("max_batch", "max_queue", "instances", "threads"):
            if getattr(self, name) < 1:
                raise ServingError(f"{name.replace('_', '-')} must be >= 1")
        if self.max_delay_ms < 0:
            raise ServingError("max-delay-ms must be >= 0")
        if self.reject_log_every_s < 0:
            raise ServingError("reject-log-every must be >= 0")
        if (self.tls_cert is None) != (self.tls_key is None):
            raise ServingError("TLS needs both --tls-cert and --tls-key")


@dataclass
class ServedModel:
    """One model as the server sees it: a name, its bundle spec and a batch ``run`` function."""

    name: str
    spec: ModelSpec
    run: batching.RunFn
    platform: str = "onnxruntime_onnx"
    signature: Signature = field(init=False)

    def __post_init__(self) -> None:
        self.signature = Signature.from_spec(self.name, self.spec)


def load_models(bundle_dir: str | Path, providers=("cpu",), threads: int = 1
                ) -> dict[str, ServedModel]:
    """Load the servable models of a bundle (raises BundleError with a clear message)."""
    bundle = load_bundle(bundle_dir)
    models = {}
    for kind in SERVED_KINDS:
        if kind in bundle.models:
            onnx = OnnxModel.load(bundle.model(kind), providers=providers, threads=threads)
            models[kind] = ServedModel(kind, onnx.spec, onnx.run)
            log.info("loaded %s from %s on %s", kind, onnx.spec.path, ",".join(onnx.providers))
    if not models:
        raise BundleError(f"bundle {bundle_dir} has no servable model ({' or '.join(SERVED_KINDS)})")
    return models


class InferenceServer:
    """``InferenceServer(models, config).start()``; or ``InferenceServer.from_bundle(dir, config)``.

    Usable as a context manager. ``port`` is the bound port (useful with ``config.port = 0``).
    """

    def __init__(self, models: Mapping[str, ServedModel], config: ServerConfig | None = None):
        self.config = config or ServerConfig()
        self.config.validate()
        if not models:
            raise ServingError("no models to serve")
        self.models = dict(models)
        self.metrics = Metrics()
        cfg = self.config
        self.batchers = {
            name: batching.Batcher(
                m.run, max_batch=cfg.max_batch, max_delay_s=cfg.max_delay_ms / 1e3,
                max_queue=cfg.max_queue, instances=cfg.instances, name=name,
                stats=batching.BatchStats(on_batch=self._batch_counter(name),
                                          on_drop=self.metrics.reject))
            for name, m in self.models.items()}
        largest = max(m.signature.row_bytes("FP32") for m in self.models.values()) * cfg.max_batch
        self.max_message_bytes = cfg.max_message_bytes or largest + _MESSAGE_SLACK
        self.workers = cfg.workers or min(512, cfg.max_queue + cfg.max_batch * cfg.instances + 8)
        self.ready = False
        self.port: int | None = None
        self._server: grpc.Server | None = None
        self._stop_logging = threading.Event()
        self.reject_log = RejectLog(log, cfg.reject_log_every_s)

    @classmethod
    def from_bundle(cls, bundle_dir: str | Path, config: ServerConfig | None = None
                    ) -> InferenceServer:
        config = config or ServerConfig()
        return cls(load_models(bundle_dir, config.providers, config.threads), config)

    # -- lifecycle ------------------------------------------------------------------------------

    @property
    def address(self) -> str:
        host = self.config.host
        return f"[{host}]:{self.port}" if ":" in host else f"{host}:{self.port}"

    def start(self) -> InferenceServer:
        cfg = self.config
        self._warm_up()
        options = [
            ("grpc.max_receive_message_length", self.max_message_bytes * _HARD_CAP_FACTOR),
            ("grpc.max_send_message_length", 16 * 1024 * 1024),
            ("grpc.so_reuseport", 0),  # a second server on a used port must fail, not share it
            ("grpc.keepalive_permit_without_calls", 1),
            ("grpc.http2.min_recv_ping_interval_without_data_ms", 5000),
        ]
        interceptors = []
        if cfg.tokens:
            interceptors.append(TokenAuthInterceptor(cfg.tokens, on_reject=lambda: self.rejected(
                "unauthenticated", "unauthenticated", "missing or invalid bearer token")))
        self._executor = ThreadPoolExecutor(self.workers, thread_name_prefix="rpc")
        server = grpc.server(self._executor, interceptors=interceptors, options=options,
                             maximum_concurrent_rpcs=self.workers)
        _add_service(server, pb, "GRPCInferenceService", _InferenceServicer(self), self)
        _add_service(server, mpb, "ServingMetrics", _MetricsServicer(self), self)
        bind = f"[{cfg.host}]:{cfg.port}" if ":" in cfg.host else f"{cfg.host}:{cfg.port}"
        try:
            if cfg.tls_cert is not None:
                creds = grpc.ssl_server_credentials(
                    [(read_pem(cfg.tls_key, "TLS key"), read_pem(cfg.tls_cert, "TLS certificate"))])
                port = server.add_secure_port(bind, creds)
            else:
                port = server.add_insecure_port(bind)
        except RuntimeError as e:
            raise ServingError(f"cannot listen on {bind} ({e}); is the port in use or the host "
                               "not an address of this machine?") from None
        if not port:
            raise ServingError(f"cannot listen on {bind}; is the port in use?")
        self.port = port
        server.start()
        self._server = server
        self.ready = True
        self._warn_exposure()
        log.info("serving %s on %s (tls=%s, auth=%s, max_batch=%d, max_delay_ms=%g, "
                 "max_queue=%d, workers=%d)", ",".join(self.models), self.address,
                 cfg.tls_cert is not None, bool(cfg.tokens), cfg.max_batch, cfg.max_delay_ms,
                 cfg.max_queue, self.workers)
        if cfg.log_every_s > 0:
            threading.Thread(target=self._log_loop, name="metrics-log", daemon=True).start()
        return self

    def stop(self, grace: float = 1.0) -> None:
        """Refuse new RPCs, let running ones finish for up to ``grace`` seconds, then fail the
        rest (UNAVAILABLE)."""
        self.ready = False
        self._stop_logging.set()
        if self._server is not None:
            self._server.stop(grace).wait()
            self._server = None
            self._executor.shutdown(wait=False)
        for b in self.batchers.values():
            b.close()
        self.reject_log.flush()
        log.info("stopped; %s", self.metrics.summary_line())

    def wait(self, timeout: float | None = None) -> bool:
        return self._server.wait_for_termination(timeout) if self._server else True

    def __enter__(self) -> InferenceServer:
        return self.start() if self._server is None else self

    def __exit__(self, *exc) -> None:
        self.stop(grace=0.2)

    def snapshot(self) -> dict:
        cfg = self.config
        return self.metrics.snapshot({
            "server": {"address": self.address, "models": sorted(self.models),
                       "max_batch": cfg.max_batch, "max_delay_ms": cfg.max_delay_ms,
                       "max_queue": cfg.max_queue, "instances": cfg.instances,
                       "workers": self.workers, "max_message_bytes": self.max_message_bytes,
                       "tls": cfg.tls_cert is not None, "auth": bool(cfg.tokens)},
            "queued_rows": {n: b.queued_rows for n, b in self.batchers.items()}})

    # -- helpers --------------------------------------------------------------------------------

    def _batch_counter(self, name: str) -> Callable[[int, int, float], None]:
        return lambda rows, items, seconds: self.metrics.batch(name, rows, seconds)

    def _warm_up(self) -> None:
        """Run each model once at batch 1 and at max batch, so no car pays for lazy init."""
        for m in self.models.values():
            for rows in sorted({1, self.config.max_batch}):
                feeds = {t.name: np.zeros((rows, *t.shape[1:]), dtype=np.float32)
                         for t in m.signature.inputs}
                m.run(feeds)

    def _warn_exposure(self) -> None:
        try:
            loopback = ipaddress.ip_address(self.config.host).is_loopback
        except ValueError:
            loopback = self.config.host == "localhost"
        if loopback:
            return
        if not self.config.tokens:
            log.warning("listening on %s without --token-file: anyone who can reach it can use "
                        "it", self.address)
        if self.config.tls_cert is None:
            log.warning("listening on %s without TLS: tokens and tensors travel in clear text",
                        self.address)

    def _log_loop(self) -> None:
        last = -1
        while not self._stop_logging.wait(self.config.log_every_s):
            self.reject_log.flush()
            if self.metrics.requests != last:
                last = self.metrics.requests
                log.info("%s", self.metrics.summary_line())

    def rejected(self, reason: str, cause: str, message: str) -> None:
        """Count a refused request (``reason``: the status family, ``cause``: what was wrong) and
        log it at most once per cause per interval, with counts; never a traceback."""
        self.metrics.reject(reason, cause)
        self.reject_log.note(cause, message)

    def model(self, name: str, version: str) -> ServedModel:
        if name not in self.models:
            raise invalid(f"unknown model '{name}'; this server serves {sorted(self.models)}", "unknown_model")
        if version not in ("", MODEL_VERSION):
            raise invalid(f"model '{name}' has only version '{MODEL_VERSION}', not '{version}'", "unknown_version")
        return self.models[name]


_BATCH_ERRORS: dict[type, tuple[grpc.StatusCode, str | None]] = {
    batching.QueueFull: (grpc.StatusCode.RESOURCE_EXHAUSTED, "queue_full"),
    batching.Expired: (grpc.StatusCode.DEADLINE_EXCEEDED, None),  # counted by the batcher
    batching.Cancelled: (grpc.StatusCode.CANCELLED, None),
    batching.Closed: (grpc.StatusCode.UNAVAILABLE, None),
    batching.RunFailed: (grpc.StatusCode.INTERNAL, None),
}


class _InferenceServicer(pb_grpc.GRPCInferenceServiceServicer):
    def __init__(self, server: InferenceServer) -> None:
        self.s = server

    def ServerLive(self, request, context):
        self.s.metrics.control()
        return pb.ServerLiveResponse(live=True)

    def ServerReady(self, request, context):
        self.s.metrics.control()
        return pb.ServerReadyResponse(ready=self.s.ready)

    def ModelReady(self, request, context):
        self.s.metrics.control()
        ready = (self.s.ready and request.name in self.s.models
                 and request.version in ("", MODEL_VERSION))
        return pb.ModelReadyResponse(ready=ready)

    def ServerMetadata(self, request, context):
        self.s.metrics.control()
        return pb.ServerMetadataResponse(name=SERVER_NAME, version=_version(), extensions=[])

    def ModelMetadata(self, request, context):
        self.s.metrics.control()
        try:
            m = self.s.model(request.name, request.version)
        except InferError as e:
            context.abort(e.code, e.message)
        cfg = self.s.config
        return pb.ModelMetadataResponse(
            name=m.name, versions=[MODEL_VERSION], platform=m.platform,
            inputs=tensor_metadata(m.signature.inputs),
            outputs=tensor_metadata(m.signature.outputs),
            properties={"max_batch_size": str(cfg.max_batch),
                        "accepted_input_datatypes": "FP32,FP16",
                        "max_message_bytes": str(self.s.max_message_bytes),
                        "sha256": m.spec.sha256})

    def ModelInfer(self, request, context):
        s = self.s
        t0 = time.perf_counter()
        code, message = None, ""
        s.metrics.request(request.model_name if request.model_name in s.models else None)
        try:
            size = request.ByteSize()
            if size > s.max_message_bytes:
                raise invalid(f"request is {size} bytes; this server takes at most "
                              f"{s.max_message_bytes} (max batch {s.config.max_batch})", "too_large")
            model = s.model(request.model_name, request.model_version)
            feeds, rows = decode_inputs(request, model.signature, s.config.max_batch)
            names = requested_outputs(request, model.signature)
            batcher = s.batchers[model.name]
            outputs = batcher.infer(feeds, rows, _deadline(context),
                                    on_item=lambda item: _cancel_on_close(context, batcher, item))
            response = encode_response(request, model.signature, names, outputs)
        except InferError as e:
            s.rejected(e.reason, e.cause, e.message)
            code, message = e.code, e.message
        except batching.BatchError as e:
            code, reason = _BATCH_ERRORS[type(e)]
            message = str(e)
            if reason:
                s.rejected(reason, reason, message)
            if isinstance(e, batching.RunFailed):
                s.metrics.error()
        except Exception:  # never let one request take the server down
            log.exception("internal error in ModelInfer")
            s.metrics.error()
            code, message = grpc.StatusCode.INTERNAL, "internal server error (see server log)"
        if code is not None:
            context.abort(code, message)
        s.metrics.success(time.perf_counter() - t0)
        return response


class _MetricsServicer(mpb_grpc.ServingMetricsServicer):
    def __init__(self, server: InferenceServer) -> None:
        self.s = server

    def GetMetrics(self, request, context):
        self.s.metrics.control()
        return mpb.MetricsResponse(json=json.dumps(self.s.snapshot()))


class _Undecodable:
    """What a request that is not a valid protobuf message deserializes to: answered
    INVALID_ARGUMENT by the servicer (gRPC's own handling logs a traceback per request)."""

    __slots__ = ("type_name", "error")

    def __init__(self, type_name: str, error: str) -> None:
        self.type_name = type_name
        self.error = error


def _lenient(message_class) -> Callable[[bytes], object]:
    from google.protobuf.message import DecodeError

    def parse(data: bytes):
        try:
            return message_class.FromString(data)
        except DecodeError as e:
            return _Undecodable(message_class.DESCRIPTOR.full_name, str(e))

    return parse


def _refusing_undecodable(method, server: InferenceServer):
    def handle(request, context):
        if isinstance(request, _Undecodable):
            message = f"the request is not a valid {request.type_name} message"
            server.rejected("invalid_argument", "undecodable", message)
            context.abort(grpc.StatusCode.INVALID_ARGUMENT, message)
        return method(request, context)

    return handle


def _add_service(grpc_server: grpc.Server, module, service: str, servicer,
                 server: InferenceServer) -> None:
    """Register every RPC of ``service`` (from the generated module's descriptor), as the
    generated add_*_to_server does, but with deserializers that do not raise."""
    descriptor = module.DESCRIPTOR.services_by_name[service]
    handlers = {}
    for method in descriptor.methods:
        request_class = getattr(module, method.input_type.name)
        response_class = getattr(module, method.output_type.name)
        handlers[method.name] = grpc.unary_unary_rpc_method_handler(
            _refusing_undecodable(getattr(servicer, method.name), server),
            request_deserializer=_lenient(request_class),
            response_serializer=response_class.SerializeToString)
    grpc_server.add_generic_rpc_handlers(
        (grpc.method_handlers_generic_handler(descriptor.full_name, handlers),))
    grpc_server.add_registered_method_handlers(descriptor.full_name, handlers)


def _deadline(context: grpc.ServicerContext) -> float | None:
    remaining = context.time_remaining()
    if remaining is None or remaining > 1e6:  # no deadline set by the client
        return None
    return time.monotonic() + remaining


def _cancel_on_close(context, batcher: batching.Batcher, item: batching.Item) -> None:
    # runs when the RPC ends for any reason; a queued item of a cancelled RPC is dropped
    if not context.add_callback(lambda: batcher.cancel(item)):
        batcher.cancel(item)


def _version() -> str:
    try:
        from importlib.metadata import version

        return version("unilcd-rc")
    except Exception:
        return "0+unknown"
