"""``python -m offboard export``: trained checkpoints -> a model bundle (ONNX + manifest.json).

Writes into OUT:

    local_head.onnx   image [-1,3,H,W], goal [-1,2] -> embedding [-1,C,h,w], router_features [-1,F],
                      action [-1,2]                              (runs on the car)
    cloud_head.onnx   embedding [-1,C,h,w], goal [-1,2] -> action [-1,2]  (the server; dynamic batch)
    cloud_raw.onnx    image [-1,3,H,W], goal [-1,2] -> action [-1,2]      (cloud on the raw image)
    manifest.json     onboard.bundle format: names, shapes, dtypes, preprocessing, sha256, the
                      training config and figures, evaluation figures (kept from an earlier
                      manifest, or merged from --evaluation FILE)
    checkpoints/      the state_dicts the ONNX files came from (verify-models re-runs them for
                      parity)

ONNX export: the TorchScript exporter (``dynamo=False``), opset 17, constant folding, batch
dimension dynamic.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path
from typing import Any

import torch
from torch import nn

from firmware_bridge.geometry import DEFAULT_LIMITS
from offboard.checkpoints import FILES, TrainedModels, load_models
from offboard.models import ModelConfig, ParamCounts, count_params
from onboard.bundle import Bundle, BundleError, TensorSpec, write_manifest

OPSET = 17
ONNX_FILES = {"local_head": "local_head.onnx", "cloud_head": "cloud_head.onnx",
              "cloud_raw": "cloud_raw.onnx"}


def tensor_specs(cfg: ModelConfig) -> dict[str, tuple[list[TensorSpec], list[TensorSpec]]]:
    """The bundle contract per model kind (names, shapes with -1 for the batch, dtypes)."""
    h, w = cfg.image_size
    image = TensorSpec("image", (-1, 3, h, w), "float32")
    goal = TensorSpec("goal", (-1, 2), "float32")
    embedding = TensorSpec("embedding", (-1, *cfg.embedding_shape), "float32")
    action = TensorSpec("action", (-1, 2), "float32")
    return {
        "local_head": ([image, goal], [embedding,
                                       TensorSpec("router_features", (-1, cfg.router_dim),
                                                  "float32"), action]),
        "cloud_head": ([embedding, goal], [action]),
        "cloud_raw": ([image, goal], [action]),
    }


def export_onnx(model: nn.Module, inputs: list[TensorSpec], outputs: list[TensorSpec],
                path: Path) -> None:
    model.eval()
    dummy = tuple(torch.zeros((2, *t.shape[1:]), dtype=torch.float32) for t in inputs)
    dynamic = {t.name: {0: "batch"} for t in (*inputs, *outputs)}
    tmp = path.with_suffix(".tmp.onnx")
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the exporter's deprecation notice for dynamo=False
        torch.onnx.export(model, dummy, str(tmp), dynamo=False, opset_version=OPSET,
                          input_names=[t.name for t in inputs],
                          output_names=[t.name for t in outputs],
                          dynamic_axes=dynamic, do_constant_folding=True)
    tmp.replace(path)


def model_for(kind: str, models: TrainedModels) -> nn.Module:
    if kind == "local_head":
        assert models.local is not None
        return models.local
    if kind == "cloud_head":
        assert models.cloud is not None
        return models.cloud.head
    assert models.cloud_raw is not None
    return models.cloud_raw


def params_of(models: TrainedModels) -> ParamCounts:
    assert models.cloud and models.local and models.cloud_raw
    return ParamCounts(extractor=count_params(models.cloud.extractor),
                       local_head=count_params(models.local.head),
                       cloud_head=count_params(models.cloud.head),
                       cloud_raw=count_params(models.cloud_raw))


def export_bundle(checkpoints: str | Path, out: str | Path, name: str | None = None,
                  evaluation: dict[str, Any] | None = None) -> Bundle:
    """Export all three models and write a validated bundle in ``out``."""
    src = Path(checkpoints)
    ckpt_dir = src / "checkpoints" if (src / "checkpoints").is_dir() else src
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    models = load_models(ckpt_dir)
    specs = tensor_specs(models.cfg)
    for kind, (ins, outs) in specs.items():
        export_onnx(model_for(kind, models), ins, outs, out / ONNX_FILES[kind])
    dest = out / "checkpoints"
    if dest.resolve() != ckpt_dir.resolve():
        dest.mkdir(exist_ok=True)
        for f in FILES.values():
            shutil.copy2(ckpt_dir / f, dest / f)

    training = _training_section(src, ckpt_dir, models)
    previous = _previous_manifest(out)
    merged_eval = {**previous.get("evaluation", {}), **(evaluation or {})}
    counts = params_of(models)
    action = training.pop("action", None) or DEFAULT_LIMITS.action_scale()
    c, h, w = models.cfg.embedding_shape
    extra = {
        "params": {"local": counts.local, "cloud": counts.cloud, "cloud_raw": counts.cloud_raw,
                   "extractor": counts.extractor, "local_head": counts.local_head,
                   "cloud_head": counts.cloud_head},
        "embedding": {"shape": [c, h, w], "bytes_fp16": 2 * c * h * w,
                      "wire_dtypes": ["float16", "float32"]},
        "router_features": router_feature_layout(models.cfg),
        "model_config": models.cfg.to_json(),
        "onnx": {"opset": OPSET, "exporter": "torch.onnx.export(dynamo=False)",
                 "torch": torch.__version__},
        "training": training,
        "evaluation": merged_eval,
    }
    return write_manifest(
        out, name=name or out.name, preprocessing=models.preprocessing,
        steering_max_rad=float(action["steering_max_rad"]),
        speed_max_mps=float(action["speed_max_mps"]),
        models={kind: (ONNX_FILES[kind], ins, outs) for kind, (ins, outs) in specs.items()},
        extra=extra)


def router_feature_layout(cfg: ModelConfig) -> dict[str, Any]:
    """Where each router feature comes from (offsets into router_features)."""
    c, p = cfg.embedding_channels, cfg.router_pool
    parts = [("embedding_avgpool", c * p * p, f"embedding average-pooled to {p}x{p}"),
             ("embedding_stats", 4 * c, "per channel: mean, std, min, max of the embedding"),
             ("goal_features", cfg.local_goal_hidden, "the local head's goal-MLP output"),
             ("local_action", 2, "the local action (steering, speed), normalised")]
    layout, offset = [], 0
    for key, n, what in parts:
        layout.append({"name": key, "offset": offset, "size": n, "what": what})
        offset += n
    return {"dim": offset, "layout": layout}


def _training_section(src: Path, ckpt_dir: Path, models: TrainedModels) -> dict[str, Any]:
    for candidate in (src / "train.json", ckpt_dir.parent / "train.json"):
        if candidate.is_file():
            t = json.loads(candidate.read_text())
            phases = {k: {m: v for m, v in p.items() if m != "history"}
                      for k, p in t.get("phases", {}).items()}
            return {"config": t.get("config"), "dataset": t.get("dataset"), "phases": phases,
                    "versions": t.get("versions"), "device": t.get("device"),
                    "action": t.get("action")}
    return {"phases": {k: {"epoch": m.get("epoch"), "val_loss": m.get("val_loss")}
                       for k, m in models.meta.items()}}


def _previous_manifest(out: Path) -> dict[str, Any]:
    try:
        return json.loads((out / "manifest.json").read_text())
    except (OSError, json.JSONDecodeError):
        return {}


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("export", help="export trained checkpoints to an ONNX model bundle",
                              description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoints", required=True,
                   help="training output folder (models/NAME) or its checkpoints/ folder")
    p.add_argument("--out", required=True, help="bundle folder to write (may be the same)")
    p.add_argument("--name", default=None, help="bundle name (default: the folder's name)")
    p.add_argument("--evaluation", default=None,
                   help="JSON file of evaluation figures to record in the manifest")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_main)


def _main(args: argparse.Namespace) -> int:
    evaluation = None
    if args.evaluation:
        evaluation = json.loads(Path(args.evaluation).read_text())
    try:
        bundle = export_bundle(args.checkpoints, args.out, args.name, evaluation)
    except (BundleError, ValueError) as e:
        print(f"export failed: {e}", file=sys.stderr)
        return 1
    files = {s.path.name: s.sha256 for s in bundle.models.values()}
    if args.json:
        print(json.dumps({"bundle": str(bundle.root), "files": files}))
    else:
        for f, digest in files.items():
            print(f"{bundle.root / f}  sha256 {digest[:16]}...")
        print(f"next: python -m offboard verify-models {bundle.root} --json")
    return 0
