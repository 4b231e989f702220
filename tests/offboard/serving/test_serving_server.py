"""The v2 gRPC server: health, metadata, inference, validation, batching, deadlines, shedding."""

from __future__ import annotations

import threading
import time

import grpc
import numpy as np
import pytest

from onboard.cloud.oip import open_inference_grpc_pb2 as pb
from tests.offboard.serving.helpers import action_of, stub_for, tensor_request


def reference(models, name, arrays):
    return models[name].run(arrays)["action"]


def test_health_and_metadata(serve):
    server = serve()
    stub = stub_for(server)
    assert stub.ServerLive(pb.ServerLiveRequest()).live
    assert stub.ServerReady(pb.ServerReadyRequest()).ready
    assert stub.ModelReady(pb.ModelReadyRequest(name="cloud_head")).ready
    assert stub.ModelReady(pb.ModelReadyRequest(name="cloud_head", version="1")).ready
    assert not stub.ModelReady(pb.ModelReadyRequest(name="nope")).ready
    assert not stub.ModelReady(pb.ModelReadyRequest(name="cloud_head", version="7")).ready
    meta = stub.ServerMetadata(pb.ServerMetadataRequest())
    assert meta.name == "unilcd-offboard"
    m = stub.ModelMetadata(pb.ModelMetadataRequest(name="cloud_head"))
    assert [(t.name, t.datatype, list(t.shape)) for t in m.inputs] == [
        ("embedding", "FP32", [-1, 1, 24, 24]), ("goal", "FP32", [-1, 2])]
    assert [(t.name, list(t.shape)) for t in m.outputs] == [("action", [-1, 2])]
    assert m.versions == ["1"] and m.platform == "onnxruntime_onnx"
    assert m.properties["max_batch_size"] == "8"
    assert "FP16" in m.properties["accepted_input_datatypes"]
    with pytest.raises(grpc.RpcError) as e:
        stub.ModelMetadata(pb.ModelMetadataRequest(name="nope"))
    assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert "cloud_head" in e.value.details()


@pytest.mark.parametrize("model", ["cloud_head", "cloud_raw"])
@pytest.mark.parametrize("datatype", ["FP32", "FP16"])
def test_infer_matches_onnxruntime(serve, models, model, datatype):
    server = serve()
    request, arrays = tensor_request(model, datatype, rows=3)
    request.id = "abc"
    response = stub_for(server).ModelInfer(request, timeout=5)
    assert response.model_name == model and response.id == "abc"
    np.testing.assert_allclose(action_of(response), reference(models, model, arrays), atol=1e-5)


def test_typed_fp32_contents_are_accepted(serve, models):
    server = serve()
    request, arrays = tensor_request("cloud_head", "FP32")
    for t, name in zip(request.inputs, ["embedding", "goal"], strict=True):
        t.contents.fp32_contents.extend(arrays[name].ravel().tolist())
    del request.raw_input_contents[:]
    response = stub_for(server).ModelInfer(request, timeout=5)
    np.testing.assert_allclose(action_of(response), reference(models, "cloud_head", arrays),
                               atol=1e-5)


def _mutations():
    """(name, mutate(request), expected words in the message)."""

    def set_(attr, value):
        return lambda r: setattr(r, attr, value)

    def inp(i, **kw):
        def f(r):
            for k, v in kw.items():
                if k == "shape":
                    del r.inputs[i].shape[:]
                    r.inputs[i].shape.extend(v)
                else:
                    setattr(r.inputs[i], k, v)
        return f

    def raw(i, blob):
        def f(r):
            r.raw_input_contents[i] = blob
        return f

    nan = np.full((1, 2), np.nan, "<f2").tobytes()
    return [
        ("unknown model", set_("model_name", "resnet"), "unknown model"),
        ("bad version", set_("model_version", "2"), "version"),
        ("wrong input name", inp(0, name="emb"), "takes inputs"),
        ("duplicate input", inp(1, name="embedding"), "takes inputs"),
        ("missing input", lambda r: (r.inputs.pop(), r.raw_input_contents.pop()), "takes inputs"),
        ("extra input", lambda r: (r.inputs.add(name="extra", datatype="FP16", shape=[1]),
                                   r.raw_input_contents.append(b"\0\0")), "takes inputs"),
        ("bad dtype", inp(1, datatype="FP64"), "datatype"),
        ("int dtype", inp(1, datatype="INT64"), "datatype"),
        ("wrong rank", inp(0, shape=[1, 24, 24]), "shape"),
        ("wrong dim", inp(0, shape=[1, 1, 24, 23]), "shape"),
        ("zero batch", inp(0, shape=[0, 1, 24, 24]), "batch"),
        ("negative batch", inp(0, shape=[-1, 1, 24, 24]), "batch"),
        ("batch over max", inp(0, shape=[9, 1, 24, 24]), "batch"),
        ("batch mismatch", inp(1, shape=[2, 2]), "differs"),
        ("short bytes", raw(0, b"\0" * 1151), "bytes"),
        ("long bytes", raw(0, b"\0" * 1153), "bytes"),
        ("missing raw", lambda r: r.raw_input_contents.pop(), "raw_input_contents"),
        ("raw and contents", lambda r: r.inputs[1].contents.fp32_contents.extend([0, 0]),
         "both"),
        ("nan", raw(1, nan), "NaN"),
        ("fp16 typed", lambda r: r.ClearField("raw_input_contents"), "raw_input_contents"),
        ("unknown output", lambda r: r.outputs.add(name="logits"), "requested outputs"),
    ]


