"""Open Inference Protocol v2 tensors <-> numpy: decoding and validating what comes off the wire.

Everything a client sends is untrusted: a request is checked against the model's signature (names,
datatypes, shapes, byte counts, finite values) before any array is built, and nothing beyond
``numpy.frombuffer`` of the exact expected byte count is ever done with the payload.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import grpc
import numpy as np

from onboard.bundle import ModelSpec, TensorSpec
from onboard.cloud.oip import open_inference_grpc_pb2 as pb

# wire datatype -> little-endian numpy dtype
WIRE_DTYPES: dict[str, np.dtype] = {
    "FP32": np.dtype("<f4"), "FP16": np.dtype("<f2"), "INT64": np.dtype("<i8"),
}
MANIFEST_TO_WIRE = {"float32": "FP32", "float16": "FP16", "int64": "INT64"}
# Float graph inputs accept either float width on the wire and are cast; FP16 is the car's default.
ACCEPTED_WIRE = {"float32": ("FP32", "FP16"), "float16": ("FP16", "FP32"), "int64": ("INT64",)}
_GRAPH_DTYPES = {"float32": np.float32, "float16": np.float16, "int64": np.int64}
MODEL_VERSION = "1"


class InferError(Exception):
    """A request the server refuses; ``reason`` labels the metrics counter (a gRPC status
    family), ``cause`` what exactly was wrong (the log and ``reject_causes`` count by it)."""

    def __init__(self, code: grpc.StatusCode, message: str, reason: str = "invalid_argument",
                 cause: str | None = None):
        super().__init__(message)
        self.code = code
        self.message = message
        self.reason = reason
        self.cause = cause or reason


def invalid(message: str, cause: str = "invalid_argument") -> InferError:
    return InferError(grpc.StatusCode.INVALID_ARGUMENT, message, cause=cause)


@dataclass(frozen=True)
class Signature:
    """What one served model accepts and returns, derived from its bundle ModelSpec."""

    name: str
    inputs: tuple[TensorSpec, ...]
    outputs: tuple[TensorSpec, ...]

    @classmethod
    def from_spec(cls, name: str, spec: ModelSpec) -> Signature:
        for t in spec.inputs + spec.outputs:
            if t.shape[:1] != (-1,) or -1 in t.shape[1:]:
                raise ValueError(f"{name}: tensor '{t.name}' shape {list(t.shape)} must have a "
                                 "dynamic batch dimension first and fixed dimensions after it")
        return cls(name, spec.inputs, spec.outputs)

    @property
    def input_names(self) -> list[str]:
        return [t.name for t in self.inputs]

    @property
    def output_names(self) -> list[str]:
        return [t.name for t in self.outputs]

    @cached_property
    def input_table(self) -> dict[str, tuple[TensorSpec, tuple[str, ...], tuple[int, ...], type]]:
        """name -> (spec, accepted wire datatypes, dims after the batch, graph dtype): built once,
        so decoding a request does no per-request lookups beyond one dict access per tensor."""
        return {t.name: (t, ACCEPTED_WIRE[t.dtype], tuple(t.shape[1:]), _GRAPH_DTYPES[t.dtype])
                for t in self.inputs}

    def response_template(self, names: tuple[str, ...], rows: int) -> pb.ModelInferResponse:
        """A response with everything but the id and the tensor bytes (cached per outputs and
        rows: a handful per model), so answering costs one CopyFrom."""
        key = (names, rows)
        cache = self._templates
        if key not in cache:
            response = pb.ModelInferResponse(model_name=self.name, model_version=MODEL_VERSION)
            dims = {t.name: (MANIFEST_TO_WIRE[t.dtype], t.shape[1:]) for t in self.outputs}
            for name in names:
                wire, rest = dims[name]
                response.outputs.add(name=name, datatype=wire, shape=[rows, *rest])
            cache[key] = response
        return cache[key]

    @cached_property
    def _templates(self) -> dict[tuple[tuple[str, ...], int], pb.ModelInferResponse]:
        return {}

    def row_bytes(self, wire: str = "FP32") -> int:
        """Bytes of one batch row of all inputs on the wire."""
        return sum(math.prod(t.shape[1:]) * WIRE_DTYPES[wire].itemsize for t in self.inputs)


def decode_inputs(request: pb.ModelInferRequest, sig: Signature, max_batch: int
                  ) -> tuple[dict[str, np.ndarray], int]:
    """Validate the request's tensors against ``sig``; returns (feeds in graph dtypes, rows)."""
    inputs = request.inputs
    table = sig.input_table
    got = [t.name for t in inputs]
    if len(got) != len(table) or set(got) != table.keys():
        raise invalid(f"model '{sig.name}' takes inputs {sig.input_names}, got {got}", "input_names")
    raw = request.raw_input_contents
    if raw and len(raw) != len(inputs):
        raise invalid(f"raw_input_contents has {len(raw)} entries for {len(inputs)} "
                      "inputs: send one blob per input, in the order of 'inputs'", "raw_count")
    feeds: dict[str, np.ndarray] = {}
    rows = -1
    for i, tensor in enumerate(inputs):
        spec, accepted, dims, graph_dtype = table[tensor.name]
        datatype = tensor.datatype
        if datatype not in accepted:
            raise invalid(f"input '{tensor.name}': datatype {datatype!r} not accepted; "
                          f"send one of {list(accepted)}", "datatype")
        shape = tuple(tensor.shape)
        if shape[1:] != dims or len(shape) != len(spec.shape):
            raise invalid(f"input '{tensor.name}': shape {list(shape)} does not match "
                          f"{list(spec.shape)} (-1 is the batch)", "shape")
        if not 1 <= shape[0] <= max_batch:
            raise invalid(f"input '{tensor.name}': batch {shape[0]} outside 1..{max_batch} "
                          "(the server's max batch)", "batch")
        if rows not in (-1, shape[0]):
            raise invalid(f"input '{tensor.name}': batch {shape[0]} differs from the other "
                          f"inputs' {rows}", "batch")
        rows = shape[0]
        wire = WIRE_DTYPES[datatype]
        count = math.prod(shape)
        if raw:
            if tensor.HasField("contents"):
                raise invalid(f"input '{tensor.name}': both raw_input_contents and contents are "
                              "set; use one", "contents")
            blob = raw[i]  # bytes: immutable, so the array may keep it without a copy
            if len(blob) != count * wire.itemsize:
                raise invalid(f"input '{tensor.name}': {len(blob)} bytes of raw content, expected "
                              f"{count * wire.itemsize} ({list(shape)} x {datatype})",
                              "byte_count")
            array = np.frombuffer(blob, dtype=wire, count=count).reshape(shape)
        else:
            array = _typed_contents(tensor, wire, count, f"input '{tensor.name}'").reshape(shape)
        if array.dtype.kind == "f" and not np.isfinite(array).all():
            raise invalid(f"input '{tensor.name}': contains NaN or infinite values", "non_finite")
        feeds[tensor.name] = array.astype(graph_dtype, copy=False)
    return feeds, rows


