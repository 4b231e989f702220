"""Load generator for the cloud server: N cars at a rate, each with its own connection.

Each car is a thread with its own ``onboard.cloud.client.CloudClient`` (its own TCP connection, as
real cars have), calling the blocking ``infer`` at ``rate_hz`` (0: back-to-back, closed loop) with
a random phase. Round trips are measured by the client; ``mean_batch`` comes from the server's
metrics service (None when the server has none, e.g. Triton). Without an address, a server is
started in a subprocess (its own interpreter, so server and cars do not share a GIL).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import grpc
import numpy as np

from firmware_bridge.schedule import Deadlines
from onboard.cloud.client import CloudClient
from onboard.cloud.oip import open_inference_grpc_pb2 as pb
from onboard.cloud.oip import serving_metrics_pb2 as mpb
from onboard.cloud.oip import serving_metrics_pb2_grpc as mpb_grpc

RESULT_KEYS = ("p50_ms", "p99_ms", "throughput_rps", "errors", "rejected", "mean_batch",
               "server_cpu_ms_per_reply", "client_cpu_ms_per_reply")
REPO_ROOT = Path(__file__).resolve().parents[2]


class BenchError(RuntimeError):
    pass


@dataclass
class BenchConfig:
    cars: int = 1
    rate_hz: float = 20.0  # per car; 0 = closed loop
    seconds: float = 10.0
    address: str | None = None  # None: start a local server
    token: str | None = None
    tls_ca: str | None = None
    tls_server_name: str | None = None
    model: str = "cloud_head"
    fp16: bool = True
    timeout_s: float = 1.0
    warmup_s: float = 1.0
    # for the local server only
    models_dir: str | None = None
    synthetic_head: str = "small"
    server_args: list[str] = field(default_factory=list)
    server: str = "offboard"  # or "triton": a tritonserver on an export of models_dir
    triton_options: Any = None  # offboard.serving.triton.TritonOptions for server="triton"


def default_models_dir() -> Path:
    here = Path("models/default")
    return here if here.is_dir() else REPO_ROOT / "models" / "default"


class LocalServer:
    """``python -m offboard serve --port 0 ...`` in a subprocess; ``address`` once it is ready."""

    def __init__(self, models_dir: str | Path, extra: list[str], token_file: str | None = None,
                 start_timeout_s: float = 120.0) -> None:
        cmd = [sys.executable, "-m", "offboard", "serve", "--models", str(models_dir),
               "--host", "127.0.0.1", "--port", "0", "--log-every", "0", *extra]
        if token_file:
            cmd += ["--token-file", token_file]
        env = dict(os.environ, PYTHONPATH=os.pathsep.join(
            [str(REPO_ROOT), *filter(None, [os.environ.get("PYTHONPATH")])]))
        self._stderr = tempfile.TemporaryFile()  # noqa: SIM115 (lives as long as the server)
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=self._stderr, text=True,
                                     env=env)
        self.address = self._wait_ready(start_timeout_s)

    def _wait_ready(self, timeout_s: float) -> str:
        result: dict = {}

        def read() -> None:
            assert self.proc.stdout is not None
            for line in self.proc.stdout:
                try:
                    event = json.loads(line)
                except json.JSONDecodeError:
                    continue
                if isinstance(event, dict) and event.get("event") == "serving":
                    result["address"] = event["address"]
                    return

        reader = threading.Thread(target=read, daemon=True)
        reader.start()
        reader.join(timeout_s)
        if "address" not in result:
            self.stop()
            self._stderr.seek(0)
            tail = self._stderr.read().decode(errors="replace").strip().splitlines()[-3:]
            raise BenchError("the local server did not start: " + (" | ".join(tail) or "timeout"))
        return result["address"]

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._stderr.close()

    def __enter__(self) -> LocalServer:
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


def fetch_metrics(client: CloudClient, timeout_s: float = 5.0) -> dict:
    """The server's counters (raises grpc.RpcError if it has no metrics service)."""
    stub = mpb_grpc.ServingMetricsStub(client.channel)
    reply = stub.GetMetrics(mpb.MetricsRequest(), timeout=timeout_s, metadata=client.metadata)
    return json.loads(reply.json)


