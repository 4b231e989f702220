"""The server's log under attack: one line per cause per interval with counts, never a traceback
per request; `offboard metrics` shows the counters by cause."""

from __future__ import annotations

import json
import logging
import re
import signal
import subprocess
import sys

import grpc
import numpy as np
import pytest

from offboard.cli import main
from offboard.serving.reject_log import MAX_MESSAGE, RejectLog
from onboard.cloud.oip import open_inference_grpc_pb2_grpc as pb_grpc
from tests.offboard.serving.helpers import tensor_request

LINE = re.compile(r"rejected (\d+) request\(s\) \[(\w+)\] since the last such line \((\d+) in all\)")


class FakeClock:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


class Lines(logging.Handler):
    def __init__(self) -> None:
        super().__init__()
        self.records: list[tuple[float, str]] = []
        self.clock: FakeClock | None = None

    def emit(self, record: logging.LogRecord) -> None:
        self.records.append((self.clock.t if self.clock else 0.0, record.getMessage()))


@pytest.mark.parametrize("seed", range(6))
def test_reject_log_bounds_lines_and_keeps_every_count(seed):
    """Random bursts of causes on an injected clock: at most one line per cause per interval
    (flushes aside), and the counts in the lines add up to every rejection, per cause."""
    rng = np.random.default_rng(seed)
    clock = FakeClock()
    handler = Lines()
    handler.clock = clock
    logger = logging.getLogger(f"test.reject_log.{seed}")
    logger.propagate = False
    logger.addHandler(handler)
    every = float(rng.choice([0.5, 5.0, 30.0]))
    rlog = RejectLog(logger, every_s=every, clock=clock)
    sent: dict[str, int] = {}
    flushes = []
    for _ in range(3000):
        clock.t += float(rng.exponential(every / 50))
        cause = str(rng.choice(["datatype", "shape", "undecodable", "unauthenticated"]))
        rlog.note(cause, "x" * int(rng.integers(0, 2 * MAX_MESSAGE)))
        sent[cause] = sent.get(cause, 0) + 1
        if rng.random() < 0.002:
            rlog.flush()
            flushes.append(clock.t)
    rlog.flush()
    flushes.append(clock.t)
    logged: dict[str, int] = {}
    last_line: dict[str, float] = {}
    for t, message in handler.records:
        m = LINE.search(message)
        assert m, message
        count, cause, total = int(m[1]), m[2], int(m[3])
        logged[cause] = logged.get(cause, 0) + count
        assert total == logged[cause]  # "in all" is the running total
        if cause in last_line and t not in flushes:
            assert t - last_line[cause] >= every, (cause, t, last_line[cause])
        last_line[cause] = t
        assert len(message) < MAX_MESSAGE + 120  # the quoted message is cut
    assert logged == sent
    assert rlog.totals() == sent
    assert len(handler.records) <= len(sent) * (2 + (clock.t - 1000.0) / every) + len(flushes) * 4


def attack(address: str) -> dict[str, int]:
    """1,400 malformed requests, 4 causes; returns how many of each were sent."""
    channel = grpc.insecure_channel(address)
    stub = pb_grpc.GRPCInferenceServiceStub(channel)
    raw = channel.unary_unary("/inference.GRPCInferenceService/ModelInfer")
    rng = np.random.default_rng(0)
    sent = {"unknown_model": 400, "datatype": 400, "non_finite": 300, "undecodable": 300}
    calls = []
    for i in range(sent["unknown_model"]):
        r, _ = tensor_request(seed=i)
        r.model_name = f"model-{i}"
        calls.append((stub.ModelInfer, r))
    for i in range(sent["datatype"]):
        r, _ = tensor_request(seed=i)
        r.inputs[int(i % 2)].datatype = ["INT8", "BYTES", "FP64", "BOOL"][i % 4]
        calls.append((stub.ModelInfer, r))
    for i in range(sent["non_finite"]):
        r, _ = tensor_request(seed=i)
        blob = bytearray(r.raw_input_contents[0])
        blob[:2] = b"\x00\x7e"  # an FP16 NaN
        r.raw_input_contents[0] = bytes(blob)
        calls.append((stub.ModelInfer, r))
    for _ in range(sent["undecodable"]):
        calls.append((raw, b"\xff\xff\xff" + rng.bytes(int(rng.integers(0, 500)))))
    for start in range(0, len(calls), 50):
        futures = [f.future(req, timeout=10) for f, req in calls[start:start + 50]]
        for fut in futures:
            with pytest.raises(grpc.RpcError) as e:
                fut.result()
            assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT, e.value
    channel.close()
    return sent


def test_1400_malformed_requests_leave_a_small_log_and_counters_by_cause(bundle_dir, tmp_path,
                                                                         capsys):
    log_path = tmp_path / "serve.log"
    with open(log_path, "wb") as log:
        proc = subprocess.Popen([sys.executable, "-m", "offboard", "serve", "--models",
                                 str(bundle_dir), "--port", "0", "--log-every", "0"],
                                stdout=subprocess.PIPE, stderr=log, text=True)
        try:
            address = json.loads(proc.stdout.readline())["address"]
            sent = attack(address)
            capsys.readouterr()
            assert main(["metrics", "--address", address, "--json"]) == 0
            snap = json.loads(capsys.readouterr().out)
            assert main(["metrics", "--address", address]) == 0
            readable = capsys.readouterr().out
        finally:
            proc.send_signal(signal.SIGTERM)
            proc.wait(20)
    text = log_path.read_text()
    assert len(text.encode()) <= 20 * 1024, len(text.encode())
    assert "Traceback" not in text
    for cause, n in sent.items():
        assert snap["reject_causes"][cause] == n, (cause, snap["reject_causes"])
        assert f"{cause} {n}" in readable
        # the log's counts for the cause add up to what was sent (the last ones on stop)
        assert sum(int(m[1]) for m in LINE.finditer(text) if m[2] == cause) == n, text
    assert snap["rejects"]["invalid_argument"] == sum(sent.values())
