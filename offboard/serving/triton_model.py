"""model.py for Triton's python backend: the exported ONNX under onnxruntime.

Copied by ``offboard export-triton --backend python`` into ``REPO/<model>/1/model.py``, beside
``model.onnx`` (FP16 inputs, FP32 outputs). For Triton builds without the onnxruntime backend
(e.g. the tritonserver bundled in nvidia-pytriton's wheel). Triton's dynamic batcher hands
``execute`` several requests at once: they run as one ONNX Runtime batch and the rows are split
back per request. Needs numpy and onnxruntime in the python backend's environment. Not imported
by the project itself (``triton_python_backend_utils`` exists only inside Triton).
"""

import json
import os

import numpy as np
import onnxruntime as ort
import triton_python_backend_utils as pb_utils


class TritonPythonModel:
    def initialize(self, args):
        config = json.loads(args["model_config"])
        self.inputs = [t["name"] for t in config["input"]]
        self.outputs = [t["name"] for t in config["output"]]
        path = os.path.join(args["model_repository"], args["model_version"], "model.onnx")
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = int(os.environ.get("UNILCD_ORT_THREADS", "1"))
        providers = ["CPUExecutionProvider"]
        if args.get("model_instance_kind") == "GPU":
            device = int(args.get("model_instance_device_id", 0))
            providers = [("CUDAExecutionProvider", {"device_id": device}), *providers]
        self.session = ort.InferenceSession(path, opts, providers=providers)

    def execute(self, requests):
        arrays = [{n: pb_utils.get_input_tensor_by_name(r, n).as_numpy() for n in self.inputs}
                  for r in requests]
        try:
            feeds = {n: np.concatenate([a[n] for a in arrays]) if len(arrays) > 1
                     else arrays[0][n] for n in self.inputs}
            outputs = self.session.run(self.outputs, feeds)
        except Exception as e:  # every request of the batch gets the error, the model lives on
            error = pb_utils.TritonError(f"onnxruntime failed: {e}")
            return [pb_utils.InferenceResponse(output_tensors=[], error=error) for _ in requests]
        responses = []
        start = 0
        for a in arrays:
            end = start + len(a[self.inputs[0]])
            tensors = [pb_utils.Tensor(n, np.ascontiguousarray(o[start:end]))
                       for n, o in zip(self.outputs, outputs)]  # noqa: B905 (py3.8 stubs)
            responses.append(pb_utils.InferenceResponse(output_tensors=tensors))
            start = end
        return responses