def _input_shape(client: CloudClient, model: str, input_name: str) -> tuple[int, ...]:
    from onboard.cloud.oip import open_inference_grpc_pb2_grpc as pb_grpc

    stub = pb_grpc.GRPCInferenceServiceStub(client.channel)
    meta = stub.ModelMetadata(pb.ModelMetadataRequest(name=model), timeout=10,
                              metadata=client.metadata)
    for t in meta.inputs:
        if t.name == input_name:
            return tuple(int(d) for d in t.shape[1:])
    raise BenchError(f"model '{model}' has no input '{input_name}'")


@dataclass
class _CarResult:
    rtts: list[float] = field(default_factory=list)
    replied_at: list[float] = field(default_factory=list)  # monotonic, every reply (warm-up too)
    errors: int = 0
    rejected: int = 0
    last_error: str | None = None


def run_bench(cfg: BenchConfig, progress: Callable[[float, int], None] | None = None) -> dict:
    """Run the benchmark; returns the RESULT_KEYS plus an 'info' dict."""
    if cfg.cars < 1 or cfg.seconds <= 0 or cfg.rate_hz < 0:
        raise BenchError("need --cars >= 1, --seconds > 0 and --rate >= 0")
    if cfg.address is None and cfg.server == "triton":
        with _local_triton(cfg) as triton:
            return _run(cfg, triton.grpc_address, progress,
                        lambda _probe: triton_metrics(triton.metrics_port), triton.proc.pid)
    if cfg.address is None:
        with _local_server(cfg) as server:
            return _run(cfg, server.address, progress, server_pid=server.proc.pid)
    return _run(cfg, cfg.address, progress)


@contextlib.contextmanager
def _local_triton(cfg: BenchConfig):
    """A tritonserver (offboard/serving/tritonserver.py) on an export of the bundle; the python
    backend unless the install has the onnxruntime one."""
    from offboard.serving.triton import TritonOptions, export_triton
    from offboard.serving.tritonserver import TritonNotFound, TritonProcess, find_tritonserver

    try:
        install = find_tritonserver()
    except TritonNotFound as e:
        raise BenchError(str(e)) from None
    options = cfg.triton_options or TritonOptions()
    if install.backends is None or not (install.backends / "onnxruntime").is_dir():
        options = dataclasses.replace(options, backend="python")
    models = Path(cfg.models_dir) if cfg.models_dir else default_models_dir()
    with tempfile.TemporaryDirectory(prefix="unilcd-bench-triton-") as tmp:
        export_triton(models, Path(tmp) / "repo", options)
        with TritonProcess(Path(tmp) / "repo", install) as triton:
            yield triton


def triton_metrics(port: int, timeout_s: float = 5.0) -> dict | None:
    """Triton's Prometheus counters as the bits of GetMetrics that bench reads (per model
    'batches' = executions, 'rows' = inferences), or None."""
    import urllib.request

    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=timeout_s) as r:
            text = r.read().decode()
    except OSError:
        return None
    models: dict[str, dict[str, float]] = {}
    for line in text.splitlines():
        for metric, key in (("nv_inference_exec_count", "batches"),
                            ("nv_inference_count", "rows")):
            if line.startswith(metric + "{"):
                labels, value = line[len(metric) + 1:].rsplit("} ", 1)
                name = labels.split('model="', 1)[1].split('"', 1)[0]
                models.setdefault(name, {})[key] = float(value)
    return {"models": models}


