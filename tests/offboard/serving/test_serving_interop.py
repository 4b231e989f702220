"""The stock tritonclient talks to our server; our stubs match Triton's; auth and TLS."""

from __future__ import annotations

import json

import grpc
import numpy as np
import pytest
import tritonclient.grpc as tc
from tritonclient.utils import InferenceServerException

from offboard.serving.tls import make_self_signed
from onboard.cloud.oip import open_inference_grpc_pb2 as pb
from onboard.cloud.oip import open_inference_grpc_pb2_grpc as pb_grpc
from onboard.cloud.oip import serving_metrics_pb2 as mpb
from onboard.cloud.oip import serving_metrics_pb2_grpc as mpb_grpc
from tests.offboard.serving.helpers import action_of, tensor_request

TOKEN = "s3cret-token"


def triton_inputs(datatype: str, seed: int = 0):
    rng = np.random.default_rng(seed)
    np_type = np.float16 if datatype == "FP16" else np.float32
    emb = rng.uniform(-1, 1, (2, 1, 24, 24)).astype(np_type)
    goal = rng.uniform(-1, 1, (2, 2)).astype(np_type)
    inputs = [tc.InferInput("embedding", list(emb.shape), datatype),
              tc.InferInput("goal", list(goal.shape), datatype)]
    inputs[0].set_data_from_numpy(emb)
    inputs[1].set_data_from_numpy(goal)
    return inputs, {"embedding": emb.astype(np.float32), "goal": goal.astype(np.float32)}


@pytest.mark.parametrize("datatype", ["FP32", "FP16"])
def test_tritonclient_interop(serve, models, datatype):
    server = serve()
    client = tc.InferenceServerClient(server.address)
    assert client.is_server_live() and client.is_server_ready()
    assert client.is_model_ready("cloud_head")
    meta = client.get_model_metadata("cloud_head", as_json=True)
    assert [i["name"] for i in meta["inputs"]] == ["embedding", "goal"]
    assert meta["outputs"][0]["shape"] == ["-1", "2"]
    assert client.get_server_metadata().name == "unilcd-offboard"
    inputs, arrays = triton_inputs(datatype)
    result = client.infer("cloud_head", inputs,
                          outputs=[tc.InferRequestedOutput("action")], request_id="42")
    assert result.get_response().id == "42"
    np.testing.assert_allclose(result.as_numpy("action"),
                               models["cloud_head"].run(arrays)["action"], atol=1e-5)
    client.close()


def test_tritonclient_sees_invalid_argument(serve):
    server = serve()
    client = tc.InferenceServerClient(server.address)
    bad = tc.InferInput("embedding", [1, 1, 24, 23], "FP32")
    bad.set_data_from_numpy(np.zeros((1, 1, 24, 23), np.float32))
    goal = tc.InferInput("goal", [1, 2], "FP32")
    goal.set_data_from_numpy(np.zeros((1, 2), np.float32))
    with pytest.raises(InferenceServerException) as e:
        client.infer("cloud_head", [bad, goal])
    assert "INVALID_ARGUMENT" in str(e.value.status()) and "shape" in e.value.message()


def test_our_messages_are_wire_compatible_with_tritons():
    from tritonclient.grpc import service_pb2 as triton

    for name, ours in pb.DESCRIPTOR.message_types_by_name.items():
        theirs = triton.DESCRIPTOR.message_types_by_name[name]
        _same_fields(ours, theirs)
    ours_svc = pb.DESCRIPTOR.services_by_name["GRPCInferenceService"]
    theirs_svc = triton.DESCRIPTOR.services_by_name["GRPCInferenceService"]
    assert ours_svc.full_name == "inference.GRPCInferenceService"
    for method in ours_svc.methods:
        other = theirs_svc.methods_by_name[method.name]
        assert method.input_type.full_name == other.input_type.full_name
        assert method.output_type.full_name == other.output_type.full_name


def _same_fields(ours, theirs) -> None:
    theirs_fields = {f.number: f for f in theirs.fields}
    for f in ours.fields:
        if f.number not in theirs_fields:
            assert (ours.name, f.name) == ("ModelMetadataResponse", "properties")  # OIP only
            continue
        t = theirs_fields[f.number]
        assert (f.name, f.type) == (t.name, t.type), (ours.full_name, f.name)
        assert f.is_repeated == t.is_repeated, (ours.full_name, f.name)
        if f.message_type is not None:
            _same_fields(f.message_type, t.message_type)