@pytest.mark.parametrize("name,mutate,words", _mutations(), ids=[m[0] for m in _mutations()])
def test_bad_requests_get_invalid_argument_with_a_message(serve, name, mutate, words):
    server = serve()
    stub = stub_for(server)
    request, _ = tensor_request()
    mutate(request)
    with pytest.raises(grpc.RpcError) as e:
        stub.ModelInfer(request, timeout=5)
    assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT, e.value.details()
    assert words in e.value.details()
    good, _ = tensor_request()
    assert stub.ModelInfer(good, timeout=5).outputs[0].name == "action"
    assert server.snapshot()["rejects"]["invalid_argument"] == 1


def test_oversize_messages(serve):
    server = serve()
    stub = stub_for(server, options=[("grpc.max_send_message_length", 64 << 20)])
    request, _ = tensor_request()
    request.raw_input_contents[0] = b"\0" * (server.max_message_bytes + 1)
    with pytest.raises(grpc.RpcError) as e:
        stub.ModelInfer(request, timeout=5)
    assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert "at most" in e.value.details()
    request.raw_input_contents[0] = b"\0" * (server.max_message_bytes * 5)
    with pytest.raises(grpc.RpcError) as e:  # beyond gRPC's own hard cap
        stub.ModelInfer(request, timeout=5)
    assert e.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
    good, _ = tensor_request()
    assert stub.ModelInfer(good, timeout=5).outputs


def test_requests_from_many_clients_are_batched(serve):
    server = serve(slow_s=0.1, max_batch=8)
    stub = stub_for(server)
    errors = []

    def one(seed):
        try:
            stub.ModelInfer(tensor_request(seed=seed)[0], timeout=10)
        except grpc.RpcError as e:
            errors.append(e)

    threads = [threading.Thread(target=one, args=(i,)) for i in range(9)]
    threads[0].start()
    time.sleep(0.03)  # the first one is running; the other 8 queue behind it
    for t in threads[1:]:
        t.start()
    for t in threads:
        t.join(10)
    assert not errors
    m = server.snapshot()["models"]["cloud_head"]
    assert m["rows"] == 9
    assert m["batches"] <= 3 and max(int(k) for k in m["batch_sizes"]) >= 4, m


def test_deadline_expired_work_is_dropped_not_computed(serve):
    server = serve(slow_s=0.4, max_batch=1)
    stub = stub_for(server)
    first = stub.ModelInfer.future(tensor_request(seed=1)[0], timeout=10)
    time.sleep(0.05)
    with pytest.raises(grpc.RpcError) as e:
        stub.ModelInfer(tensor_request(seed=2)[0], timeout=0.1)
    assert e.value.code() == grpc.StatusCode.DEADLINE_EXCEEDED
    assert first.result().outputs
    time.sleep(0.1)
    snap = server.snapshot()
    assert snap["rejects"]["expired"] == 1 and snap["rejects"]["cancelled"] == 0
    assert snap["models"]["cloud_head"]["rows"] == 1  # only the first request was computed


def test_load_is_shed_with_resource_exhausted(serve):
    server = serve(slow_s=0.2, max_batch=1, max_queue=2)
    stub = stub_for(server)
    futures = [stub.ModelInfer.future(tensor_request(seed=i)[0], timeout=10) for i in range(8)]
    codes = []
    for f in futures:
        try:
            f.result()
            codes.append(grpc.StatusCode.OK)
        except grpc.RpcError as e:
            codes.append(e.code())
    assert codes.count(grpc.StatusCode.RESOURCE_EXHAUSTED) >= 4
    assert codes.count(grpc.StatusCode.OK) >= 2
    assert set(codes) <= {grpc.StatusCode.OK, grpc.StatusCode.RESOURCE_EXHAUSTED}
    snap = server.snapshot()
    assert snap["rejects"]["queue_full"] == codes.count(grpc.StatusCode.RESOURCE_EXHAUSTED)
    assert stub.ModelInfer(tensor_request()[0], timeout=5).outputs


def test_binds_loopback_by_default(serve):
    server = serve()
    assert server.address.startswith("127.0.0.1:")


def test_metrics_service(serve):
    from onboard.cloud.oip import serving_metrics_pb2 as mpb
    from onboard.cloud.oip import serving_metrics_pb2_grpc as mpb_grpc

    server = serve()
    stub = stub_for(server)
    for i in range(3):
        stub.ModelInfer(tensor_request(seed=i)[0], timeout=5)
    channel = grpc.insecure_channel(server.address)
    import json

    snap = json.loads(mpb_grpc.ServingMetricsStub(channel).GetMetrics(mpb.MetricsRequest()).json)
    assert snap["requests"] == 3 and snap["ok"] == 3 and snap["batches"] == 3
    assert snap["mean_batch"] == 1.0 and snap["latency"]["count"] == 3
    assert snap["latency"]["p50_ms"] > 0
    assert snap["server"]["max_batch"] == 8
