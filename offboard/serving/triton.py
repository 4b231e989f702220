"""``offboard export-triton``: a Triton model repository that serves what ``offboard serve`` serves.

One folder per served model (``cloud_head``, and ``cloud_raw`` if the bundle has it), with the
same model names, tensor names and dims as the bundled server (docs/serving.md), so that a car
profile's ``cloud.address`` can point at either server unchanged::

    REPO/
      cloud_head/config.pbtxt
      cloud_head/1/model.onnx        # the bundle's graph behind a Cast: FP16 inputs, FP32 out
      cloud_head/1/model.py          # --backend python only: the same ONNX under onnxruntime
      unilcd_export.json             # provenance: the bundle's sha256 and the files written

Why the Cast: Triton checks a request's datatype against config.pbtxt and does not cast, and its
onnxruntime backend refuses a config whose datatype differs from the graph's. The car sends FP16
(docs/serving.md), so the exported graph takes FP16 and casts to FP32 first, exactly what
``offboard serve`` does on receipt; the export checks that both graphs give the same actions.

Every config.pbtxt is built as Triton's own ``ModelConfig`` protobuf (tritonclient ships it),
written with ``text_format`` and parsed back and checked before the repository appears; the
repository is written to a temporary folder and renamed into place at the end, so a failed
export leaves nothing behind.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from offboard.serving.export_common import ExportError
from offboard.serving.protocol import MODEL_VERSION, Signature
from offboard.serving.server import SERVED_KINDS
from onboard.bundle import Bundle, BundleError, ModelSpec, load_bundle, sha256_file

BACKENDS = ("onnxruntime", "python")
ONNX_PLATFORM = "onnxruntime_onnx"
MODEL_FILE = "model.onnx"
PYTHON_FILE = "model.py"
PROVENANCE_FILE = "unilcd_export.json"
CONFIG_FILE = "config.pbtxt"
# the same defaults as `offboard serve` (offboard/serving/server.py ServerConfig)
DEFAULT_MAX_BATCH = 8
DEFAULT_MAX_QUEUE = 128
DEFAULT_QUEUE_DELAY_US = 0  # `serve --max-delay-ms 0`: run at once with what has queued
_WIRE_TYPE = "TYPE_FP16"  # inputs, as the car sends them
_OUTPUT_TYPE = "TYPE_FP32"


@dataclass(frozen=True)
class TritonOptions:
    backend: str = "onnxruntime"
    max_batch: int = DEFAULT_MAX_BATCH
    queue_delay_us: int = DEFAULT_QUEUE_DELAY_US
    max_queue: int = DEFAULT_MAX_QUEUE
    instances: int = 1
    gpu: bool = False

    def validate(self) -> None:
        if self.backend not in BACKENDS:
            raise ExportError(f"unknown backend {self.backend!r}; choose from {list(BACKENDS)}")
        for name in ("max_batch", "max_queue", "instances"):
            if getattr(self, name) < 1:
                raise ExportError(f"--{name.replace('_', '-')} must be >= 1, got "
                                  f"{getattr(self, name)}")
        if self.queue_delay_us < 0:
            raise ExportError(f"--queue-delay-us must be >= 0, got {self.queue_delay_us}")


@dataclass
class ExportResult:
    repo: Path
    models: dict[str, dict[str, Any]] = field(default_factory=dict)
    provenance: dict[str, Any] = field(default_factory=dict)


def model_config_pb2():
    """Triton's ModelConfig protobuf module (from tritonclient), or a clear error."""
    try:
        from tritonclient.grpc import model_config_pb2
    except ImportError as e:
        raise ExportError("export-triton needs Triton's ModelConfig protobuf from tritonclient: "
                          "pip install 'unilcd-rc[triton]' (or 'tritonclient[grpc]') "
                          f"({e})") from None
    return model_config_pb2


def served_specs(bundle: Bundle) -> dict[str, ModelSpec]:
    """The bundle's models that `offboard serve` serves; a bundle without a cloud head fails."""
    if "cloud_head" not in bundle.models:
        have = ", ".join(sorted(bundle.models)) or "none"
        raise ExportError(f"bundle {bundle.root} has no cloud_head (it has: {have}); "
                          "nothing to serve in the cloud: export one with `offboard export`")
    return {k: bundle.models[k] for k in SERVED_KINDS if k in bundle.models}


def preferred_batch_sizes(max_batch: int) -> list[int]:
    """Powers of two from 2 up to max_batch, and max_batch: the sizes a fleet's load fills."""
    sizes = {max_batch}
    size = 2
    while size < max_batch:
        sizes.add(size)
        size *= 2
    return sorted(s for s in sizes if s > 1)


