"""offboard export-triton / export-kserve: what Triton's ModelConfig and KServe's models accept,
the same contract as `offboard serve`, and bad input that leaves nothing behind."""

from __future__ import annotations

import json
import py_compile
import shutil
from pathlib import Path

import numpy as np
import onnxruntime as ort
import pytest

from offboard.cli import main
from offboard.serving import kserve, triton
from offboard.serving.bench import default_models_dir
from offboard.serving.server import InferenceServer, ServerConfig
from onboard.bundle import load_bundle, sha256_file
from onboard.cloud.oip import open_inference_grpc_pb2 as pb
from tests.offboard.serving.helpers import action_of, stub_for, tensor_request

pytest.importorskip("tritonclient.grpc.model_config_pb2")
DEFAULT = default_models_dir()


def one_line_error(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and "Traceback" not in err[0], err
    return err[0]


def leftovers(parent: Path) -> list[str]:
    return sorted(p.name for p in parent.iterdir()) if parent.exists() else []


@pytest.mark.parametrize("command", ["export-triton", "export-kserve"])
def test_commands_have_help(command, capsys):
    with pytest.raises(SystemExit) as e:
        main([command, "--help"])
    assert e.value.code == 0 and "usage:" in capsys.readouterr().out


@pytest.fixture(scope="module")
def default_repo(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("triton") / "repo"
    assert main(["export-triton", "--models", str(DEFAULT), "--out", str(out), "--max-batch",
                 "16", "--queue-delay-us", "500", "--instances", "2", "--json"]) == 0
    return out


def test_the_repository_serves_what_offboard_serve_serves(default_repo):
    """Names, inputs, outputs and dims of every config.pbtxt (parsed by Triton's ModelConfig)
    are those `offboard serve` reports in ModelMetadata, with FP16 inputs."""
    mc = triton.model_config_pb2()
    server = InferenceServer.from_bundle(DEFAULT, ServerConfig(port=0, log_every_s=0))
    with server:
        stub = stub_for(server)
        served = {name: stub.ModelMetadata(pb.ModelMetadataRequest(name=name), timeout=10)
                  for name in server.models}
    assert sorted(p.name for p in default_repo.iterdir() if p.is_dir()) == sorted(served)
    for name, meta in served.items():
        config = triton.parse_config((default_repo / name / "config.pbtxt").read_text())
        assert config.name == name and config.platform == "onnxruntime_onnx"
        assert config.max_batch_size == 16
        assert [(t.name, list(t.dims)) for t in config.input] == [
            (t.name, list(t.shape[1:])) for t in meta.inputs]
        assert [(t.name, list(t.dims)) for t in config.output] == [
            (t.name, list(t.shape[1:])) for t in meta.outputs]
        assert {mc.DataType.Name(t.data_type) for t in config.input} == {"TYPE_FP16"}
        assert [mc.DataType.Name(t.data_type) for t in config.output] == ["TYPE_FP32"]
        batching = config.dynamic_batching
        assert list(batching.preferred_batch_size) == [2, 4, 8, 16]
        assert batching.max_queue_delay_microseconds == 500
        assert [(g.count, mc.ModelInstanceGroup.Kind.Name(g.kind))
                for g in config.instance_group] == [(2, "KIND_CPU")]
        assert (default_repo / name / "1" / "model.onnx").is_file()


def test_the_exported_graph_answers_fp16_as_the_server_does(default_repo):
    """model.onnx takes the car's FP16 request and gives the bundled server's action."""
    server = InferenceServer.from_bundle(DEFAULT, ServerConfig(port=0, log_every_s=0))
    session = ort.InferenceSession(str(default_repo / "cloud_head" / "1" / "model.onnx"))
    assert {i.name: i.type for i in session.get_inputs()} == {
        "embedding": "tensor(float16)", "goal": "tensor(float16)"}
    with server:
        for seed in range(3):
            request, arrays = tensor_request("cloud_head", "FP16", rows=2, seed=seed)
            served = action_of(stub_for(server).ModelInfer(request, timeout=10))
            feeds = {k: v.astype(np.float16) for k, v in arrays.items()}
            np.testing.assert_array_equal(session.run(None, feeds)[0], served)


def test_provenance_records_the_bundles_sha256(default_repo):
    record = json.loads((default_repo / "unilcd_export.json").read_text())
    bundle = load_bundle(DEFAULT)
    assert record["bundle_manifest_sha256"] == sha256_file(DEFAULT / "manifest.json")
    for name, entry in record["models"].items():
        assert entry["source_sha256"] == bundle.models[name].sha256
        assert entry["model_onnx_sha256"] == sha256_file(default_repo / name / "1" / "model.onnx")
        assert bundle.models[name].sha256 in (default_repo / name / "config.pbtxt").read_text()


def test_python_backend_and_gpu(bundle_dir, tmp_path):
    out = tmp_path / "repo"
    assert main(["export-triton", "--models", str(bundle_dir), "--out", str(out), "--backend",
                 "python", "--gpu"]) == 0
    mc = triton.model_config_pb2()
    for name in ("cloud_head", "cloud_raw"):
        config = triton.parse_config((out / name / "config.pbtxt").read_text())
        assert config.backend == "python" and not config.platform
        assert mc.ModelInstanceGroup.Kind.Name(config.instance_group[0].kind) == "KIND_GPU"
        model_py = out / name / "1" / "model.py"
        py_compile.compile(str(model_py), doraise=True)
        assert "class TritonPythonModel" in model_py.read_text()


def test_the_checker_refuses_a_config_that_differs(default_repo):
    """check_config fails on each way a config can drift from the bundle (datatype, dims, name)."""
    sig = triton.Signature.from_spec("cloud_head", load_bundle(DEFAULT).models["cloud_head"])
    options = triton.TritonOptions()
    text = (default_repo / "cloud_head" / "config.pbtxt").read_text()
    triton.check_config(triton.parse_config(text), "cloud_head", sig, options)
    for old, new, words in [("TYPE_FP16", "TYPE_FP32", "inputs are"),
                            ("dims: 24\n", "dims: 23\n", "inputs are"),
                            ('name: "cloud_head"', 'name: "cloud"', "the folder is"),
                            ("max_batch_size: 16", "max_batch_size: 0", "max_batch_size is 0")]:
        with pytest.raises(triton.ExportError, match=words):
            triton.check_config(triton.parse_config(text.replace(old, new, 1)), "cloud_head",
                                sig, options)
    with pytest.raises(triton.ExportError, match="not a valid Triton ModelConfig"):
        triton.parse_config(text.replace("max_batch_size", "max_batch"))


def bundle_without_cloud_head(src: Path, dest: Path) -> Path:
    shutil.copytree(src, dest)
    manifest = json.loads((dest / "manifest.json").read_text())
    for kind in ("cloud_head", "cloud_raw"):
        manifest["models"].pop(kind, None)
    (dest / "manifest.json").write_text(json.dumps(manifest))
    return dest


@pytest.mark.parametrize("extra,words", [
    (["--backend", "tensorflow"], "unknown backend 'tensorflow'"),
    (["--max-batch", "0"], "--max-batch must be >= 1"),
    (["--max-batch", "-3"], "--max-batch must be >= 1"),
    (["--instances", "0"], "--instances must be >= 1"),
    (["--queue-delay-us", "-1"], "--queue-delay-us must be >= 0"),
    ("no-cloud-head", "has no cloud_head"),
])
def test_bad_input_is_one_clear_error_and_writes_nothing(extra, words, bundle_dir, tmp_path,
                                                         capsys):
    models = bundle_dir
    if extra == "no-cloud-head":
        models, extra = bundle_without_cloud_head(bundle_dir, tmp_path / "bundle"), []
    parent = tmp_path / "out"
    parent.mkdir()
    assert main(["export-triton", "--models", str(models), "--out", str(parent / "repo"),
                 *extra]) == 2
    assert words in one_line_error(capsys)
    assert leftovers(parent) == []


def test_a_failure_midway_leaves_no_partial_repository(bundle_dir, tmp_path, monkeypatch):
    """The second model fails after the first was written: no repo, no temp folder."""
    real = triton.check_same_actions
    calls = []

    def fail_second(*args, **kw):
        calls.append(1)
        if len(calls) == 2:
            raise triton.ExportError("simulated failure on the second model")
        return real(*args, **kw)

    monkeypatch.setattr(triton, "check_same_actions", fail_second)
    parent = tmp_path / "out"
    with pytest.raises(triton.ExportError, match="simulated"):
        triton.export_triton(bundle_dir, parent / "repo")
    assert len(calls) == 2 and leftovers(parent) == []


def test_an_existing_out_is_not_touched(bundle_dir, tmp_path, capsys):
    out = tmp_path / "repo"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    assert main(["export-triton", "--models", str(bundle_dir), "--out", str(out)]) == 2
    assert "already exists" in one_line_error(capsys)
    assert leftovers(out) == ["keep.txt"]


# -- KServe -----------------------------------------------------------------------------------

def test_export_kserve_yaml_structure(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("UNILCD_KSERVE_PYTHON", str(tmp_path / "none"))  # structure only here
    out = tmp_path / "isvc.yaml"
    assert main(["export-kserve", "--models", str(DEFAULT), "--storage-uri",
                 "s3://fleet/unilcd/repo", "--out", str(out), "--gpu", "--min-replicas", "2",
                 "--max-replicas", "6", "--token-secret", "unilcd-token"]) == 0
    doc = kserve.load_yaml(out.read_text())
    assert doc["apiVersion"] == "serving.kserve.io/v1beta1" and doc["kind"] == "InferenceService"
    predictor = doc["spec"]["predictor"]
    assert (predictor["minReplicas"], predictor["maxReplicas"]) == (2, 6)
    model = predictor["model"]
    assert model["modelFormat"] == {"name": "triton"} and model["runtime"] == "kserve-tritonserver"
    assert model["protocolVersion"] == "v2" and model["storageUri"] == "s3://fleet/unilcd/repo"
    assert model["ports"] == [{"name": "h2c", "protocol": "TCP", "containerPort": 9000}]
    assert model["resources"]["limits"]["nvidia.com/gpu"] == "1"
    assert model["env"][0]["valueFrom"]["secretKeyRef"] == {"name": "unilcd-token",
                                                             "key": "token"}
    assert "authorization=Bearer $(UNILCD_CLOUD_TOKEN)" in model["args"][0]
    assert "unilcd-token" not in model["args"][0]  # the token itself never in the YAML


@pytest.mark.parametrize("extra,words", [
    (["--storage-uri", "bucket/repo"], "storage URI 'bucket/repo'"),
    (["--storage-uri", "s3://"], "storage URI 's3://'"),
    (["--storage-uri", "s3://b/r", "--min-replicas", "3", "--max-replicas", "2"], "replicas"),
    (["--storage-uri", "s3://b/r", "--name", "Unilcd_Cloud"], "DNS-1035"),
])
def test_export_kserve_bad_input(extra, words, tmp_path, capsys):
    parent = tmp_path / "out"
    parent.mkdir()
    assert main(["export-kserve", "--models", str(DEFAULT), "--out", str(parent / "i.yaml"),
                 *extra]) == 2
    assert words in one_line_error(capsys)
    assert leftovers(parent) == []


def test_export_kserve_needs_a_cloud_head(bundle_dir, tmp_path, capsys):
    models = bundle_without_cloud_head(bundle_dir, tmp_path / "bundle")
    assert main(["export-kserve", "--models", str(models), "--storage-uri", "s3://b/r", "--out",
                 str(tmp_path / "i.yaml")]) == 2
    assert "has no cloud_head" in one_line_error(capsys)
    assert not (tmp_path / "i.yaml").exists()


def random_document(rng: np.random.Generator, depth: int = 0):
    """Nested mappings and lists of awkward scalars (quotes, colons, dashes, unicode, empties)."""
    scalars = ["", "a: b", "- x", '"q"', "#", "é ü", "multi\nline", "  pad  ", "1", 0, -7, 2.5,
               True, False, None, "true", "null"]
    kind = rng.integers(0, 4) if depth < 4 else 3
    if kind == 0:
        keys = ["name", "a.b/c", "with space", "x:y", "-k", "k"]
        return {str(rng.choice(keys)) + str(i): random_document(rng, depth + 1)
                for i in range(int(rng.integers(0, 4)))}
    if kind == 1:
        return [random_document(rng, depth + 1) for _ in range(int(rng.integers(0, 4)))]
    return scalars[int(rng.integers(0, len(scalars)))]


def test_the_yaml_writer_reads_back_what_it_wrote():
    rng = np.random.default_rng(0)
    for _ in range(300):
        doc = {"root": random_document(rng)}
        assert kserve.load_yaml(kserve.dump_yaml(doc)) == doc
    with pytest.raises(ValueError):
        kserve.load_yaml("a: 1\n  b: 2\n")


def test_the_yaml_is_what_pyyaml_reads_when_installed():
    yaml = pytest.importorskip("yaml")
    rng = np.random.default_rng(1)
    for _ in range(200):
        doc = {"root": random_document(rng)}
        assert yaml.safe_load(kserve.dump_yaml(doc)) == doc


@pytest.mark.kserve
def test_the_kserve_sdk_accepts_the_inference_service_and_refuses_a_typo():
    """Opt-in (`make test-kserve`): the SDK's V1beta1InferenceService in its own environment
    (it pins protobuf < 7, the project needs >= 7.35)."""
    if kserve.kserve_python() is None:
        try:
            import kserve as _sdk  # noqa: F401
        except ImportError:
            pytest.skip("no kserve SDK: `make test-kserve` makes .venv-kserve "
                        "(or set UNILCD_KSERVE_PYTHON)")
    isvc = kserve.build_inference_service("gs://fleet/repo", gpu=True, min_replicas=1,
                                          max_replicas=3, token_secret="tok")
    assert kserve.validate_with_sdk(isvc) is not None
    typo = json.loads(json.dumps(isvc))
    typo["spec"]["predictor"]["model"]["storageURI"] = typo["spec"]["predictor"]["model"].pop(
        "storageUri")
    with pytest.raises(kserve.ExportError, match="storageURI"):
        kserve.validate_with_sdk(typo)
    wrong_type = json.loads(json.dumps(isvc))
    wrong_type["spec"]["predictor"]["minReplicas"] = "1"
    with pytest.raises(kserve.ExportError, match="minReplicas must be int"):
        kserve.validate_with_sdk(wrong_type)
