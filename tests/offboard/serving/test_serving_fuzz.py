"""Thousands of malformed requests and random bytes; the server must keep serving correctly."""

from __future__ import annotations

import socket

import grpc
import numpy as np

from onboard.cloud.oip import open_inference_grpc_pb2 as pb
from tests.offboard.serving.helpers import action_of, stub_for, tensor_request

DATATYPES = ["FP32", "FP16", "INT64", "FP64", "BYTES", "BOOL", "INT8", "", "fp32", "FP16\0"]
NAMES = ["embedding", "goal", "image", "action", "", "embedding ", "EMBEDDING", "x" * 300,
         "goal\0", "é"]
DIMS = [-(2 ** 62), -5, -1, 0, 1, 2, 3, 8, 9, 23, 24, 25, 96, 2 ** 31, 2 ** 62]
MODELS = ["cloud_head", "cloud_raw", "local_head", "router", "", "cloud_head/1", "../x", "\0"]


def mutate(rng: np.random.Generator, request: pb.ModelInferRequest) -> None:
    for _ in range(int(rng.integers(1, 4))):
        kind = int(rng.integers(0, 12))
        inputs = request.inputs
        if kind == 0:
            request.model_name = str(rng.choice(MODELS))
        elif kind == 1:
            request.model_version = str(rng.choice(["", "1", "0", "2", "latest", "-1"]))
        elif kind == 2 and inputs:
            inputs[int(rng.integers(len(inputs)))].name = str(rng.choice(NAMES))
        elif kind == 3 and inputs:
            inputs[int(rng.integers(len(inputs)))].datatype = str(rng.choice(DATATYPES))
        elif kind == 4 and inputs:
            t = inputs[int(rng.integers(len(inputs)))]
            del t.shape[:]
            t.shape.extend(int(d) for d in rng.choice(DIMS, size=int(rng.integers(0, 7))))
        elif kind == 5 and request.raw_input_contents:
            i = int(rng.integers(len(request.raw_input_contents)))
            request.raw_input_contents[i] = rng.bytes(int(rng.integers(0, 3000)))
        elif kind == 6:
            if rng.random() < 0.5 and request.raw_input_contents:
                request.raw_input_contents.pop()
            else:
                request.raw_input_contents.append(rng.bytes(int(rng.integers(0, 64))))
        elif kind == 7 and inputs:
            inputs[int(rng.integers(len(inputs)))].contents.fp32_contents.extend(
                rng.standard_normal(int(rng.integers(0, 600))).tolist())
        elif kind == 8:
            if rng.random() < 0.5 and inputs:
                inputs.pop()
            else:
                inputs.add(name=str(rng.choice(NAMES)), datatype=str(rng.choice(DATATYPES)),
                           shape=[int(d) for d in rng.choice(DIMS, size=2)])
        elif kind == 9:
            request.outputs.add(name=str(rng.choice(NAMES)))
        elif kind == 10:
            request.parameters[str(rng.choice(NAMES))].int64_param = int(rng.integers(0, 9))
            request.id = rng.bytes(8).hex()
        elif kind == 11 and request.raw_input_contents:
            blob = bytearray(request.raw_input_contents[0])
            blob[:4] = b"\x00\x00\xc0\x7f"  # a NaN in FP32 and in FP16, same length
            request.raw_input_contents[0] = bytes(blob)


def test_malformed_requests_and_random_bytes_do_not_hurt_the_server(serve, models):
    server = serve()
    stub = stub_for(server, options=[("grpc.max_send_message_length", 64 << 20)])
    rng = np.random.default_rng(1234)
    codes: dict[str, int] = {}
    futures = []
    for i in range(2500):
        request, _ = tensor_request(model=str(rng.choice(["cloud_head", "cloud_raw"])),
                                    datatype=str(rng.choice(["FP16", "FP32"])), seed=i)
        mutate(rng, request)
        futures.append(stub.ModelInfer.future(request, timeout=10))
        if len(futures) == 64:
            _collect(futures, codes)
    # oversize messages, near and beyond the limits
    for size in (server.max_message_bytes + 1, 3 * server.max_message_bytes,
                 5 * server.max_message_bytes):
        request, _ = tensor_request()
        request.raw_input_contents[0] = bytes(size)
        futures.append(stub.ModelInfer.future(request, timeout=10))
    _collect(futures, codes)
    assert set(codes) <= {"OK", "INVALID_ARGUMENT", "RESOURCE_EXHAUSTED"}, codes
    assert codes["INVALID_ARGUMENT"] > 2000

    # undecodable protobuf bytes straight to the method
    raw = grpc.insecure_channel(server.address).unary_unary(
        "/inference.GRPCInferenceService/ModelInfer")
    undecodable = 0
    for _ in range(300):
        try:
            raw(rng.bytes(int(rng.integers(0, 2000))), timeout=5)
        except grpc.RpcError as e:
            # the server's lenient deserializer answers it (not gRPC's INTERNAL + traceback)
            assert e.code() == grpc.StatusCode.INVALID_ARGUMENT, e
            undecodable += 1

    # random bytes, HTTP/1 and broken HTTP/2 at the TCP port
    preface = b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n"
    payloads = [rng.bytes(int(rng.integers(1, 65536))) for _ in range(150)]
    payloads += [preface + rng.bytes(int(rng.integers(0, 4096))) for _ in range(100)]
    payloads += [b"GET / HTTP/1.1\r\nHost: x\r\n\r\n", b"", preface, preface * 50]
    for payload in payloads:
        with socket.create_connection(("127.0.0.1", server.port), timeout=2) as s:
            try:
                s.sendall(payload)
                s.settimeout(0.05)
                s.recv(65536)
            except OSError:
                pass  # the server may reset the connection: that is fine

    # and it still answers correctly
    request, arrays = tensor_request(seed=99)
    response = stub_for(server).ModelInfer(request, timeout=5)
    np.testing.assert_allclose(action_of(response), models["cloud_head"].run(arrays)["action"],
                               atol=1e-5)
    assert stub.ServerLive(pb.ServerLiveRequest(), timeout=5).live
    snap = server.snapshot()
    assert snap["errors"] == 0
    assert snap["rejects"]["invalid_argument"] == codes["INVALID_ARGUMENT"] + undecodable
    assert sum(snap["reject_causes"].values()) == snap["rejected"]


def _collect(futures: list, codes: dict[str, int]) -> None:
    for f in futures:
        try:
            response = f.result()
            out = action_of(response)
            assert out.shape[1] == 2 and np.isfinite(out).all()
            code = "OK"
        except grpc.RpcError as e:
            code = e.code().name
            if code == "INVALID_ARGUMENT":
                assert e.details(), "a rejection must say why"
        codes[code] = codes.get(code, 0) + 1
    futures.clear()