def build_config(name: str, sig: Signature, options: TritonOptions):
    """The ModelConfig message of one served model."""
    mc = model_config_pb2()
    config = mc.ModelConfig(name=name, max_batch_size=options.max_batch)
    if options.backend == "python":
        config.backend = "python"
    else:
        config.platform = ONNX_PLATFORM
    for spec in sig.inputs:
        config.input.add(name=spec.name, data_type=mc.DataType.Value(_WIRE_TYPE),
                         dims=list(spec.shape[1:]))
    for spec in sig.outputs:
        config.output.add(name=spec.name, data_type=mc.DataType.Value(_OUTPUT_TYPE),
                          dims=list(spec.shape[1:]))
    batching = config.dynamic_batching
    batching.preferred_batch_size.extend(preferred_batch_sizes(options.max_batch))
    batching.max_queue_delay_microseconds = options.queue_delay_us
    batching.default_queue_policy.max_queue_size = options.max_queue
    batching.default_queue_policy.timeout_action = mc.ModelQueuePolicy.REJECT
    kind = mc.ModelInstanceGroup.KIND_GPU if options.gpu else mc.ModelInstanceGroup.KIND_CPU
    config.instance_group.add(count=options.instances, kind=kind)
    return config


def config_text(config) -> str:
    from google.protobuf import text_format

    return text_format.MessageToString(config)


def parse_config(text: str, where: str = CONFIG_FILE):
    """Parse config.pbtxt text as Triton's ModelConfig (ExportError naming the problem)."""
    from google.protobuf import text_format

    mc = model_config_pb2()
    config = mc.ModelConfig()
    try:
        text_format.Parse(text, config)
    except text_format.ParseError as e:
        raise ExportError(f"{where} is not a valid Triton ModelConfig: {e}") from None
    return config


def check_config(config, name: str, sig: Signature, options: TritonOptions,
                 where: str = CONFIG_FILE) -> None:
    """What Triton and the car both need from a served model's config (ExportError otherwise)."""
    mc = model_config_pb2()
    problems = []
    if config.name != name:
        problems.append(f"name is {config.name!r}, the folder is {name!r}")
    if options.backend == "python":
        if config.backend != "python" or config.platform:
            problems.append("the python backend needs backend: \"python\" and no platform")
    elif config.platform != ONNX_PLATFORM:
        problems.append(f"platform is {config.platform!r}, expected {ONNX_PLATFORM!r}")
    if config.max_batch_size < 1:
        problems.append(f"max_batch_size is {config.max_batch_size}, must be >= 1")
    for label, got, want, dtype in (("input", config.input, sig.inputs, _WIRE_TYPE),
                                    ("output", config.output, sig.outputs, _OUTPUT_TYPE)):
        have = [(t.name, mc.DataType.Name(t.data_type), list(t.dims)) for t in got]
        expect = [(t.name, dtype, list(t.shape[1:])) for t in want]
        if have != expect:
            problems.append(f"{label}s are {have}, expected {expect}")
    if not config.HasField("dynamic_batching"):
        problems.append("no dynamic_batching")
    elif any(not 1 <= s <= config.max_batch_size
             for s in config.dynamic_batching.preferred_batch_size):
        problems.append(f"preferred_batch_size {list(config.dynamic_batching.preferred_batch_size)}"
                        f" outside 1..max_batch_size {config.max_batch_size}")
    groups = list(config.instance_group)
    if not groups or any(g.count < 1 for g in groups):
        problems.append("instance_group needs a count >= 1")
    if problems:
        raise ExportError(f"{where}: " + "; ".join(problems))


def cast_inputs_to_fp16(source: Path, dest: Path) -> None:
    """Write ``source`` ONNX with its float32 inputs taken as float16 and cast to float32 first
    (names unchanged), so that Triton accepts FP16 requests as the car sends them."""
    import onnx
    from onnx import TensorProto, helper

    model = onnx.load(str(source))
    graph = model.graph
    casts = []
    for inp in graph.input:
        elem = inp.type.tensor_type.elem_type
        if elem != TensorProto.FLOAT:
            raise ExportError(f"{source}: input '{inp.name}' is not float32 (ONNX type {elem})")
        inner = f"{inp.name}__fp32"
        for node in graph.node:
            node.input[:] = [inner if x == inp.name else x for x in node.input]
        for out in graph.output:  # an input passed straight through (not the case here)
            if out.name == inp.name:
                raise ExportError(f"{source}: input '{inp.name}' is also an output")
        inp.type.tensor_type.elem_type = TensorProto.FLOAT16
        casts.append(helper.make_node("Cast", [inp.name], [inner], to=TensorProto.FLOAT,
                                      name=f"{inp.name}_to_fp32"))
    nodes = casts + list(graph.node)
    del graph.node[:]
    graph.node.extend(nodes)
    onnx.checker.check_model(model)
    onnx.save(model, str(dest))


