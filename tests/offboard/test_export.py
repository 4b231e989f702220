"""Export: the bundle contract, torch vs onnxruntime parity, and bundle validation errors."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from offboard.checkpoints import CheckpointError, load_models, save_checkpoint
from offboard.cli import main
from offboard.export import export_bundle
from offboard.models import LocalPolicy
from offboard.verify import verify_models
from onboard.bundle import BundleError, load_bundle
from onboard.inference import OnnxModel

REPORT_KEYS = {"ok", "parity_max_abs", "params", "embedding_bytes_fp16", "files"}


@pytest.fixture
def bundle_copy(exported_bundle: Path, tmp_path: Path) -> Path:
    dst = tmp_path / "bundle"
    shutil.copytree(exported_bundle, dst)
    return dst


def _edit_manifest(root: Path, edit) -> None:
    m = json.loads((root / "manifest.json").read_text())
    edit(m)
    (root / "manifest.json").write_text(json.dumps(m))


def test_bundle_contract(exported_bundle: Path, tiny_cfg) -> None:
    b = load_bundle(exported_bundle)
    assert set(b.models) == {"local_head", "cloud_head", "cloud_raw"}
    lh = b.model("local_head")
    assert [t.name for t in lh.inputs] == ["image", "goal"]
    assert [t.name for t in lh.outputs] == ["embedding", "router_features", "action"]
    assert lh.input("image").shape == (-1, 3, 96, 96)
    assert lh.output("router_features").shape == (-1, tiny_cfg.router_dim)
    assert b.embedding_shape == (1, 24, 24)
    assert [t.name for t in b.model("cloud_head").inputs] == ["embedding", "goal"]
    assert [t.name for t in b.model("cloud_raw").inputs] == ["image", "goal"]
    m = b.manifest
    assert m["embedding"]["bytes_fp16"] == 1152
    assert m["router_features"]["dim"] == tiny_cfg.router_dim
    assert m["params"]["local"] * 5 <= m["params"]["cloud"]
    assert m["preprocessing"]["mean"] == [0.5, 0.45, 0.4]
    assert m["onnx"]["opset"] == 17
    assert {"training", "evaluation", "model_config"} <= set(m)


def test_dynamic_batch(exported_bundle: Path) -> None:
    b = load_bundle(exported_bundle)
    rng = np.random.default_rng(0)
    head = OnnxModel.load(b.model("cloud_head"))
    for n in (1, 5):
        out = head.run({"embedding": rng.normal(size=(n, 1, 24, 24)).astype(np.float32),
                        "goal": rng.normal(size=(n, 2)).astype(np.float32)})
        assert out["action"].shape == (n, 2)


def test_verify_parity_and_report(exported_bundle: Path, dataset_dir: Path) -> None:
    report, problems = verify_models(exported_bundle, data=dataset_dir, frames=8)
    assert problems == [] and report["ok"]
    assert set(report) == REPORT_KEYS
    assert report["parity_max_abs"] <= 1e-4
    assert report["embedding_bytes_fp16"] == 1152
    assert set(report["params"]) == {"local", "cloud"}
    assert set(report["files"]) == {"local_head.onnx", "cloud_head.onnx", "cloud_raw.onnx"}
    assert all(f["checker"] == "ok" and f["sha256_ok"] for f in report["files"].values())


def test_verify_cli_prints_exactly_the_report(exported_bundle: Path, capsys) -> None:
    assert main(["verify-models", str(exported_bundle), "--json", "--frames", "4"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert set(report) == REPORT_KEYS and report["ok"] is True


def test_reexport_keeps_evaluation_figures(bundle_copy: Path) -> None:
    export_bundle(bundle_copy, bundle_copy, evaluation={"local": {"high": {"NS": 50.0}}})
    export_bundle(bundle_copy, bundle_copy)
    assert load_bundle(bundle_copy).manifest["evaluation"] == {"local": {"high": {"NS": 50.0}}}


# -- validation errors -----------------------------------------------------------------------------


def test_missing_bundle_and_manifest(tmp_path: Path) -> None:
    with pytest.raises(BundleError, match="does not exist"):
        load_bundle(tmp_path / "nope")
    with pytest.raises(BundleError, match="manifest.json is missing"):
        load_bundle(tmp_path)


def test_missing_file(bundle_copy: Path) -> None:
    (bundle_copy / "cloud_head.onnx").unlink()
    with pytest.raises(BundleError, match="cloud_head.onnx is missing"):
        load_bundle(bundle_copy)
    report, problems = verify_models(bundle_copy)
    assert not report["ok"] and "missing" in problems[0]


def test_corrupt_file(bundle_copy: Path) -> None:
    path = bundle_copy / "local_head.onnx"
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(BundleError, match="corrupt"):
        load_bundle(bundle_copy)
    report, problems = verify_models(bundle_copy)
    assert not report["ok"] and not report["files"]["local_head.onnx"]["sha256_ok"]


def test_mismatched_embedding_shape(bundle_copy: Path) -> None:
    def edit(m):
        m["models"]["cloud_head"]["inputs"][0]["shape"] = [-1, 2, 12, 12]

    _edit_manifest(bundle_copy, edit)
    with pytest.raises(BundleError, match="embedding"):
        load_bundle(bundle_copy)


def test_bad_json(bundle_copy: Path) -> None:
    (bundle_copy / "manifest.json").write_text('{"format": "unilcd-bundle/1", ')
    with pytest.raises(BundleError, match="not valid JSON"):
        load_bundle(bundle_copy)
    report, _ = verify_models(bundle_copy)
    assert report["ok"] is False


def test_manifest_names_not_in_graph(bundle_copy: Path) -> None:
    def edit(m):
        m["models"]["local_head"]["outputs"][1]["name"] = "features"

    _edit_manifest(bundle_copy, edit)
    with pytest.raises(BundleError, match="'features' is not in the graph"):
        OnnxModel.load(load_bundle(bundle_copy).model("local_head"))


def test_verify_needs_checkpoints(bundle_copy: Path) -> None:
    shutil.rmtree(bundle_copy / "checkpoints")
    report, problems = verify_models(bundle_copy)
    assert not report["ok"] and any("checkpoint" in p for p in problems)


def test_parity_catches_swapped_weights(bundle_copy: Path, tiny_cfg, pre) -> None:
    # checkpoints that are not the ones the ONNX came from: verify must fail on parity
    models = load_models(bundle_copy / "checkpoints")
    for p in models.cloud_raw.parameters():
        p.data.mul_(1.5)
    save_checkpoint(bundle_copy / "checkpoints" / "cloud_raw.pt", "cloud_raw", models.cloud_raw,
                    tiny_cfg, pre)
    report, problems = verify_models(bundle_copy, frames=4)
    assert not report["ok"] and report["parity_max_abs"] > 1e-4


def test_local_on_another_extractor_is_refused(bundle_copy: Path, tiny_cfg, pre) -> None:
    save_checkpoint(bundle_copy / "checkpoints" / "local.pt", "local", LocalPolicy(tiny_cfg),
                    tiny_cfg, pre)
    with pytest.raises(CheckpointError, match="another extractor"):
        load_models(bundle_copy / "checkpoints")


def test_pickled_model_is_refused(bundle_copy: Path) -> None:
    (bundle_copy / "checkpoints" / "cloud.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="unreadable"):
        load_models(bundle_copy / "checkpoints")


def test_local_head_with_its_own_sizes_on_the_cloud_extractor(bundle_copy: Path, tiny_cfg,
                                                              pre) -> None:
    # a local head retrained with other local sizes (train-policies --phases local --model ...)
    # on the same extractor: the bundle takes the local sizes from local.pt
    from dataclasses import replace

    models = load_models(bundle_copy / "checkpoints")
    cfg = replace(tiny_cfg, local_pool=3, local_hidden=(8,))
    assert cfg.shared_part() == tiny_cfg.shared_part() and cfg != tiny_cfg
    save_checkpoint(bundle_copy / "checkpoints" / "local.pt", "local",
                    LocalPolicy(cfg, models.cloud.extractor), cfg, pre)
    again = load_models(bundle_copy / "checkpoints")
    assert again.cfg == cfg and again.local.head.pool.output_size == 3
    other = replace(tiny_cfg, stem_width=16)
    save_checkpoint(bundle_copy / "checkpoints" / "local.pt", "local", LocalPolicy(other),
                    other, pre)
    with pytest.raises(CheckpointError, match="another model config"):
        load_models(bundle_copy / "checkpoints")


def test_verify_checks_the_evaluation_suites_extra_routers(bundle_copy: Path) -> None:
    from offboard.router_export import install_extra_router

    shipped = Path(__file__).resolve().parents[2] / "models" / "default" / "routers"
    install_extra_router(bundle_copy, shipped / "unilcd.onnx", "unilcd", {"training": {}})
    report, problems = verify_models(bundle_copy, frames=2)
    assert report["routers"]["unilcd"]["loads"] and report["routers"]["unilcd"]["sha256_ok"]
    assert not [p for p in problems if "router unilcd" in p]
    (bundle_copy / "routers" / "unilcd.onnx").write_bytes(b"not a model")
    report, problems = verify_models(bundle_copy, frames=2)
    found = [p for p in problems if "router unilcd" in p]
    assert not report["ok"] and not report["routers"]["unilcd"]["loads"]
    assert any("sha256" in p for p in found) and any("does not load" in p for p in found)