@pytest.fixture
def token_server(serve):
    return serve(tokens=(TOKEN, "other-car"))


@pytest.mark.parametrize("header,ok", [
    (None, False),
    (("authorization", "Bearer wrong"), False),
    (("authorization", TOKEN), False),  # no "Bearer " scheme
    (("authorization", f"Bearer {TOKEN}"), True),
    (("authorization", "Bearer other-car"), True),
])
def test_bearer_token_auth(token_server, header, ok):
    stub = pb_grpc.GRPCInferenceServiceStub(grpc.insecure_channel(token_server.address))
    metadata = [header] if header else None
    request, _ = tensor_request()
    calls = [lambda: stub.ServerLive(pb.ServerLiveRequest(), metadata=metadata, timeout=5),
             lambda: stub.ModelInfer(request, metadata=metadata, timeout=5),
             lambda: mpb_grpc.ServingMetricsStub(grpc.insecure_channel(token_server.address))
             .GetMetrics(mpb.MetricsRequest(), metadata=metadata, timeout=5)]
    for call in calls:
        if ok:
            call()
        else:
            with pytest.raises(grpc.RpcError) as e:
                call()
            assert e.value.code() == grpc.StatusCode.UNAUTHENTICATED
            assert "Bearer" in e.value.details()
    assert token_server.snapshot()["rejects"]["unauthenticated"] == (0 if ok else 3)


def test_tritonclient_with_token(token_server, models):
    client = tc.InferenceServerClient(token_server.address)
    inputs, arrays = triton_inputs("FP16")
    with pytest.raises(InferenceServerException):
        client.infer("cloud_head", inputs)
    result = client.infer("cloud_head", inputs, headers={"authorization": f"Bearer {TOKEN}"})
    np.testing.assert_allclose(result.as_numpy("action"),
                               models["cloud_head"].run(arrays)["action"], atol=1e-5)


def test_tls_round_trip(serve, tmp_path, models):
    cert, key = make_self_signed(tmp_path)
    server = serve(tls_cert=cert, tls_key=key, tokens=(TOKEN,))
    creds = grpc.ssl_channel_credentials(cert.read_bytes())
    channel = grpc.secure_channel(f"localhost:{server.port}", creds)
    stub = pb_grpc.GRPCInferenceServiceStub(channel)
    request, arrays = tensor_request()
    response = stub.ModelInfer(request, metadata=[("authorization", f"Bearer {TOKEN}")],
                               timeout=10)
    np.testing.assert_allclose(action_of(response), models["cloud_head"].run(arrays)["action"],
                               atol=1e-5)
    # plaintext to a TLS port fails; so does a client that does not trust the certificate
    plain = pb_grpc.GRPCInferenceServiceStub(grpc.insecure_channel(server.address))
    with pytest.raises(grpc.RpcError) as e:
        plain.ServerLive(pb.ServerLiveRequest(), timeout=2)
    assert e.value.code() == grpc.StatusCode.UNAVAILABLE
    other_cert, _ = make_self_signed(tmp_path / "other")
    stranger = pb_grpc.GRPCInferenceServiceStub(grpc.secure_channel(
        f"localhost:{server.port}", grpc.ssl_channel_credentials(other_cert.read_bytes())))
    with pytest.raises(grpc.RpcError) as e:
        stranger.ServerLive(pb.ServerLiveRequest(), timeout=2)
    assert e.value.code() == grpc.StatusCode.UNAVAILABLE
    # tritonclient over TLS too
    client = tc.InferenceServerClient(f"localhost:{server.port}", ssl=True,
                                      root_certificates=str(cert))
    assert client.is_server_live(headers={"authorization": f"Bearer {TOKEN}"})
    snap = json.loads(mpb_grpc.ServingMetricsStub(channel).GetMetrics(
        mpb.MetricsRequest(), metadata=[("authorization", f"Bearer {TOKEN}")]).json)
    assert snap["server"]["tls"] and snap["server"]["auth"]