def _typed_contents(tensor, wire: np.dtype, count: int, where: str) -> np.ndarray:
    if tensor.datatype == "FP32":
        values = tensor.contents.fp32_contents
    elif tensor.datatype == "INT64":
        values = tensor.contents.int64_contents
    else:
        raise invalid(f"{where}: {tensor.datatype} must be sent in raw_input_contents", "contents")
    if len(values) != count:
        raise invalid(f"{where}: {len(values)} values in contents, expected {count}", "contents")
    return np.asarray(values, dtype=wire)


def requested_outputs(request: pb.ModelInferRequest, sig: Signature) -> list[str]:
    if not request.outputs:
        return sig.output_names
    names = [o.name for o in request.outputs]
    unknown = [n for n in names if n not in sig.output_names]
    if unknown or len(set(names)) != len(names):
        raise invalid(f"requested outputs {names}: model '{sig.name}' has "
                      f"{sig.output_names} (each at most once)", "outputs")
    return names


def encode_response(request: pb.ModelInferRequest, sig: Signature, names: list[str],
                    outputs: dict[str, np.ndarray]) -> pb.ModelInferResponse:
    rows = len(outputs[names[0]])
    response = pb.ModelInferResponse()
    response.CopyFrom(sig.response_template(tuple(names), rows))
    response.id = request.id
    raw = response.raw_output_contents
    for out in response.outputs:
        raw.append(np.ascontiguousarray(outputs[out.name], dtype=WIRE_DTYPES[out.datatype]
                                        ).tobytes())
    return response


def tensor_metadata(specs: tuple[TensorSpec, ...]) -> list[pb.ModelMetadataResponse.TensorMetadata]:
    return [pb.ModelMetadataResponse.TensorMetadata(
        name=t.name, datatype=MANIFEST_TO_WIRE[t.dtype], shape=list(t.shape)) for t in specs]