@contextlib.contextmanager
def _local_server(cfg: BenchConfig) -> Iterator[LocalServer]:
    """A LocalServer on the configured bundle (or a synthetic one); cleaned up after."""
    models = Path(cfg.models_dir) if cfg.models_dir else default_models_dir()
    with tempfile.TemporaryDirectory(prefix="unilcd-bench-") as tmp:
        if not (models / "manifest.json").is_file():
            if cfg.models_dir:
                raise BenchError(f"{models} is not a model bundle (no manifest.json)")
            from offboard.serving.synthetic import make_synthetic_bundle

            print(f"bench: {models} not found; using a synthetic bundle "
                  f"('{cfg.synthetic_head}' cloud head, random weights)", file=sys.stderr)
            models = make_synthetic_bundle(Path(tmp) / "bundle", cloud_head=cfg.synthetic_head)
        token_file = None
        if cfg.token:
            token_file = str(Path(tmp) / "token")
            Path(token_file).write_text(cfg.token + "\n")
        server = LocalServer(models, cfg.server_args, token_file)
        try:
            yield server
        finally:
            server.stop()


def process_tree_cpu_s(pid: int) -> float | None:
    """User + system CPU seconds of a process and all its descendants (Linux /proc), or None."""
    tick = os.sysconf("SC_CLK_TCK")
    stats: dict[int, tuple[int, float]] = {}  # pid -> (parent pid, cpu seconds)
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        stats[int(entry.name)] = (int(fields[1]), (int(fields[11]) + int(fields[12])) / tick)
    if pid not in stats:
        return None
    total, frontier = 0.0, [pid]
    while frontier:
        current = frontier.pop()
        total += stats[current][1]
        frontier += [p for p, (parent, _) in stats.items() if parent == current]
    return total


