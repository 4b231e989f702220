"""A learned router from an ONNX file plugs into the same interface; providers fall back to CPU."""

import numpy as np
import pytest
import torch

from onboard.bundle import ModelSpec, TensorSpec, sha256_file
from onboard.inference import resolve_providers
from onboard.routers import OnnxRouter, RouterInput


def export_router(path, width):
    """A linear 'router' that prefers the cloud when feature 0 is positive."""
    lin = torch.nn.Linear(width, 2)
    with torch.no_grad():
        lin.weight.zero_()
        lin.bias.zero_()
        lin.weight[1, 0] = 1.0
    torch.onnx.export(lin, (torch.zeros(1, width),), str(path), input_names=["features"],
                      output_names=["logits"], dynamic_axes={"features": {0: "b"}},
                      dynamo=False)
    return ModelSpec("router", path, sha256_file(path), (TensorSpec("features", (-1, width),
                                                                     "float32"),),
                     (TensorSpec("logits", (-1, 2), "float32"),))


def test_onnx_router_decides_from_features_and_history(tmp_path):
    spec = export_router(tmp_path / "router.onnx", 4 + 3 * 2)
    router = OnnxRouter(spec)
    hist = np.zeros((2, 3), np.float32)
    assert router.decide(RouterInput(0.0, np.array([1, 0, 0, 0], np.float32), hist, None))
    assert not router.decide(RouterInput(0.0, np.array([-1, 0, 0, 0], np.float32), hist, None))
    with pytest.raises(ValueError, match="expects 10 features"):
        router.decide(RouterInput(0.0, np.zeros(5, np.float32), hist, None))


def test_providers_fall_back_to_cpu():
    assert resolve_providers(["tensorrt", "cuda", "cpu"])[-1] == "CPUExecutionProvider"
    assert resolve_providers(["tensorrt"]) == [p for p in resolve_providers(["tensorrt"])
                                               if p in ("TensorrtExecutionProvider",
                                                        "CPUExecutionProvider")]
    assert resolve_providers([]) == ["CPUExecutionProvider"]