def check_same_actions(original: Path, exported: Path, sig: Signature, rows: int = 3,
                       seed: int = 0) -> float:
    """Run both graphs on the same FP16-representable inputs: the exported graph (FP16 in) must
    give what the bundled server gives (FP16 cast to FP32 on receipt). Returns the max gap."""
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    a = ort.InferenceSession(str(original), opts, providers=["CPUExecutionProvider"])
    b = ort.InferenceSession(str(exported), opts, providers=["CPUExecutionProvider"])
    rng = np.random.default_rng(seed)
    half = {t.name: rng.standard_normal((rows, *t.shape[1:])).astype(np.float16)
            for t in sig.inputs}
    want = a.run(None, {k: v.astype(np.float32) for k, v in half.items()})
    got = b.run(None, half)
    gap = max(float(np.max(np.abs(w - g))) for w, g in zip(want, got, strict=True))
    if gap > 1e-6:
        raise ExportError(f"{exported}: the FP16-input graph differs from {original} by {gap}")
    return gap


def python_model_source() -> str:
    """model.py for Triton's python backend (read from offboard/serving/triton_model.py)."""
    return (Path(__file__).with_name("triton_model.py")).read_text()


def export_triton(models_dir: str | Path, out: str | Path,
                  options: TritonOptions | None = None) -> ExportResult:
    """Write the Triton repository of the bundle at ``models_dir`` to ``out`` (a new folder)."""
    options = options or TritonOptions()
    options.validate()
    out = Path(out)
    if out.exists():
        raise ExportError(f"{out} already exists; choose a new --out (nothing was written)")
    try:
        bundle = load_bundle(models_dir)
    except BundleError as e:
        raise ExportError(str(e)) from None
    specs = served_specs(bundle)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        result = _write_repository(bundle, specs, tmp, options)
        check_repository(tmp, bundle, options)
        os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    result.repo = out
    return result


def _write_repository(bundle: Bundle, specs: dict[str, ModelSpec], repo: Path,
                      options: TritonOptions) -> ExportResult:
    result = ExportResult(repo)
    for name, spec in specs.items():
        sig = Signature.from_spec(name, spec)
        version = repo / name / MODEL_VERSION
        version.mkdir(parents=True)
        onnx_path = version / MODEL_FILE
        cast_inputs_to_fp16(spec.path, onnx_path)
        gap = check_same_actions(spec.path, onnx_path, sig)
        if options.backend == "python":
            (version / PYTHON_FILE).write_text(python_model_source())
        header = (f"# {name}: written by `offboard export-triton` from bundle "
                  f"'{bundle.name}', {spec.path.name} sha256 {spec.sha256}\n")
        (repo / name / CONFIG_FILE).write_text(
            header + config_text(build_config(name, sig, options)))
        result.models[name] = {
            "source": spec.path.name, "source_sha256": spec.sha256,
            "model_onnx_sha256": sha256_file(onnx_path), "max_abs_gap_vs_source": gap,
            "inputs": {t.name: [-1, *t.shape[1:]] for t in sig.inputs},
            "outputs": {t.name: [-1, *t.shape[1:]] for t in sig.outputs}}
    result.provenance = {
        "format": "unilcd-triton-export/1",
        "bundle": str(Path(bundle.root).resolve()),
        "bundle_name": bundle.name,
        "bundle_manifest_sha256": sha256_file(Path(bundle.root) / "manifest.json"),
        "backend": options.backend,
        "max_batch": options.max_batch, "queue_delay_us": options.queue_delay_us,
        "max_queue": options.max_queue, "instances": options.instances,
        "instance_kind": "KIND_GPU" if options.gpu else "KIND_CPU",
        "input_datatype": "FP16", "models": result.models}
    (repo / PROVENANCE_FILE).write_text(json.dumps(result.provenance, indent=1) + "\n")
    return result


def check_repository(repo: str | Path, bundle: Bundle, options: TritonOptions) -> None:
    """Parse every config.pbtxt with Triton's ModelConfig and check it against the bundle; check
    the version folders hold what the backend loads."""
    repo = Path(repo)
    for name, spec in served_specs(bundle).items():
        where = repo / name / CONFIG_FILE
        if not where.is_file():
            raise ExportError(f"{where} is missing")
        config = parse_config(where.read_text(), str(where))
        check_config(config, name, Signature.from_spec(name, spec), options, str(where))
        needed = [MODEL_FILE] + ([PYTHON_FILE] if options.backend == "python" else [])
        for file in needed:
            if not (repo / name / MODEL_VERSION / file).is_file():
                raise ExportError(f"{repo / name / MODEL_VERSION / file} is missing")
