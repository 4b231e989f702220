"""A learned router from an ONNX file plugs into the same interface; providers fall back to CPU."""

import numpy as np
import pytest
import torch

from onboard.bundle import ModelSpec, TensorSpec, sha256_file
from onboard.inference import resolve_providers
from onboard.loop.routers import ObservationLayout, OnnxRouter, RouterInput


def export_router(path, width, layout: ObservationLayout | None = None):
    """A linear 'router' that prefers the cloud when feature 0 is positive; its layout goes to
    the sidecar JSON beside it (features + local action + k = 4 by default)."""
    import json

    layout = layout or ObservationLayout(width - 2 - 12, 4)
    assert layout.width == width
    path.with_suffix(".json").write_text(json.dumps({"observation": layout.to_json()}))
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


def test_onnx_router_decides_from_its_layout(tmp_path):
    layout = ObservationLayout(4, history=2, local_action=True, network=True)
    spec = export_router(tmp_path / "router.onnx", layout.width, layout)
    router = OnnxRouter(spec, layout)
    hist = np.zeros((2, 3), np.float32)
    x = RouterInput(0.0, np.array([1, 0, 0, 0], np.float32), hist, None)
    assert router.decide(x)
    assert not router.decide(RouterInput(0.0, np.array([-1, 0, 0, 0], np.float32), hist, None))
    v = layout.vector(RouterInput(0.0, np.arange(4, dtype=np.float32), hist + 7, None,
                                  np.array([8, 9], np.float32), np.array([0.1, 0.2])))
    np.testing.assert_allclose(v, [0, 1, 2, 3, 8, 9, *[7] * 6, 0.1, 0.2], rtol=1e-6)
    with pytest.raises(ValueError, match="router input has 15 values"):
        router.decide(RouterInput(0.0, np.zeros(5, np.float32), hist, None))
    with pytest.raises(ValueError, match="takes 14 inputs but its layout"):
        OnnxRouter(spec, ObservationLayout(4, history=1))


def test_providers_keep_the_wanted_order_skip_missing_ones_and_end_with_cpu(monkeypatch):
    import onnxruntime as ort

    monkeypatch.setattr(ort, "get_available_providers",
                        lambda: ["CUDAExecutionProvider", "CPUExecutionProvider"])
    assert resolve_providers(["tensorrt", "cuda", "cpu"]) == ["CUDAExecutionProvider",
                                                              "CPUExecutionProvider"]
    assert resolve_providers(["tensorrt"]) == ["CPUExecutionProvider"]  # missing: skipped
    assert resolve_providers(["cpu", "cuda"]) == ["CUDAExecutionProvider", "CPUExecutionProvider"]
    assert resolve_providers([]) == ["CPUExecutionProvider"]


def test_a_router_onnx_file_outside_a_bundle(tmp_path):
    from onboard.bundle import BundleError
    from onboard.loop.routers import make_router

    layout = ObservationLayout(4, history=2, local_action=False)
    export_router(tmp_path / "mine.onnx", 10, layout)
    router = make_router("onnx", onnx_file=tmp_path / "mine.onnx")
    assert router.name == "onnx:mine" and router.width == 10 and router.layout == layout
    hist = np.zeros((2, 3), np.float32)
    assert router.decide(RouterInput(0.0, np.array([1, 0, 0, 0], np.float32), hist, None))
    (tmp_path / "mine.json").unlink()
    with pytest.raises(BundleError, match="has no mine.json beside it"):
        make_router("onnx", onnx_file=tmp_path / "mine.onnx")
    with pytest.raises(BundleError, match="does not exist"):
        make_router("onnx", onnx_file=tmp_path / "none.onnx")
    (tmp_path / "junk.onnx").write_bytes(b"not a model")
    with pytest.raises(BundleError, match="not an ONNX model"):
        make_router("onnx", onnx_file=tmp_path / "junk.onnx")


def test_a_decision_margin_asks_for_a_clearer_cloud_preference(tmp_path):
    import json

    from onboard.bundle import BundleError

    path = tmp_path / "router.onnx"
    layout = ObservationLayout(4, history=0, local_action=True)
    export_router(path, layout.width, layout)
    x = lambda f0: RouterInput(0.0, np.array([f0, 0, 0, 0], np.float32),  # noqa: E731
                               np.zeros((0, 3), np.float32), None)
    plain = OnnxRouter.from_file(path)
    assert plain.cloud_margin == 0.0 and plain.decide(x(1.0))  # logit gap 1.0 > 0
    side = path.with_suffix(".json")
    side.write_text(json.dumps({"observation": layout.to_json(),
                                "decision": {"cloud_logit_margin": 1.5}}))
    strict = OnnxRouter.from_file(path)
    assert strict.cloud_margin == 1.5
    assert not strict.decide(x(1.0)) and strict.decide(x(1.6))
    side.write_text(json.dumps({"observation": layout.to_json(),
                                "decision": {"cloud_logit_margin": "wide"}}))
    with pytest.raises(BundleError, match="router.json"):
        OnnxRouter.from_file(path)
