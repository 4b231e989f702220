"""Helpers for the serving and cloud-client tests (fixtures are in conftest.py beside this)."""

from __future__ import annotations

import time

import grpc
import numpy as np

from offboard.serving.server import InferenceServer, ServedModel, ServerConfig
from onboard.cloud.oip import open_inference_grpc_pb2 as pb
from onboard.cloud.oip import open_inference_grpc_pb2_grpc as pb_grpc

EMB_SHAPE = (1, 24, 24)
IMAGE_SHAPE = (3, 96, 96)


def start_server(models: dict[str, ServedModel], slow_s: float = 0.0, **config
                 ) -> InferenceServer:
    """A started server on a free port (``slow_s``: each batch takes at least that long)."""
    if slow_s:
        models = {k: slowed(m, slow_s) for k, m in models.items()}
    config.setdefault("port", 0)
    config.setdefault("log_every_s", 0)
    return InferenceServer(models, ServerConfig(**config)).start()


def slowed(model: ServedModel, seconds: float) -> ServedModel:
    """The same model, taking at least ``seconds`` per batch (to make queues form)."""

    def run(feeds):
        time.sleep(seconds)
        return model.run(feeds)

    return ServedModel(model.name, model.spec, run)


def stub_for(server: InferenceServer, **channel_kw) -> pb_grpc.GRPCInferenceServiceStub:
    channel = grpc.insecure_channel(server.address, **channel_kw)
    return pb_grpc.GRPCInferenceServiceStub(channel)


def tensor_request(model: str = "cloud_head", datatype: str = "FP16", rows: int = 1,
                   seed: int = 0) -> tuple[pb.ModelInferRequest, dict[str, np.ndarray]]:
    """A valid request and the float32 arrays it carries."""
    rng = np.random.default_rng(seed)
    first = ("embedding", EMB_SHAPE) if model == "cloud_head" else ("image", IMAGE_SHAPE)
    wire = np.dtype("<f2") if datatype == "FP16" else np.dtype("<f4")
    arrays = {}
    request = pb.ModelInferRequest(model_name=model)
    for name, shape in (first, ("goal", (2,))):
        array = rng.uniform(-1, 1, (rows, *shape)).astype(wire)
        arrays[name] = array.astype(np.float32)
        t = request.inputs.add(name=name, datatype=datatype, shape=list(array.shape))
        assert t.name == name
        request.raw_input_contents.append(array.tobytes())
    return request, arrays


def action_of(response: pb.ModelInferResponse) -> np.ndarray:
    out = response.outputs[0]
    assert out.name == "action" and out.datatype == "FP32"
    return np.frombuffer(response.raw_output_contents[0], "<f4").reshape(list(out.shape))


def metrics_of(server: InferenceServer) -> dict:
    return server.snapshot()