def _run(cfg: BenchConfig, address: str, progress,
         metrics: Callable[[CloudClient], dict | None] | None = None,
         server_pid: int | None = None) -> dict:
    def client() -> CloudClient:
        return CloudClient(address, model=cfg.model, fp16=cfg.fp16, token=cfg.token,
                           tls_ca=cfg.tls_ca, tls=cfg.tls_ca is not None,
                           tls_server_name=cfg.tls_server_name, default_deadline_s=cfg.timeout_s,
                           breaker_failures=0, max_in_flight=1, cancel_superseded=False)

    probe = client()
    if not probe.wait_ready(10):
        probe.close()
        raise BenchError(f"cannot connect to {address}")
    try:
        shape = _input_shape(probe, cfg.model, probe.input_name)
    except grpc.RpcError as e:
        probe.close()
        raise BenchError(f"{address}: ModelMetadata failed: {e.code().name}: {e.details()}"
                         ) from None

    clients = [client() for _ in range(cfg.cars)]
    results = [_CarResult() for _ in clients]
    t_start = time.monotonic() + 0.2
    t_measure = t_start + cfg.warmup_s
    t_end = t_measure + cfg.seconds
    metrics_at: dict[str, dict | None] = {}
    # (monotonic time, server CPU seconds) before the cars start and after they all stopped, from
    # this thread while no car runs: a sampler thread among 64 busy cars can wait seconds for the
    # GIL, and its window would be anything
    cpu_at: dict[str, tuple[float, float | None]] = {}

    def car(i: int) -> None:
        c, res = clients[i], results[i]
        rng = np.random.default_rng(i)
        x = rng.random(shape, dtype=np.float32)
        goal = rng.uniform(-1, 1, 2).astype(np.float32)
        period = 1.0 / cfg.rate_hz if cfg.rate_hz > 0 else 0.0
        slots = Deadlines(period, t_start + rng.uniform(0, period)) if period else None
        base = None
        while True:
            now = time.monotonic()
            if now >= t_end:
                break
            if slots is not None:
                if now < slots.next_t:
                    time.sleep(slots.next_t - now)
                slots.advance(time.monotonic())
            measuring = time.monotonic() >= t_measure
            if measuring and base is None:
                base = (c.stats.timeouts + c.stats.failed + c.stats.invalid, c.stats.rejected)
            reply = c.infer(x, goal, cfg.timeout_s)
            if reply is not None:
                res.replied_at.append(time.monotonic())
            if measuring and reply is not None:
                res.rtts.append(reply.rtt)
        if base is not None:
            res.errors = c.stats.timeouts + c.stats.failed + c.stats.invalid - base[0]
            res.rejected = c.stats.rejected - base[1]
        res.last_error = c.stats.last_error

    def sample_metrics(key: str, at: float) -> None:
        time.sleep(max(0.0, at - time.monotonic()))
        try:
            metrics_at[key] = (metrics or fetch_metrics)(probe)
        except grpc.RpcError:
            metrics_at[key] = None

    threads = [threading.Thread(target=car, args=(i,), daemon=True) for i in range(cfg.cars)]
    threads += [threading.Thread(target=sample_metrics, args=(k, t), daemon=True)
                for k, t in (("start", t_measure), ("end", t_end))]
    if server_pid is not None:
        cpu_at["start"] = (time.monotonic(), process_tree_cpu_s(server_pid))
    client_at = {"start": (time.monotonic(), time.process_time())}
    for t in threads:
        t.start()
    while any(t.is_alive() for t in threads):
        if progress is not None:
            done = (time.monotonic() - t_start) / (t_end - t_start)
            progress(min(1.0, max(0.0, done)), sum(len(r.rtts) for r in results))
        time.sleep(0.25)
    if server_pid is not None:
        cpu_at["end"] = (time.monotonic(), process_tree_cpu_s(server_pid))
    client_at["end"] = (time.monotonic(), time.process_time())
    for c in clients:
        c.close()
    probe.close()

    rtts = np.sort(np.concatenate([np.asarray(r.rtts) for r in results])) * 1e3
    errors = sum(r.errors for r in results)
    mean_batch = _mean_batch(metrics_at.get("start"), metrics_at.get("end"), cfg.model)
    out = {
        "p50_ms": round(float(np.percentile(rtts, 50)), 3) if rtts.size else None,
        "p99_ms": round(float(np.percentile(rtts, 99)), 3) if rtts.size else None,
        "throughput_rps": round(rtts.size / cfg.seconds, 1),
        "errors": int(errors),
        "rejected": int(sum(r.rejected for r in results)),
        "mean_batch": mean_batch,
        # CPU time of the server's process tree (a server bench started) per measured reply
        "server_cpu_ms_per_reply": _cpu_ms_per_reply(cpu_at, results),
        # this process's CPU (the cars, every thread; a server it started is a child, not
        # counted): near 1000 ms per second of run, the Python client is the bottleneck
        "client_cpu_ms_per_reply": _cpu_ms_per_reply(client_at, results),
    }
    last = next((r.last_error for r in results if r.last_error), None)
    out["info"] = {"address": address, "cars": cfg.cars, "rate_hz": cfg.rate_hz,
                   "seconds": cfg.seconds, "model": cfg.model,
                   "datatype": "FP16" if cfg.fp16 else "FP32", "input_shape": [1, *shape],
                   "replies": int(rtts.size), "last_error": last,
                   "server": (metrics_at.get("end") or {}).get("server")}
    return out


def _cpu_ms_per_reply(cpu_at: dict[str, tuple[float, float | None]],
                      results: list[_CarResult]) -> float | None:
    """CPU between the two samples over the replies that came back between them: the whole
    run, warm-up included, so that both samples are taken while no car competes for the GIL."""
    if "start" not in cpu_at or "end" not in cpu_at:
        return None
    (t0, cpu0), (t1, cpu1) = cpu_at["start"], cpu_at["end"]
    replies = sum(int(np.count_nonzero((np.asarray(r.replied_at) > t0)
                                       & (np.asarray(r.replied_at) <= t1))) for r in results)
    if cpu0 is None or cpu1 is None or replies == 0:
        return None
    return round(1e3 * (cpu1 - cpu0) / replies, 3)


def _mean_batch(start: dict | None, end: dict | None, model: str) -> float | None:
    if not start or not end:
        return None
    a = start.get("models", {}).get(model, {})
    b = end.get("models", {}).get(model, {})
    batches = b.get("batches", 0) - a.get("batches", 0)
    rows = b.get("rows", 0) - a.get("rows", 0)
    return round(rows / batches, 3) if batches > 0 else None
