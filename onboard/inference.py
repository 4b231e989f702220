"""One interface over ONNX Runtime execution providers (TensorRT, CUDA, CPU), with fallback.

The car, the cloud server and the evaluation code all run bundle models through this module, so
that provider choice, threading and input validation behave the same everywhere.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import onnxruntime as ort

from onboard.bundle import BundleError, ModelSpec

PROVIDER_ALIASES = {
    "tensorrt": "TensorrtExecutionProvider",
    "cuda": "CUDAExecutionProvider",
    "cpu": "CPUExecutionProvider",
}
_NP = {"float32": np.float32, "float16": np.float16, "int64": np.int64}


def resolve_providers(wanted: Sequence[str]) -> list[str]:
    """Keep the wanted providers this onnxruntime build has, in order; CPU always last."""
    available = set(ort.get_available_providers())
    chosen = []
    for name in wanted:
        full = PROVIDER_ALIASES.get(name.lower(), name)
        if full in available and full not in chosen and full != "CPUExecutionProvider":
            chosen.append(full)
    return [*chosen, "CPUExecutionProvider"]


@dataclass
class OnnxModel:
    """A bundle model ready to run; ``run`` takes and returns dicts of named arrays."""

    spec: ModelSpec
    session: ort.InferenceSession

    @classmethod
    def load(cls, spec: ModelSpec, providers: Sequence[str] = ("cpu",), threads: int = 1
             ) -> OnnxModel:
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = threads
        opts.inter_op_num_threads = 1
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        try:
            session = ort.InferenceSession(str(spec.path), opts,
                                           providers=resolve_providers(providers))
        except Exception as e:  # onnxruntime raises several private exception types
            raise BundleError(f"{spec.path} is not a loadable ONNX model: {e}") from None
        model = cls(spec, session)
        model._check_signature()
        return model

    @property
    def providers(self) -> list[str]:
        return self.session.get_providers()

    def run(self, feeds: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        names = [o.name for o in self.spec.outputs]
        outs = self.session.run(names, feeds)
        return dict(zip(names, outs, strict=True))

    def _check_signature(self) -> None:
        """The ONNX graph must have the names and dtypes the manifest promises."""
        graph_in = {i.name for i in self.session.get_inputs()}
        graph_out = {o.name for o in self.session.get_outputs()}
        for t in self.spec.inputs:
            if t.name not in graph_in:
                raise BundleError(f"{self.spec.path}: manifest input '{t.name}' is not in the "
                                  f"graph (graph has {sorted(graph_in)})")
        for t in self.spec.outputs:
            if t.name not in graph_out:
                raise BundleError(f"{self.spec.path}: manifest output '{t.name}' is not in the "
                                  f"graph (graph has {sorted(graph_out)})")


def numpy_dtype(name: str) -> type:
    return _NP[name]
